//! The websocket server: one thread and one [`PolicySession`] per connection.
//!
//! A connection is an episode stream: on connect the server sends its metadata, then answers
//! every binary frame (a msgpack observation or control message) with one binary frame. Bad
//! input is answered with a text frame (openpi's client raises it as the server's error) and the
//! connection is closed; the server goes on serving the others. The accept loop and every
//! connection poll the stop flag, so SIGINT/SIGTERM end the server within a poll period.
//! Connection threads are named `conn-<id>`, the id of the server's log lines.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use tungstenite::protocol::WebSocketConfig;
use tungstenite::protocol::frame::CloseFrame;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::{Message, WebSocket};
use tvcache_methods::{Method, RouterConfig};
use tvcache_model::Vla;
use tvcache_runtime::{Observation, PolicySession, StepOutput};
use tvcache_types::{Frame, Retention};

use crate::ServeError;
use crate::msgpack::{self, Limits, Writer};
use crate::request::{self, Expect, Request};

/// How often the accept loop and idle connections look at the stop flag.
const POLL: Duration = Duration::from_millis(100);
/// How long a client may take to send its HTTP request line and headers.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// How long a reply may wait for a client that does not read.
const WRITE_TIMEOUT: Duration = Duration::from_secs(10);

/// What the server serves and its limits.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// The policy, shared by every connection's session.
    pub model: Arc<Vla>,
    /// How the model is named in the metadata (its directory, as given).
    pub model_name: String,
    /// The caching or pruning method of every session.
    pub method: Method,
    /// Its token retention.
    pub retention: Retention,
    /// Its routing parameters.
    pub router: RouterConfig,
    /// Connections served at once; one more is answered "server busy" and closed.
    pub max_sessions: usize,
    /// A connection that sends nothing for this long is closed.
    pub idle_timeout: Duration,
    /// Largest message accepted, bytes (the websocket layer refuses larger ones before
    /// buffering them whole).
    pub max_message_bytes: usize,
    /// Longest instruction, UTF-8 bytes.
    pub max_prompt_bytes: usize,
    /// Print a line per connection to stderr.
    pub log: bool,
}

impl ServeConfig {
    /// Default largest message: 8 MiB, some thirty times a 224×224 observation (150 KiB) and
    /// room for several cameras; our choice.
    pub const MAX_MESSAGE_BYTES: usize = 8 << 20;
    /// Default longest instruction: 1 KiB, far beyond any robot instruction and the 1 024
    /// positions of the bundled model's context; our choice.
    pub const MAX_PROMPT_BYTES: usize = 1024;
    /// Default connections at once: 4, our choice (each gets its own session on a shared
    /// model; the cores are shared too, so more clients only queue).
    pub const MAX_SESSIONS: usize = 4;
    /// Default idle timeout: 5 minutes, our choice (long enough for a simulator's reset).
    pub const IDLE_TIMEOUT: Duration = Duration::from_secs(300);

    /// What requests are checked against.
    fn expect(&self) -> Expect {
        let cfg = self.model.config();
        Expect {
            image: cfg.grid.image_size(),
            cameras: cfg.grid.cameras(),
            proprio: cfg.proprio_dim,
            max_prompt_bytes: self.max_prompt_bytes,
        }
    }

    /// The metadata map sent on connect (see `docs/serving.md`).
    fn metadata(&self) -> Vec<u8> {
        let cfg = self.model.config();
        let (h, w) = cfg.grid.image_size();
        let mut keys: Vec<String> = (0..cfg.grid.cameras())
            .map(|c| request::image_keys(c)[0].clone())
            .collect();
        if cfg.proprio_dim > 0 {
            keys.push(request::STATE_KEY.to_owned());
        }
        keys.push(request::PROMPT_KEY.to_owned());
        let mut m = Writer::default();
        m.map(13);
        m.str("server")
            .str(concat!("tvcache ", env!("CARGO_PKG_VERSION")));
        m.str("model").str(&self.model_name);
        m.str("method").str(&self.method.to_string());
        m.str("retention").f64(self.retention.get());
        m.str("action_dim").uint(cfg.action_dim as u64);
        m.str("chunk").uint(cfg.chunk as u64);
        m.str("image_size").array(2).uint(h as u64).uint(w as u64);
        m.str("cameras").uint(cfg.grid.cameras() as u64);
        m.str("proprio_dim").uint(cfg.proprio_dim as u64);
        m.str("observation_keys").array(keys.len());
        for k in &keys {
            m.str(k);
        }
        m.str("action_units").str(if cfg.action_bounds.is_some() {
            "robot"
        } else {
            "normalised"
        });
        m.str("max_message_bytes")
            .uint(self.max_message_bytes as u64);
        m.str("max_prompt_bytes").uint(self.max_prompt_bytes as u64);
        m.buf
    }
}

