//! Replaying recorded episodes through a caching method.
//!
//! One [`Replayer`] serves a whole run: the model, the router and the two caches (the method's
//! and the full-token reference's) are built once and reset at every episode start, so nothing
//! grows with episode length but the per-step records themselves. The full-token reference is
//! the same for every method and retention, so a sweep computes it once
//! ([`Replayer::reference`]) and hands it to every replay instead of recomputing it.
//!
//! A pruning baseline's router computes everything; its decisions run inside the step
//! ([`Pruner`]): DivPrune's before the backbone, FastV's and SparseVLM's after the layers they
//! rank with. Their cost is routing, not model time ([`StepRecord::routing_ms`]).

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde::Serialize;
use tvcache_episodes::Episode;
use tvcache_methods::Router;
use tvcache_model::{Device, KvCache, NoProbe, Observation, Vla};
use tvcache_similarity::Frame;
use tvcache_types::{Fate, Plan};

use crate::capture::{CaptureProbe, Captured, Pruner};
use crate::proxy::{MatchRule, matches, normalized_l1};

/// Everything measured at one query of the policy.
#[derive(Debug, Clone, Serialize)]
pub struct StepRecord {
    /// Frame index of the query.
    pub t: usize,
    /// Model latency (embedding, planned forward, action head), ms, without the pruning
    /// decisions made inside the step.
    pub model_ms: f64,
    /// Routing latency by component, ms: patch similarity, head filtering, token selection,
    /// reuse-layer selection, bookkeeping, total. A pruning baseline's decisions (DivPrune's
    /// before the backbone, FastV's and SparseVLM's inside the forward) count as token
    /// selection, and in the total.
    pub routing_ms: [f64; 6],
    /// Exact FLOPs executed.
    pub flops: u64,
    /// FLOPs under the papers' convention.
    pub flops_convention: f64,
    /// Mean fraction of visual tokens computed per layer, as executed.
    pub effective_retention: f64,
    /// |P_static|, |P_task|, |P_reuse| of the routing decision.
    pub sets: [usize; 3],
    /// Reuse layers the schedule chose (TVCache) or applied (VLA-Cache).
    pub reuse_layers: Vec<usize>,
    /// Visual tokens reused at each layer, as executed.
    pub reused_per_layer: Vec<usize>,
    /// Visual tokens dropped at each layer (token pruning; caching methods drop none).
    pub dropped_per_layer: Vec<usize>,
    /// Reuses the cache refused (missing or stale entries).
    pub forced: usize,
    /// Actions executed from this query's chunk.
    pub executed: usize,
    /// Of those, how many match the expert's.
    pub match_expert: usize,
    /// Of those, how many match the full-token model's.
    pub match_full: usize,
    /// Sum over executed actions of the range-normalised L1 error to the expert.
    pub l1_expert: f64,
    /// Sum over executed actions of the range-normalised L1 error to the full-token model.
    pub l1_full: f64,
}

/// The per-episode result.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeRecord {
    /// Episode directory.
    pub dir: String,
    /// Task name.
    pub task: String,
    /// One record per query.
    pub steps: Vec<StepRecord>,
}

/// One query's predicted action chunk, `[chunk][A]`.
pub type Chunk = Vec<Vec<f32>>;

/// Replays episodes through one method.
pub struct Replayer<'m> {
    model: &'m Vla,
    router: Router,
    pruner: Option<Pruner>,
    cache: KvCache,
    reference: KvCache,
    rule: MatchRule,
    query_every: usize,
}

impl<'m> Replayer<'m> {
    /// A replayer for `router` on `model`.
    pub fn new(
        model: &'m Vla,
        router: Router,
        rule: MatchRule,
        query_every: usize,
        device: &Device,
    ) -> Result<Self> {
        let visual = model.config().grid.num_tokens();
        let pruner = Pruner::new(
            router.method(),
            model.backbone.config().layers,
            visual,
            router.retention(),
        )?;
        let cache = model.backbone.new_cache(visual, None, device)?;
        let reference = model.backbone.new_cache(visual, None, device)?;
        if query_every == 0 || query_every > model.config().chunk {
            bail!(
                "--query-every: {query_every} must be between 1 and the model's chunk length {}",
                model.config().chunk
            );
        }
        Ok(Replayer {
            model,
            router,
            pruner,
            cache,
            reference,
            rule,
            query_every,
        })
    }

    /// The full-token model's chunk at every query of `ep`, on the reference cache; `on_step`
    /// runs after every query.
    pub fn reference(&mut self, ep: &Episode, mut on_step: impl FnMut()) -> Result<Vec<Chunk>> {
        let cfg = self.model.config();
        let (layers, visual) = (self.model.backbone.config().layers, cfg.grid.num_tokens());
        self.reference.reset();
        let prompt = self.model.encode(&ep.instruction);
        let mut chunks = Vec::with_capacity(ep.len().div_ceil(self.query_every));
        for t in (0..ep.len()).step_by(self.query_every) {
            let frames = self.frames(ep, t)?;
            let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
            let obs = self.observation(ep, t, &refs, &prompt);
            let mut all = Plan::compute_all(layers, visual);
            let out = self
                .model
                .step(&obs, &mut all, &mut self.reference, &mut NoProbe)?;
            chunks.push(out.actions);
            on_step();
        }
        Ok(chunks)
    }

    /// Every camera's frame `t` of `ep`.
    fn frames(&self, ep: &Episode, t: usize) -> Result<Vec<Vec<u8>>> {
        let cameras = self.model.config().grid.cameras();
        Ok((0..cameras)
            .map(|c| ep.load_frame(t, c))
            .collect::<Result<_, _>>()?)
    }

