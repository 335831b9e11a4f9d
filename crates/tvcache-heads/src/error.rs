use thiserror::Error;
use tvcache_types::TypesError;

/// Why head filtering or token selection could not be computed.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum HeadsError {
    /// An attention block with no heads, no text rows or no visual columns.
    #[error("attention block dimension `{field}` must be positive, got {value}")]
    Dimension {
        /// `"heads"`, `"text"` or `"vision"`.
        field: &'static str,
        /// The rejected length.
        value: usize,
    },
    /// A score weight that is not a finite number.
    #[error("head-score weight `{field}` must be finite, got {value}")]
    Weight {
        /// `"alpha"` or `"beta"`.
        field: &'static str,
        /// The rejected weight.
        value: f32,
    },
    /// A head count outside `1..=N_H`.
    #[error("head count {count} is outside 1..={heads}")]
    HeadCount {
        /// The requested number of heads.
        count: usize,
        /// Number of heads in the block.
        heads: usize,
    },
    /// A head fraction outside `(0, 1]` (or not a number).
    #[error("head fraction {value} is outside (0, 1]")]
    HeadFraction {
        /// The rejected fraction.
        value: f64,
    },
    /// A head score that is NaN, so heads cannot be ranked.
    #[error("score of head {head} is {value}, not a number")]
    Score {
        /// Index of the head.
        head: usize,
        /// The rejected score.
        value: f32,
    },
    /// An empty head set `M_l`, over which no mean exists.
    #[error("head set is empty")]
    EmptyHeadSet,
    /// A head index beyond the block's heads.
    #[error("head index {head} is out of range for {heads} heads")]
    HeadIndex {
        /// The offending head index.
        head: usize,
        /// Number of heads in the block.
        heads: usize,
    },
    /// A head listed twice in the head set.
    #[error("head {head} appears twice in the head set")]
    DuplicateHead {
        /// The repeated head index.
        head: usize,
    },
    /// A task top-`k` larger than the number of visual tokens.
    #[error("task top-k {k} exceeds the {visual} visual tokens")]
    TaskCount {
        /// The requested `k`.
        k: usize,
        /// Number of visual tokens `L_v`.
        visual: usize,
    },
    /// A task threshold `τ_task` that is not a finite number.
    #[error("task threshold tau_task must be finite, got {value}")]
    TaskThreshold {
        /// The rejected threshold.
        value: f32,
    },
    /// A relevance score that is NaN, so tokens cannot be ranked.
    #[error("relevance of visual token {index} is {value}, not a number")]
    Relevance {
        /// Index of the visual token.
        index: usize,
        /// The rejected score.
        value: f32,
    },
    /// A static token index beyond the visual tokens of the task set.
    #[error("static token index {index} is out of range for {universe} visual tokens")]
    TokenIndex {
        /// The offending token index.
        index: usize,
        /// Number of visual tokens.
        universe: usize,
    },
    /// A token listed twice in the ordered static set.
    #[error("static token {index} appears twice")]
    DuplicateToken {
        /// The repeated token index.
        index: usize,
    },
    /// A value of the shared vocabulary was rejected.
    #[error(transparent)]
    Types(#[from] TypesError),
}
