use ndarray::ArrayView2;
use tvcache_similarity::Frame;
use tvcache_types::TextVisionAttention;

use crate::{MethodsError, Schedule};

/// What the previous control step left for routing this one: its camera frames and the
/// attention its forward captured (as [`Router::needs`](crate::Router::needs) asked).
///
/// An attention field the method needs but that is `None` (nothing was captured, e.g. the
/// previous step ran without capture) makes the step compute everything; a field that is
/// present but of the wrong shape is an error.
#[derive(Debug, Clone, Copy)]
pub struct PreviousStep<'a> {
    /// One frame per camera of the grid, in camera order.
    pub frames: &'a [Frame<'a>],
    /// The per-head text→vision block `C_l` at the relevance layer.
    pub per_head: Option<TextVisionAttention<'a>>,
    /// The head-mean text→vision block `[L_t, L_v]` of every layer, shallowest first.
    pub head_mean: Option<&'a [ArrayView2<'a, f32>]>,
    /// The entropy of the head-mean full attention of every layer, shallowest first.
    pub full_entropy: Option<&'a [f32]>,
}

/// The attention a routed step reads, present and of the router's shape.
#[derive(Debug)]
pub(crate) struct Attention<'a> {
    /// The per-head block at the relevance layer.
    pub per_head: TextVisionAttention<'a>,
    /// What the layer schedule reads.
    pub layers: LayerInput<'a>,
}

/// What the layer schedule reads, one entry per layer.
#[derive(Debug)]
pub(crate) enum LayerInput<'a> {
    /// Head-mean text→vision blocks (TVCache's schedule).
    HeadMean(&'a [ArrayView2<'a, f32>]),
    /// Full-attention entropies (VLA-Cache's schedule).
    FullEntropy(&'a [f32]),
}

impl<'a> PreviousStep<'a> {
    /// The previous frames without any attention.
    pub fn frames_only(frames: &'a [Frame<'a>]) -> Self {
        PreviousStep {
            frames,
            per_head: None,
            head_mean: None,
            full_entropy: None,
        }
    }

    /// The attention that the relevance and `schedule` read, or `None` if some of it was not
    /// captured; what is present must have `visual` visual columns and one entry per layer of
    /// `layers`. Values are checked by the algorithm crates that read them.
    pub(crate) fn attention(
        &self,
        schedule: Schedule,
        visual: usize,
        layers: usize,
    ) -> Result<Option<Attention<'a>>, MethodsError> {
        let input = match schedule {
            Schedule::TvCache => self.head_mean.map(LayerInput::HeadMean),
            Schedule::VlaCache => self.full_entropy.map(LayerInput::FullEntropy),
        };
        let (Some(per_head), Some(input)) = (self.per_head, input) else {
            return Ok(None);
        };
        if per_head.vision() != visual {
            return Err(MethodsError::AttentionVision {
                vision: per_head.vision(),
                expected: visual,
            });
        }
        match input {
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

    /// Captured inputs for 3 layers: a per-head block of `vision` columns, head means of the given
    /// widths (`None`: not captured) and `entropies` full entropies (`None`: not captured).
    struct Inputs {
        vision: Option<usize>,
        head_mean: Option<Vec<usize>>,
        entropies: Option<usize>,
    }

    /// Checks what `attention` makes of `inputs` for a router of 4 visual tokens and 3 layers:
    /// `Ok(true)` present and valid, `Ok(false)` not captured.
    fn check(inputs: Inputs, schedule: Schedule, expected: Result<bool, MethodsError>) {
        let per_head = inputs.vision.map(|v| Array3::<f32>::zeros((2, 1, v)));
        let blocks: Option<Vec<Array2<f32>>> = inputs
            .head_mean
            .as_ref()
            .map(|w| w.iter().map(|&c| Array2::zeros((1, c))).collect());
        let views: Option<Vec<ArrayView2<'_, f32>>> = blocks
            .as_ref()
            .map(|b| b.iter().map(|a| a.view()).collect());
        let entropies = inputs.entropies.map(|n| vec![1.0f32; n]);
        let previous = PreviousStep {
            frames: &[],
            per_head: per_head
                .as_ref()
                .map(|a| TextVisionAttention::new(a.view()).expect("zeros are valid")),
            head_mean: views.as_deref(),
            full_entropy: entropies.as_deref(),
        };
        let got = previous.attention(schedule, 4, 3).map(|a| a.is_some());
        assert_eq!(got, expected, "{schedule:?}");
    }

    fn all(vision: usize, head_mean: &[usize], entropies: usize) -> Inputs {
        Inputs {
            vision: Some(vision),
            head_mean: Some(head_mean.to_vec()),
            entropies: Some(entropies),
        }
    }

    #[test]
    fn present_and_valid() {
        check(all(4, &[4, 4, 4], 3), Schedule::TvCache, Ok(true));
        check(all(4, &[4, 4, 4], 3), Schedule::VlaCache, Ok(true));
        // Each schedule reads only its own input: the other may be anything.
        check(all(4, &[4, 4, 4], 7), Schedule::TvCache, Ok(true));
        check(all(4, &[9], 3), Schedule::VlaCache, Ok(true));
    }

    #[test]
    fn not_captured_is_none_before_any_shape_check() {
        let no_per_head = Inputs {
            vision: None,
            ..all(4, &[4, 4, 4], 3)
        };
        check(no_per_head, Schedule::TvCache, Ok(false));
        let no_head_mean = Inputs {
            head_mean: None,
            ..all(9, &[4, 4, 4], 3)
        };
        check(no_head_mean, Schedule::TvCache, Ok(false));
        let no_entropy = Inputs {
            entropies: None,
            ..all(9, &[4, 4, 4], 3)
        };
        check(no_entropy, Schedule::VlaCache, Ok(false));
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
            all(4, &[4, 4], 3),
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
            all(4, &[4, 4, 4], 4),
            Schedule::VlaCache,
            Err(MethodsError::EntropyCount {
                entropies: 4,
                layers: 3,
            }),
        );
    }
}
