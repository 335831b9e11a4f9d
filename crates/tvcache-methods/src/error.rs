use thiserror::Error;
use tvcache_heads::HeadsError;
use tvcache_layers::LayersError;
use tvcache_similarity::SimilarityError;
use tvcache_types::TypesError;

/// Why a router could not be built or could not route a step.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MethodsError {
    /// A method name that is none of the CLI names.
    #[error(
        "unknown method `{name}` (expected one of: vanilla, vla-cache, tvcache, vla-cache+head, vla-cache+layer)"
    )]
    UnknownMethod {
        /// The rejected name.
        name: String,
    },
    /// A model without layers.
    #[error("model depth `layers` must be positive, got 0")]
    ZeroLayers,
    /// A scaled relevance-layer rule whose layer is not a layer of its reference depth.
    #[error("relevance layer {layer} is not a layer of the reference depth {reference_depth}")]
    RelevanceRule {
        /// The layer at the reference depth.
        layer: usize,
        /// The depth the layer was given for.
        reference_depth: usize,
    },
    /// A fixed relevance layer beyond the model's depth.
    #[error("relevance layer {layer} is out of range for a model of {layers} layers")]
    RelevanceLayer {
        /// The rejected layer.
        layer: usize,
        /// `N_L`.
        layers: usize,
    },
    /// A per-head attention block whose visual columns do not match the grid.
    #[error(
        "per-head attention has {vision} visual columns, the grid has {expected} visual tokens"
    )]
    AttentionVision {
        /// Visual columns of the block.
        vision: usize,
        /// `L_v` of the grid.
        expected: usize,
    },
    /// A number of head-mean blocks other than one per layer.
    #[error("`head_mean` holds {blocks} blocks, expected one per layer ({layers})")]
    HeadMeanCount {
        /// Number of blocks passed.
        blocks: usize,
        /// `N_L`.
        layers: usize,
    },
    /// A head-mean block whose visual columns do not match the grid.
    #[error(
        "`head_mean[{layer}]` has {vision} visual columns, the grid has {expected} visual tokens"
    )]
    HeadMeanVision {
        /// The layer of the block.
        layer: usize,
        /// Visual columns of the block.
        vision: usize,
        /// `L_v` of the grid.
        expected: usize,
    },
    /// A number of full-attention entropies other than one per layer.
    #[error("`full_entropy` holds {entropies} values, expected one per layer ({layers})")]
    EntropyCount {
        /// Number of entropies passed.
        entropies: usize,
        /// `N_L`.
        layers: usize,
    },
    /// Patch similarity or `P_static` was rejected.
    #[error(transparent)]
    Similarity(#[from] SimilarityError),
    /// Head filtering, `P_task` or `P_reuse` was rejected.
    #[error(transparent)]
    Heads(#[from] HeadsError),
    /// Layer entropies, layer selection or a layer schedule was rejected.
    #[error(transparent)]
    Layers(#[from] LayersError),
    /// A value of the shared vocabulary was rejected.
    #[error(transparent)]
    Types(#[from] TypesError),
}
