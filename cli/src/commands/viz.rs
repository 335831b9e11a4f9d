//! `tvcache viz`: pictures of what a caching method decided on one recorded episode.
//!
//! The episode is replayed through each requested method ([`trace`]); then, per chosen step,
//! the frame with every patch tinted by why it was reused, recomputed or dropped (one overlay
//! per method, side by side when there are several), and, for the first method that routed the
//! step, the text→vision relevance from all heads and from the selected heads (the paper's
//! Fig. 5), the head scores `S = α·I − β·H` and the per-layer entropy and stability with the
//! chosen reuse layers and the reuse schedule; per method, the whole episode's overlays as a GIF
//! and a strip. Each step's classes and sets are written beside its overlay as JSON.
//!
//! Nothing is written until every flag is checked and every step computed and drawn: the
//! pictures go into a temporary directory next to `--out`, which takes its place at the end.

mod drawing;
mod output;
mod pictures;
mod trace;

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Result, anyhow, bail};
use clap::Args;
use tvcache_episodes::{Dataset, Episode};
use tvcache_methods::{Method, RouterConfig};
use tvcache_runtime::PolicySession;
use tvcache_types::Retention;

use crate::replay::{ReplayArgs, Session};
use drawing::Drawing;
use output::Staging;
use pictures::spread;
use trace::Step;

/// Steps drawn when `--steps` is not given (spread over the episode after the first).
const DEFAULT_STEPS: usize = 4;
/// The largest `--scale`: a 224 px frame at 8× is 1.8k px wide already.
const MAX_SCALE: u32 = 8;

/// Arguments of `viz`.
#[derive(Debug, Args, Clone)]
pub struct VizArgs {
    /// An episode directory, or a dataset directory (its first episode in dataset order is drawn).
    #[arg(long, alias = "episode")]
    pub episodes: PathBuf,
    /// Model directory (config.json, vla.json, tokenizer.json, model.safetensors).
    #[arg(long, default_value = "fixtures/model")]
    pub model: PathBuf,
    /// Caching method, or several comma-separated to compare side by side (tvcache,vla-cache).
    #[arg(long, value_delimiter = ',', default_value = "tvcache")]
    pub method: Vec<String>,
    /// Token-retention ratio r in (0, 1].
    #[arg(long, default_value_t = 0.25)]
    pub retention: f64,
    /// Steps (frame indices) to draw, comma-separated (default: four spread over the episode).
    #[arg(long, value_delimiter = ',')]
    pub steps: Vec<usize>,
    /// Upscaling of the frame in the per-step pictures (nearest neighbour, 1 to 8).
    #[arg(long, default_value_t = 3)]
    pub scale: u32,
    /// Output directory (created; files of the same names in an existing one are replaced).
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs the subcommand.
pub fn run(args: &VizArgs) -> Result<()> {
    let methods = parse_methods(&args.method)?;
    let retention = Retention::new(args.retention).map_err(|e| anyhow!("--retention: {e}"))?;
    if !(1..=MAX_SCALE).contains(&args.scale) {
        bail!("--scale: {} is not between 1 and {MAX_SCALE}", args.scale);
    }
    let staging = Staging::plan(&args.out)?;
    Dataset::discover(&args.episodes).map_err(|e| anyhow!("--episodes: {e}"))?;
    let session = Session::open(&ReplayArgs {
        episodes: args.episodes.clone(),
        model: args.model.clone(),
        query_every: 1,
        tolerance: 0.1,
        gripper_dim: None,
    })?;
    let ep = &session.dataset.episodes[0];
    let steps = chosen_steps(&args.steps, ep)?;
    let config = RouterConfig::default();
    let mut sessions = methods
        .iter()
        .map(|&m| {
            PolicySession::new(Arc::clone(&session.model), m, &config, retention)
                .map_err(|e| anyhow!("--method {m}: {e:#}"))
        })
        .collect::<Result<Vec<_>>>()?;
    let traces = sessions
        .iter_mut()
        .map(|s| trace::trace(s, ep, &steps, config.similarity.tau))
        .collect::<Result<Vec<Vec<Step>>>>()?;

    let mut drawing = Drawing {
        dir: staging.create()?,
        index: String::new(),
        ep,
        grid: session.model.config().grid,
        methods: &methods,
        traces: &traces,
        retention: retention.get(),
        scale: args.scale,
        config: &config,
    };
    drawing.begin(&args.model);
    for &t in &steps {
        let summary = drawing.step(t)?;
        println!("step {t}: {summary}");
    }
    drawing.episodes()?;
    let dir = drawing.finish()?;
    let count = dir.count();
    staging.commit(dir)?;
    println!(
        "tvcache viz: {count} files for {} ({} steps) in {}",
        ep.dir.display(),
        ep.len(),
        args.out.display()
    );
    Ok(())
}

/// `--method`: known names, each once.
fn parse_methods(names: &[String]) -> Result<Vec<Method>> {
    let mut methods: Vec<Method> = Vec::new();
    for name in names {
        let m: Method = name.trim().parse().map_err(|e| anyhow!("--method: {e}"))?;
        if methods.contains(&m) {
            bail!("--method: {m} is given twice");
        }
        methods.push(m);
    }
    if methods.is_empty() {
        bail!("--method: no method given");
    }
    Ok(methods)
}

/// `--steps`, sorted and each in the episode, or the default spread after the first step
/// (which computes everything).
fn chosen_steps(asked: &[usize], ep: &Episode) -> Result<Vec<usize>> {
    let len = ep.len();
    if len == 0 {
        bail!("--episodes: {} has no steps", ep.dir.display());
    }
    if asked.is_empty() {
        return Ok(match len {
            1 => vec![0],
            _ => spread(len - 1, DEFAULT_STEPS)
                .iter()
                .map(|t| t + 1)
                .collect(),
        });
    }
    if let Some(t) = asked.iter().find(|&&t| t >= len) {
        bail!(
            "--steps: {t} is beyond the episode ({} has {len} steps, 0 to {})",
            ep.dir.display(),
            len - 1
        );
    }
    let mut steps = asked.to_vec();
    steps.sort_unstable();
    steps.dedup();
    Ok(steps)
}
