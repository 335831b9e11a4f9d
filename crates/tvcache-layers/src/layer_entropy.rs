use ndarray::{Array2, ArrayView2, Axis};
use tvcache_types::TextVisionAttention;
use tvcache_types::entropy::{checked_normalized_entropy, vectorized};

use crate::LayersError;

/// The head-mean block of one layer, `C̄_l = (1/N_H) · Σ_n C_l^(n)`, shape `[L_t, L_v]`.
///
/// For callers that hold the per-head block; the model computes this mean on its side so that
/// routing never reads all heads of all layers. A block with no heads has no attention and is
/// returned as zeros, which [`layer_entropy`] treats as maximally diffuse rows.
pub fn head_mean(attention: &TextVisionAttention<'_>) -> Array2<f32> {
    attention
        .view()
        .mean_axis(Axis(0))
        .unwrap_or_else(|| Array2::zeros((attention.text(), attention.vision())))
}

/// `E^(l) = H(C̃_l) = −(1/L_t) · Σ_i Σ_j c̃_ij · ln c̃_ij`, with `c̃_ij = c̄_ij / Σ_k c̄_ik`
/// (paper §III-D, eq. 3).
///
/// `block` is the head-mean attention `[rows, columns]` of one layer: for TVCache the text rows
/// against the visual columns. Each row is renormalised over the columns, its Shannon entropy
/// (nats) taken, and the row entropies averaged, as eq. (2) averages over text rows. A row with
/// no mass gets the uniform maximum `ln L_v` (see `tvcache_types::entropy`).
///
/// The values are checked in the same pass that reads them (finite and non-negative); a
/// non-contiguous view is copied row by row into one scratch buffer.
pub fn layer_entropy(block: ArrayView2<'_, f32>) -> Result<f32, LayersError> {
    let (rows, cols) = block.dim();
    if rows == 0 || cols == 0 {
        return Err(LayersError::EmptyBlock { rows, cols });
    }
    // Compiled for the CPU's widest vector unit (bit-identical results at every width, see
    // `vectorized`).
    let total = vectorized(
        #[inline(always)]
        || -> Result<f64, LayersError> {
            let mut scratch: Vec<f32> = Vec::new();
            let mut total = 0.0f64;
            for (row_index, row) in block.axis_iter(Axis(0)).enumerate() {
                let values: &[f32] = match row.to_slice() {
                    Some(slice) => slice,
                    None => {
                        scratch.clear();
                        scratch.extend(row.iter().copied());
                        &scratch
                    }
                };
                // One pass computes the entropy and checks the values; only a bad row is read
                // again, to name its first offender.
                let (h, ok) = checked_normalized_entropy(values);
                if !ok {
                    check_row(row_index, values)?;
                }
                total += f64::from(h);
            }
            Ok(total)
        },
    )?;
    Ok((total / rows as f64) as f32)
}

