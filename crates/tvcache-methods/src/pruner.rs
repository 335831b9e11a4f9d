//! The pruning baselines' decisions inside one step: which layer each reads, what it must have
//! captured there, and how its decision enters the plan.

use ndarray::ArrayView2;
use tvcache_types::{CaptureRequest, Fate, LayerAttention, Plan, Retention};

use crate::{FastV, MethodsError, Pruning, SparseVlm, apply_drops, divprune};

/// A pruning baseline set up for one model depth, number of visual tokens and retention.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Pruner {
    /// FastV: ranks with layer `K − 1`'s action→vision head mean, keeps `keep`, drops the rest
    /// from layer `K`.
    FastV {
        /// The layers `K − 1` and `K`.
        fastv: FastV,
        /// `⌈r·L_v⌉`.
        keep: usize,
    },
    /// SparseVLM: at each pruning layer, from its text→vision head mean, drops from the next.
    SparseVlm(SparseVlm),
    /// DivPrune: keeps `keep` diverse visual embeddings before the backbone.
    DivPrune {
        /// `⌈r·L_v⌉`.
        keep: usize,
    },
}

impl Pruner {
    /// The pruner of `pruning` for `layers` layers, `visual` tokens and `retention`.
    pub(crate) fn new(
        pruning: Pruning,
        layers: usize,
        visual: usize,
        retention: Retention,
    ) -> Result<Self, MethodsError> {
        let keep = retention.keep_count(visual);
        Ok(match pruning {
            Pruning::FastV => Pruner::FastV {
                fastv: FastV::for_depth(layers)?,
                keep,
            },
            Pruning::SparseVlm => Pruner::SparseVlm(SparseVlm::new(layers, retention, visual)?),
            Pruning::DivPrune => Pruner::DivPrune { keep },
        })
    }

    /// What the decision reads at `layer`.
    pub(crate) fn request(&self, layer: usize) -> CaptureRequest {
        match self {
            Pruner::FastV { fastv, .. } => CaptureRequest {
                action_mean: fastv.attention_layer() == layer,
                ..CaptureRequest::NONE
            },
            Pruner::SparseVlm(s) => CaptureRequest {
                head_mean: s.prune_layers().contains(&layer),
                ..CaptureRequest::NONE
            },
            Pruner::DivPrune { .. } => CaptureRequest::NONE,
        }
    }

    /// Whether the decision reads the visual input embeddings before the first layer.
    pub(crate) fn reads_embeddings(&self) -> bool {
        matches!(self, Pruner::DivPrune { .. })
    }

    /// DivPrune's decision on the visual embeddings `[L_v, d]`: the tokens it does not keep are
    /// dropped from layer 0. A no-op for the others.
    pub(crate) fn before_backbone(
        &self,
        visual: ArrayView2<'_, f32>,
        plan: &mut Plan,
    ) -> Result<(), MethodsError> {
        let Pruner::DivPrune { keep } = *self else {
            return Ok(());
        };
        if visual.nrows() != plan.visual_tokens() {
            return Err(MethodsError::EmbeddingRows {
                rows: visual.nrows(),
                visual: plan.visual_tokens(),
            });
        }
        let kept = divprune(visual, keep)?;
        apply_drops(plan, &kept.complement(), 0)
    }

    /// FastV's or SparseVLM's decision after `layer`, if it decides there.
    pub(crate) fn after_layer(
        &self,
        layer: usize,
        attention: &LayerAttention,
        plan: &mut Plan,
    ) -> Result<(), MethodsError> {
        let missing = |what| MethodsError::NotCaptured { layer, what };
        match self {
            Pruner::FastV { fastv, keep } if fastv.attention_layer() == layer => {
                let a = attention
                    .action_mean
                    .as_ref()
                    .ok_or_else(|| missing("action_mean"))?;
                let dropped = fastv.decide(a.view(), *keep)?;
                apply_drops(plan, &dropped, fastv.layer())
            }
            Pruner::SparseVlm(s) if s.prune_layers().contains(&layer) => {
                let a = attention
                    .head_mean
                    .as_ref()
                    .ok_or_else(|| missing("head_mean"))?;
                let alive = plan.tokens_with(layer, Fate::Drop).complement();
                let dropped = s.decide(layer, a.view(), &alive)?;
                apply_drops(plan, &dropped, layer + 1)
            }
            _ => Ok(()),
        }
    }
}
