use thiserror::Error;

/// Why a picture could not be drawn or encoded.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum VizError {
    /// An RGB buffer whose length is not `width · height · 3`.
    #[error("rgb buffer for a {width}×{height} image has {actual} bytes, expected {expected}")]
    BufferSize {
        /// Declared width in pixels.
        width: u32,
        /// Declared height in pixels.
        height: u32,
        /// `width · height · 3`.
        expected: usize,
        /// Length of the buffer that was given.
        actual: usize,
    },
    /// A per-patch or per-category slice of the wrong length.
    #[error("`{field}` has {actual} entries, expected {expected}")]
    Length {
        /// Which input (for stacked bars, the component's name).
        field: String,
        /// The length it must have (`rows · cols` for per-patch slices).
        expected: usize,
        /// The length it has.
        actual: usize,
    },
    /// A frame whose size does not match the patch grid it is drawn with.
    #[error(
        "frame is {width}×{height} px but a grid of {rows}×{cols} patches of {patch} px needs {expected_width}×{expected_height}"
    )]
    FrameSize {
        /// Frame width in pixels.
        width: u32,
        /// Frame height in pixels.
        height: u32,
        /// Patch rows of the grid.
        rows: usize,
        /// Patch columns of the grid.
        cols: usize,
        /// Patch side in pixels.
        patch: usize,
        /// `cols · patch`.
        expected_width: usize,
        /// `rows · patch`.
        expected_height: usize,
    },
    /// A size, scale or count that must be positive.
    #[error("`{field}` must be positive, got 0")]
    Zero {
        /// Which parameter was zero (`scale`, `rows`, `cols`, `patch`, `columns`).
        field: &'static str,
    },
    /// An index beyond the input it points into.
    #[error("`{field}` index {index} is out of range for {len} entries")]
    Index {
        /// Which index (`patch`, `highlighted`).
        field: &'static str,
        /// The offending index.
        index: usize,
        /// Number of entries it indexes.
        len: usize,
    },
    /// A picture larger than this crate (or its output format) handles.
    #[error("{what} of {width}×{height} px is too large (limit {limit})")]
    TooLarge {
        /// What was being built (`image`, `gif frame`).
        what: &'static str,
        /// Requested width in pixels.
        width: u64,
        /// Requested height in pixels.
        height: u64,
        /// The limit, in words.
        limit: &'static str,
    },
    /// An input with nothing to draw: no frames, no bars, no series, a series without points.
    #[error("`{name}` is empty")]
    Empty {
        /// The input, or the name of the empty series.
        name: String,
    },
    /// The drawing backend failed (plotters' message).
    #[error("drawing failed: {0}")]
    Backend(String),
    /// The PNG or GIF encoder failed.
    #[error("{format} encoding failed: {message}")]
    Encode {
        /// `png` or `gif`.
        format: &'static str,
        /// The encoder's message.
        message: String,
    },
}

/// A plotters error as ours.
pub(crate) fn backend<E: std::fmt::Display>(e: E) -> VizError {
    VizError::Backend(e.to_string())
}