/// A bound policy server.
#[derive(Debug)]
pub struct Server {
    listener: TcpListener,
    shared: Arc<Shared>,
}

#[derive(Debug)]
struct Shared {
    config: ServeConfig,
    expect: Expect,
    metadata: Vec<u8>,
    active: AtomicUsize,
    next_id: AtomicU64,
}

impl Server {
    /// Binds to `addr`; the model and method are checked here, before any client connects.
    pub fn bind(
        addr: impl ToSocketAddrs + std::fmt::Display,
        config: ServeConfig,
    ) -> Result<Server, ServeError> {
        // A session is built once here so that a method the model cannot run fails at start-up.
        PolicySession::new(
            Arc::clone(&config.model),
            config.method,
            &config.router,
            config.retention,
        )?;
        let listener = TcpListener::bind(&addr).map_err(|source| ServeError::Bind {
            addr: addr.to_string(),
            source,
        })?;
        listener.set_nonblocking(true)?;
        let shared = Shared {
            expect: config.expect(),
            metadata: config.metadata(),
            config,
            active: AtomicUsize::new(0),
            next_id: AtomicU64::new(1),
        };
        Ok(Server {
            listener,
            shared: Arc::new(shared),
        })
    }

    /// The address it listens on (with the port the system chose for port 0).
    pub fn local_addr(&self) -> Result<SocketAddr, ServeError> {
        Ok(self.listener.local_addr()?)
    }

    /// Serves until `stop` is set, then closes every connection and returns once their
    /// threads have finished.
    pub fn run(&self, stop: &AtomicBool) -> Result<(), ServeError> {
        thread::scope(|scope| {
            while !stop.load(Ordering::Relaxed) {
                match self.listener.accept() {
                    Ok((stream, peer)) => {
                        let shared = &*self.shared;
                        let id = shared.next_id.fetch_add(1, Ordering::Relaxed);
                        let spawned = thread::Builder::new()
                            .name(format!("conn-{id}"))
                            .spawn_scoped(scope, move || {
                                shared.connection(Socket(stream), peer, id, stop)
                            });
                        if let Err(e) = spawned {
                            // The stream went with the closure: the client sees the end.
                            shared.log(format_args!(
                                "connection {id} from {peer}: no thread for it: {e}"
                            ));
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => thread::sleep(POLL),
                    // A connection that failed before it was accepted (reset, out of file
                    // descriptors for a moment) does not stop the server.
                    Err(e) if transient(&e) => thread::sleep(POLL),
                    Err(e) => return Err(e.into()),
                }
            }
            Ok(())
        })
    }
}

fn transient(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::*;
    matches!(
        e.kind(),
        ConnectionAborted | ConnectionReset | Interrupted | TimedOut
    ) || e.raw_os_error().is_some_and(|n| n == 24 || n == 23) // EMFILE, ENFILE
}

/// A connection's TCP stream, whose reads and writes go on where a signal interrupted them.
///
/// SIGINT and SIGTERM, the server's stop signals, interrupt a blocking read or write on a socket
/// that has a timeout even though their handlers ask for restarted calls: signal(7) lists socket
/// calls under SO_RCVTIMEO/SO_SNDTIMEO among those never restarted. The kernel may deliver the
/// signal to any thread, and the connection whose thread took it ended without its close frame.
/// Reads still time out every poll period, so the stop flag is seen as promptly as before.
struct Socket(TcpStream);

/// Calls `io` again for as long as a signal interrupts it.
fn restarted<T>(mut io: impl FnMut() -> std::io::Result<T>) -> std::io::Result<T> {
    loop {
        match io() {
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            done => return done,
        }
    }
}

impl Read for Socket {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        restarted(|| self.0.read(buf))
    }
}

impl Write for Socket {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        restarted(|| self.0.write(buf))
    }

