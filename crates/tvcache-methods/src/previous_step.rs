use ndarray::{ArrayView2, ArrayView3, Axis};
#[cfg(doc)]
use tvcache_types::TextVisionAttention;
use tvcache_types::{Capture, Frame};

use crate::{MethodsError, Schedule};

/// What the previous control step left for routing this one: its camera frames and the
/// attention its forward captured (as [`Router::request`](crate::Router::request) asked).
///
/// An attention slice the method needs but that is missing (nothing was captured, e.g. the
/// previous step ran without capture) makes the step compute everything; a slice that is
/// present but of the wrong shape is an error.
#[derive(Debug, Clone, Copy)]
pub struct PreviousStep<'a> {
    /// One frame per camera of the grid, in camera order.
    pub frames: &'a [Frame<'a>],
    /// What the previous step's forward captured, layer by layer.
    pub capture: &'a Capture,
}

/// The attention a routed step reads, present and of the router's shape.
#[derive(Debug)]
pub(crate) struct Attention<'a> {
    /// The per-head block at the relevance layer, its values not yet checked: the router checks
    /// them ([`TextVisionAttention::new`], or in the pass that scores the heads).
    pub per_head: ArrayView3<'a, f32>,
    /// What the layer schedule reads.
    pub layers: LayerInput<'a>,
}

/// What the layer schedule reads, one entry per layer.
#[derive(Debug)]
pub(crate) enum LayerInput<'a> {
    /// Head-mean text→vision blocks (TVCache's schedule).
    HeadMean(Vec<ArrayView2<'a, f32>>),
    /// Full-attention entropies (VLA-Cache's schedule).
    FullEntropy(Vec<f32>),
}

/// A capture of no layer, for a previous step that left only its frames.
static NOTHING: Capture = Capture::empty();

