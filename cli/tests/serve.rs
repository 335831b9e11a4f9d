//! `tvcache serve` driven through a real websocket client on 127.0.0.1, with requests packed as
//! openpi's `msgpack_numpy` packs them: a whole episode (actions equal `tvcache run --json`'s,
//! for the stateful newer methods too), a reset, every kind of bad input, a client that
//! vanishes, two clients, SIGTERM.

#![allow(clippy::unwrap_used)]

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use tungstenite::{Message, WebSocket};
use tvcache_episodes::Episode;
use tvcache_serve::msgpack::{Limits, Value, decode};

use common::{reach_report_with, root};

/// A running server, killed when dropped.
struct Server {
    child: Child,
    port: u16,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start(args: &[&str]) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_tvcache"))
        .args(common::with_small(
            &[&["serve", "--port", "0", "--quiet"][..], args].concat(),
        ))
        .current_dir(root())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = line
        .split("ws://127.0.0.1:")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no address in {line:?}"));
    Server { child, port }
}

type Ws = WebSocket<TcpStream>;

/// Connects and returns the socket with the metadata map it was sent.
fn connect(port: u16) -> (Ws, Vec<u8>) {
    let stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(60)))
        .unwrap();
    let (mut ws, _) = tungstenite::client(format!("ws://127.0.0.1:{port}/"), stream).unwrap();
    let meta = match ws.read().unwrap() {
        Message::Binary(b) => b.to_vec(),
        other => panic!("expected the metadata, got {other:?}"),
    };
    (ws, meta)
}

/// A numpy array as `msgpack_numpy.pack_array` writes it (bin keys, `dtype.str`).
fn ndarray(buf: &mut Vec<u8>, dtype: &str, shape: &[usize], data: &[u8]) {
    rmp::encode::write_map_len(buf, 4).unwrap();
    rmp::encode::write_bin(buf, b"__ndarray__").unwrap();
    rmp::encode::write_bool(buf, true).unwrap();
    rmp::encode::write_bin(buf, b"data").unwrap();
    rmp::encode::write_bin(buf, data).unwrap();
    rmp::encode::write_bin(buf, b"dtype").unwrap();
    rmp::encode::write_str(buf, dtype).unwrap();
    rmp::encode::write_bin(buf, b"shape").unwrap();
    rmp::encode::write_array_len(buf, shape.len() as u32).unwrap();
    for &n in shape {
        rmp::encode::write_uint(buf, n as u64).unwrap();
    }
}

/// An observation: image (dtype, shape, bytes), float32 state, prompt; `None` leaves a key out.
fn observation(
    image: Option<(&str, &[usize], &[u8])>,
    state: Option<&[f32]>,
    prompt: Option<&str>,
) -> Vec<u8> {
    let mut buf = Vec::new();
    let n = [image.is_some(), state.is_some(), prompt.is_some()]
        .iter()
        .filter(|&&b| b)
        .count();
    rmp::encode::write_map_len(&mut buf, n as u32).unwrap();
    if let Some((dtype, shape, data)) = image {
        rmp::encode::write_str(&mut buf, "observation/image").unwrap();
        ndarray(&mut buf, dtype, shape, data);
    }
    if let Some(state) = state {
        rmp::encode::write_str(&mut buf, "observation/state").unwrap();
        let bytes: Vec<u8> = state.iter().flat_map(|x| x.to_le_bytes()).collect();
        ndarray(&mut buf, "<f4", &[state.len()], &bytes);
    }
    if let Some(p) = prompt {
        rmp::encode::write_str(&mut buf, "prompt").unwrap();
        rmp::encode::write_str(&mut buf, p).unwrap();
    }
    buf
}

/// Frame `t` of `ep` as an observation.
fn frame(ep: &Episode, t: usize) -> Vec<u8> {
    let pixels = ep.load_frame(t, 0).unwrap();
    let state = ep.proprio.as_ref().unwrap()[t].clone();
    observation(
        Some(("|u1", &[224, 224, 3], &pixels)),
        Some(&state),
        Some(&ep.instruction),
    )
}

