//! Task-relevant token selection by attention-head filtering (paper §III-C).
//!
//! Input is one layer's text→vision attention block `C_l ∈ ℝ^{N_H × L_t × L_v}`
//! ([`tvcache_types::TextVisionAttention`]). The steps, one function each:
//!
//! 1. [`score_heads`]: per head, the semantic response intensity `I`, the attention entropy `H`
//!    of the row-normalised attention and the score `S = α·I − β·H` (eq. 2).
//! 2. [`select_heads`]: the head set `M_l`, the best-scoring heads under a [`HeadBudget`].
//! 3. [`token_relevance`]: `V_j`, the attention each visual token receives from the text,
//!    averaged over `M_l` ([`mean_head_relevance`] is the same over every head, VLA-Cache's
//!    relevance).
//! 4. [`select_task`]: the interaction-critical set `P_task` under a [`TaskRule`].
//! 5. [`reuse_tokens`]: `P_reuse = P_static \ P_task`, in `P_static`'s priority order.
//!
//! [`HeadFilter`] bundles steps 1–4 with the paper's defaults. The crate knows nothing about
//! pixels, layers, caches or the model: `P_static` arrives as a plain ordered slice of token
//! indices, so the crate does not depend on the similarity crate.
#![deny(missing_docs)]

mod block;
mod error;
mod head_filter;
mod head_score;
mod head_selection;
mod relevance;
mod reuse_tokens;
mod task_tokens;

pub use error::HeadsError;
pub use head_filter::{HeadFilter, TaskSelection};
pub use head_score::{HeadScore, ScoreWeights, score_heads, score_summed_heads};
pub use head_selection::{HeadBudget, select_heads};
pub use relevance::{mean_head_relevance, token_relevance};
pub use reuse_tokens::reuse_tokens;
pub use task_tokens::{TaskRule, select_task};
