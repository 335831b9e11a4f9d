//! FastV: drop the visual tokens that the prediction attends to least, once, after a shallow
//! layer (a pruning baseline of the paper's Table I).

use ndarray::ArrayView2;
use tvcache_types::TokenSet;

use crate::MethodsError;
use crate::pruning::{check_attention, check_keep, column_sums, top_k};

/// FastV's `K`: the tokens are ranked with the attention of layer `K − 1 = 1` and dropped from
/// layer `K = 2` on (0-based). FastV's paper and code default (`fast_v_agg_layer`, "K=2 default");
/// it is absolute there (the same `K` for its 32- and 40-layer models), and absolute here.
pub const FASTV_LAYER: usize = 2;

/// FastV's decision for one forward pass: after layer `K − 1`, rank the visual tokens by the
/// attention they receive from the predicting tokens, and drop all but the best from layer `K`.
///
/// The decision is made inside the forward: the model's hook after layer `K − 1` hands over that
/// layer's head-mean attention from the action queries to the visual tokens
/// ([`FastV::decide`]) and drops the returned tokens from layer [`FastV::layer`] on
/// ([`apply_drops`](crate::apply_drops)).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FastV {
    layer: usize,
}

impl FastV {
    /// FastV dropping from layer `layer` (`K`) of a model of `layers` layers: `1 ≤ K < N_L`, as
    /// layer `K − 1` must exist to rank and layer `K` to drop from.
    pub fn new(layer: usize, layers: usize) -> Result<Self, MethodsError> {
        if layer == 0 || layer >= layers {
            return Err(MethodsError::FastVLayer { layer, layers });
        }
        Ok(FastV { layer })
    }

    /// FastV's default [`FASTV_LAYER`] for a model of `layers` layers, moved up to `N_L − 1` for
    /// a 2-layer model (the only layer it can drop from); a 1-layer model cannot run FastV.
    pub fn for_depth(layers: usize) -> Result<Self, MethodsError> {
        if layers < 2 {
            return Err(MethodsError::PruningDepth {
                method: "FastV",
                layers,
                needed: 2,
            });
        }
        FastV::new(FASTV_LAYER.min(layers - 1), layers)
    }

    /// `K`: the first layer without the dropped tokens.
    pub fn layer(&self) -> usize {
        self.layer
    }

    /// `K − 1`: the layer whose attention ranks the tokens (the model captures it for the hook).
    pub fn attention_layer(&self) -> usize {
        self.layer - 1
    }

    /// The visual tokens to drop from layer `K` on: all but the `keep` with the highest
    /// [`fastv_scores`], ties kept by lower index.
    ///
    /// `action_to_vision` is layer `K − 1`'s head-mean attention `[L_a, L_v]` from the action
    /// queries (or any predicting rows) to the visual tokens; `keep` is `⌈r·L_v⌉`
    /// (`Retention::keep_count`) under the comparison's common budget.
    pub fn decide(
        &self,
        action_to_vision: ArrayView2<'_, f32>,
        keep: usize,
    ) -> Result<TokenSet, MethodsError> {
        let scores = fastv_scores(action_to_vision)?;
        check_keep(keep, scores.len())?;
        Ok(top_k(&scores, keep)?.complement())
    }
}