/// Sends `msg` and returns the binary reply (panics on a text frame).
fn ask(ws: &mut Ws, msg: Vec<u8>) -> Vec<u8> {
    ws.send(Message::Binary(msg.into())).unwrap();
    match ws.read().unwrap() {
        Message::Binary(b) => b.to_vec(),
        other => panic!("expected a binary reply, got {other:?}"),
    }
}

/// The `actions` of a reply, `[chunk][A]`.
fn actions(reply: &[u8]) -> Vec<Vec<f32>> {
    let v = decode(reply, Limits::WIRE).unwrap();
    let arr = v.get("actions").unwrap();
    assert_eq!(arr.get("dtype"), Some(&Value::Str("<f4")));
    let Some(Value::Array(shape)) = arr.get("shape") else {
        panic!("no shape")
    };
    let cols = shape[1].as_u64().unwrap() as usize;
    let Some(Value::Bin(data)) = arr.get("data") else {
        panic!("no data")
    };
    data.chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect::<Vec<_>>()
        .chunks(cols)
        .map(<[f32]>::to_vec)
        .collect()
}

/// Sends `msg` and expects an error text frame containing `needle`, then the close.
fn expect_error(ws: &mut Ws, msg: Message, needle: &str) {
    ws.send(msg).unwrap();
    match ws.read().unwrap() {
        Message::Text(t) => assert!(t.contains(needle), "{t:?} does not contain {needle:?}"),
        other => panic!("expected an error frame, got {other:?}"),
    }
    loop {
        match ws.read() {
            Ok(Message::Close(_)) => {}
            Ok(other) => panic!("expected the close, got {other:?}"),
            Err(_) => break,
        }
    }
}

fn healthz(port: u16) -> String {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
        .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

fn reach_episode() -> Episode {
    Episode::open(&root().join("fixtures/episodes/reach/ep_100")).unwrap()
}

/// The chunks `tvcache run --json` predicted for `ep_100` of reach, one per query.
fn run_chunks(method: &str, retention: &str, every: usize) -> Vec<Vec<Vec<f32>>> {
    let every = every.to_string();
    let name = format!("serve-run-{method}");
    let report = reach_report_with(method, retention, &name, &["--query-every", &every]);
    let ep = report["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| Path::new(e["dir"].as_str().unwrap()).ends_with("ep_100"))
        .unwrap();
    ep["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            s["actions"]
                .as_array()
                .unwrap()
                .iter()
                .map(|row| {
                    row.as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x.as_f64().unwrap() as f32)
                        .collect()
                })
                .collect()
        })
        .collect()
}

#[test]
fn serves_an_episode_with_the_actions_of_run_and_resets() {
    let expected = run_chunks("tvcache", "0.25", 2);
    let server = start(&["--method", "tvcache", "--retention", "0.25"]);
    assert!(healthz(server.port).starts_with("HTTP/1.1 200"));
    let (mut ws, meta) = connect(server.port);
    let meta = decode(&meta, Limits::WIRE).unwrap();
    assert_eq!(meta.get("method"), Some(&Value::Str("tvcache")));
    assert_eq!(meta.get("chunk"), Some(&Value::UInt(8)));
    assert_eq!(meta.get("action_dim"), Some(&Value::UInt(4)));
    let ep = reach_episode();
    let times: Vec<usize> = (0..ep.len()).step_by(2).collect();
    assert_eq!(times.len(), expected.len());
    for (q, &t) in times.iter().enumerate() {
        let reply = ask(&mut ws, frame(&ep, t));
        assert_eq!(actions(&reply), expected[q], "query {q} (frame {t})");
        let v = decode(&reply, Limits::WIRE).unwrap();
        assert_eq!(v.get("query"), Some(&Value::UInt(q as u64)));
        let timing = v.get("server_timing").unwrap();
        for key in ["infer_ms", "decode_ms", "encode_ms"] {
            assert!(
                matches!(timing.get(key), Some(Value::F64(x)) if *x >= 0.0),
                "{key}"
            );
        }
        assert!(
            v.get("routing")
                .unwrap()
                .get("effective_retention")
                .is_some()
        );
    }
    // A reset on the same connection: the next query is a first query again.
    let mut ctrl = Vec::new();
    rmp::encode::write_map_len(&mut ctrl, 1).unwrap();
    rmp::encode::write_str(&mut ctrl, "__ctrl__").unwrap();
    rmp::encode::write_str(&mut ctrl, "episode_start").unwrap();
    let ack = ask(&mut ws, ctrl);
    let ack = decode(&ack, Limits::WIRE).unwrap();
    assert_eq!(ack.get("ok"), Some(&Value::Bool(true)));
    let reply = ask(&mut ws, frame(&ep, 0));
    assert_eq!(actions(&reply), expected[0]);
    assert_eq!(
        decode(&reply, Limits::WIRE).unwrap().get("query"),
        Some(&Value::UInt(0))
    );
}

