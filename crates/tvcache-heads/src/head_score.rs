use tvcache_types::entropy::entropy_from_sums;
use tvcache_types::{SummedAttention, TextVisionAttention};

use crate::HeadsError;
use crate::block::check_block;

/// The weights of the head score `S = α·I − β·H`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreWeights {
    /// `α`, the weight of the response intensity `I`.
    pub alpha: f32,
    /// `β`, the weight of the attention entropy `H`.
    pub beta: f32,
}

impl Default for ScoreWeights {
    /// `α = β = 0.5`: the paper's "for all experiments without model- or benchmark-specific
    /// tuning" (§III-C, restated in §IV-A).
    fn default() -> Self {
        ScoreWeights {
            alpha: 0.5,
            beta: 0.5,
        }
    }
}

impl ScoreWeights {
    /// Both weights must be finite; zero or negative weights are allowed (ablations).
    pub fn validate(&self) -> Result<(), HeadsError> {
        for (field, value) in [("alpha", self.alpha), ("beta", self.beta)] {
            if !value.is_finite() {
                return Err(HeadsError::Weight { field, value });
            }
        }
        Ok(())
    }
}

/// How one head grounds the text onto the image (§III-C).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadScore {
    /// Semantic response intensity `I_l^(n)`: text→vision attention mass per text row.
    pub intensity: f32,
    /// Attention entropy `H_l^(n)` (nats): how spread that attention is over the image.
    pub entropy: f32,
    /// `S_head(n) = α·I − β·H`: higher is a stronger, more focused head.
    pub score: f32,
}

/// Scores every head of `C_l`: intensity, entropy and `S = α·I − β·H` (paper §III-C, eq. 2).
///
/// Rows with no visual mass (every visual token dropped, say) count as fully spread: their
/// entropy is the uniform maximum `ln L_v`, never NaN. A block that is still to be checked is
/// scored faster through [`score_summed_heads`], which reads it once.
pub fn score_heads(
    c: &TextVisionAttention<'_>,
    weights: ScoreWeights,
) -> Result<Vec<HeadScore>, HeadsError> {
    score_summed_heads(&SummedAttention::of(*c), weights)
}

/// [`score_heads`] from the row sums of a [`SummedAttention`] (the same bits): each text row's
/// mass `Σ_j c_{i,j}` for `I`, and its normalised entropy from `(Σ_j c_{i,j}, Σ_j c_{i,j} ln
/// c_{i,j})` for `H`.
pub fn score_summed_heads(
    summed: &SummedAttention<'_>,
    weights: ScoreWeights,
) -> Result<Vec<HeadScore>, HeadsError> {
    let c = summed.attention();
    check_block(&c)?;
    weights.validate()?;
    let mut row_sums = Vec::with_capacity(c.text());
    let mut row_entropies = Vec::with_capacity(c.text());
    let mut scores = Vec::with_capacity(c.heads());
    for n in 0..c.heads() {
        row_sums.clear();
        row_entropies.clear();
        for i in 0..c.text() {
            let sums = summed.row(n, i);
            row_sums.push(sums.0);
            row_entropies.push(entropy_from_sums(c.vision(), sums));
        }
        let intensity = response_intensity(&row_sums);
        let entropy = attention_entropy(&row_entropies);
        scores.push(HeadScore {
            intensity,
            entropy,
            score: head_score(intensity, entropy, weights),
        });
    }
    Ok(scores)
}

/// `I_l^(n) = (1/L_t) Σ_{i=1}^{L_t} Σ_{j=1}^{L_v} c_{i,j}^(n)`  (paper §III-C, eq. 2), from the
/// `L_t > 0` row masses `Σ_j c_{i,j}^(n)`.
fn response_intensity(row_sums: &[f32]) -> f32 {
    row_sums.iter().sum::<f32>() / row_sums.len() as f32
}

/// `H_l^(n) = −(1/L_t) Σ_{i=1}^{L_t} Σ_{j=1}^{L_v} c̃_{i,j}^(n) log c̃_{i,j}^(n)`, with `c̃` each row
/// normalised over the visual dimension  (paper §III-C, eq. 2), from the `L_t > 0` row entropies
/// `−Σ_j c̃_{i,j} log c̃_{i,j}` ([`entropy_from_sums`]).
fn attention_entropy(row_entropies: &[f32]) -> f32 {
    row_entropies.iter().sum::<f32>() / row_entropies.len() as f32
}

