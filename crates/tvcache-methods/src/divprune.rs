//! DivPrune: keep the most diverse visual tokens, chosen before the backbone by greedy max–min
//! diversity on their embeddings (a pruning baseline of the paper's Table I).
//!
//! DivPrune looks at no attention and no text: it prunes once, before the first layer, so the
//! dropped tokens are removed from layer 0 on
//! ([`apply_drops`](crate::apply_drops)`(plan, &kept.complement(), 0)`).

use ndarray::linalg::general_mat_mul;
use ndarray::{Array2, ArrayView2, Axis, Slice};
use tvcache_types::TokenSet;

use crate::MethodsError;
use crate::pruning::{check_keep, find_entry};

/// `ε` added to every embedding norm before the rows are normalised, so that a zero embedding
/// has cosine 0 with everything (distance 1) instead of NaN: the project's cosine `ε`
/// (VLA-Cache's `calculate_patch_similarity`, tvcache-similarity's default). DivPrune's code
/// divides by the bare norm.
pub const DIVPRUNE_EPS: f32 = 1e-8;

/// The `keep` visual tokens DivPrune keeps, from the projected visual embeddings `[L_v, d]`
/// (the backbone's input rows of the visual tokens); the others are dropped from layer 0 on.
///
/// `keep` is `⌈r·L_v⌉` (`Retention::keep_count`) under the comparison's common budget.
pub fn divprune(embeddings: ArrayView2<'_, f32>, keep: usize) -> Result<TokenSet, MethodsError> {
    let order = divprune_order(embeddings, keep)?;
    Ok(TokenSet::from_indices(embeddings.nrows(), order)?)
}

/// DivPrune's picks in the order the greedy made them (see [`divprune`]); the first `k` picks
/// for any `k ≤ keep` are the picks for `keep = k`.
///
/// Costs the upper triangle of one `[L_v, d] × [d, L_v]` product (the cosine matrix,
/// `O(L_v²·d)`: ≈ 40 ms for `[512, 4096]` on one core of the build machine) and `O(L_v·keep)`
/// for the greedy, which keeps each candidate's distance to the chosen set as a running minimum.
pub fn divprune_order(
    embeddings: ArrayView2<'_, f32>,
    keep: usize,
) -> Result<Vec<usize>, MethodsError> {
    let (tokens, dims) = embeddings.dim();
    if tokens == 0 || dims == 0 {
        return Err(MethodsError::PruningShape {
            input: "embeddings",
            rows: tokens,
            cols: dims,
        });
    }
    if let Some((token, dim, value)) = find_entry(embeddings, |v| !v.is_finite()) {
        return Err(MethodsError::EmbeddingValue { token, dim, value });
    }
    check_keep(keep, tokens)?;
    let distances = cosine_distances(embeddings);
    Ok(greedy_max_min(&distances, keep))
}

/// Rows of the cosine matrix computed per matrix product: the product covers only the upper
/// triangle, one strip of rows at a time (`D` is symmetric). Our choice: at 512 tokens, 64-row
/// strips skip 44% of the full product and keep the product's kernel efficient (measured 52 ms
/// for the full `[512, 4096]` product against 35 ms in strips on the build machine).
const STRIP_ROWS: usize = 64;

/// `D_{i,j} = 1 − e_i·e_j / ((‖e_i‖ + ε)(‖e_j‖ + ε))`: DivPrune's distance, one minus the cosine
/// similarity of the embeddings (`1.0 - pairwise_cosine_similarity(...)`), with [`DIVPRUNE_EPS`].
///
/// The rows are normalised once (norms in `f64`, so that no finite embedding overflows); the
/// upper triangle is then a few `f32` matrix products and the lower one its mirror, so `D` is
/// exactly symmetric.
fn cosine_distances(embeddings: ArrayView2<'_, f32>) -> Distances {
    let tokens = embeddings.nrows();
    let mut unit = Array2::<f32>::zeros(embeddings.raw_dim());
    unit.assign(&embeddings);
    for mut row in unit.rows_mut() {
        let norm = row
            .iter()
            .map(|&x| f64::from(x) * f64::from(x))
            .sum::<f64>()
            .sqrt();
        let scale = (1.0 / (norm + f64::from(DIVPRUNE_EPS))) as f32;
        row.mapv_inplace(|x| x * scale);
    }
    let mut cosines = Array2::<f32>::zeros((tokens, tokens));
    for start in (0..tokens).step_by(STRIP_ROWS) {
        let end = (start + STRIP_ROWS).min(tokens);
        let rows = unit.slice_axis(Axis(0), Slice::from(start..end));
        let columns = unit.slice_axis(Axis(0), Slice::from(start..));
        let mut strip = cosines.view_mut();
        strip.slice_axis_inplace(Axis(0), Slice::from(start..end));
        strip.slice_axis_inplace(Axis(1), Slice::from(start..));
        general_mat_mul(1.0, &rows, &columns.t(), 0.0, &mut strip);
    }
    for r in 1..tokens {
        for c in 0..r {
            cosines[[r, c]] = cosines[[c, r]];
        }
    }
    cosines.mapv_inplace(|cosine| 1.0 - cosine);
    // `cosines` was allocated in standard layout and only written in place: its buffer is the
    // matrix in row-major order, from offset 0.
    Distances {
        tokens,
        values: cosines.into_raw_vec_and_offset().0,
    }
}

