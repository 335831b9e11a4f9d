use crate::{RgbImage, VizError};

/// The patch grid of one camera frame: `rows × cols` square patches of `patch` pixels, so the
/// frame is `cols·patch` wide and `rows·patch` high. Patch `j` sits at row `j / cols`, column
/// `j % cols` (row-major), the order in which the vision encoder emits visual tokens.
///
/// Plain data, so callers map their own grid type onto it; the drawing functions validate it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Grid {
    /// Patch rows.
    pub rows: usize,
    /// Patch columns.
    pub cols: usize,
    /// Patch side in pixels.
    pub patch: usize,
}

impl Grid {
    /// Number of patches, `rows · cols`.
    pub fn len(&self) -> usize {
        self.rows.saturating_mul(self.cols)
    }

    /// Whether the grid has no patch (a zero dimension).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every dimension positive.
    pub(crate) fn validate(&self) -> Result<(), VizError> {
        for (field, value) in [
            ("rows", self.rows),
            ("cols", self.cols),
            ("patch", self.patch),
        ] {
            if value == 0 {
                return Err(VizError::Zero { field });
            }
        }
        Ok(())
    }

    /// The frame is exactly `cols·patch × rows·patch` pixels.
    pub(crate) fn check_frame(&self, frame: &RgbImage) -> Result<(), VizError> {
        self.validate()?;
        let expected_width = self.cols.saturating_mul(self.patch);
        let expected_height = self.rows.saturating_mul(self.patch);
        if frame.width() as usize != expected_width || frame.height() as usize != expected_height {
            return Err(VizError::FrameSize {
                width: frame.width(),
                height: frame.height(),
                rows: self.rows,
                cols: self.cols,
                patch: self.patch,
                expected_width,
                expected_height,
            });
        }
        Ok(())
    }

    /// A per-patch slice has one entry per patch.
    pub(crate) fn check_len(&self, field: &str, len: usize) -> Result<(), VizError> {
        if len != self.len() {
            return Err(VizError::Length {
                field: field.to_string(),
                expected: self.len(),
                actual: len,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(grid: Grid, frame: (u32, u32), expected: Result<(), VizError>) {
        let img = RgbImage::new(frame.0, frame.1, [0; 3]).unwrap();
        assert_eq!(grid.check_frame(&img), expected, "{grid:?} with {frame:?}");
    }

    #[test]
    fn frames_must_match_the_grid() {
        let g = Grid {
            rows: 2,
            cols: 3,
            patch: 4,
        };
        check(g, (12, 8), Ok(()));
        check(
            g,
            (8, 12),
            Err(VizError::FrameSize {
                width: 8,
                height: 12,
                rows: 2,
                cols: 3,
                patch: 4,
                expected_width: 12,
                expected_height: 8,
            }),
        );
        check(
            Grid { patch: 0, ..g },
            (0, 0),
            Err(VizError::Zero { field: "patch" }),
        );
        check(
            Grid { rows: 0, ..g },
            (12, 0),
            Err(VizError::Zero { field: "rows" }),
        );
    }

    #[test]
    fn per_patch_slices_have_rows_times_cols_entries() {
        let g = Grid {
            rows: 2,
            cols: 3,
            patch: 4,
        };
        assert_eq!(g.len(), 6);
        assert_eq!(g.check_len("classes", 6), Ok(()));
        assert_eq!(
            g.check_len("classes", 5),
            Err(VizError::Length {
                field: "classes".into(),
                expected: 6,
                actual: 5
            })
        );
    }
}
