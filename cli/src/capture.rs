//! The probe that captures exactly the attention a router asked for, and runs the in-forward
//! decision of a pruning baseline.

use std::time::{Duration, Instant};

use ndarray::{Array2, Array3, ArrayView2};
use tvcache_methods::{
    FastV, Method, MethodsError, Needs, PreviousStep, Pruning, Routed, Router, SparseVlm,
    apply_drops, divprune,
};
use tvcache_model::{CaptureRequest, LayerAttention, ModelError, Probe};
use tvcache_similarity::Frame;
use tvcache_types::{Fate, Plan, Retention, TextVisionAttention};

/// Attention kept from one step for routing the next.
#[derive(Debug, Default)]
pub struct Captured {
    /// Per-head text→vision block of the relevance layer.
    pub per_head: Option<Array3<f32>>,
    /// Head-mean text→vision block of every layer.
    pub head_mean: Vec<Array2<f32>>,
    /// VLA-Cache's full-attention entropy of every layer.
    pub full_entropy: Vec<f32>,
}

impl Captured {
    /// Routes the current step with `router`, reading this capture of the previous step
    /// together with that step's frames.
    pub fn route_next(
        &self,
        router: &Router,
        previous: &[Frame<'_>],
        current: &[Frame<'_>],
    ) -> anyhow::Result<Routed> {
        let per_head = self
            .per_head
            .as_ref()
            .map(|a| TextVisionAttention::new(a.view()))
            .transpose()?;
        let means: Vec<ArrayView2<'_, f32>> = self.head_mean.iter().map(|a| a.view()).collect();
        let step = PreviousStep {
            frames: previous,
            per_head,
            head_mean: (!means.is_empty()).then_some(means.as_slice()),
            full_entropy: (!self.full_entropy.is_empty()).then_some(self.full_entropy.as_slice()),
        };
        Ok(router.route(Some(&step), current)?)
    }
}

/// A pruning baseline's decision, set up once per replay for the model's depth, visual tokens
/// and retention.
#[derive(Debug, Clone)]
pub enum Pruner {
    /// FastV: ranks with layer `K − 1`'s action→vision head mean inside the forward, keeps
    /// `keep`, drops the rest from layer `K`.
    FastV {
        /// The layers `K − 1` and `K`.
        fastv: FastV,
        /// `⌈r·L_v⌉`.
        keep: usize,
    },
    /// SparseVLM: at each pruning layer, from its text→vision head mean, drops from the next.
    SparseVlm(SparseVlm),
    /// DivPrune: keeps `keep` diverse visual embeddings before the backbone
    /// ([`Pruner::before_backbone`]).
    DivPrune {
        /// `⌈r·L_v⌉`.
        keep: usize,
    },
}

impl Pruner {
    /// The pruner of `method`, or `None` when it does not prune.
    pub fn new(
        method: Method,
        layers: usize,
        visual: usize,
        retention: Retention,
    ) -> Result<Option<Self>, MethodsError> {
        let keep = retention.keep_count(visual);
        Ok(match method.pruning() {
            None => None,
            Some(Pruning::FastV) => Some(Pruner::FastV {
                fastv: FastV::for_depth(layers)?,
                keep,
            }),
            Some(Pruning::SparseVlm) => Some(Pruner::SparseVlm(SparseVlm::new(
                layers, retention, visual,
            )?)),
            Some(Pruning::DivPrune) => Some(Pruner::DivPrune { keep }),
        })
    }

    /// DivPrune's decision on the visual rows `[L_v · d]` (row-major, width `d`) before the first
    /// layer: the tokens it does not keep are dropped from layer 0. A no-op for the others.
    pub fn before_backbone(
        &self,
        rows: &[f32],
        d: usize,
        plan: &mut Plan,
    ) -> Result<(), ModelError> {
        let Pruner::DivPrune { keep } = *self else {
            return Ok(());
        };
        let visual = plan.visual_tokens();
        let view = ArrayView2::from_shape((visual, d), rows).map_err(|_| ModelError::Shape {
            what: "visual embeddings",
            got: format!("{} values", rows.len()),
            expected: format!("{visual} rows of {d}"),
        })?;
        let kept = divprune(view, keep).map_err(hook("divprune"))?;
        apply_drops(plan, &kept.complement(), 0).map_err(hook("divprune"))
    }
}

/// Wraps a pruning decision's error as the model's hook error.
fn hook(name: &'static str) -> impl Fn(MethodsError) -> ModelError {
    move |e| ModelError::Hook {
        hook: name,
        source: Box::new(e),
    }
}

/// A [`Probe`] that fills a [`Captured`] according to a router's [`Needs`] and, for FastV and
/// SparseVLM, writes the pruning decision into the plan after the layers it ranks with.
#[derive(Debug)]
pub struct CaptureProbe<'p> {
    needs: Needs,
    pruner: Option<&'p Pruner>,
    /// What was captured so far.
    pub captured: Captured,
    /// Wall-clock time spent in pruning decisions during this forward.
    pub decision_time: Duration,
}

impl<'p> CaptureProbe<'p> {
    /// A probe for `needs`, running `pruner`'s in-forward decisions if given.
    pub fn new(needs: Needs, pruner: Option<&'p Pruner>) -> Self {
        CaptureProbe {
            needs,
            pruner,
            captured: Captured::default(),
            decision_time: Duration::ZERO,
        }
    }