/// A symmetric `L_v × L_v` distance matrix, row-major, so that every row is one slice.
#[derive(Debug)]
struct Distances {
    tokens: usize,
    values: Vec<f32>,
}

impl Distances {
    /// `D_{i,·}`, which is also the column `D_{·,i}`.
    fn row(&self, i: usize) -> &[f32] {
        &self.values[i * self.tokens..(i + 1) * self.tokens]
    }
}

/// DivPrune's greedy max–min selection over the distance matrix `D` (`keep ≥ 1` tokens of `L_v`):
///
/// - first, `argmax_j min_{i≠j} D_{i,j}`: the token farthest from its nearest neighbour
///   (DivPrune's second-smallest entry of each column, the smallest being the token itself);
/// - then, repeatedly, `argmax_{j∉S} min_{s∈S} D_{s,j}`: the token farthest from the chosen set.
///
/// Ties go to the lower index (`torch.argmax` returns the first maximum). Chosen tokens are
/// excluded explicitly: DivPrune relies on `D_{j,j} = 0` for that, which fails for duplicates.
fn greedy_max_min(distances: &Distances, keep: usize) -> Vec<usize> {
    let tokens = distances.tokens;
    // D is symmetric, so the minimum of column j is the minimum of row j, off the diagonal.
    let nearest: Vec<f32> = (0..tokens)
        .map(|i| {
            let (before, from_diagonal) = distances.row(i).split_at(i);
            let min = |values: &[f32]| values.iter().fold(f32::INFINITY, |m, &d| m.min(d));
            min(before).min(min(&from_diagonal[1..]))
        })
        .collect();
    let first = argmax(&nearest);
    let mut order = Vec::with_capacity(keep);
    let mut to_chosen = vec![f32::INFINITY; tokens];
    let mut pick = first;
    loop {
        order.push(pick);
        if order.len() == keep {
            return order;
        }
        for (m, &d) in to_chosen.iter_mut().zip(distances.row(pick)) {
            *m = m.min(d);
        }
        to_chosen[pick] = f32::NEG_INFINITY;
        pick = argmax(&to_chosen);
    }
}

