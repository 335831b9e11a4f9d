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
    fn dimensions() {
        let a = Array3::<f32>::zeros((2, 3, 4));
        let c = TextVisionAttention::new(a.view()).unwrap();
        assert_eq!((c.heads(), c.text(), c.vision()), (2, 3, 4));
        assert_eq!(c.head(1).dim(), (3, 4));
    }
}
