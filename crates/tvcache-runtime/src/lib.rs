//! The step runtime: everything one query of a policy does, behind one call.
//!
//! A [`PolicySession`] owns what a stream of observations needs between queries — the model
//! (shared, [`std::sync::Arc`]), the method's [`Router`](tvcache_methods::Router) (a caching
//! router or a pruning baseline, built by the same constructor), the key/value cache, the
//! previous step's frames and captured attention — and [`PolicySession::step`] runs one query:
//!
//! 1. route: the previous step's frames and [`Capture`](tvcache_types::Capture) against the
//!    current frames give the plan (paper §III-B–D; the compute-all plan on the first step);
//! 2. execute: the model's planned forward, during which the router's pruning decisions run
//!    (DivPrune before the first layer, FastV and SparseVLM after the layers they rank with)
//!    and exactly the attention the router asked for is captured;
//! 3. keep: this step's frames and capture for the next one.
//!
//! It returns a [`StepOutput`]: the action chunk, the plan as executed, the routing statistics,
//! the timings (model and routing apart) and the FLOPs. [`PolicySession::reset`] starts a new
//! episode. A session holds no globals and prints nothing; each is independent, so a server holds
//! one per connection and a replay one per method.
#![deny(missing_docs)]

mod error;
mod observation;
mod probe;
mod session;
mod step;

pub use error::RuntimeError;
pub use observation::Observation;
pub use session::PolicySession;
pub use step::{StepOutput, StepTimings};