/// `S_head(n) = α·I_l^(n) − β·H_l^(n)`  (paper §III-C).
fn head_score(intensity: f32, entropy: f32, weights: ScoreWeights) -> f32 {
    weights.alpha * intensity - weights.beta * entropy
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::block::example;
    use ndarray::{Array3, ArrayView3, Axis, ShapeBuilder, Slice};
    use proptest::prelude::*;

    fn check(block: ArrayView3<'_, f32>, weights: ScoreWeights, expected: &[(f32, f32, f32)]) {
        let c = TextVisionAttention::new(block).expect("valid attention");
        let got = score_heads(&c, weights).expect("valid block");
        assert_eq!(got.len(), expected.len());
        for (n, (g, &(i, h, score))) in got.iter().zip(expected).enumerate() {
            let close = |a: f32, b: f32| (a - b).abs() < 1e-5;
            assert!(
                close(g.intensity, i) && close(g.entropy, h) && close(g.score, score),
                "head {n}: {g:?}"
            );
        }
    }

    #[test]
    fn scores_by_hand() {
        // Head 0, rows [.5 .25 .25] and [.2 .1 .1]:
        //   I = (1.0 + 0.4)/2 = 0.7;
        //   both rows normalise to [.5 .25 .25]: H_row = −(.5 ln .5 + 2·.25 ln .25) = 1.5 ln 2,
        //   H = 1.5 ln 2 = 1.0397208;
        //   S = 0.5·0.7 − 0.5·1.0397208 = −0.1698604.
        // Head 1, rows [.9 0 0] (one-hot) and [0 0 0] (no mass):
        //   I = (0.9 + 0)/2 = 0.45;
        //   H = (0 + ln 3)/2 = 0.5493061 (the empty row is uniform);
        //   S = 0.5·0.45 − 0.5·0.5493061 = −0.0496531.
        let h0 = 1.5 * 2f32.ln();
        let h1 = 3f32.ln() / 2.0;
        check(
            example().view(),
            ScoreWeights::default(),
            &[(0.7, h0, 0.35 - 0.5 * h0), (0.45, h1, 0.225 - 0.5 * h1)],
        );
        // α = 1, β = 0 scores by intensity alone; α = 0, β = 1 by focus alone.
        check(
            example().view(),
            ScoreWeights {
                alpha: 1.0,
                beta: 0.0,
            },
            &[(0.7, h0, 0.7), (0.45, h1, 0.45)],
        );
        check(
            example().view(),
            ScoreWeights {
                alpha: 0.0,
                beta: 1.0,
            },
            &[(0.7, h0, -h0), (0.45, h1, -h1)],
        );
    }

    #[test]
    fn uniform_one_hot_and_empty_heads() {
        // 3 heads × 2 rows × 4 tokens: uniform 0.25 (H = ln 4, I = 1), one-hot (H = 0, I = 1),
        // all zero (H = ln 4, I = 0). None is NaN.
        let mut a = Array3::<f32>::zeros((3, 2, 4));
        a.index_axis_mut(Axis(0), 0).fill(0.25);
        a[[1, 0, 2]] = 1.0;
        a[[1, 1, 0]] = 1.0;
        let ln4 = 4f32.ln();
        check(
            a.view(),
            ScoreWeights::default(),
            &[
                (1.0, ln4, 0.5 - 0.5 * ln4),
                (1.0, 0.0, 0.5),
                (0.0, ln4, -0.5 * ln4),
            ],
        );
    }

    #[test]
    fn strided_blocks_score_like_contiguous_ones() {
        // Every other visual column of a wider block, and a block stored vision-major: neither
        // has contiguous rows.
        let wide = Array3::from_shape_fn((3, 4, 10), |(n, i, j)| {
            ((n * 7 + i * 3 + j * 5) % 11) as f32 / 11.0
        });
        let strided = wide.slice_axis(Axis(2), Slice::new(0, None, 2));
        let dense = strided.to_owned();
        let weights = ScoreWeights::default();
        let expect = |v: ArrayView3<'_, f32>| {
            score_heads(&TextVisionAttention::new(v).expect("valid"), weights).expect("valid block")
        };
        let reference: Vec<(f32, f32, f32)> = expect(dense.view())
            .iter()
            .map(|h| (h.intensity, h.entropy, h.score))
            .collect();
        check(strided, weights, &reference);
        let mut vision_major = Array3::<f32>::zeros((3, 4, 5).f());
        vision_major.assign(&dense);
        check(vision_major.view(), weights, &reference);
    }

    #[test]
    fn errors_are_typed() {
        let a = example();
        let c = TextVisionAttention::new(a.view()).expect("valid");
        let nan = ScoreWeights {
            alpha: f32::NAN,
            beta: 0.5,
        };
        assert!(matches!(
            score_heads(&c, nan),
            Err(HeadsError::Weight { field: "alpha", .. })
        ));
        let inf = ScoreWeights {
            alpha: 0.5,
            beta: f32::INFINITY,
        };
        assert_eq!(
            score_heads(&c, inf),
            Err(HeadsError::Weight {
                field: "beta",
                value: f32::INFINITY
            })
        );
        let empty = Array3::<f32>::zeros((2, 0, 3));
        let c = TextVisionAttention::new(empty.view()).expect("valid");
        assert_eq!(
            score_heads(&c, ScoreWeights::default()),
            Err(HeadsError::Dimension {
                field: "text",
                value: 0
            })
        );
    }

    proptest! {
        #[test]
        fn scores_are_finite_and_bounded(
            (heads, text, vision, values) in (1usize..5, 1usize..5, 1usize..40)
                .prop_flat_map(|(h, t, v)| (Just(h), Just(t), Just(v),
                    proptest::collection::vec(prop_oneof![Just(0.0f32), 0.0f32..1.0], h * t * v))),
        ) {
            let a = Array3::from_shape_vec((heads, text, vision), values).expect("sized");
            let c = TextVisionAttention::new(a.view()).expect("valid");
            for h in score_heads(&c, ScoreWeights::default()).expect("valid block") {
                prop_assert!(h.score.is_finite() && h.intensity.is_finite() && h.entropy.is_finite());
                prop_assert!(h.intensity >= 0.0 && h.intensity <= vision as f32);
                prop_assert!(h.entropy >= 0.0 && h.entropy <= (vision as f32).ln() + 1e-5);
            }
        }
    }
}
