//! The step loop of `tvcache viz`: one episode replayed through one method, keeping what the
//! pictures need of every step (the routing statistics and the plan as executed) and, at the
//! steps to draw, the attention the router read.
//!
//! It is the loop of [`crate::replay::Replayer::episode`] without the full-token reference and
//! the proxies (which change nothing the method computes), built from the same public pieces:
//! [`Router::route`] on the previous step's frames and captured attention, then [`Vla::step`]
//! (or [`Vla::step_prepared`] for DivPrune) with a [`CaptureProbe`] for what [`Router::needs`].
//! So its sets and per-layer counts equal `tvcache run`'s, which `cli/tests/viz.rs` checks.

use anyhow::{Context, Result};
use ndarray::Array3;
use tvcache_episodes::Episode;
use tvcache_methods::{Method, Outcome, Router, RouterConfig, RoutingStats};
use tvcache_model::{Device, Observation, Vla};
use tvcache_similarity::{Frame, patch_similarity};
use tvcache_types::{Fate, Plan, Retention};
use tvcache_viz::PatchClass;

use crate::capture::{CaptureProbe, Captured, Pruner};

/// What one control step decided, as executed.
#[derive(Debug)]
pub struct Step {
    /// Frame index.
    pub t: usize,
    /// The router's statistics (`P_static`, `M_l`, `P_task`, `P_reuse`, entropies, layers).
    pub stats: RoutingStats,
    /// Per visual token, why it was reused, recomputed or dropped ([`classify`]).
    pub classes: Vec<PatchClass>,
    /// Per visual token, the patch similarity to the previous step that `P_static` was chosen
    /// by (eq. 1); empty when the router did not run.
    pub similarity: Vec<f32>,
    /// Visual tokens reused at each layer, as executed.
    pub reused_per_layer: Vec<usize>,
    /// Visual tokens dropped at each layer, as executed.
    pub dropped_per_layer: Vec<usize>,
    /// The per-head text→vision block `[N_H, L_t, L_v]` at the relevance layer that the router
    /// read for this step (captured by the previous step); kept only at the steps to draw.
    pub attention: Option<Array3<f32>>,
}

/// Replays `ep` through `router` (built by [`router`] from `config`) on `model`, keeping the
/// attention of the steps in `keep` (frame indices).
pub fn trace(
    model: &Vla,
    router: &Router,
    config: &RouterConfig,
    ep: &Episode,
    keep: &[usize],
    device: &Device,
) -> Result<Vec<Step>> {
    let cfg = model.config();
    let (h, w) = cfg.grid.image_size();
    let layers = model.backbone.config().layers;
    let visual = cfg.grid.num_tokens();
    let pruner = Pruner::new(router.method(), layers, visual, router.retention())?;
    let mut cache = model.backbone.new_cache(visual, None, device)?;
    let prompt = model.encode(&ep.instruction);
    let mut previous: Option<(Vec<Vec<u8>>, Captured)> = None;
    let mut steps = Vec::with_capacity(ep.len());
    for t in 0..ep.len() {
        let frames = (0..cfg.grid.cameras())
            .map(|c| ep.load_frame(t, c))
            .collect::<Result<Vec<_>, _>>()?;
        let current: Vec<Frame<'_>> = frames
            .iter()
            .map(|f| Frame::new(h, w, f))
            .collect::<Result<_, _>>()
            .context("current frame")?;
        let (routed, read, similarity) = match previous.take() {
            None => (router.route(None, &current)?, None, Vec::new()),
            Some((prev_frames, captured)) => {
                let prev: Vec<Frame<'_>> = prev_frames
                    .iter()
                    .map(|f| Frame::new(h, w, f))
                    .collect::<Result<_, _>>()
                    .context("previous frame")?;
                let routed = captured.route_next(router, &prev, &current)?;
                // The similarities the router ranked by, to tell a patch that changed from one
                // that stayed but did not fit the static budget.
                let similarity = match routed.stats.outcome {
                    Outcome::Routed => {
                        patch_similarity(&prev, &current, &router.grid(), config.similarity.eps)?
                    }
                    _ => Vec::new(),
                };
                let read = captured.per_head.filter(|_| keep.contains(&t));
                (routed, read, similarity)
            }
        };
        let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
        let proprio = ep
            .proprio
            .as_ref()
            .map(|p| p[t].as_slice())
            .filter(|_| cfg.proprio_dim > 0);
        let obs = Observation {
            frames: &refs,
            prompt: &prompt,
            proprio,
        };
        let mut plan: Plan = routed.plan;
        let mut probe = CaptureProbe::new(router.needs(), pruner.as_ref());
        match &pruner {
            Some(p @ Pruner::DivPrune { .. }) => model.step_prepared(
                &obs,
                &mut plan,
                &mut cache,
                &mut probe,
                &mut |rows: &[f32], d: usize, plan: &mut Plan| p.before_backbone(rows, d, plan),
            )?,
            _ => model.step(&obs, &mut plan, &mut cache, &mut probe)?,
        };
        let count = |fate: Fate| -> Vec<usize> {
            (0..layers).map(|l| plan.counts(l)[fate as usize]).collect()
        };
        steps.push(Step {
            t,
            classes: classify(&routed.stats, &plan, &similarity, config.similarity.tau),
            similarity,
            reused_per_layer: count(Fate::Reuse),
            dropped_per_layer: count(Fate::Drop),
            stats: routed.stats,
            attention: read,
        });
        previous = Some((frames, probe.captured));
    }
    Ok(steps)
}