#[test]
fn stateful_methods_serve_the_actions_of_run_at_the_same_executed_rows() {
    // ADP's and SpecPrune-VLA's motion signals read the executed rows, FlashVLA reuses chunks,
    // VLA-Pruner keeps a history, EfficientVLA calibrates on the first query: served at
    // `--executed-rows 2`, each answers what `run --query-every 2` predicted, query by query.
    let ep = reach_episode();
    let times: Vec<usize> = (0..ep.len()).step_by(2).collect();
    for method in [
        "adp",
        "specprune-vla",
        "flashvla",
        "vla-pruner",
        "efficientvla",
    ] {
        let expected = run_chunks(method, "0.25", 2);
        assert_eq!(times.len(), expected.len(), "{method}");
        let server = start(&[
            "--method",
            method,
            "--retention",
            "0.25",
            "--executed-rows",
            "2",
        ]);
        let (mut ws, _) = connect(server.port);
        for (q, &t) in times.iter().enumerate() {
            let reply = ask(&mut ws, frame(&ep, t));
            assert_eq!(
                actions(&reply),
                expected[q],
                "{method}: query {q} (frame {t})"
            );
        }
    }
}

#[test]
fn bad_input_gets_an_error_frame_and_the_server_goes_on() {
    let server = start(&[
        "--method",
        "vla-cache",
        "--retention",
        "0.5",
        "--max-message-mib",
        "1",
    ]);
    let ep = reach_episode();
    let pixels = ep.load_frame(0, 0).unwrap();
    let state = [0.0f32; 4];
    let big = vec![0u8; 1024 * 1024 * 3];
    let long = "word ".repeat(300);
    let cases: Vec<(Message, &str)> = vec![
        (Message::Binary(vec![0xc1, 0x00].into()), "not msgpack"),
        (
            Message::Binary(
                observation(
                    Some(("<f4", &[112, 112, 3], &vec![0; 112 * 112 * 12])),
                    Some(&state),
                    Some("x"),
                )
                .into(),
            ),
            "observation/image: expected uint8 [224, 224, 3], got float32 [112, 112, 3]",
        ),
        (
            Message::Binary(
                observation(
                    Some(("|u1", &[224, 112, 3], &pixels[..224 * 112 * 3])),
                    Some(&state),
                    Some("x"),
                )
                .into(),
            ),
            "observation/image: expected uint8 [224, 224, 3], got uint8 [224, 112, 3]",
        ),
        (
            Message::Binary(
                observation(
                    Some(("|u1", &[1024, 1024, 3], &big)),
                    Some(&state),
                    Some("x"),
                )
                .into(),
            ),
            "message too large",
        ),
        (
            Message::Binary(
                observation(Some(("|u1", &[224, 224, 3], &pixels)), None, Some("x")).into(),
            ),
            "missing key \"observation/state\"",
        ),
        (
            Message::Binary(observation(None, Some(&state), Some("x")).into()),
            "missing key \"observation/image\"",
        ),
        (
            Message::Binary(
                observation(
                    Some(("|u1", &[224, 224, 3], &pixels)),
                    Some(&state),
                    Some(&long),
                )
                .into(),
            ),
            "prompt: expected a string of at most 1024 bytes, got 1500 bytes",
        ),
        (
            Message::text("{\"prompt\": \"hi\"}"),
            "expected a binary frame",
        ),
    ];
    for (msg, needle) in cases {
        let (mut ws, _) = connect(server.port);
        expect_error(&mut ws, msg, needle);
    }
    assert!(healthz(server.port).starts_with("HTTP/1.1 200"));
    let (mut ws, _) = connect(server.port);
    assert_eq!(actions(&ask(&mut ws, frame(&ep, 0))).len(), 8);
}

