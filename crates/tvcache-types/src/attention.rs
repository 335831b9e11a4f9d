use ndarray::{ArrayView2, ArrayView3, Axis};

use crate::TypesError;

/// A read-only text→vision attention block `C_l ∈ ℝ^{N_H × L_t × L_v}` of one layer (§III-C):
/// `c[n, i, j]` is the softmax weight from text token `i` to visual token `j` at head `n`.
///
/// Rows need not sum to one (the softmax also covers BOS and text keys); a row may even be all
/// zero (every visual token dropped). Construction checks that every value is finite and
/// non-negative, so the consumers never meet a NaN they did not make.
#[derive(Debug, Clone, Copy)]
pub struct TextVisionAttention<'a> {
    view: ArrayView3<'a, f32>,
}

impl<'a> TextVisionAttention<'a> {
    /// Wraps a `[heads, text, vision]` view after checking its values.
    ///
    /// The check runs on every routed step over the whole block (557 k values at OpenVLA-OFT's
    /// size), so it is a fold without early exit that the compiler vectorises; only a block that
    /// fails it is searched for the first offending position.
    pub fn new(view: ArrayView3<'a, f32>) -> Result<Self, TypesError> {
        // NaN and ±∞ fall outside the range; −0 is inside.
        let valid = |x: f32| (0.0..=f32::MAX).contains(&x);
        let all_valid = crate::entropy::vectorized(
            #[inline(always)]
            || match view.as_slice() {
                Some(values) => values.iter().fold(true, |ok, &x| ok & valid(x)),
                None => view.iter().fold(true, |ok, &x| ok & valid(x)),
            },
        );
        if all_valid {
            return Ok(TextVisionAttention { view });
        }
        if let Some(((head, text, vision), &value)) = view
            .indexed_iter()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
        {
            return Err(TypesError::AttentionValue {
                head,
                text,
                vision,
                value,
            });
        }
        Ok(TextVisionAttention { view })
    }

    /// Number of heads `N_H`.
    pub fn heads(&self) -> usize {
        self.view.len_of(Axis(0))
    }

    /// Number of text rows `L_t`.
    pub fn text(&self) -> usize {
        self.view.len_of(Axis(1))
    }

    /// Number of visual columns `L_v`.
    pub fn vision(&self) -> usize {
        self.view.len_of(Axis(2))
    }

    /// The whole block.
    pub fn view(&self) -> ArrayView3<'a, f32> {
        self.view
    }

    /// The `[text, vision]` block of head `n`.
    pub fn head(&self, n: usize) -> ArrayView2<'a, f32> {
        self.view.index_axis_move(Axis(0), n)
    }
}

/// A checked attention block with every text row's sums, `(Σ_j c_j, Σ_j c_j ln c_j)`
/// ([`entropy::checked_sums`](crate::entropy::checked_sums)), in `[head][row]` order: what the
/// head scores of eq. (2) read of each row.
///
/// [`SummedAttention::new`] checks the values in the pass that sums them, so a block that is
/// scored is read once instead of twice (once to check, once to score).
#[derive(Debug, Clone)]
pub struct SummedAttention<'a> {
    attention: TextVisionAttention<'a>,
    sums: Vec<(f32, f32)>,
}

impl<'a> SummedAttention<'a> {
    /// Checks `view` as [`TextVisionAttention::new`] does (the same error for the same block)
    /// while summing its rows: a row whose sums flag a value that may be invalid (see
    /// `checked_sums`) sends the whole block to that exact check.
    pub fn new(view: ArrayView3<'a, f32>) -> Result<Self, TypesError> {
        let (sums, all_valid) = row_sums(view);
        let attention = if all_valid {
            TextVisionAttention { view }
        } else {
            TextVisionAttention::new(view)?
        };
        Ok(SummedAttention { attention, sums })
    }

    /// The sums of an already checked block (the same values [`SummedAttention::new`] gives).
    pub fn of(attention: TextVisionAttention<'a>) -> Self {
        let (sums, _) = row_sums(attention.view);
        SummedAttention { attention, sums }
    }

    /// The block.
    pub fn attention(&self) -> TextVisionAttention<'a> {
        self.attention
    }

    /// `(Σ_j c_j, Σ_j c_j ln c_j)` of text row `row` of head `head`.
    pub fn row(&self, head: usize, row: usize) -> (f32, f32) {
        self.sums[head * self.attention.text() + row]
    }
}