impl<'a> PreviousStep<'a> {
    /// The previous frames without any attention.
    pub fn frames_only(frames: &'a [Frame<'a>]) -> Self {
        PreviousStep {
            frames,
            capture: &NOTHING,
        }
    }

    /// The attention that the relevance (the per-head block of `relevance_layer`) and `schedule`
    /// read, or `None` if some of it was not captured; what is present must have `visual` visual
    /// columns and one entry per layer of `layers`. Values are checked by the router and the
    /// algorithm crates that read them.
    pub(crate) fn attention(
        &self,
        schedule: Schedule,
        relevance_layer: usize,
        visual: usize,
        layers: usize,
    ) -> Result<Option<Attention<'a>>, MethodsError> {
        let capture = self.capture;
        let input = match schedule {
            Schedule::TvCache => capture.head_means().map(LayerInput::HeadMean),
            Schedule::VlaCache => capture.full_entropies().map(LayerInput::FullEntropy),
        };
        let (Some(per_head), Some(input)) = (capture.per_head(relevance_layer), input) else {
            return Ok(None);
        };
        let per_head = per_head.view();
        if per_head.len_of(Axis(2)) != visual {
            return Err(MethodsError::AttentionVision {
                vision: per_head.len_of(Axis(2)),
                expected: visual,
            });
        }
        match &input {
            LayerInput::HeadMean(blocks) if blocks.len() != layers => {
                return Err(MethodsError::HeadMeanCount {
                    blocks: blocks.len(),
                    layers,
                });
            }
            LayerInput::HeadMean(blocks) => {
                if let Some((layer, block)) =
                    blocks.iter().enumerate().find(|(_, b)| b.ncols() != visual)
                {
                    return Err(MethodsError::HeadMeanVision {
                        layer,
                        vision: block.ncols(),
                        expected: visual,
                    });
                }
            }
            LayerInput::FullEntropy(entropies) if entropies.len() != layers => {
                return Err(MethodsError::EntropyCount {
                    entropies: entropies.len(),
                    layers,
                });
            }
            LayerInput::FullEntropy(_) => {}
        }
        Ok(Some(Attention {
            per_head,
            layers: input,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, Array3};
    use tvcache_types::LayerAttention;

    /// A capture of `depth` layers: the per-head block of `vision` columns at layer 0 (`None`: not
    /// captured), at every layer a head mean of the given width (`None`: not captured) and, where
    /// `entropy`, a full entropy.
    struct Inputs {
        vision: Option<usize>,
        head_mean: Vec<Option<usize>>,
        entropy: Vec<bool>,
    }

    /// Checks what `attention` makes of `inputs` for a router of 4 visual tokens and 3 layers with
    /// relevance layer 0: `Ok(true)` present and valid, `Ok(false)` not captured.
    fn check(inputs: Inputs, schedule: Schedule, expected: Result<bool, MethodsError>) {
        let depth = inputs.head_mean.len().max(inputs.entropy.len());
        let mut capture = Capture::new(depth);
        for layer in 0..depth {
            let width = inputs.head_mean.get(layer).copied().flatten();
            capture.set(
                layer,
                LayerAttention {
                    per_head: inputs
                        .vision
                        .filter(|_| layer == 0)
                        .map(|v| Array3::<f32>::zeros((2, 1, v))),
                    head_mean: width.map(|c| Array2::zeros((1, c))),
                    full_entropy: inputs
                        .entropy
                        .get(layer)
                        .copied()
                        .unwrap_or(false)
                        .then_some(1.0),
                    action_mean: None,
                    ..LayerAttention::default()
                },
            );
        }
        let previous = PreviousStep {
            frames: &[],
            capture: &capture,
        };
        let got = previous.attention(schedule, 0, 4, 3).map(|a| a.is_some());
        assert_eq!(got, expected, "{schedule:?}");
    }

    fn all(vision: usize, head_mean: &[usize], entropies: usize) -> Inputs {
        Inputs {
            vision: Some(vision),
            head_mean: head_mean.iter().map(|&w| Some(w)).collect(),
            entropy: vec![true; entropies],
        }
    }

    #[test]
    fn present_and_valid() {
        check(all(4, &[4, 4, 4], 3), Schedule::TvCache, Ok(true));
        check(all(4, &[4, 4, 4], 3), Schedule::VlaCache, Ok(true));
        // Each schedule reads only its own input: the other may be missing anywhere.
        check(all(4, &[4, 4, 4], 2), Schedule::TvCache, Ok(true));
        check(all(4, &[4, 9], 3), Schedule::VlaCache, Ok(true));
    }

    #[test]
    fn not_captured_is_none_before_any_shape_check() {
        let no_per_head = Inputs {
            vision: None,
            ..all(4, &[4, 4, 4], 3)
        };
        check(no_per_head, Schedule::TvCache, Ok(false));
        let no_head_mean = Inputs {
            head_mean: vec![Some(4), None, Some(4)],
            ..all(9, &[], 3)
        };
        check(no_head_mean, Schedule::TvCache, Ok(false));
        let no_entropy = Inputs {
            entropy: vec![true, false, true],
            ..all(9, &[4, 4, 4], 0)
        };
        check(no_entropy, Schedule::VlaCache, Ok(false));
        check(
            all(4, &[4, 4, 4], 3),
            Schedule::VlaCache,
            Ok(true), // the control: the same capture with every entropy present
        );
    }

    #[test]
    fn wrong_shapes_are_typed_errors() {
        check(
            all(6, &[4, 4, 4], 3),
            Schedule::VlaCache,
            Err(MethodsError::AttentionVision {
                vision: 6,
                expected: 4,
            }),
        );
        check(
            all(4, &[4, 4], 2),
            Schedule::TvCache,
            Err(MethodsError::HeadMeanCount {
                blocks: 2,
                layers: 3,
            }),
        );
        check(
            all(4, &[4, 4, 5], 3),
            Schedule::TvCache,
            Err(MethodsError::HeadMeanVision {
                layer: 2,
                vision: 5,
                expected: 4,
            }),
        );
        check(
            all(4, &[4, 4, 4, 4], 4),
            Schedule::VlaCache,
            Err(MethodsError::EntropyCount {
                entropies: 4,
                layers: 3,
            }),
        );
    }
}