    /// What the pruner reads at `layer`: (head mean, action mean).
    fn pruner_needs(&self, layer: usize) -> (bool, bool) {
        match self.pruner {
            Some(Pruner::FastV { fastv, .. }) => (false, fastv.attention_layer() == layer),
            Some(Pruner::SparseVlm(s)) => (s.prune_layers().contains(&layer), false),
            Some(Pruner::DivPrune { .. }) | None => (false, false),
        }
    }

    /// The pruner's decision after `layer`, if it decides there.
    fn prune(
        &self,
        layer: usize,
        attention: &LayerAttention,
        plan: &mut Plan,
    ) -> Result<(), ModelError> {
        let missing = |what: &str| ModelError::Hook {
            hook: "pruning",
            source: format!("layer {layer}: {what} attention requested but not captured").into(),
        };
        match self.pruner {
            Some(Pruner::FastV { fastv, keep }) if fastv.attention_layer() == layer => {
                let a = attention
                    .action_mean
                    .as_ref()
                    .ok_or_else(|| missing("action_mean"))?;
                let dropped = fastv.decide(a.view(), *keep).map_err(hook("fastv"))?;
                apply_drops(plan, &dropped, fastv.layer()).map_err(hook("fastv"))
            }
            Some(Pruner::SparseVlm(s)) if s.prune_layers().contains(&layer) => {
                let a = attention
                    .head_mean
                    .as_ref()
                    .ok_or_else(|| missing("head_mean"))?;
                let alive = plan.tokens_with(layer, Fate::Drop).complement();
                let dropped = s
                    .decide(layer, a.view(), &alive)
                    .map_err(hook("sparsevlm"))?;
                apply_drops(plan, &dropped, layer + 1).map_err(hook("sparsevlm"))
            }
            _ => Ok(()),
        }
    }
}

impl Probe for CaptureProbe<'_> {
    fn request(&self, layer: usize) -> CaptureRequest {
        let (head_mean, action_mean) = self.pruner_needs(layer);
        CaptureRequest {
            per_head: self.needs.per_head_layer == Some(layer),
            head_mean: self.needs.head_mean_all_layers || head_mean,
            action_mean,
            full_entropy: self.needs.full_entropy_all_layers,
        }
    }

    fn after_layer(
        &mut self,
        layer: usize,
        attention: LayerAttention,
        plan: &mut Plan,
    ) -> Result<(), ModelError> {
        if self.pruner.is_some() {
            let start = Instant::now();
            self.prune(layer, &attention, plan)?;
            self.decision_time += start.elapsed();
        }
        if let Some(p) = attention.per_head {
            self.captured.per_head = Some(p);
        }
        if let Some(m) = attention
            .head_mean
            .filter(|_| self.needs.head_mean_all_layers)
        {
            self.captured.head_mean.push(m);
        }
        if let Some(e) = attention.full_entropy {
            self.captured.full_entropy.push(e);
        }
        Ok(())
    }
}