/// Rejects NaN, infinite and negative values, naming the first offender.
#[inline(always)]
fn check_row(row: usize, values: &[f32]) -> Result<(), LayersError> {
    // NaN and ±∞ are outside the range.
    let valid = |x: f32| (0.0..=f32::MAX).contains(&x);
    match values.iter().position(|&x| !valid(x)) {
        Some(col) => Err(LayersError::AttentionValue {
            row,
            col,
            value: values[col],
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array3, array};

    const LN2: f32 = std::f32::consts::LN_2;

    fn check(block: Array2<f32>, expected: f32) {
        let e = layer_entropy(block.view()).expect("valid block");
        assert!(
            (e - expected).abs() < 1e-5,
            "E({block:?}) = {e}, expected {expected}"
        );
    }

    #[test]
    fn entropy_by_hand() {
        // Uniform rows: ln L_v = ln 4 = 2 ln 2.
        check(Array2::from_elem((2, 4), 0.25), 2.0 * LN2);
        // One-hot rows: fully concentrated.
        check(array![[0.0, 0.3, 0.0], [0.9, 0.0, 0.0]], 0.0);
        // Row 0 renormalises to [½, ¼, ¼, 0]: −(½ ln ½ + 2·¼ ln ¼) = 1.5 ln 2.
        // Row 1 is uniform: 2 ln 2. Mean: 1.75 ln 2.
        check(
            array![[0.2, 0.1, 0.1, 0.0], [1.0, 1.0, 1.0, 1.0]],
            1.75 * LN2,
        );
        // A zero row counts as maximally diffuse (ln 4 = 2 ln 2); with a one-hot row: ln 2.
        check(array![[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.7, 0.0]], LN2);
        // One column: every row is a point mass.
        check(array![[0.4], [0.0]], 0.0);
    }

    #[test]
    fn strided_views_match_contiguous() {
        let a = array![
            [0.2, 0.5, 0.0],
            [0.1, 0.1, 0.4],
            [0.3, 0.0, 0.0],
            [0.0, 0.2, 0.2]
        ];
        // `t()` is a column-major view: every row goes through the scratch buffer.
        let strided = layer_entropy(a.t()).expect("valid");
        let copied = layer_entropy(a.t().as_standard_layout().view()).expect("valid");
        assert_eq!(strided, copied);
        // Row 0 of aᵀ is [0.2, 0.1, 0.3, 0.0] → [⅓, ⅙, ½, 0]; checked against libm below.
        let by_hand = |p: &[f32]| {
            -p.iter()
                .filter(|&&x| x > 0.0)
                .map(|&x| x * x.ln())
                .sum::<f32>()
        };
        let expected = (by_hand(&[1.0 / 3.0, 1.0 / 6.0, 0.5, 0.0])
            + by_hand(&[0.5 / 0.8, 0.1 / 0.8, 0.0, 0.2 / 0.8])
            + by_hand(&[0.0, 0.4 / 0.6, 0.0, 0.2 / 0.6]))
            / 3.0;
        assert!((strided - expected).abs() < 1e-5, "{strided} vs {expected}");
    }

    #[test]
    fn head_mean_comes_before_entropy() {
        // Head 0 = [[1, 0], [0, 1]], head 1 = [[0, 1], [0, 1]]: mean [[½, ½], [0, 1]].
        let per_head =
            Array3::from_shape_vec((2, 2, 2), vec![1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0])
                .expect("shape");
        let attention = TextVisionAttention::new(per_head.view()).expect("valid");
        let mean = head_mean(&attention);
        assert_eq!(mean, array![[0.5, 0.5], [0.0, 1.0]]);
        // Entropy of the mean: (ln 2 + 0)/2. Every single head is one-hot (entropy 0), so a
        // mean of per-head entropies would give 0 here.
        check(mean, LN2 / 2.0);
    }

    #[test]
    fn head_mean_of_no_heads_is_zero() {
        let none = Array3::<f32>::zeros((0, 3, 5));
        let attention = TextVisionAttention::new(none.view()).expect("valid");
        assert_eq!(head_mean(&attention), Array2::<f32>::zeros((3, 5)));
    }

    #[test]
    fn bad_blocks_are_typed_errors() {
        let empty = Array2::<f32>::zeros((0, 4));
        assert_eq!(
            layer_entropy(empty.view()),
            Err(LayersError::EmptyBlock { rows: 0, cols: 4 })
        );
        let no_cols = Array2::<f32>::zeros((3, 0));
        assert_eq!(
            layer_entropy(no_cols.view()),
            Err(LayersError::EmptyBlock { rows: 3, cols: 0 })
        );
        for bad in [f32::NAN, f32::INFINITY, -0.1] {
            let mut a = Array2::<f32>::from_elem((2, 3), 0.1);
            a[[1, 2]] = bad;
            match layer_entropy(a.view()) {
                Err(LayersError::AttentionValue {
                    row: 1,
                    col: 2,
                    value,
                }) => {
                    assert!(value.is_nan() || value == bad)
                }
                other => panic!("{bad}: {other:?}"),
            }
        }
    }

    proptest::proptest! {
        #[test]
        fn bounded_and_never_nan(
            rows in 1usize..6,
            cols in 1usize..40,
            kinds in proptest::collection::vec(0u8..4, 6),
            values in proptest::collection::vec(0.0f32..1.0, 240),
        ) {
            // Each row is uniform, one-hot, all-zero or random.
            let mut a = Array2::<f32>::zeros((rows, cols));
            for (i, mut row) in a.rows_mut().into_iter().enumerate() {
                match kinds[i] {
                    0 => row.fill(1.0 / cols as f32),
                    1 => row[i % cols] = 1.0,
                    2 => {}
                    _ => row.iter_mut().enumerate().for_each(|(j, x)| *x = values[(i * cols + j) % 240]),
                }
            }
            let e = layer_entropy(a.view()).expect("valid");
            proptest::prop_assert!(e.is_finite());
            proptest::prop_assert!(e >= 0.0 && e <= (cols as f32).ln() + 1e-5, "{e}");
        }
    }
}
