use std::time::Duration;

use tvcache_methods::{RoutingStats, RoutingTimings};
use tvcache_model::flops::FlopCount;
use tvcache_types::{Fate, Plan};

/// Everything one query produced and measured.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// The predicted chunk `[chunk][A]`, in robot units (normalised when the model has no
    /// bounds).
    pub actions: Vec<Vec<f32>>,
    /// The plan as executed: the router's, less the reuses the cache refused, plus the drops a
    /// pruning baseline made during the forward.
    pub plan: Plan,
    /// Why the router planned what it did (`P_static` with the similarities, `M_l`, `P_task`,
    /// `P_reuse`, entropies, reuse layers).
    pub stats: RoutingStats,
    /// Model and routing time.
    pub timings: StepTimings,
    /// FLOPs executed, the embedding and the action head included.
    pub flops: FlopCount,
    /// Reuses the cache refused (missing or stale entries).
    pub forced: usize,
}

/// Where the time of one query went.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StepTimings {
    /// The model: embedding, planned forward and action head, less the pruning decisions made
    /// inside it.
    pub model: Duration,
    /// Of `model`, the time the forward's own timers see spent assembling the attention the
    /// method reads on the host (`tvcache_model::PlannedOutput::capture`); zero for a method
    /// that reads none. What keeping the probabilities costs inside the attention kernels is
    /// not in it: `model − capture_free` is the whole cost.
    pub capture: Duration,
    /// With [`crate::PolicySession::with_capture_cost`]: the model time of the same plan on
    /// the same cache state with nothing captured and nothing decided, timed beside `model`;
    /// zero where no forward ran; `None` without it.
    pub capture_free: Option<Duration>,
    /// Routing by component; a pruning baseline's decisions (DivPrune's before the backbone,
    /// FastV's and SparseVLM's inside the forward) count as token selection and in the total.
    pub routing: RoutingTimings,
}

impl StepOutput {
    /// Visual tokens reused at each layer, as executed.
    pub fn reused_per_layer(&self) -> Vec<usize> {
        self.per_layer(Fate::Reuse)
    }

    /// Visual tokens dropped at each layer, as executed.
    pub fn dropped_per_layer(&self) -> Vec<usize> {
        self.per_layer(Fate::Drop)
    }

    fn per_layer(&self, fate: Fate) -> Vec<usize> {
        (0..self.plan.layers())
            .map(|l| self.plan.counts(l)[fate as usize])
            .collect()
    }
}
