//! The small vocabulary that every tvcache crate speaks.
//!
//! The algorithm crates (patch similarity, head filtering, layer selection, the cache store) and
//! the burn model never depend on each other; they meet here. Everything in this crate is plain
//! data with validating constructors, so a value that exists is a value that is valid:
//!
//! - [`Frame`]: one borrowed 8-bit RGB camera image, as every crate takes frames.
//! - [`VisualGrid`]: how camera frames are cut into square patches (paper §III-B).
//! - [`TokenLayout`]: where BOS, visual, text, proprio and action tokens sit in a sequence.
//! - [`Retention`]: a token-retention ratio `r ∈ (0, 1]` and the budgets derived from it.
//! - [`TokenSet`]: a sorted set of visual-token indices.
//! - [`TextVisionAttention`]: a read-only `[heads, text, vision]` attention block `C_l` (§III-C);
//!   [`SummedAttention`]: one with each text row's sums, from the pass that checked it.
//! - [`CaptureRequest`], [`LayerAttention`], [`Capture`]: what a forward pass is asked to copy of
//!   its attention, what it copied at one layer, and at every layer of a step; the model fills
//!   them and the methods read them.
//! - [`BackboneRequest`], [`BackboneInput`]: what a method reads of a step's input before the
//!   first layer (embeddings, their layer-0 norm, layer 0's raw text→vision `q·k`).
//! - [`Plan`]: the fate of every visual token at every layer (compute, reuse or drop), the
//!   contract between the methods that decide and the model that executes.
//! - [`entropy`]: the Shannon entropy of attention rows used by eqs. (2) and (3).
//! - [`simd`]: which vector unit the kernels run on (`TVCACHE_MAX_ISA` caps it).
//! - [`stats`]: medians and percentiles shared by reports and benchmarks.
#![deny(missing_docs)]

mod attention;
mod backbone_input;
mod capture;
pub mod entropy;
mod error;
mod frame;
mod grid;
mod layout;
mod plan;
mod retention;
pub mod simd;
pub mod stats;
mod token_set;

pub use attention::{SummedAttention, TextVisionAttention};
pub use backbone_input::{BackboneInput, BackboneRequest};
pub use capture::{Capture, CaptureRequest, LayerAttention};
pub use error::TypesError;
pub use frame::Frame;
pub use grid::VisualGrid;
pub use layout::TokenLayout;
pub use plan::{Fate, Plan};
pub use retention::Retention;
pub use token_set::TokenSet;
