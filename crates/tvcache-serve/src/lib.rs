//! A policy server on openpi's wire protocol.
//!
//! Robot-learning code already drives VLA policies through openpi's `openpi-client`: a websocket
//! whose frames are msgpack maps, numpy arrays packed as maps with the `__ndarray__` marker
//! (`msgpack_numpy`). [`Server`] speaks it, so an unmodified client (a simulator's evaluation
//! loop, a robot) runs a tvcache policy with any caching or pruning method. Every connection is
//! one episode stream with its own [`tvcache_runtime::PolicySession`] on the shared model: a new
//! connection, or the control message `{"__ctrl__": "episode_start"}`, starts an episode whose
//! first query computes every token.
//!
//! - `msgpack`: the decoder (borrowing, bounded) and the writers of the replies;
//! - `request`: the keys of an observation and how each is checked;
//! - `server`: the accept loop, `GET /healthz`, the per-connection session and its errors.
//!
//! The protocol, keys, limits and errors are documented in `docs/serving.md`.

#![deny(missing_docs)]

mod error;
pub mod msgpack;
pub mod request;
mod server;

pub use error::ServeError;
pub use server::{ServeConfig, Server};