    fn flush(&mut self) -> std::io::Result<()> {
        restarted(|| self.0.flush())
    }
}

/// One slot of `max_sessions`, given back when dropped.
struct Slot<'a>(&'a AtomicUsize);

impl<'a> Slot<'a> {
    fn take(active: &'a AtomicUsize, max: usize) -> Option<Slot<'a>> {
        active
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < max).then_some(n + 1)
            })
            .ok()
            .map(|_| Slot(active))
    }
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// What a connection's first bytes ask for.
enum Opening {
    /// `GET /healthz`: answered 200 and closed, not a session.
    Health(usize),
    /// Anything else: the websocket handshake decides.
    WebSocket,
    /// Nothing arrived in time, or the client went away.
    Gone,
}

/// Looks at the request head without consuming it, so the websocket handshake still reads it.
fn opening(stream: &TcpStream) -> Opening {
    let mut buf = [0u8; 4096];
    let deadline = Instant::now() + HANDSHAKE_TIMEOUT;
    let mut seen = 0;
    loop {
        let n = match restarted(|| stream.peek(&mut buf)) {
            Ok(0) | Err(_) => return Opening::Gone,
            Ok(n) => n,
        };
        if let Some(end) = buf[..n].windows(4).position(|w| w == b"\r\n\r\n") {
            let line = buf[..end].split(|&b| b == b'\n').next().unwrap_or_default();
            let health = line.starts_with(b"GET /healthz ") || line.starts_with(b"HEAD /healthz ");
            return if health {
                Opening::Health(end + 4)
            } else {
                Opening::WebSocket
            };
        }
        if n == buf.len() {
            return Opening::WebSocket;
        }
        if Instant::now() > deadline {
            return Opening::Gone;
        }
        if n == seen {
            thread::sleep(Duration::from_millis(2));
        }
        seen = n;
    }
}

/// The state of one episode on a connection.
#[derive(Default)]
struct Episode {
    /// Queries answered since the episode started.
    queries: u64,
    /// Of the whole connection: queries and their summed inference time.
    total_queries: u64,
    infer_ms: f64,
    /// Summed msgpack decode + encode time of those queries.
    wire_ms: f64,
}

impl Shared {
    fn log(&self, msg: std::fmt::Arguments<'_>) {
        if self.config.log {
            eprintln!("{msg}");
        }
    }

    fn connection(&self, mut stream: Socket, peer: SocketAddr, id: u64, stop: &AtomicBool) {
        // Accepted sockets may inherit the listener's non-blocking mode on some systems.
        let tcp = &stream.0;
        let setup = tcp
            .set_nonblocking(false)
            .and_then(|()| tcp.set_read_timeout(Some(HANDSHAKE_TIMEOUT)))
            .and_then(|()| tcp.set_write_timeout(Some(WRITE_TIMEOUT)))
            .and_then(|()| tcp.set_nodelay(true));
        if setup.is_err() {
            return;
        }
        match opening(&stream.0) {
            Opening::Gone => return,
            Opening::Health(head) => {
                let mut sink = vec![0; head];
                if stream.read_exact(&mut sink).is_ok() {
                    let _ = stream.write_all(
                        b"HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\nContent-Length: 3\r\nConnection: close\r\n\r\nOK\n",
                    );
                }
                return;
            }
            Opening::WebSocket => {}
        }
        let ws_config = WebSocketConfig::default()
            .max_message_size(Some(self.config.max_message_bytes))
            .max_frame_size(Some(self.config.max_message_bytes));
        let mut ws = match tungstenite::accept_with_config(stream, Some(ws_config)) {
            Ok(ws) => ws,
            Err(e) => {
                self.log(format_args!(
                    "connection {id} from {peer}: handshake failed: {e}"
                ));
                return;
            }
        };
        let Some(_slot) = Slot::take(&self.active, self.config.max_sessions) else {
            let max = self.config.max_sessions;
            self.log(format_args!(
                "connection {id} from {peer}: refused, {max} sessions open"
            ));
            refuse(
                &mut ws,
                &format!(
                    "server busy: {max} sessions already open (tvcache serve --max-sessions {max})"
                ),
            );
            return;
        };
        self.log(format_args!("connection {id} from {peer}: opened"));
        let mut episode = Episode::default();
        let why = self.session(&mut ws, stop, &mut episode);
        let n = episode.total_queries.max(1) as f64;
        self.log(format_args!(
            "connection {id}: closed ({why}) after {} queries, means: infer {:.1} ms, wire {:.2} ms",
            episode.total_queries,
            episode.infer_ms / n,
            episode.wire_ms / n
        ));
    }

