use thiserror::Error;
use tvcache_types::TypesError;

/// Why patch similarity or the static set could not be computed.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SimilarityError {
    /// A different number of frames than the grid has cameras.
    #[error("{which} frames: got {frames} frames for a grid of {cameras} cameras")]
    CameraCount {
        /// `"previous"` or `"current"`.
        which: &'static str,
        /// Number of frames passed.
        frames: usize,
        /// Number of cameras in the grid.
        cameras: usize,
    },
    /// A frame that cannot be cut into whole patches.
    #[error("camera {camera}: frame {height}×{width} is not divisible by patch size {patch}")]
    NotDivisible {
        /// Camera index.
        camera: usize,
        /// Frame height in pixels.
        height: usize,
        /// Frame width in pixels.
        width: usize,
        /// Patch side in pixels.
        patch: usize,
    },
    /// A frame that cuts into whole patches, but not into the grid's rows and columns.
    #[error(
        "camera {camera}: frame {height}×{width} does not match the grid's {expected_height}×{expected_width}"
    )]
    FrameSize {
        /// Camera index.
        camera: usize,
        /// Frame height in pixels.
        height: usize,
        /// Frame width in pixels.
        width: usize,
        /// Height the grid expects.
        expected_height: usize,
        /// Width the grid expects.
        expected_width: usize,
    },
    /// A previous frame whose size differs from the current frame of the same camera.
    #[error(
        "camera {camera}: previous frame {previous_height}×{previous_width} differs from current frame {height}×{width}"
    )]
    FrameMismatch {
        /// Camera index.
        camera: usize,
        /// Previous frame height.
        previous_height: usize,
        /// Previous frame width.
        previous_width: usize,
        /// Current frame height.
        height: usize,
        /// Current frame width.
        width: usize,
    },
    /// A similarity threshold `τ` that is not a finite number.
    #[error("similarity threshold tau must be finite, got {value}")]
    Threshold {
        /// The rejected threshold.
        value: f32,
    },
    /// A cosine `ε` that is not a finite positive number.
    #[error("cosine epsilon eps must be finite and positive, got {value}")]
    Epsilon {
        /// The rejected epsilon.
        value: f32,
    },
    /// A value of the shared vocabulary was rejected.
    #[error(transparent)]
    Types(#[from] TypesError),
}