/// Every row's `(Σ x, Σ x ln x)` in `[head][row]` order, and whether every row may be valid; in
/// one pass compiled for the widest vector unit (bit-identical at every width, see
/// [`vectorized`](crate::entropy::vectorized)). A row that is not contiguous in memory is copied
/// into one scratch buffer first.
fn row_sums(view: ArrayView3<'_, f32>) -> (Vec<(f32, f32)>, bool) {
    let (heads, text, _) = view.dim();
    let mut sums = Vec::with_capacity(heads * text);
    let mut scratch = Vec::new();
    // A plain loop, not an iterator chain: a closure handed to `map` would be compiled outside
    // the vector unit's target features.
    let all_valid = crate::entropy::vectorized(
        #[inline(always)]
        || {
            let mut ok = true;
            for head in view.outer_iter() {
                for row in head.rows() {
                    let slice = match row.to_slice() {
                        Some(slice) => slice,
                        None => {
                            scratch.clear();
                            scratch.extend(row.iter().copied());
                            &scratch
                        }
                    };
                    let (s, h, valid) = crate::entropy::checked_sums(slice);
                    ok &= valid;
                    sums.push((s, h));
                }
            }
            ok
        },
    );
    (sums, all_valid)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    #[test]
    fn rejects_nan_and_negative_with_position() {
        let mut a = Array3::<f32>::zeros((2, 3, 4));
        a[[1, 2, 3]] = f32::NAN;
        let err = TextVisionAttention::new(a.view()).unwrap_err();
        assert!(matches!(
            err,
            TypesError::AttentionValue {
                head: 1,
                text: 2,
                vision: 3,
                ..
            }
        ));
        a[[1, 2, 3]] = -0.5;
        assert!(TextVisionAttention::new(a.view()).is_err());
        a[[1, 2, 3]] = f32::INFINITY;
        assert!(TextVisionAttention::new(a.view()).is_err());
        a[[1, 2, 3]] = -0.0;
        assert!(
            TextVisionAttention::new(a.view()).is_ok(),
            "−0 is a zero weight"
        );
        // A view that is not contiguous takes the same check; positions are the view's.
        a[[0, 1, 2]] = f32::NAN;
        let permuted = a.view().permuted_axes([1, 0, 2]);
        assert!(permuted.as_slice().is_none());
        let err = TextVisionAttention::new(permuted).unwrap_err();
        assert!(matches!(
            err,
            TypesError::AttentionValue {
                head: 1,
                text: 0,
                vision: 2,
                ..
            }
        ));
    }

    #[test]
    fn summed_blocks_check_as_plain_ones_and_sum_each_row() {
        let mut a = Array3::<f32>::zeros((2, 3, 4));
        a[[0, 1, 0]] = 0.5;
        a[[0, 1, 3]] = 0.25;
        a[[1, 2, 2]] = 1.0;
        let summed = SummedAttention::new(a.view()).expect("valid");
        let expected = 0.5 * 0.5f32.ln() + 0.25 * 0.25f32.ln();
        let (s, h) = summed.row(0, 1);
        assert_eq!(s, 0.75);
        assert!((h - expected).abs() < 1e-6, "{h} vs {expected}");
        assert_eq!(summed.row(1, 2), (1.0, 0.0));
        assert_eq!(summed.row(1, 0), (0.0, 0.0));
        // The same sums from a block checked before, and from a strided copy of it.
        let of = SummedAttention::of(TextVisionAttention::new(a.view()).unwrap());
        assert_eq!(of.sums, summed.sums);
        let wide = ndarray::concatenate(Axis(2), &[a.view(), a.view()]).unwrap();
        let strided = wide.slice_axis(Axis(2), ndarray::Slice::new(0, None, 2));
        assert!(strided.as_slice().is_none());
        let picked = a.select(Axis(2), &[0, 2, 0, 2]);
        assert_eq!(
            SummedAttention::new(strided).unwrap().sums,
            SummedAttention::new(picked.view()).unwrap().sums
        );
        // Every invalid value gets the plain check's error, at the same position.
        for bad in [f32::NAN, -0.5, f32::INFINITY, f32::NEG_INFINITY] {
            a[[1, 0, 3]] = bad;
            // Compared as messages: a NaN value is not equal to itself.
            let plain = TextVisionAttention::new(a.view()).unwrap_err().to_string();
            let summed = SummedAttention::new(a.view()).unwrap_err().to_string();
            assert_eq!(summed, plain);
            assert!(plain.contains("[head 1, text 0, vision 3]"), "{plain}");
        }
        // Finite values whose sum overflows are valid: flagged by the sums, cleared by the check.
        let mut big = Array3::<f32>::zeros((1, 1, 2));
        big.fill(f32::MAX);
        assert!(SummedAttention::new(big.view()).is_ok());
    }

    #[test]
    fn dimensions() {
        let a = Array3::<f32>::zeros((2, 3, 4));
        let c = TextVisionAttention::new(a.view()).unwrap();
        assert_eq!((c.heads(), c.text(), c.vision()), (2, 3, 4));
        assert_eq!(c.head(1).dim(), (3, 4));
    }
}