#[test]
fn a_vanishing_client_frees_its_session_and_extra_clients_are_refused() {
    let server = start(&[
        "--method",
        "vanilla",
        "--retention",
        "1",
        "--max-sessions",
        "1",
    ]);
    let ep = reach_episode();
    let (mut first, _) = connect(server.port);
    // The one session is taken: a second client is told so.
    let stream = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    let (mut second, _) =
        tungstenite::client(format!("ws://127.0.0.1:{}/", server.port), stream).unwrap();
    match second.read().unwrap() {
        Message::Text(t) => assert!(t.starts_with("server busy: 1 sessions already open"), "{t}"),
        other => panic!("expected the refusal, got {other:?}"),
    }
    // The first sends a query and vanishes without reading the answer.
    first.send(Message::Binary(frame(&ep, 0).into())).unwrap();
    drop(first);
    // Its slot comes back: a new client is served.
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let stream = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
        let url = format!("ws://127.0.0.1:{}/", server.port);
        let (mut ws, _) = tungstenite::client(url, stream).unwrap();
        match ws.read().unwrap() {
            Message::Binary(_) => {
                assert_eq!(actions(&ask(&mut ws, frame(&ep, 0))).len(), 8);
                break;
            }
            Message::Text(t) if t.starts_with("server busy") && Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(100));
            }
            other => panic!("expected the metadata, got {other:?}"),
        }
    }
}

#[test]
fn two_clients_get_their_own_sessions() {
    let ep = reach_episode();
    let server = start(&["--method", "tvcache", "--retention", "0.25"]);
    // One client alone, as the reference.
    let (mut alone, _) = connect(server.port);
    let reference: Vec<_> = (0..4)
        .map(|t| actions(&ask(&mut alone, frame(&ep, t))))
        .collect();
    drop(alone);
    // Two at once, interleaved, one of them a step behind: each sees its own episode.
    let (mut a, _) = connect(server.port);
    let (mut b, _) = connect(server.port);
    assert_eq!(actions(&ask(&mut a, frame(&ep, 0))), reference[0]);
    for t in 1..4 {
        assert_eq!(actions(&ask(&mut a, frame(&ep, t))), reference[t]);
        assert_eq!(actions(&ask(&mut b, frame(&ep, t - 1))), reference[t - 1]);
    }
}

#[test]
fn sigterm_stops_it_cleanly() {
    let server = start(&["--method", "fastv", "--retention", "0.5"]);
    let (ws, _) = connect(server.port);
    let pid = server.child.id().to_string();
    stops_cleanly_on(server, ws, &pid);
}

/// The kernel may hand a process's signal to any of its threads; one that takes it in a socket
/// read with a timeout sees the read interrupted. `kill` given a thread's id offers the signal
/// to that thread first, so this one lands on the connection's own thread.
#[cfg(target_os = "linux")]
#[test]
fn sigterm_taken_by_a_connection_thread_stops_it_cleanly() {
    let server = start(&["--method", "fastv", "--retention", "0.5"]);
    let (ws, _) = connect(server.port);
    let tasks = format!("/proc/{}/task", server.child.id());
    let conn: Vec<String> = std::fs::read_dir(&tasks)
        .unwrap()
        .map(|t| t.unwrap().path())
        .filter(|t| std::fs::read_to_string(t.join("comm")).is_ok_and(|c| c.trim() == "conn-1"))
        .map(|t| t.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(conn.len(), 1, "one thread named conn-1 in {tasks}");
    stops_cleanly_on(server, ws, &conn[0]);
}

/// Sends SIGTERM to `target` (the server or one of its threads) and checks that the open
/// connection gets the server's close and the server exits 0.
fn stops_cleanly_on(mut server: Server, mut ws: Ws, target: &str) {
    let status = Command::new("kill")
        .args(["-TERM", target])
        .status()
        .unwrap();
    assert!(status.success());
    // The open connection is closed by the server.
    match ws.read() {
        Ok(Message::Close(Some(frame))) => {
            assert_eq!(frame.reason.as_str(), "server shutting down")
        }
        other => panic!("expected the server's close, got {other:?}"),
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(status) = server.child.try_wait().unwrap() {
            break status;
        }
        assert!(
            Instant::now() < deadline,
            "still running 20 s after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{status}");
}
