use thiserror::Error;
use tvcache_types::TypesError;

/// Why a cache layout, plan or call was rejected.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CacheError {
    /// A layout field that is zero.
    #[error("cache layout field `{field}` must be positive, got 0")]
    ZeroField {
        /// The zero field.
        field: &'static str,
    },
    /// A layout whose byte size does not fit in `usize`.
    #[error(
        "cache layout of {layers} layers × {kv_heads} kv heads × {head_dim} dims × {visual_tokens} tokens × {bytes_per_value} bytes overflows usize"
    )]
    Overflow {
        /// Number of layers.
        layers: usize,
        /// Number of key/value heads.
        kv_heads: usize,
        /// Dimension of one head.
        head_dim: usize,
        /// Number of visual tokens.
        visual_tokens: usize,
        /// Bytes per stored value.
        bytes_per_value: usize,
    },
    /// A plan whose shape differs from the cache layout.
    #[error("plan has {plan} {field}, the cache layout has {layout}")]
    PlanShape {
        /// `"layers"` or `"visual tokens"`.
        field: &'static str,
        /// The plan's value.
        plan: usize,
        /// The layout's value.
        layout: usize,
    },
    /// A plan enforced or recorded before `begin_step` since the last reset.
    #[error("no step has begun since the last reset: call begin_step first")]
    NoStep,
    /// A cache position outside the layout.
    #[error(
        "cache entry (layer {layer}, token {token}) is outside {layers} layers × {visual_tokens} tokens"
    )]
    Entry {
        /// The requested layer.
        layer: usize,
        /// The requested token.
        token: usize,
        /// Number of layers.
        layers: usize,
        /// Number of visual tokens.
        visual_tokens: usize,
    },
    /// A plan operation refused by `tvcache-types` (unreachable after this crate's checks).
    #[error(transparent)]
    Types(#[from] TypesError),
}
