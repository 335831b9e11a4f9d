//! The probe that captures exactly the attention a router asked for.

use ndarray::{Array2, Array3};
use tvcache_methods::Needs;
use tvcache_model::{CaptureRequest, LayerAttention, ModelError, Probe};
use tvcache_types::Plan;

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

/// A [`Probe`] that fills a [`Captured`] according to a router's [`Needs`].
#[derive(Debug)]
pub struct CaptureProbe {
    needs: Needs,
    /// What was captured so far.
    pub captured: Captured,
}

impl CaptureProbe {
    /// A probe for `needs`.
    pub fn new(needs: Needs) -> Self {
        CaptureProbe {
            needs,
            captured: Captured::default(),
        }
    }
}

impl Probe for CaptureProbe {
    fn request(&self, layer: usize) -> CaptureRequest {
        CaptureRequest {
            per_head: self.needs.per_head_layer == Some(layer),
            head_mean: self.needs.head_mean_all_layers,
            action_mean: false,
            full_entropy: self.needs.full_entropy_all_layers,
        }
    }

    fn after_layer(
        &mut self,
        _layer: usize,
        attention: LayerAttention,
        _plan: &mut Plan,
    ) -> Result<(), ModelError> {
        if let Some(p) = attention.per_head {
            self.captured.per_head = Some(p);
        }
        if let Some(m) = attention.head_mean {
            self.captured.head_mean.push(m);
        }
        if let Some(e) = attention.full_entropy {
            self.captured.full_entropy.push(e);
        }
        Ok(())
    }
}
