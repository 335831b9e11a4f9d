//! What a replay records of every query.

use serde::Serialize;
use tvcache_methods::{Outcome, RoutingTimings};
use tvcache_runtime::StepOutput;

/// Everything measured at one query of the policy.
#[derive(Debug, Clone, Serialize)]
pub struct StepRecord {
    /// Frame index of the query.
    pub t: usize,
    /// Model latency (embedding, planned forward, action head), ms, without the pruning
    /// decisions made inside the step.
    pub model_ms: f64,
    /// Of `model_ms`, the time the forward's own timers see spent assembling the attention the
    /// method reads on the host, ms (what keeping the probabilities costs inside the kernels
    /// is not in it).
    pub capture_ms: f64,
    /// The model time of the same plan on the same cache state with nothing captured, timed
    /// beside the method's forward (`tvcache_runtime::StepTimings::capture_free`), ms: so
    /// `model_ms − capture_free_ms` is what the captures cost. `None` without paired timing.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub capture_free_ms: Option<f64>,
    /// End-to-end latency (routing + model) of the full-token model on the same query, timed
    /// right after the method's step: the paired Vanilla timing, ms (`None` where the
    /// full-token model did not run).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vanilla_ms: Option<f64>,
    /// Routing latency by component, ms. A pruning baseline's decisions (DivPrune's before the
    /// backbone, FastV's and SparseVLM's inside the forward) count as token selection, and in
    /// the total.
    pub routing_ms: RoutingMs,
    /// Exact FLOPs executed.
    pub flops: u64,
    /// FLOPs by VLA-Cache's code formula.
    pub flops_convention: f64,
    /// FLOPs by the paper's appendix formula.
    pub flops_paper: f64,
    /// Mean fraction of visual tokens computed per layer, as executed.
    pub effective_retention: f64,
    /// The sizes of the routing decision's sets.
    pub sets: SetSizes,
    /// The layers at which some visual token's reuse begins, as executed, ascending (TVCache's
    /// and VLA-Cache's schedules; a chosen layer where no token joins is not among them).
    pub reuse_layers: Vec<usize>,
    /// The `K` reuse layers TVCache's entropy-guided selection chose (paper §III-D, eq. 4),
    /// ascending; empty for the other methods and for a query whose schedule did not run.
    pub chosen_layers: Vec<usize>,
    /// Visual tokens reused at each layer, as executed.
    pub reused_per_layer: Vec<usize>,
    /// Visual tokens dropped at each layer (token pruning; caching methods drop none).
    pub dropped_per_layer: Vec<usize>,
    /// Layers skipped whole (EfficientVLA's layer pruning), ascending.
    pub skipped_layers: Vec<usize>,
    /// Whether the query ran no forward and acted with the previous chunk (FlashVLA's action
    /// reuse; every visual token then counts as dropped and the FLOPs are 0).
    pub action_reused: bool,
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
    /// The predicted chunk `[chunk][A]`, in robot units (what `tvcache serve` answers for the
    /// same observations), of which the first `executed` rows are executed.
    pub actions: Chunk,
}

/// Routing latency by component, ms (the paper's runtime table, §V): the components sum to
/// `total`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct RoutingMs {
    /// Patch similarity and `P_static`.
    pub patch_similarity: f64,
    /// Head scores and the head set `M_l`.
    pub head_filtering: f64,
    /// `V_j`, `P_task`, `P_reuse`, and a pruning baseline's decisions.
    pub token_selection: f64,
    /// Layer entropies and the reuse layers.
    pub layer_selection: f64,
    /// Everything else.
    pub bookkeeping: f64,
    /// The whole routing of the query.
    pub total: f64,
}

impl RoutingMs {
    /// The components and the total in table order: patch similarity, head filtering, token
    /// selection, reuse-layer selection, bookkeeping, total.
    pub fn in_order(&self) -> [f64; 6] {
        [
            self.patch_similarity,
            self.head_filtering,
            self.token_selection,
            self.layer_selection,
            self.bookkeeping,
            self.total,
        ]
    }
}

impl From<RoutingTimings> for RoutingMs {
    fn from(t: RoutingTimings) -> Self {
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        RoutingMs {
            patch_similarity: ms(t.patch_similarity),
            head_filtering: ms(t.head_filtering),
            token_selection: ms(t.token_selection),
            layer_selection: ms(t.layer_selection),
            bookkeeping: ms(t.bookkeeping),
            total: ms(t.total),
        }
    }
}

/// `|P_static|`, `|P_task|`, `|P_reuse|` of one routing decision (0 when it did not route).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SetSizes {
    /// `|P_static|`.
    pub p_static: usize,
    /// `|P_task|`.
    pub p_task: usize,
    /// `|P_reuse|`.
    pub p_reuse: usize,
}

/// End-to-end latency of a step (routing + model), ms.
pub fn end_to_end_ms(out: &StepOutput) -> f64 {
    (out.timings.model + out.timings.routing.total).as_secs_f64() * 1e3
}

impl StepRecord {
    /// The record of a query at frame `t` that executes `executed` actions, with nothing
    /// matched yet.
    pub fn new(t: usize, executed: usize, out: &StepOutput) -> Self {
        let stats = &out.stats;
        StepRecord {
            t,
            model_ms: out.timings.model.as_secs_f64() * 1e3,
            capture_ms: out.timings.capture.as_secs_f64() * 1e3,
            capture_free_ms: out.timings.capture_free.map(|d| d.as_secs_f64() * 1e3),
            vanilla_ms: None,
            routing_ms: out.timings.routing.into(),
            flops: out.flops.total(),
            flops_convention: out.flops.convention_total(),
            flops_paper: out.flops.paper_total(),
            effective_retention: out.plan.effective_retention(),
            sets: SetSizes {
                p_static: stats.static_count(),
                p_task: stats.task_count(),
                p_reuse: stats.reuse_count(),
            },
            reuse_layers: stats.reuse_layers.clone(),
            chosen_layers: stats
                .layer_choice
                .as_ref()
                .map_or_else(Vec::new, |c| c.layers().to_vec()),
            reused_per_layer: out.reused_per_layer(),
            dropped_per_layer: out.dropped_per_layer(),
            skipped_layers: out.plan.skipped_layers(),
            action_reused: stats.outcome == Outcome::ActionReused,
            forced: out.forced,
            executed,
            match_expert: 0,
            match_full: 0,
            l1_expert: 0.0,
            l1_full: 0.0,
            actions: out.actions.clone(),
        }
    }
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
