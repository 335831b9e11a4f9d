//! Where across depth the reusable visual tokens are reused (paper §III-D, "Cache Resource
//! Allocation via Reuse-Layer Selection").
//!
//! The pipeline runs once per control step, on the attention of the previous step:
//!
//! 1. [`layer_entropy`]: `E^(l) = H(C̃_l)`, the mean Shannon entropy of the head-mean
//!    text→vision attention rows of layer `l` (eq. 3). The model hands over the head mean
//!    (`[L_t, L_v]` per layer), never all heads; [`head_mean`] serves callers that hold them.
//! 2. [`stability_scores`]: `R^(l) = 1 − Ē^(l)` from the min-max normalised entropies.
//! 3. [`select_layers`]: `K` layers maximising `Σ R` with pairwise distance `≥ d_min` (eq. 4),
//!    by the paper's interval-constrained greedy, with the exact optimum ([`optimal_layers`])
//!    as the fallback when the greedy stalls.
//! 4. [`DepthSchedule`]: from the `i`-th chosen layer on, the first `⌊γ_i·|P_reuse|⌋` tokens of
//!    `P_reuse` are reused, with a non-decreasing `γ` ending at 1.
//!
//! [`TvCacheSchedule`] chains 2–4; [`VlaCacheSchedule`] is the VLA-Cache baseline (damped
//! per-layer proportions applied at fixed layers). Both produce a [`tvcache_types::Plan`], which
//! is nested by construction. Nothing here knows the model, its tensors or the cache: inputs
//! are entropies and token indices, outputs are plans.
#![deny(missing_docs)]

mod depth_schedule;
mod error;
mod layer_entropy;
mod priority;
mod selection;
mod stability;
mod tvcache_schedule;
mod vla_cache_schedule;

pub use depth_schedule::{DEFAULT_GAMMAS, DepthSchedule, reuse_count};
pub use error::LayersError;
pub use layer_entropy::{head_mean, layer_entropy};
pub use selection::{
    DEFAULT_D_MIN, DEFAULT_K, LayerChoice, SelectionConfig, greedy_layers, objective,
    optimal_layers, select_layers,
};
pub use stability::{normalised_entropies, stability_scores};
pub use tvcache_schedule::{LayerPlan, TvCacheSchedule};
pub use vla_cache_schedule::{
    VLA_CACHE_DEPTH, VLA_CACHE_GROWTH, VLA_CACHE_LAYERS, VlaCacheSchedule, damp_upward_jumps,
    scale_layers, vla_reuse_count,
};
