//! `tvcache serve`: the policy as a websocket server on openpi's wire protocol
//! (`docs/serving.md`).

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use tvcache_methods::RouterConfig;
use tvcache_serve::{ServeConfig, Server};

use crate::util::flags::{load_model, method_and_retention};

/// Arguments of `serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Model directory (config.json, vla.json, tokenizer.json, model.safetensors).
    #[arg(long, default_value = "fixtures/model")]
    model: PathBuf,
    /// Method: vanilla, vla-cache, tvcache, vla-cache+head, vla-cache+layer (caching), fastv,
    /// sparsevlm, divprune, vla-pruner, fastvla, adp, flashvla, specprune-vla, efficientvla
    /// (pruning).
    #[arg(long, default_value = "tvcache")]
    method: String,
    /// Action rows the client executes per query (the motion signals of adp and specprune-vla
    /// read these rows of each chunk); openpi's clients call it the replan stride.
    #[arg(long, default_value_t = 1)]
    executed_rows: usize,
    /// Token-retention ratio r in (0, 1] (the paper evaluates 0.5, 0.25, 0.125).
    #[arg(long, default_value_t = 0.25)]
    retention: f64,
    /// Address to listen on; 127.0.0.1 keeps the server to this machine.
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port (openpi's servers default to 8000); 0 lets the system choose, printed at start.
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Connections served at once, each with its own session; one more is refused.
    #[arg(long, default_value_t = ServeConfig::MAX_SESSIONS)]
    max_sessions: usize,
    /// Close a connection that sends nothing for this many seconds.
    #[arg(long, default_value_t = ServeConfig::IDLE_TIMEOUT.as_secs())]
    idle_timeout_s: u64,
    /// Largest message accepted, MiB.
    #[arg(long, default_value_t = (ServeConfig::MAX_MESSAGE_BYTES >> 20) as u64)]
    max_message_mib: u64,
    /// Longest instruction accepted, bytes.
    #[arg(long, default_value_t = ServeConfig::MAX_PROMPT_BYTES)]
    max_prompt_bytes: usize,
    /// No line per connection on stderr.
    #[arg(long)]
    quiet: bool,
}

/// Runs the server until SIGINT or SIGTERM (a second one ends the process at once).
pub fn run(args: &ServeArgs) -> Result<()> {
    let (method, retention) = method_and_retention(&args.method, args.retention)?;
    if args.max_sessions == 0 {
        bail!("--max-sessions: must be at least 1");
    }
    if args.executed_rows == 0 {
        bail!("--executed-rows: must be at least 1");
    }
    if args.idle_timeout_s == 0 {
        bail!("--idle-timeout-s: must be at least 1");
    }
    let max_message_bytes = usize::try_from(args.max_message_mib)
        .ok()
        .and_then(|m| m.checked_mul(1 << 20))
        .filter(|&b| b > 0)
        .with_context(|| {
            format!(
                "--max-message-mib: {} is not a size in MiB from 1 up",
                args.max_message_mib
            )
        })?;
    let model = load_model(&args.model)?;
    let config = ServeConfig {
        model: Arc::new(model),
        model_name: args.model.display().to_string(),
        method,
        retention,
        router: RouterConfig {
            executed_rows: args.executed_rows,
            ..RouterConfig::default()
        },
        max_sessions: args.max_sessions,
        idle_timeout: Duration::from_secs(args.idle_timeout_s),
        max_message_bytes,
        max_prompt_bytes: args.max_prompt_bytes,
        log: !args.quiet,
    };
    let addr = format!("{}:{}", args.host, args.port);
    let server = Server::bind(addr.as_str(), config)?;
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // The first signal asks the server to stop; a second, while it is stopping, exits.
        signal_hook::flag::register_conditional_shutdown(signal, 1, Arc::clone(&stop))
            .and_then(|_| signal_hook::flag::register(signal, Arc::clone(&stop)))
            .context("installing the SIGINT/SIGTERM handlers")?;
    }
    let local = server.local_addr()?;
    println!(
        "serving {method} at retention {} on ws://{local} (GET /healthz answers 200); Ctrl-C stops",
        retention.get()
    );
    // A supervisor reading stdout through a pipe learns the port now, not at exit.
    std::io::stdout().flush()?;
    server.run(&stop)?;
    // Whoever started the server may have stopped reading its output by now.
    let _ = writeln!(std::io::stdout(), "stopped");
    Ok(())
}
