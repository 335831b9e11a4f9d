//! Temporal patch similarity: which visual tokens did not change since the last control step
//! (paper §III-B, eq. 1).
//!
//! The comparison works on raw camera pixels, before the vision encoder, exactly as VLA-Cache's
//! public code does: each 8-bit RGB frame ([`tvcache_types::Frame`]) is cut into the square patches of a
//! [`tvcache_types::VisualGrid`], every patch is flattened to its `patch² · 3` values, and the
//! same patch of the previous frame is compared by cosine similarity with an additive `ε`
//! ([`patch_similarity`]). The patches at or above the threshold `τ`, most similar first, are cut
//! to the static budget `k = ⌊(1 − r)·L_v⌋` to form `P_static` ([`select_static`]).
//!
//! Several cameras are handled as one token sequence: one grid per camera, tokens concatenated
//! in camera order, and a single top-`k` over all of them.
//!
//! The crate knows nothing about attention, layers or the model: it turns pixels into a ranked
//! set of candidate tokens, and the head filter decides which of them are safe to reuse.
#![deny(missing_docs)]

mod config;
mod error;
mod patch_similarity;
mod static_tokens;

pub use config::SimilarityConfig;
pub use error::SimilarityError;
pub use patch_similarity::patch_similarity;
pub use static_tokens::{StaticTokens, select_static};
