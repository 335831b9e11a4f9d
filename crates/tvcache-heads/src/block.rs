use tvcache_types::TextVisionAttention;

use crate::HeadsError;

/// Every dimension of `C_l` must be positive: without heads there is nothing to rank, without
/// text rows `1/L_t` is undefined, without visual columns there is nothing to select.
pub(crate) fn check_block(c: &TextVisionAttention<'_>) -> Result<(), HeadsError> {
    for (field, value) in [
        ("heads", c.heads()),
        ("text", c.text()),
        ("vision", c.vision()),
    ] {
        if value == 0 {
            return Err(HeadsError::Dimension { field, value });
        }
    }
    Ok(())
}

/// The worked example of the tests: 2 heads, 2 text rows, 3 visual tokens. Head 0 spreads its
/// attention (rows `[.5 .25 .25]` and `[.2 .1 .1]`); head 1 is one-hot on token 0 in its first row
/// and has no visual mass in its second.
#[cfg(test)]
pub(crate) fn example() -> ndarray::Array3<f32> {
    ndarray::arr3(&[
        [[0.5, 0.25, 0.25], [0.2, 0.1, 0.1]],
        [[0.9, 0.0, 0.0], [0.0, 0.0, 0.0]],
    ])
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    fn check(dims: (usize, usize, usize), expected: Result<(), HeadsError>) {
        let a = Array3::<f32>::zeros(dims);
        let c = TextVisionAttention::new(a.view()).expect("zeros are valid attention");
        assert_eq!(check_block(&c), expected, "block {dims:?}");
    }

    #[test]
    fn every_dimension_must_be_positive() {
        check((2, 3, 4), Ok(()));
        check(
            (0, 3, 4),
            Err(HeadsError::Dimension {
                field: "heads",
                value: 0,
            }),
        );
        check(
            (2, 0, 4),
            Err(HeadsError::Dimension {
                field: "text",
                value: 0,
            }),
        );
        check(
            (2, 3, 0),
            Err(HeadsError::Dimension {
                field: "vision",
                value: 0,
            }),
        );
    }
}
