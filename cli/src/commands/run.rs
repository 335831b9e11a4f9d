//! `tvcache run`: replay recorded episodes through one caching method and report.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;

use crate::replay::{EpisodeRecord, ReplayArgs, Session};
use crate::report::run_report::{Report, RunConfig};
use crate::report::summary::{TaskSummary, WARMUP_QUERIES};
use crate::util::files::write_json;
use crate::util::flags::method_and_retention;
use crate::util::progress;

/// Arguments of `run`.
#[derive(Debug, Args, Clone)]
pub struct RunArgs {
    /// What is replayed and how it is judged.
    #[command(flatten)]
    pub replay: ReplayArgs,
    /// Method: vanilla, vla-cache, tvcache, vla-cache+head, vla-cache+layer (caching), fastv,
    /// sparsevlm, divprune, vla-pruner, fastvla, adp, flashvla, specprune-vla, efficientvla
    /// (pruning).
    #[arg(long, default_value = "tvcache")]
    pub method: String,
    /// Token-retention ratio r in (0, 1] (the paper evaluates 0.5, 0.25, 0.125).
    #[arg(long, default_value_t = 0.25)]
    pub retention: f64,
    /// Write the full report (config, per-step records, summary) as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Loads the model and the dataset, checks they fit each other, and replays every episode.
pub fn execute(args: &RunArgs) -> Result<Report> {
    let (method, retention) = method_and_retention(&args.method, args.retention)?;
    let session = Session::open(&args.replay)?;
    // Validate the router and the query period before the bar appears.
    session.replayer(method, retention)?;
    let bar = progress::bar(
        session.queries() as u64,
        &format!("{} r={}", args.method, args.retention),
    );
    // With --json, every finished episode is appended to `<json>.partial.jsonl` first, so a
    // killed run keeps what it finished; the file goes once the report is written.
    let mut partial = match &args.json {
        Some(path) => Some(PartialLog::create(path)?),
        None => None,
    };
    let records = session.replay_each(
        method,
        retention,
        None,
        || bar.inc(1),
        |rec| match &mut partial {
            Some(log) => log.append(rec),
            None => Ok(()),
        },
    )?;
    bar.finish_and_clear();
    Ok(Report {
        config: RunConfig {
            method: method.to_string(),
            retention: retention.get(),
            replay: session.config.clone(),
        },
        summary: session.summarize(&records),
        episodes: records,
    })
}

/// Prints the human-readable report.
pub fn print(report: &Report) {
    let c = &report.config;
    println!(
        "tvcache run: method {} at retention {:.3} on {} (model {})",
        c.method, c.retention, c.replay.episodes, c.replay.model
    );
    println!(
        "{:<24} {:>4} {:>7} {:>9} {:>9} {:>10} {:>10} {:>9} {:>9} {:>9}",
        "task",
        "eps",
        "queries",
        "success%",
        "fidelity%",
        "L1 expert",
        "eff. ret.",
        "GFLOPs",
        "VLA-C. G",
        "paper G"
    );
    let row = |t: &TaskSummary| {
        println!(
            "{:<24} {:>4} {:>7} {:>9.2} {:>9.2} {:>10.4} {:>10.4} {:>9.3} {:>9.3} {:>9.3}",
            t.task,
            t.episodes,
            t.queries,
            t.success_proxy,
            t.fidelity,
            t.l1_expert,
            t.effective_retention,
            t.gflops,
            t.gflops_convention,
            t.gflops_paper
        );
    };
    report.summary.tasks.iter().for_each(row);
    row(&report.summary.overall);
    let o = &report.summary.overall;
    println!(
        "GFLOPs per query: exact (every executed matmul), VLA-Cache code (4nd² + 2n²d + 3ndm per layer), paper App. ((4LD² + 2L²D) − (4L_rD² + 2L·L_rD) per layer)"
    );
    let ci = |c: [f64; 2]| format!("[{:.1}, {:.1}]", c[0], c[1]);
    println!(
        "95 % bootstrap intervals over episodes (by task): success proxy {:.2} % {}, fidelity {:.2} % {}",
        o.success_proxy,
        ci(o.success_proxy_ci),
        o.fidelity,
        ci(o.fidelity_ci)
    );
    println!(
        "nominal retention {:.3}, effective retention {:.4}, mean |P_reuse| {:.1}, refused reuses {}",
        c.retention, o.effective_retention, o.mean_reuse, o.forced
    );
    let t = &report.summary.timing;
    println!(
        "latency (ms, {} queries after {} warm-up): end-to-end mean {:.2} p50 {:.2} p95 {:.2}; model mean {:.2}; control {:.2} Hz",
        t.measured,
        WARMUP_QUERIES,
        t.latency_ms[0],
        t.latency_ms[1],
        t.latency_ms[2],
        t.model_ms[0],
        t.control_hz
    );
    println!(
        "routing (ms): patch sim. {:.3}, head filtering {:.3}, token selection {:.3}, reuse-layer selection {:.3}, bookkeeping {:.3}, total {:.3}",
        t.routing_ms[0],
        t.routing_ms[1],
        t.routing_ms[2],
        t.routing_ms[3],
        t.routing_ms[4],
        t.routing_ms[5]
    );
    println!(
        "capture (ms, part of the model time): mean {:.3} against the same plan with nothing captured, {:.3} on the host's timers; peak memory {}",
        t.capture_ms,
        t.capture_host_ms,
        peak_memory().unwrap_or_else(|| "not available on this system".to_owned())
    );
}

/// The process's peak resident memory so far, from Linux's `/proc/self/status` (`VmHWM`).
fn peak_memory() -> Option<String> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))?
        .trim()
        .strip_suffix("kB")?
        .trim()
        .parse()
        .ok()?;
    Some(format!("{:.1} MiB", kib / 1024.0))
}

/// The episodes a `run --json OUT` has finished, one JSON line each, in `OUT.partial.jsonl`.
struct PartialLog {
    path: PathBuf,
    file: std::fs::File,
}

impl PartialLog {
    /// The sidecar path of a report path.
    fn path_for(report: &Path) -> PathBuf {
        let mut name = report
            .file_name()
            .map(|n| n.to_os_string())
            .unwrap_or_default();
        name.push(".partial.jsonl");
        report.with_file_name(name)
    }

    fn create(report: &Path) -> Result<Self> {
        let path = Self::path_for(report);
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
        }
        let file =
            std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        Ok(PartialLog { path, file })
    }

    /// Appends one episode as one line, and waits until it is on disk.
    fn append(&mut self, rec: &EpisodeRecord) -> Result<()> {
        use std::io::Write;
        let line = serde_json::to_string(rec)? + "\n";
        self.file
            .write_all(line.as_bytes())
            .with_context(|| format!("writing {}", self.path.display()))?;
        self.file
            .sync_data()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// Runs the subcommand.
pub fn run(args: &RunArgs) -> Result<()> {
    let report = execute(args)?;
    if let Some(path) = &args.json {
        write_json(path, &report)?;
        let partial = PartialLog::path_for(path);
        std::fs::remove_file(&partial)
            .with_context(|| format!("removing {}", partial.display()))?;
    }
    print(&report);
    Ok(())
}