    /// The model's input at frame `t` of `ep`.
    fn observation<'a>(
        &self,
        ep: &'a Episode,
        t: usize,
        frames: &'a [&'a [u8]],
        prompt: &'a [usize],
    ) -> Observation<'a> {
        let proprio = ep
            .proprio
            .as_ref()
            .map(|p| p[t].as_slice())
            .filter(|_| self.model.config().proprio_dim > 0);
        Observation {
            frames,
            prompt,
            proprio,
        }
    }

    /// Replays one episode; `ranges` are the expert action ranges of its task. `reference`, if
    /// given, holds the full-token chunk of every query ([`Replayer::reference`]); otherwise
    /// the full-token model runs beside the method at every query.
    pub fn episode(
        &mut self,
        ep: &Episode,
        ranges: &[f64],
        reference: Option<&[Chunk]>,
        mut on_step: impl FnMut(),
    ) -> Result<EpisodeRecord> {
        let cfg = self.model.config();
        let (h, w) = cfg.grid.image_size();
        let queries = ep.len().div_ceil(self.query_every);
        if let Some(r) = reference.filter(|r| r.len() != queries) {
            bail!(
                "the reference holds {} chunks for {queries} queries",
                r.len()
            );
        }
        self.cache.reset();
        self.reference.reset();
        let prompt = self.model.encode(&ep.instruction);
        let layers = self.model.backbone.config().layers;
        let visual = cfg.grid.num_tokens();
        let vanilla = self.router.method().is_full_token();
        let mut previous: Option<(Vec<Vec<u8>>, Captured)> = None;
        let mut steps = Vec::with_capacity(queries);
        for (q, t) in (0..ep.len()).step_by(self.query_every).enumerate() {
            let frames = self.frames(ep, t)?;
            let current: Vec<Frame<'_>> = frames
                .iter()
                .map(|f| Frame::new(h, w, f))
                .collect::<Result<_, _>>()
                .context("current frame")?;
            let routed = match &previous {
                None => self.router.route(None, &current)?,
                Some((prev_frames, captured)) => {
                    let prev: Vec<Frame<'_>> = prev_frames
                        .iter()
                        .map(|f| Frame::new(h, w, f))
                        .collect::<Result<_, _>>()
                        .context("previous frame")?;
                    captured.route_next(&self.router, &prev, &current)?
                }
            };
            let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
            let obs = self.observation(ep, t, &refs, &prompt);
            let mut plan: Plan = routed.plan;
            let mut probe = CaptureProbe::new(self.router.needs(), self.pruner.as_ref());
            let mut before = Duration::ZERO;
            let start = Instant::now();
            let out = match &self.pruner {
                Some(pruner @ Pruner::DivPrune { .. }) => self.model.step_prepared(
                    &obs,
                    &mut plan,
                    &mut self.cache,
                    &mut probe,
                    &mut |rows: &[f32], d: usize, plan: &mut Plan| {
                        let clock = Instant::now();
                        pruner.before_backbone(rows, d, plan)?;
                        before += clock.elapsed();
                        Ok(())
                    },
                )?,
                _ => self
                    .model
                    .step(&obs, &mut plan, &mut self.cache, &mut probe)?,
            };
            let decisions = before + probe.decision_time;
            let model_ms = start.elapsed().saturating_sub(decisions).as_secs_f64() * 1e3;
            let mut timings = routed.timings;
            timings.token_selection += decisions;
            timings.total += decisions;
            let full_actions = match reference {
                _ if vanilla => out.actions.clone(),
                Some(chunks) => chunks[q].clone(),
                None => {
                    let mut all = Plan::compute_all(layers, visual);
                    self.model
                        .step(&obs, &mut all, &mut self.reference, &mut NoProbe)?
                        .actions
                }
            };
            let executed = self.query_every.min(ep.len() - t);
            let mut rec = StepRecord {
                t,
                model_ms,
                routing_ms: timings.components().map(|(_, d)| d.as_secs_f64() * 1e3),
                flops: out.flops.total(),
                flops_convention: out.flops.convention_total(),
                effective_retention: plan.effective_retention(),
                sets: [
                    routed.stats.static_count(),
                    routed.stats.task_count(),
                    routed.stats.reuse_count(),
                ],
                reuse_layers: routed.stats.reuse_layers.clone(),
                reused_per_layer: (0..layers)
                    .map(|l| plan.counts(l)[Fate::Reuse as usize])
                    .collect(),
                dropped_per_layer: (0..layers)
                    .map(|l| plan.counts(l)[Fate::Drop as usize])
                    .collect(),
                forced: out.planned.enforced.forced(),
                executed,
                match_expert: 0,
                match_full: 0,
                l1_expert: 0.0,
                l1_full: 0.0,
            };
            let executed_rows = out
                .actions
                .iter()
                .zip(&ep.actions[t..])
                .zip(&full_actions)
                .take(executed);
            for ((a, expert), full) in executed_rows {
                rec.match_expert += usize::from(matches(a, expert, ranges, &self.rule));
                rec.match_full += usize::from(matches(a, full, ranges, &self.rule));
                rec.l1_expert += normalized_l1(a, expert, ranges, &self.rule);
                rec.l1_full += normalized_l1(a, full, ranges, &self.rule);
            }
            steps.push(rec);
            previous = Some((frames, probe.captured));
            on_step();
        }
        Ok(EpisodeRecord {
            dir: ep.dir.display().to_string(),
            task: ep.task.clone(),
            steps,
        })
    }
}