/// The router of `method` at `retention` on `model` (`tvcache run`'s with the default `config`).
pub fn router(
    model: &Vla,
    config: &RouterConfig,
    method: Method,
    retention: Retention,
) -> Result<Router> {
    Ok(Router::new(
        method,
        config,
        model.config().grid,
        model.backbone.config().layers,
        retention,
    )?)
}

/// Why each visual token of a step was reused, recomputed or dropped, from the router's sets and
/// the plan as executed (the cache may have refused a reuse; a pruning baseline's drops are
/// written into the plan during the forward):
///
/// - `Dropped`: dropped at some layer (the pruning baselines);
/// - otherwise, when the router did not run (vanilla, a pruning baseline, the first step, no
///   attention captured): `Computed`;
/// - `Reused`: in `P_reuse` and reused from some layer on;
/// - `TaskRelevant`: in `P_static` and in `P_task` (static, but kept for the task);
/// - `Changed`: not in `P_static` because its similarity is below `tau` (recomputed because it
///   changed); without `similarity` (empty), every token outside `P_static`;
/// - `Computed`: the rest, computed for want of room rather than for a reason of its own: similar
///   enough but beyond the static budget `⌊(1 − r)·L_v⌋`, or in `P_reuse` but never reused (the
///   layer schedule reused fewer than all of `P_reuse`, or the cache refused the reuse).
pub fn classify(
    stats: &RoutingStats,
    plan: &Plan,
    similarity: &[f32],
    tau: f32,
) -> Vec<PatchClass> {
    let visual = plan.visual_tokens();
    let mut in_static = vec![false; visual];
    let mut in_reuse = vec![false; visual];
    for &j in stats.p_static.iter().filter(|&&j| j < visual) {
        in_static[j] = true;
    }
    for &j in stats.p_reuse.iter().filter(|&&j| j < visual) {
        in_reuse[j] = true;
    }
    let routed = stats.outcome == Outcome::Routed;
    (0..visual)
        .map(|j| {
            if plan.drop_start(j).is_some() {
                PatchClass::Dropped
            } else if !routed {
                PatchClass::Computed
            } else if in_reuse[j] && plan.reuse_start(j).is_some() {
                PatchClass::Reused
            } else if in_static[j] && stats.p_task.contains(j) {
                PatchClass::TaskRelevant
            } else if !in_static[j] && similarity.get(j).is_none_or(|&s| s < tau) {
                PatchClass::Changed
            } else {
                PatchClass::Computed
            }
        })
        .collect()
}

/// The name of an outcome in the step files.
pub fn outcome_name(outcome: Outcome) -> &'static str {
    match outcome {
        Outcome::Vanilla => "vanilla",
        Outcome::FirstStep => "first-step",
        Outcome::NoAttention => "no-attention",
        Outcome::Routed => "routed",
    }
}

#[cfg(test)]
mod tests {
    use tvcache_types::TokenSet;

    use super::*;

    /// Six tokens, two layers; `p_static`, `p_task` and `p_reuse` as given, `reused` tokens
    /// reused from layer 1 and `dropped` dropped from layer 1.
    fn check(
        outcome: Outcome,
        sets: (&[usize], &[usize], &[usize]),
        similarity: &[f32],
        reused: &[usize],
        dropped: &[usize],
        expected: &str,
    ) {
        let mut plan = Plan::compute_all(2, 6);
        for &j in reused {
            plan.set_reuse_from(j, 1).expect("in range");
        }
        for &j in dropped {
            plan.set_drop_from(j, 1).expect("in range");
        }
        let stats = RoutingStats {
            outcome,
            relevance_layer: Some(0),
            p_static: sets.0.to_vec(),
            heads: vec![0],
            p_task: TokenSet::from_indices(6, sets.1.iter().copied()).expect("in range"),
            p_reuse: sets.2.to_vec(),
            entropies: vec![],
            layer_choice: None,
            reuse_layers: vec![],
        };
        let letters: String = classify(&stats, &plan, similarity, 0.9)
            .iter()
            .map(|c| match c {
                PatchClass::Reused => 'R',
                PatchClass::TaskRelevant => 'T',
                PatchClass::Changed => 'C',
                PatchClass::Dropped => 'D',
                PatchClass::Computed => '.',
            })
            .collect();
        assert_eq!(
            letters, expected,
            "{outcome:?} {sets:?} {similarity:?} {reused:?} {dropped:?}"
        );
    }

    #[test]
    fn classes_by_hand() {
        // Static 0..4, of which 1 and 2 task-relevant: reuse 0 and 3; 3's reuse not executed.
        // 4 and 5 are outside P_static: 4 changed (0.5 < τ = 0.9), 5 similar but over budget.
        let sim = [1.0, 1.0, 0.99, 0.95, 0.5, 0.95];
        check(
            Outcome::Routed,
            (&[3, 0, 1, 2], &[1, 2, 5], &[3, 0]),
            &sim,
            &[0],
            &[],
            "RTT.C.",
        );
        // Without similarities, everything outside P_static counts as changed.
        check(
            Outcome::Routed,
            (&[3, 0, 1, 2], &[1, 2, 5], &[3, 0]),
            &[],
            &[0, 3],
            &[],
            "RTTRCC",
        );
        check(Outcome::FirstStep, (&[], &[], &[]), &[], &[], &[], "......");
        check(
            Outcome::Vanilla,
            (&[], &[], &[]),
            &[],
            &[],
            &[2, 4],
            "..D.D.",
        );
    }
}