    /// Serves one connection until it ends; returns why it ended.
    fn session(&self, ws: &mut WebSocket<Socket>, stop: &AtomicBool, ep: &mut Episode) -> String {
        let cfg = &self.config;
        let mut session = match PolicySession::new(
            Arc::clone(&cfg.model),
            cfg.method,
            &cfg.router,
            cfg.retention,
        ) {
            Ok(s) => s,
            Err(e) => {
                let msg = format!("cannot start a session: {e}");
                refuse(ws, &msg);
                return msg;
            }
        };
        if ws
            .send(Message::Binary(self.metadata.clone().into()))
            .is_err()
            || ws.get_ref().0.set_read_timeout(Some(POLL)).is_err()
        {
            return "the client went away".to_owned();
        }
        let mut last = Instant::now();
        loop {
            if stop.load(Ordering::Relaxed) {
                close(ws, CloseCode::Away, "server shutting down");
                return "server shutting down".to_owned();
            }
            let bytes = match ws.read() {
                Ok(Message::Binary(bytes)) => bytes,
                Ok(Message::Text(_)) => {
                    let msg = "expected a binary frame holding a msgpack map, got a text frame";
                    refuse(ws, msg);
                    return msg.to_owned();
                }
                Ok(Message::Close(_)) => return "closed by the client".to_owned(),
                Ok(_) => continue, // ping, pong: tungstenite answers pings itself
                Err(tungstenite::Error::Io(e))
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    if last.elapsed() > cfg.idle_timeout {
                        let msg = format!("idle for {} s", cfg.idle_timeout.as_secs());
                        close(ws, CloseCode::Away, &msg);
                        return msg;
                    }
                    continue;
                }
                Err(tungstenite::Error::Capacity(e)) => {
                    let msg = format!(
                        "message too large: {e} (the limit is {} bytes, tvcache serve --max-message-mib)",
                        cfg.max_message_bytes
                    );
                    refuse(ws, &msg);
                    drain(&ws.get_ref().0);
                    return msg;
                }
                Err(e) => return format!("the client went away ({e})"),
            };
            last = Instant::now();
            match self.answer(&bytes, &mut session, ep) {
                Ok(reply) => {
                    if ws.send(Message::Binary(reply.into())).is_err() {
                        return "the client went away".to_owned();
                    }
                }
                Err(msg) => {
                    refuse(ws, &msg);
                    return msg;
                }
            }
        }
    }

    /// The reply to one binary frame, or the error line to send instead.
    fn answer(
        &self,
        bytes: &[u8],
        session: &mut PolicySession,
        ep: &mut Episode,
    ) -> Result<Vec<u8>, String> {
        let start = Instant::now();
        let value = msgpack::decode(bytes, Limits::WIRE).map_err(|e| e.to_string())?;
        let obs = match request::parse(&value, &self.expect).map_err(|e| e.0)? {
            Request::EpisodeStart => {
                session.reset();
                ep.queries = 0;
                let mut w = Writer::default();
                w.map(2)
                    .str(request::CTRL_KEY)
                    .str(request::EPISODE_START)
                    .str("ok")
                    .bool(true);
                return Ok(w.buf);
            }
            Request::Observe(obs) => obs,
        };
        let (h, w) = self.expect.image;
        let frames = obs
            .images
            .iter()
            .map(|p| Frame::new(h, w, p))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| format!("observation/image: {e}"))?;
        let decode = start.elapsed();
        let started = Instant::now();
        let out = session
            .step(&Observation {
                frames: &frames,
                instruction: obs.prompt,
                proprio: obs.state.as_deref(),
            })
            .map_err(|e| format!("inference failed: {e}"))?;
        let infer = started.elapsed();
        let encoding = Instant::now();
        let mut reply = Writer::default();
        reply.map(4);
        reply.str("actions");
        encode_actions(&mut reply, &out);
        reply.str("query").uint(ep.queries);
        reply.str("routing");
        encode_routing(&mut reply, &out, self.config.method, self.config.retention);
        let encode = encoding.elapsed();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        // Everything of the reply is encoded before `encode_ms` is taken but this last map.
        reply.str("server_timing").map(6);
        reply.str("infer_ms").f64(ms(infer));
        reply.str("model_ms").f64(ms(out.timings.model));
        reply.str("capture_ms").f64(ms(out.timings.capture));
        reply.str("routing_ms").f64(ms(out.timings.routing.total));
        reply.str("decode_ms").f64(ms(decode));
        reply.str("encode_ms").f64(ms(encode));
        ep.queries += 1;
        ep.total_queries += 1;
        ep.infer_ms += ms(infer);
        ep.wire_ms += ms(decode) + ms(encode);
        Ok(reply.buf)
    }
}

