use tvcache_types::TextVisionAttention;

use crate::HeadsError;
use crate::block::check_block;

/// `V_j = (1/|M_l|) Σ_{m∈M_l} Σ_{i=1}^{L_t} c_{i,j}^(m)`  (paper §III-C): the attention visual
/// token `j` receives from all text rows, averaged over the head set `M_l`.
///
/// Returns one value per visual token. `heads` is `M_l` in any order (as from
/// [`select_heads`](crate::select_heads)); it must be non-empty, in range and without repeats.
pub fn token_relevance(
    c: &TextVisionAttention<'_>,
    heads: &[usize],
) -> Result<Vec<f32>, HeadsError> {
    check_block(c)?;
    if heads.is_empty() {
        return Err(HeadsError::EmptyHeadSet);
    }
    let mut seen = vec![false; c.heads()];
    for &head in heads {
        match seen.get_mut(head) {
            None => {
                return Err(HeadsError::HeadIndex {
                    head,
                    heads: c.heads(),
                });
            }
            Some(true) => return Err(HeadsError::DuplicateHead { head }),
            Some(flag) => *flag = true,
        }
    }
    let mut relevance = vec![0.0f32; c.vision()];
    // Element-wise adds in a fixed head and row order, compiled for the CPU's widest vector unit:
    // the same bits at every width. Plain loops, so that everything is inlined into the
    // vectorised function.
    tvcache_types::entropy::vectorized(
        #[inline(always)]
        || {
            for &head in heads {
                for row in c.head(head).rows() {
                    match row.as_slice() {
                        Some(slice) => {
                            for (v, &x) in relevance.iter_mut().zip(slice) {
                                *v += x;
                            }
                        }
                        None => {
                            for (v, &x) in relevance.iter_mut().zip(row.iter()) {
                                *v += x;
                            }
                        }
                    }
                }
            }
        },
    );
    let scale = 1.0 / heads.len() as f32;
    relevance.iter_mut().for_each(|v| *v *= scale);
    Ok(relevance)
}

/// [`token_relevance`] over every head: the plain head mean of the text→vision attention, summed
/// over text rows. This is VLA-Cache's relevance up to the constant factor `L_t` (its code
/// averages the text rows), which changes no ranking.
pub fn mean_head_relevance(c: &TextVisionAttention<'_>) -> Result<Vec<f32>, HeadsError> {
    let all: Vec<usize> = (0..c.heads()).collect();
    token_relevance(c, &all)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::block::example;
    use ndarray::{Array3, Axis, Slice};
    use proptest::prelude::*;

    fn check(heads: &[usize], expected: &[f32]) {
        let a = example();
        let c = TextVisionAttention::new(a.view()).expect("valid");
        let got = token_relevance(&c, heads).expect("valid head set");
        assert_eq!(got.len(), expected.len());
        for (j, (&g, &e)) in got.iter().zip(expected).enumerate() {
            assert!(
                (g - e).abs() < 1e-6,
                "V_{j} over {heads:?} = {g}, expected {e}"
            );
        }
    }

    #[test]
    fn relevance_by_hand() {
        // M = {1}: column sums of head 1, [.9 0 0] + [0 0 0] = [.9 0 0], divided by 1.
        check(&[1], &[0.9, 0.0, 0.0]);
        // M = {0}: [.5 .25 .25] + [.2 .1 .1] = [.7 .35 .35].
        check(&[0], &[0.7, 0.35, 0.35]);
        // M = {0, 1}: ([.7 .35 .35] + [.9 0 0]) / 2 = [.8 .175 .175], in either order.
        check(&[0, 1], &[0.8, 0.175, 0.175]);
        check(&[1, 0], &[0.8, 0.175, 0.175]);
        let a = example();
        let c = TextVisionAttention::new(a.view()).expect("valid");
        assert_eq!(mean_head_relevance(&c), token_relevance(&c, &[0, 1]));
    }

    #[test]
    fn errors_are_typed() {
        let a = example();
        let c = TextVisionAttention::new(a.view()).expect("valid");
        assert_eq!(token_relevance(&c, &[]), Err(HeadsError::EmptyHeadSet));
        assert_eq!(
            token_relevance(&c, &[0, 2]),
            Err(HeadsError::HeadIndex { head: 2, heads: 2 })
        );
        assert_eq!(
            token_relevance(&c, &[1, 1]),
            Err(HeadsError::DuplicateHead { head: 1 })
        );
        let empty = Array3::<f32>::zeros((0, 2, 3));
        let c = TextVisionAttention::new(empty.view()).expect("valid");
        assert_eq!(
            mean_head_relevance(&c),
            Err(HeadsError::Dimension {
                field: "heads",
                value: 0
            })
        );
    }

    #[test]
    fn strided_blocks_give_the_same_relevance() {
        let wide = Array3::from_shape_fn((3, 4, 10), |(n, i, j)| {
            ((n * 5 + i * 7 + j * 3) % 13) as f32 / 13.0
        });
        let strided = wide.slice_axis(Axis(2), Slice::new(1, None, 2));
        let dense = strided.to_owned();
        let got = |v| {
            token_relevance(&TextVisionAttention::new(v).expect("valid"), &[2, 0]).expect("valid")
        };
        assert_eq!(got(strided), got(dense.view()));
    }

    proptest! {
        #[test]
        fn all_heads_is_the_plain_mean(
            (heads, text, vision, values) in (1usize..6, 1usize..5, 1usize..40)
                .prop_flat_map(|(h, t, v)| (Just(h), Just(t), Just(v),
                    proptest::collection::vec(0.0f32..1.0, h * t * v))),
        ) {
            let a = Array3::from_shape_vec((heads, text, vision), values).expect("sized");
            let c = TextVisionAttention::new(a.view()).expect("valid");
            // Reference: sum over text rows, then mean over heads, by ndarray.
            let reference = a.sum_axis(Axis(1)).mean_axis(Axis(0)).expect("heads > 0");
            let got = mean_head_relevance(&c).expect("valid block");
            for (g, r) in got.iter().zip(reference.iter()) {
                prop_assert!((g - r).abs() <= 1e-5 * r.abs().max(1.0), "{g} vs {r}");
            }
        }
    }
}
