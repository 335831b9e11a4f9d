//! What `run` and `sweep` share: a model and a dataset loaded once, checked against each other,
//! with the match rule and the per-task action ranges the proxies divide by.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde::{Deserialize, Serialize};
use tvcache_episodes::Dataset;
use tvcache_methods::Method;
use tvcache_model::Vla;
use tvcache_types::Retention;

use crate::replay::proxy::{MatchRule, action_ranges, floored_ranges};
use crate::replay::{Chunk, EpisodeRecord, Replayer};
use crate::report::summary::{Summary, stratify, summarize, timing};
use crate::util::flags::load_model;

/// The flags that say what is replayed and how it is judged (shared by `run` and `sweep`).
#[derive(Debug, Args, Clone)]
pub struct ReplayArgs {
    /// Dataset directory: every directory below it holding an `episode.json` is an episode.
    #[arg(long)]
    pub episodes: PathBuf,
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
}

/// Everything besides the method and the retention that decides a run's figures; a sweep
/// resumes only onto results with an equal one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayConfig {
    /// Dataset root, as given.
    pub episodes: String,
    /// Model directory, as given.
    pub model: String,
    /// Query period.
    pub query_every: usize,
    /// Match tolerance.
    pub tolerance: f64,
    /// Gripper dimension (the flag, or else the model's).
    pub gripper_dim: Option<usize>,
}

/// A loaded, mutually checked model and dataset.
pub struct Session {
    /// The policy, shared by every replay's sessions.
    pub model: Arc<Vla>,
    /// The episodes.
    pub dataset: Dataset,
    /// How actions are compared.
    pub rule: MatchRule,
    /// The configuration figures depend on.
    pub config: ReplayConfig,
    /// Tasks in dataset order with their episode indices.
    tasks: Vec<(String, Vec<usize>)>,
    /// Per episode, the expert action ranges of its task.
    ranges: Vec<Vec<f64>>,
    /// Whether the full-token model runs beside the method at every query for the paired
    /// Vanilla timing and the capture cost ([`Replayer::set_paired_timing`]); on unless a
    /// sweep turns it off.
    pub paired_timing: bool,
}

impl Session {
    /// Validates the flags, loads the model and the dataset and checks they fit each other.
    pub fn open(args: &ReplayArgs) -> Result<Session> {
        if !(args.tolerance.is_finite() && args.tolerance > 0.0) {
            bail!("--tolerance: {} is not a positive number", args.tolerance);
        }
        let model = load_model(&args.model)?;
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
        let tasks = dataset.tasks();
        let everything = action_ranges(
            dataset
                .episodes
                .iter()
                .flat_map(|e| e.actions.iter().map(Vec::as_slice)),
        );
        // The policy's action range per dimension, from the bounds it normalises with.
        let policy: Option<Vec<f64>> = cfg.action_bounds.as_ref().map(|(lo, hi)| {
            lo.iter()
                .zip(hi)
                .map(|(&l, &h)| (f64::from(h) - f64::from(l)).max(0.0))
                .collect()
        });
        let mut ranges = vec![Vec::new(); dataset.episodes.len()];
        for (_, idx) in &tasks {
            let rows = idx
                .iter()
                .flat_map(|&i| dataset.episodes[i].actions.iter().map(Vec::as_slice));
            let task_ranges = floored_ranges(&action_ranges(rows), &everything, policy.as_deref());
            for &i in idx {
                ranges[i] = task_ranges.clone();
            }
        }
        let config = ReplayConfig {
            episodes: args.episodes.display().to_string(),
            model: args.model.display().to_string(),
            query_every: args.query_every,
            tolerance: args.tolerance,
            gripper_dim: gripper,
        };
        Ok(Session {
            model: Arc::new(model),
            dataset,
            rule,
            config,
            tasks,
            ranges,
            paired_timing: true,
        })
    }

    /// Queries one replay of the whole dataset makes.
    pub fn queries(&self) -> usize {
        let every = self.config.query_every.max(1);
        self.dataset
            .episodes
            .iter()
            .map(|e| e.len().div_ceil(every))
            .sum()
    }

    /// A replayer for `method` at `retention` on this model.
    pub fn replayer(&self, method: Method, retention: Retention) -> Result<Replayer> {
        let mut replayer = Replayer::new(
            &self.model,
            method,
            retention,
            self.rule.clone(),
            self.config.query_every,
        )?;
        replayer.set_paired_timing(self.paired_timing);
        Ok(replayer)
    }

    /// Replays every episode through `method` at `retention`. With `reference` (one
    /// [`Session::reference`] chunk list per episode) the full-token actions are taken from it
    /// instead of being recomputed; `on_step` runs after every query.
    pub fn replay(
        &self,
        method: Method,
        retention: Retention,
        reference: Option<&[Vec<Chunk>]>,
        on_step: impl FnMut(),
    ) -> Result<Vec<EpisodeRecord>> {
        self.replay_each(method, retention, reference, on_step, |_| Ok(()))
    }

    /// [`Session::replay`], handing every finished episode to `on_episode` as soon as it is done
    /// (so a caller can keep it safe before the next one starts).
    pub fn replay_each(
        &self,
        method: Method,
        retention: Retention,
        reference: Option<&[Vec<Chunk>]>,
        mut on_step: impl FnMut(),
        mut on_episode: impl FnMut(&EpisodeRecord) -> Result<()>,
    ) -> Result<Vec<EpisodeRecord>> {
        let mut replayer = self.replayer(method, retention)?;
        let mut records = Vec::with_capacity(self.dataset.episodes.len());
        for (i, ep) in self.dataset.episodes.iter().enumerate() {
            let chunks = reference.and_then(|r| r.get(i)).map(Vec::as_slice);
            let rec = replayer
                .episode(ep, &self.ranges[i], chunks, &mut on_step)
                .with_context(|| format!("replaying {}", ep.dir.display()))?;
            on_episode(&rec)?;
            records.push(rec);
        }
        Ok(records)
    }

    /// The full-token model's action chunks for every query of every episode: the reference
    /// fidelity is measured against, the same for every method and retention.
    pub fn reference(&self, mut on_step: impl FnMut()) -> Result<Vec<Vec<Chunk>>> {
        let mut replayer = self.replayer(Method::Vanilla, Retention::FULL)?;
        self.dataset
            .episodes
            .iter()
            .map(|ep| {
                replayer
                    .reference(ep, &mut on_step)
                    .with_context(|| format!("replaying {}", ep.dir.display()))
            })
            .collect()
    }

    /// Per-task and overall summaries of `records` (one per episode, in dataset order).
    pub fn summarize(&self, records: &[EpisodeRecord]) -> Summary {
        let tasks: Vec<_> = self
            .tasks
            .iter()
            .map(|(task, idx)| {
                let eps: Vec<&EpisodeRecord> = idx.iter().map(|&i| &records[i]).collect();
                summarize(task, &eps)
            })
            .collect();
        let all: Vec<&EpisodeRecord> = records.iter().collect();
        let mut overall = summarize("overall", &all);
        stratify(&mut overall, &tasks);
        Summary {
            tasks,
            overall,
            timing: timing(records),
        }
    }
}

/// The dataset must be what the model sees: frame size, cameras, action and proprio widths.
pub fn check_fits(model: &Vla, dataset: &Dataset) -> Result<()> {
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
