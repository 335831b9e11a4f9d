//! `tvcache run`: replay recorded episodes through one caching method and report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use serde::Serialize;
use tvcache_episodes::Dataset;
use tvcache_methods::{Method, Router, RouterConfig};
use tvcache_model::{Backend, Vla};
use tvcache_types::Retention;
use tvcache_types::stats::{mean, quantile};

use crate::progress;
use crate::proxy::{MatchRule, action_ranges, floored_ranges};
use crate::replay::{EpisodeRecord, Replayer};

/// The paper's latency protocol excludes the first 10 queries as warm-up (§IV-A).
pub const WARMUP_QUERIES: usize = 10;

/// Arguments of `run`.
#[derive(Debug, Args, Clone)]
pub struct RunArgs {
    /// Dataset directory: every directory below it holding an `episode.json` is an episode.
    #[arg(long)]
    pub episodes: PathBuf,
    /// Caching method: vanilla, vla-cache, tvcache, vla-cache+head, vla-cache+layer.
    #[arg(long, default_value = "tvcache")]
    pub method: String,
    /// Token-retention ratio r in (0, 1] (the paper evaluates 0.5, 0.25, 0.125).
    #[arg(long, default_value_t = 0.25)]
    pub retention: f64,
    /// Model directory (config.json, vla.json, tokenizer.json, model.safetensors).
    #[arg(long, default_value = "fixtures/model")]
    pub model: PathBuf,
    /// Query the policy every N steps and execute N actions of its chunk (OFT uses 8).
    #[arg(long, default_value_t = 1)]
    pub query_every: usize,
    /// Action tolerance as a fraction of each dimension's expert range over the task.
    #[arg(long, default_value_t = 0.1)]
    pub tolerance: f64,
    /// Gripper action dimension compared by sign (default: the model's `gripper_dim`).
    #[arg(long)]
    pub gripper_dim: Option<usize>,
    /// Write the full report (config, per-step records, summary) as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// The report of one run.
#[derive(Debug, Serialize)]
pub struct Report {
    /// What was run.
    pub config: RunConfig,
    /// Per-task and overall summaries.
    pub summary: Summary,
    /// Every query of every episode.
    pub episodes: Vec<EpisodeRecord>,
}

/// The configuration echoed into the report.
#[derive(Debug, Serialize, Clone)]
pub struct RunConfig {
    /// Dataset root.
    pub episodes: String,
    /// Model directory.
    pub model: String,
    /// Method name.
    pub method: String,
    /// Nominal retention.
    pub retention: f64,
    /// Query period.
    pub query_every: usize,
    /// Match tolerance.
    pub tolerance: f64,
    /// Gripper dimension.
    pub gripper_dim: Option<usize>,
}

/// Deterministic and timing figures, per task and overall.
#[derive(Debug, Serialize)]
pub struct Summary {
    /// One row per task, in dataset order.
    pub tasks: Vec<TaskSummary>,
    /// All episodes together.
    pub overall: TaskSummary,
    /// Latency, over every query after the warm-up.
    pub timing: Timing,
}

/// The deterministic figures of a group of episodes.
#[derive(Debug, Serialize, Clone)]
pub struct TaskSummary {
    /// Task name (`overall` for all).
    pub task: String,
    /// Episodes.
    pub episodes: usize,
    /// Queries.
    pub queries: usize,
    /// Success proxy, % (mean over episodes of the share of executed actions matching the expert).
    pub success_proxy: f64,
    /// Fidelity, % (the same against the full-token model).
    pub fidelity: f64,
    /// Mean range-normalised L1 error to the expert.
    pub l1_expert: f64,
    /// Mean range-normalised L1 error to the full-token model.
    pub l1_full: f64,
    /// Measured mean fraction of visual tokens computed per layer.
    pub effective_retention: f64,
    /// Mean exact FLOPs per query, G.
    pub gflops: f64,
    /// Mean FLOPs per query under the papers' convention, G.
    pub gflops_convention: f64,
    /// Mean |P_reuse| per query.
    pub mean_reuse: f64,
    /// Reuses the cache refused, in all.
    pub forced: usize,
}

/// Latency figures (ms) and the control frequency.
#[derive(Debug, Serialize)]
pub struct Timing {
    /// Queries measured (after the warm-up).
    pub measured: usize,
    /// End-to-end latency (routing + model): mean, p50, p95.
    pub latency_ms: [f64; 3],
    /// Model-only latency: mean, p50, p95.
    pub model_ms: [f64; 3],
    /// Control frequency 1 / mean end-to-end latency, Hz.
    pub control_hz: f64,
    /// Mean routing cost by component: patch similarity, head filtering, token selection,
    /// reuse-layer selection, bookkeeping, total.
    pub routing_ms: [f64; 6],
}

fn summarize(task: &str, episodes: &[&EpisodeRecord]) -> TaskSummary {
    let steps: Vec<_> = episodes.iter().flat_map(|e| &e.steps).collect();
    let rate = |f: &dyn Fn(&crate::replay::StepRecord) -> usize| -> f64 {
        let per_ep: Vec<f64> = episodes
            .iter()
            .map(|e| {
                let n: usize = e.steps.iter().map(|s| s.executed).sum();
                let m: usize = e.steps.iter().map(f).sum();
                if n == 0 {
                    0.0
                } else {
                    100.0 * m as f64 / n as f64
                }
            })
            .collect();
        mean(&per_ep).unwrap_or(0.0)
    };
    let executed: usize = steps.iter().map(|s| s.executed).sum::<usize>().max(1);
    let per_step = |f: &dyn Fn(&crate::replay::StepRecord) -> f64| {
        mean(&steps.iter().map(|s| f(s)).collect::<Vec<_>>()).unwrap_or(0.0)
    };
    TaskSummary {
        task: task.to_owned(),
        episodes: episodes.len(),
        queries: steps.len(),
        success_proxy: rate(&|s| s.match_expert),
        fidelity: rate(&|s| s.match_full),
        l1_expert: steps.iter().map(|s| s.l1_expert).sum::<f64>() / executed as f64,
        l1_full: steps.iter().map(|s| s.l1_full).sum::<f64>() / executed as f64,
        effective_retention: per_step(&|s| s.effective_retention),
        gflops: per_step(&|s| s.flops as f64 / 1e9),
        gflops_convention: per_step(&|s| s.flops_convention / 1e9),
        mean_reuse: per_step(&|s| s.sets[2] as f64),
        forced: steps.iter().map(|s| s.forced).sum(),
    }
}

fn timing(episodes: &[EpisodeRecord]) -> Timing {
    let steps: Vec<_> = episodes
        .iter()
        .flat_map(|e| &e.steps)
        .skip(WARMUP_QUERIES)
        .collect();
    let e2e: Vec<f64> = steps.iter().map(|s| s.model_ms + s.routing_ms[5]).collect();
    let model: Vec<f64> = steps.iter().map(|s| s.model_ms).collect();
    let three = |v: &[f64]| -> [f64; 3] {
        [
            mean(v).unwrap_or(f64::NAN),
            quantile(v, 0.5).unwrap_or(f64::NAN),
            quantile(v, 0.95).unwrap_or(f64::NAN),
        ]
    };
    let mut routing = [0.0; 6];
    for (i, r) in routing.iter_mut().enumerate() {
        *r = mean(&steps.iter().map(|s| s.routing_ms[i]).collect::<Vec<_>>()).unwrap_or(f64::NAN);
    }
    let latency = three(&e2e);
    Timing {
        measured: steps.len(),
        latency_ms: latency,
        model_ms: three(&model),
        control_hz: 1e3 / latency[0],
        routing_ms: routing,
    }
}

/// Loads the model and the dataset, checks they fit each other, and replays every episode.
pub fn execute(args: &RunArgs) -> Result<Report> {
    let method: Method = args
        .method
        .parse()
        .map_err(|e| anyhow::anyhow!("--method: {e}"))?;
    let retention =
        Retention::new(args.retention).map_err(|e| anyhow::anyhow!("--retention: {e}"))?;
    if !(args.tolerance.is_finite() && args.tolerance > 0.0) {
        bail!("--tolerance: {} is not a positive number", args.tolerance);
    }
    let device = Backend::default().device();
    let model = Vla::load(&args.model, &device).with_context(|| {
        format!(
            "loading the model from {} (pass --model DIR)",
            args.model.display()
        )
    })?;
    let dataset = Dataset::open(&args.episodes)?;
    check_fits(&model, &dataset)?;
    let cfg = model.config();
    let gripper = args.gripper_dim.or(cfg.gripper_dim);
    if let Some(g) = gripper.filter(|&g| g >= cfg.action_dim) {
        bail!(
            "--gripper-dim: {g} is not below the action dimension {}",
            cfg.action_dim
        );
    }
    let rule = MatchRule {
        tolerance: args.tolerance,
        gripper,
    };
    let router = Router::new(
        method,
        &RouterConfig::default(),
        cfg.grid,
        model.backbone.config().layers,
        retention,
    )?;
    let mut replayer = Replayer::new(&model, router, rule, args.query_every, &device)?;

    let tasks = dataset.tasks();
    let everything = action_ranges(
        dataset
            .episodes
            .iter()
            .flat_map(|e| e.actions.iter().map(Vec::as_slice)),
    );
    let mut ranges: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for (task, idx) in &tasks {
        let rows = idx
            .iter()
            .flat_map(|&i| dataset.episodes[i].actions.iter().map(Vec::as_slice));
        ranges.insert(
            task.as_str(),
            floored_ranges(&action_ranges(rows), &everything),
        );
    }
    let total: usize = dataset
        .episodes
        .iter()
        .map(|e| e.len().div_ceil(args.query_every))
        .sum();
    let bar = progress::bar(
        total as u64,
        &format!("{} r={}", args.method, args.retention),
    );
    let mut records = Vec::with_capacity(dataset.episodes.len());
    for ep in &dataset.episodes {
        let r = &ranges[ep.task.as_str()];
        let rec = replayer
            .episode(ep, r, || bar.inc(1))
            .with_context(|| format!("replaying {}", ep.dir.display()))?;
        records.push(rec);
    }
    bar.finish_and_clear();

    let mut task_rows = Vec::new();
    for (task, idx) in &tasks {
        let eps: Vec<&EpisodeRecord> = idx.iter().map(|&i| &records[i]).collect();
        task_rows.push(summarize(task, &eps));
    }
    let all: Vec<&EpisodeRecord> = records.iter().collect();
    let summary = Summary {
        tasks: task_rows,
        overall: summarize("overall", &all),
        timing: timing(&records),
    };
    let config = RunConfig {
        episodes: args.episodes.display().to_string(),
        model: args.model.display().to_string(),
        method: method.to_string(),
        retention: retention.get(),
        query_every: args.query_every,
        tolerance: args.tolerance,
        gripper_dim: gripper,
    };
    Ok(Report {
        config,
        summary,
        episodes: records,
    })
}

/// The dataset must be what the model sees: frame size, cameras, action and proprio widths.
fn check_fits(model: &Vla, dataset: &Dataset) -> Result<()> {
    let cfg = model.config();
    let (h, w) = cfg.grid.image_size();
    for ep in &dataset.episodes {
        let file = ep.dir.join("episode.json");
        let f = file.display();
        if ep.image_size != (h, w) {
            bail!(
                "{f}: field \"image_size\": [{}, {}], the model expects [{h}, {w}]",
                ep.image_size.0,
                ep.image_size.1
            );
        }
        let cams = ep.cameras.len().max(1);
        if cams != cfg.grid.cameras() {
            bail!(
                "{f}: field \"cameras\": {cams} camera(s), the model expects {}",
                cfg.grid.cameras()
            );
        }
        if ep.action_dim() != cfg.action_dim {
            bail!(
                "{f}: field \"actions\": {} dimensions, the model predicts {}",
                ep.action_dim(),
                cfg.action_dim
            );
        }
        match (&ep.proprio, cfg.proprio_dim) {
            (_, 0) => {}
            (None, p) => {
                bail!("{f}: field \"proprio\": missing, the model takes {p} proprio values")
            }
            (Some(rows), p) => {
                if let Some(r) = rows.first().filter(|r| r.len() != p) {
                    bail!(
                        "{f}: field \"proprio\": {} values per row, the model takes {p}",
                        r.len()
                    );
                }
            }
        }
    }
    Ok(())
}

/// Prints the human-readable report.
pub fn print(report: &Report) {
    let c = &report.config;
    println!(
        "tvcache run: method {} at retention {:.3} on {} (model {})",
        c.method, c.retention, c.episodes, c.model
    );
    println!(
        "{:<24} {:>4} {:>7} {:>9} {:>9} {:>10} {:>10} {:>9} {:>9}",
        "task",
        "eps",
        "queries",
        "success%",
        "fidelity%",
        "L1 expert",
        "eff. ret.",
        "GFLOPs",
        "conv. G"
    );
    let row = |t: &TaskSummary| {
        println!(
            "{:<24} {:>4} {:>7} {:>9.2} {:>9.2} {:>10.4} {:>10.4} {:>9.3} {:>9.3}",
            t.task,
            t.episodes,
            t.queries,
            t.success_proxy,
            t.fidelity,
            t.l1_expert,
            t.effective_retention,
            t.gflops,
            t.gflops_convention
        );
    };
    report.summary.tasks.iter().for_each(row);
    row(&report.summary.overall);
    let o = &report.summary.overall;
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
}

/// Writes `value` as pretty JSON to `path` atomically (temporary file, then rename).
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    tvcache_model::atomic_write(path, text.as_bytes())?;
    Ok(())
}

/// Runs the subcommand.
pub fn run(args: &RunArgs) -> Result<()> {
    let report = execute(args)?;
    if let Some(path) = &args.json {
        write_json(path, &report)?;
    }
    print(&report);
    Ok(())
}
