//! The visual-token cache store: which cached keys and values can serve a reuse.
//!
//! TVCache (paper §III-A, "KV Caching in VLA Inference", and §III-D, "Synergistic Inference
//! Execution") skips reused visual tokens at the reuse layers and loads their key/value states
//! from the previous steps instead. This crate owns the *bookkeeping* of that cache: for every
//! (layer, visual token) the step at which its entry was last computed. It does not hold or know
//! the tensors; [`CacheStore`] is generic over the storage `S` the model provides and hands it
//! out through [`CacheStore::storage`] and [`CacheStore::storage_mut`].
//!
//! One step runs [`CacheStore::begin_step`], then [`CacheStore::enforce`] on the plan the
//! routing produced (a reuse whose entries are missing or older than `max_age` is delayed until
//! every layer it skips has a usable entry), the forward, and [`CacheStore::record`]. The
//! bookkeeping is one vector of `N_L · L_v` stamps allocated up front; [`CacheLayout`] gives the
//! exact byte size of keys, values and bookkeeping.
#![deny(missing_docs)]

mod enforce_report;
mod error;
mod layout;
mod store;

pub use enforce_report::EnforceReport;
pub use error::CacheError;
pub use layout::CacheLayout;
pub use store::CacheStore;
