use thiserror::Error;

/// Why a value of this crate could not be built.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum TypesError {
    /// A pixel buffer whose length is not `height · width · 3`.
    #[error("pixel buffer holds {len} bytes, expected height {height} × width {width} × 3")]
    PixelBuffer {
        /// Declared frame height in pixels.
        height: usize,
        /// Declared frame width in pixels.
        width: usize,
        /// Length of the buffer that was passed.
        len: usize,
    },
    /// A retention ratio outside `(0, 1]` (or not a number).
    #[error("retention ratio {value} is outside (0, 1]")]
    Retention {
        /// The rejected ratio.
        value: f64,
    },
    /// A grid with a zero dimension.
    #[error("visual grid field `{field}` must be positive, got {value}")]
    Grid {
        /// Which field was zero.
        field: &'static str,
        /// The rejected value.
        value: usize,
    },
    /// A token index that does not fit the universe it was declared in.
    #[error("token index {index} is out of range for {universe} visual tokens")]
    TokenIndex {
        /// The offending index.
        index: usize,
        /// The number of visual tokens.
        universe: usize,
    },
    /// Two sets or a set and a plan declared over different numbers of tokens.
    #[error("token universes differ: {left} vs {right}")]
    Universe {
        /// Universe of the left operand.
        left: usize,
        /// Universe of the right operand.
        right: usize,
    },
    /// An attention block whose values are not finite and non-negative.
    #[error(
        "attention value {value} at [head {head}, text {text}, vision {vision}] is not a finite non-negative number"
    )]
    AttentionValue {
        /// Head index.
        head: usize,
        /// Text-row index.
        text: usize,
        /// Visual-column index.
        vision: usize,
        /// The offending value.
        value: f32,
    },
    /// A layer index beyond the plan's depth.
    #[error("layer {layer} is out of range for a plan of {layers} layers")]
    Layer {
        /// The offending layer.
        layer: usize,
        /// Number of layers in the plan.
        layers: usize,
    },
}
