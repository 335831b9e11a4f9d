use thiserror::Error;
use tvcache_types::TypesError;

/// Why a layer-selection input or configuration was rejected.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum LayersError {
    /// A head-mean attention block with no rows or no visual columns.
    #[error("attention block must have at least one row and one column, got {rows} × {cols}")]
    EmptyBlock {
        /// Number of rows of the block.
        rows: usize,
        /// Number of columns of the block.
        cols: usize,
    },
    /// An attention value that is not a finite non-negative number.
    #[error(
        "attention value {value} at [row {row}, column {col}] is not a finite non-negative number"
    )]
    AttentionValue {
        /// Row of the offending value.
        row: usize,
        /// Column of the offending value.
        col: usize,
        /// The offending value.
        value: f32,
    },
    /// No layer entropies at all.
    #[error("layer entropies are empty: at least one layer is needed")]
    NoLayers,
    /// A layer entropy that is NaN or infinite.
    #[error("entropy of layer {layer} is {value}, not a finite number")]
    Entropy {
        /// The offending layer.
        layer: usize,
        /// The offending value.
        value: f32,
    },
    /// A layer stability score that is NaN or infinite.
    #[error("stability score of layer {layer} is {value}, not a finite number")]
    Score {
        /// The offending layer.
        layer: usize,
        /// The offending value.
        value: f32,
    },
    /// A layer budget `K` of zero.
    #[error("layer budget k must be positive, got 0")]
    ZeroBudget,
    /// A minimum layer distance `d_min` of zero.
    #[error("minimum layer distance d_min must be positive, got 0")]
    ZeroDistance,
    /// `K` layers `d_min` apart do not fit into `N_L` layers: `(K − 1)·d_min + 1 > N_L`.
    #[error(
        "k = {k} layers at least d_min = {d_min} apart need {needed} layers, the model has {layers}"
    )]
    Infeasible {
        /// The layer budget.
        k: usize,
        /// The minimum distance.
        d_min: usize,
        /// `(K − 1)·d_min + 1`, saturated.
        needed: usize,
        /// `N_L`.
        layers: usize,
    },
    /// An empty retention schedule `γ`.
    #[error("gamma schedule is empty: one proportion per reuse layer is needed")]
    NoGammas,
    /// A retention proportion outside `(0, 1]` (or not a number).
    #[error("gamma[{index}] = {value} is outside (0, 1]")]
    GammaRange {
        /// Position in the schedule.
        index: usize,
        /// The offending proportion.
        value: f64,
    },
    /// A retention proportion smaller than its predecessor.
    #[error("gamma[{index}] = {value} is below gamma[{}] = {previous}: the schedule must be non-decreasing", index - 1)]
    GammaOrder {
        /// Position in the schedule.
        index: usize,
        /// The proportion before it.
        previous: f64,
        /// The offending proportion.
        value: f64,
    },
    /// A schedule whose last proportion is not exactly one (full retention at the terminal layer).
    #[error("last gamma is {value}, must be 1.0 (full retention at the terminal reuse layer)")]
    GammaLast {
        /// The offending proportion.
        value: f64,
    },
    /// A schedule whose length differs from the number of reuse layers.
    #[error("gamma schedule has {gammas} proportions for {layers} reuse layers")]
    GammaCount {
        /// Number of proportions.
        gammas: usize,
        /// Number of reuse layers.
        layers: usize,
    },
    /// No reuse layers at all.
    #[error("reuse layers are empty: at least one layer is needed")]
    NoReuseLayers,
    /// A reuse layer beyond the model's depth.
    #[error("reuse layer {layer} is out of range for {layers} layers")]
    LayerIndex {
        /// The offending layer.
        layer: usize,
        /// `N_L`.
        layers: usize,
    },
    /// The same reuse layer named twice.
    #[error("reuse layer {layer} is named twice")]
    DuplicateLayer {
        /// The repeated layer.
        layer: usize,
    },
    /// A reuse-priority entry that is not a visual token.
    #[error("p_reuse[{position}] = {token} is out of range for {visual_tokens} visual tokens")]
    TokenIndex {
        /// Position in the priority order.
        position: usize,
        /// The offending token.
        token: usize,
        /// `L_v`.
        visual_tokens: usize,
    },
    /// The same token listed twice in the reuse-priority order.
    #[error("p_reuse[{position}] = {token} repeats an earlier entry")]
    DuplicateToken {
        /// Position of the repetition.
        position: usize,
        /// The repeated token.
        token: usize,
    },
    /// A reference depth of zero for VLA-Cache's layer indices.
    #[error("reference depth must be positive, got 0")]
    ZeroDepth,
    /// A damping factor for upward reuse jumps outside `[0, 1]` (or not a number).
    #[error("growth factor {value} is outside [0, 1]")]
    Growth {
        /// The offending factor.
        value: f64,
    },
    /// A plan operation refused by `tvcache-types` (unreachable after this crate's checks).
    #[error(transparent)]
    Types(#[from] TypesError),
}