/// The index of the first largest value (`values` holds no NaN).
fn argmax(values: &[f32]) -> usize {
    let mut best = 0;
    for (j, &v) in values.iter().enumerate().skip(1) {
        if v > values[best] {
            best = j;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, array};
    use proptest::prelude::*;

    /// DivPrune's greedy order on `embeddings` for `keep`, and the kept set it implies.
    fn check(embeddings: &Array2<f32>, keep: usize, expected: Result<&[usize], MethodsError>) {
        let got = divprune_order(embeddings.view(), keep);
        assert_eq!(
            got.as_deref(),
            expected.as_ref().map(|e| *e),
            "keep {keep} of {embeddings:?}"
        );
        if let Ok(order) = got {
            let kept = divprune(embeddings.view(), keep).expect("same input");
            let mut sorted = order.clone();
            sorted.sort_unstable();
            assert_eq!(kept.as_slice(), sorted.as_slice());
        }
    }

    /// Five 2-D embeddings at 0°, 45°, 90°, 180° and 0° (twice as long as the first).
    ///
    /// D = 1 − cos Δθ: D01 = D12 = D14 = 1 − √½ = 0.2929, D02 = D23 = D24 = 1, D03 = D34 = 2,
    /// D13 = 1 + √½ = 1.7071, D04 = 0. Nearest-neighbour distances [0, 0.29, 0.29, 1, 0]: token 3
    /// first. To {3}: [2, 1.71, 1, ·, 2], the tie of 0 and 4 goes to 0. To {3, 0}:
    /// [·, 0.29, 1, ·, 0] → 2. To {3, 0, 2}: [·, 0.29, ·, ·, 0] → 1, then 4.
    fn fan() -> Array2<f32> {
        array![[1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [-1.0, 0.0], [2.0, 0.0]]
    }

    #[test]
    fn greedy_by_hand() {
        let e = fan();
        check(&e, 5, Ok(&[3, 0, 2, 1, 4]));
        check(&e, 1, Ok(&[3]));
        check(&e, 2, Ok(&[3, 0]));
        check(&e, 3, Ok(&[3, 0, 2]));
        assert_eq!(divprune(e.view(), 3).expect("valid").as_slice(), &[0, 2, 3]);
    }

    #[test]
    fn distances_by_hand() {
        let d = cosine_distances(fan().view());
        let half = 1.0 - std::f32::consts::FRAC_1_SQRT_2;
        for ((i, j), want) in [
            ((0, 1), half),
            ((0, 2), 1.0),
            ((0, 3), 2.0),
            ((0, 4), 0.0),
            ((1, 3), 1.0 + std::f32::consts::FRAC_1_SQRT_2),
            ((2, 3), 1.0),
        ] {
            assert!(
                (d.row(i)[j] - want).abs() < 1e-6,
                "D{i}{j} = {}",
                d.row(i)[j]
            );
            assert_eq!(d.row(i)[j], d.row(j)[i], "exactly symmetric");
        }
    }

    #[test]
    fn zero_and_identical_embeddings() {
        // A zero embedding is at distance 1 from everything (cosine 0 with ε), never NaN: every
        // nearest-neighbour distance is 1 and the ties go by index.
        let z = array![[0.0f32, 0.0], [1.0, 0.0], [0.0, 1.0]];
        assert!(
            cosine_distances(z.view())
                .values
                .iter()
                .all(|d| d.is_finite())
        );
        check(&z, 3, Ok(&[0, 1, 2]));
        check(&Array2::zeros((4, 3)), 4, Ok(&[0, 1, 2, 3]));
        // Identical embeddings: every distance is 0, yet no token is picked twice.
        let same = Array2::from_elem((4, 3), 0.5f32);
        check(&same, 4, Ok(&[0, 1, 2, 3]));
        check(&array![[3.0f32, -1.0]], 1, Ok(&[0]));
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let e = fan();
        check(&e, 0, Err(MethodsError::KeepCount { keep: 0, visual: 5 }));
        check(&e, 6, Err(MethodsError::KeepCount { keep: 6, visual: 5 }));
        check(
            &Array2::zeros((0, 4)),
            1,
            Err(MethodsError::PruningShape {
                input: "embeddings",
                rows: 0,
                cols: 4,
            }),
        );
        check(
            &Array2::zeros((3, 0)),
            1,
            Err(MethodsError::PruningShape {
                input: "embeddings",
                rows: 3,
                cols: 0,
            }),
        );
        let mut bad = fan();
        bad[[2, 1]] = f32::INFINITY;
        check(
            &bad,
            2,
            Err(MethodsError::EmbeddingValue {
                token: 2,
                dim: 1,
                value: f32::INFINITY,
            }),
        );
    }

    #[test]
    fn strided_views_give_the_same_picks() {
        // The transpose of a [2, 5] array is a [5, 2] view that is not standard layout.
        let t = fan().t().to_owned();
        assert_eq!(
            divprune_order(t.t(), 5).expect("valid"),
            vec![3, 0, 2, 1, 4]
        );
    }

    /// `1 − cos` in `f64`, straight from the definition: the reference the greedy is held to.
    fn reference_distance(a: &[f32], b: &[f32]) -> f64 {
        let norm = |v: &[f32]| v.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>().sqrt();
        let dot: f64 = a
            .iter()
            .zip(b)
            .map(|(&x, &y)| f64::from(x) * f64::from(y))
            .sum();
        let eps = f64::from(DIVPRUNE_EPS);
        1.0 - dot / ((norm(a) + eps) * (norm(b) + eps))
    }

    proptest! {
        #[test]
        fn each_pick_maximises_its_distance_to_the_chosen(
            (tokens, dims, values) in (1usize..24, 1usize..6)
                .prop_flat_map(|(n, d)| (Just(n), Just(d), proptest::collection::vec(
                    prop_oneof![Just(0.0f32), -1.0f32..1.0], n * d))),
            keep_seed in 0usize..1000,
        ) {
            let e = Array2::from_shape_vec((tokens, dims), values).expect("shape");
            let keep = 1 + keep_seed % tokens;
            let order = divprune_order(e.view(), keep).expect("valid");
            let kept = divprune(e.view(), keep).expect("valid");
            prop_assert_eq!(order.len(), keep);
            prop_assert_eq!(kept.len(), keep);
            prop_assert_eq!(kept.complement().len(), tokens - keep);
            // The greedy is deterministic: a smaller budget takes a prefix of the same order.
            let full = divprune_order(e.view(), tokens).expect("valid");
            prop_assert_eq!(&full[..keep], &order[..]);

            let rows: Vec<Vec<f32>> = e.rows().into_iter().map(|r| r.to_vec()).collect();
            let d = |i: usize, j: usize| reference_distance(&rows[i], &rows[j]);
            let tol = 1e-5;
            if tokens > 1 {
                let nearest = |j: usize| (0..tokens).filter(|&i| i != j).map(|i| d(i, j)).fold(f64::INFINITY, f64::min);
                let best = nearest(order[0]);
                for j in 0..tokens {
                    prop_assert!(best >= nearest(j) - tol, "first pick {} vs {}", order[0], j);
                }
            }
            for t in 1..keep {
                let to_chosen = |j: usize| order[..t].iter().map(|&s| d(s, j)).fold(f64::INFINITY, f64::min);
                let best = to_chosen(order[t]);
                for j in (0..tokens).filter(|j| !order[..t].contains(j)) {
                    prop_assert!(best >= to_chosen(j) - tol, "pick {} at step {} vs {}", order[t], t, j);
                }
            }
        }
    }
}