/// `s_j = (1/L_a) Σ_a Ā_{a,j}`: FastV's importance of visual token `j`, the head-mean attention
/// `Ā` it receives at layer `K − 1` from the predicting rows, averaged over those rows.
///
/// FastV reads the last token's row (`last_layer_attention_avg[-1]`, the next-token query of an
/// autoregressive decoder). An action-chunking VLA predicts from all `L_a` action queries at once,
/// so their mean stands in for it; one row gives FastV's score exactly.
pub fn fastv_scores(action_to_vision: ArrayView2<'_, f32>) -> Result<Vec<f32>, MethodsError> {
    check_attention("action_to_vision", action_to_vision)?;
    let rows = action_to_vision.nrows() as f32;
    let mut scores = column_sums(action_to_vision);
    for s in &mut scores {
        *s /= rows;
    }
    Ok(scores)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, array};
    use proptest::prelude::*;

    /// FastV at its default layer on `attention`, keeping `keep`: the dropped tokens.
    fn check(attention: &Array2<f32>, keep: usize, expected: Result<&[usize], MethodsError>) {
        let fastv = FastV::for_depth(32).expect("32 layers");
        let got = fastv.decide(attention.view(), keep);
        assert_eq!(
            got.as_ref().map(|d| d.as_slice()),
            expected.as_ref().map(|e| *e),
            "keep {keep} of {attention:?}"
        );
        if let Ok(dropped) = got {
            assert_eq!(dropped.universe(), attention.ncols());
        }
    }

    /// Two action rows over 5 visual tokens; dyadic values so every tie is exact.
    /// Row means: s = [0.25, 0.25, 0.125, 0.375, 0.25].
    fn two_rows() -> Array2<f32> {
        array![
            [0.125, 0.5, 0.0, 0.375, 0.25],
            [0.375, 0.0, 0.25, 0.375, 0.25]
        ]
    }

    #[test]
    fn scores_by_hand() {
        // (0.125 + 0.375)/2 = 0.25, (0.5 + 0)/2 = 0.25, (0 + 0.25)/2 = 0.125, 0.375, 0.25.
        assert_eq!(
            fastv_scores(two_rows().view()).expect("valid"),
            vec![0.25, 0.25, 0.125, 0.375, 0.25]
        );
    }

    #[test]
    fn decisions_by_hand() {
        let a = two_rows();
        // Token 3 (0.375) first, then the 0.25 tie of tokens 0, 1, 4 goes to token 0.
        check(&a, 2, Ok(&[1, 2, 4]));
        check(&a, 1, Ok(&[0, 1, 2, 4]));
        // Only the weakest (token 2, 0.125) goes.
        check(&a, 4, Ok(&[2]));
        // keep = L_v drops nothing.
        check(&a, 5, Ok(&[]));
        // One row is FastV's last-token score: [0.375, 0, 0.25, 0.375, 0.25]; the 0.375 tie of
        // tokens 0 and 3 goes to token 0.
        let last = array![[0.375f32, 0.0, 0.25, 0.375, 0.25]];
        check(&last, 1, Ok(&[1, 2, 3, 4]));
        check(&last, 2, Ok(&[1, 2, 4]));
        // A row without visual mass ranks every token alike: the lowest indices stay.
        check(&Array2::zeros((3, 4)), 2, Ok(&[2, 3]));
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let a = two_rows();
        check(&a, 0, Err(MethodsError::KeepCount { keep: 0, visual: 5 }));
        check(&a, 6, Err(MethodsError::KeepCount { keep: 6, visual: 5 }));
        check(
            &Array2::zeros((0, 5)),
            1,
            Err(MethodsError::PruningShape {
                input: "action_to_vision",
                rows: 0,
                cols: 5,
            }),
        );
        check(
            &Array2::zeros((2, 0)),
            1,
            Err(MethodsError::PruningShape {
                input: "action_to_vision",
                rows: 2,
                cols: 0,
            }),
        );
        let mut nan = two_rows();
        nan[[1, 3]] = f32::NAN;
        let err = FastV::for_depth(32)
            .expect("32 layers")
            .decide(nan.view(), 2)
            .expect_err("NaN");
        assert!(matches!(
            err,
            MethodsError::PruningAttention { row: 1, col: 3, .. }
        ));
    }

    #[test]
    fn layers_by_hand() {
        let default = FastV::for_depth(32).expect("32 layers");
        assert_eq!((default.attention_layer(), default.layer()), (1, 2));
        // K is absolute: the same at 18 layers; a 2-layer model can only drop from layer 1.
        assert_eq!(FastV::for_depth(18).map(|f| f.layer()), Ok(2));
        assert_eq!(FastV::for_depth(2).map(|f| f.layer()), Ok(1));
        assert_eq!(
            FastV::for_depth(1),
            Err(MethodsError::PruningDepth {
                method: "FastV",
                layers: 1,
                needed: 2
            })
        );
        assert_eq!(FastV::new(5, 8).map(|f| f.attention_layer()), Ok(4));
        for (layer, layers) in [(0, 8), (8, 8), (9, 8)] {
            assert_eq!(
                FastV::new(layer, layers),
                Err(MethodsError::FastVLayer { layer, layers })
            );
        }
    }

    proptest! {
        #[test]
        fn drops_exactly_the_weakest(
            (rows, cols, values) in (1usize..5, 1usize..40)
                .prop_flat_map(|(r, c)| (Just(r), Just(c), proptest::collection::vec(0.0f32..1.0, r * c))),
            keep_seed in 0usize..1000,
        ) {
            let a = Array2::from_shape_vec((rows, cols), values).expect("shape");
            let keep = 1 + keep_seed % cols;
            let dropped = FastV::for_depth(32).expect("32").decide(a.view(), keep).expect("valid");
            prop_assert_eq!(dropped.len(), cols - keep);
            // Every kept token scores at least as high as every dropped one, and beats it
            // outright when the dropped one has the lower index.
            let s = fastv_scores(a.view()).expect("valid");
            let kept = dropped.complement();
            prop_assert_eq!(kept.intersection(&dropped).expect("same universe").len(), 0);
            for k in kept.iter() {
                for d in dropped.iter() {
                    prop_assert!(s[k] > s[d] || (s[k] == s[d] && k < d), "kept {} dropped {}", k, d);
                }
            }
        }
    }
}