/// The chunk as `float32 [chunk, A]`, in the units the model's `vla.json` bounds give (robot
/// units) or normalised when it has none.
fn encode_actions(w: &mut Writer, out: &StepOutput) {
    let rows = out.actions.len();
    let dim = out.actions.first().map_or(0, Vec::len);
    let flat: Vec<f32> = out.actions.iter().flatten().copied().collect();
    w.ndarray_f32(&[rows, dim], &flat);
}

/// The step's routing facts, as executed.
fn encode_routing(w: &mut Writer, out: &StepOutput, method: Method, retention: Retention) {
    let reused = out.reused_per_layer();
    let dropped = out.dropped_per_layer();
    w.map(12);
    w.str("method").str(&method.to_string());
    w.str("retention").f64(retention.get());
    w.str("effective_retention")
        .f64(out.plan.effective_retention());
    w.str("flops").uint(out.flops.total());
    w.str("flops_convention").f64(out.flops.convention_total());
    w.str("flops_paper").f64(out.flops.paper_total());
    w.str("static").uint(out.stats.static_count() as u64);
    w.str("task").uint(out.stats.task_count() as u64);
    // Plans are nested: what is reused (dropped) at some layer is so at the last one.
    w.str("reused")
        .uint(reused.last().copied().unwrap_or(0) as u64);
    w.str("dropped")
        .uint(dropped.last().copied().unwrap_or(0) as u64);
    w.str("forced").uint(out.forced as u64);
    w.str("reuse_layers").array(out.stats.reuse_layers.len());
    for &l in &out.stats.reuse_layers {
        w.uint(l as u64);
    }
}

/// Sends `msg` as a text frame (openpi's client raises it as the server's error) and closes.
fn refuse(ws: &mut WebSocket<Socket>, msg: &str) {
    let _ = ws.send(Message::text(msg));
    close(ws, CloseCode::Policy, "see the previous message");
}

/// Ends a connection whose client may still be sending the rest of a refused message: the
/// write side is shut (the client reads the error and the close, then the end), and what the
/// client still sends is read and discarded for up to a second, so that closing the socket
/// with unread bytes does not reset the connection before the client has read the error.
fn drain(stream: &TcpStream) {
    let _ = stream.shutdown(std::net::Shutdown::Write);
    let _ = stream.set_read_timeout(Some(POLL));
    let deadline = Instant::now() + Duration::from_secs(1);
    let mut buf = [0u8; 1 << 16];
    while Instant::now() < deadline {
        match restarted(|| std::io::Read::read(&mut &*stream, &mut buf)) {
            Ok(0) => return,
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return,
        }
    }
}

/// Closes the websocket and waits briefly for the client's close.
fn close(ws: &mut WebSocket<Socket>, code: CloseCode, reason: &str) {
    let frame = CloseFrame {
        code,
        reason: reason.to_owned().into(),
    };
    if ws.close(Some(frame)).is_err() {
        return;
    }
    let _ = ws.get_ref().0.set_read_timeout(Some(POLL));
    let deadline = Instant::now() + Duration::from_secs(1);
    while Instant::now() < deadline {
        match ws.read() {
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return,
            Ok(_) => {}
        }
    }
}
