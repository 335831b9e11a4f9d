use crate::TypesError;

/// How camera frames are cut into visual tokens: `cameras` grids of `rows × cols` square
/// patches of `patch` pixels, concatenated in camera order.
///
/// The default is OpenVLA's: one 224×224 frame in 14-pixel patches, a 16×16 grid of 256 tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct VisualGrid {
    rows: usize,
    cols: usize,
    patch: usize,
    cameras: usize,
}

impl Default for VisualGrid {
    /// 16×16 patches of 14 px on one camera: OpenVLA's 224×224 input (VLA-Cache's code).
    fn default() -> Self {
        VisualGrid {
            rows: 16,
            cols: 16,
            patch: 14,
            cameras: 1,
        }
    }
}

impl VisualGrid {
    /// A grid; every dimension must be positive.
    pub fn new(rows: usize, cols: usize, patch: usize, cameras: usize) -> Result<Self, TypesError> {
        for (field, value) in [
            ("rows", rows),
            ("cols", cols),
            ("patch", patch),
            ("cameras", cameras),
        ] {
            if value == 0 {
                return Err(TypesError::Grid { field, value });
            }
        }
        Ok(VisualGrid {
            rows,
            cols,
            patch,
            cameras,
        })
    }

    /// The grid that covers a `height × width` frame with `patch`-pixel squares, if it divides.
    pub fn for_image(height: usize, width: usize, patch: usize, cameras: usize) -> Option<Self> {
        if patch == 0 || !height.is_multiple_of(patch) || !width.is_multiple_of(patch) {
            return None;
        }
        VisualGrid::new(height / patch, width / patch, patch, cameras).ok()
    }

    /// Patch rows per camera.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Patch columns per camera.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Patch side in pixels.
    pub fn patch(&self) -> usize {
        self.patch
    }

    /// Number of cameras.
    pub fn cameras(&self) -> usize {
        self.cameras
    }

    /// Frame size `(height, width)` in pixels that this grid expects from each camera.
    pub fn image_size(&self) -> (usize, usize) {
        (self.rows * self.patch, self.cols * self.patch)
    }

    /// Visual tokens per camera.
    pub fn tokens_per_camera(&self) -> usize {
        self.rows * self.cols
    }

    /// All visual tokens `L_v`, over every camera.
    pub fn num_tokens(&self) -> usize {
        self.tokens_per_camera() * self.cameras
    }

    /// Values in one flattened RGB patch (`patch² · 3`).
    pub fn patch_values(&self) -> usize {
        self.patch * self.patch * 3
    }

    /// `(camera, row, col)` of visual token `j` (row-major within each camera).
    pub fn locate(&self, token: usize) -> (usize, usize, usize) {
        let per = self.tokens_per_camera();
        let (camera, within) = (token / per, token % per);
        (camera, within / self.cols, within % self.cols)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_openvla() {
        let g = VisualGrid::default();
        assert_eq!(
            (g.num_tokens(), g.image_size(), g.patch_values()),
            (256, (224, 224), 588)
        );
    }

    #[test]
    fn for_image_requires_divisibility() {
        assert_eq!(
            VisualGrid::for_image(224, 224, 14, 2).map(|g| g.num_tokens()),
            Some(512)
        );
        assert_eq!(VisualGrid::for_image(225, 224, 14, 1), None);
        assert_eq!(VisualGrid::for_image(224, 224, 0, 1), None);
    }

    #[test]
    fn locate_walks_cameras_then_rows() {
        let g = VisualGrid::new(2, 3, 4, 2).unwrap();
        assert_eq!(g.locate(0), (0, 0, 0));
        assert_eq!(g.locate(4), (0, 1, 1));
        assert_eq!(g.locate(6), (1, 0, 0));
        assert_eq!(g.locate(11), (1, 1, 2));
    }

    #[test]
    fn zero_dimensions_are_errors() {
        assert!(matches!(
            VisualGrid::new(0, 1, 1, 1),
            Err(TypesError::Grid { field: "rows", .. })
        ));
        assert!(matches!(
            VisualGrid::new(1, 1, 1, 0),
            Err(TypesError::Grid {
                field: "cameras",
                ..
            })
        ));
    }
}
