//! Replaying recorded episodes through a method: the model and dataset loaded once and checked
//! against each other ([`Session`]), one [`Replayer`] per method and retention over the step
//! runtime, the per-query records ([`StepRecord`]) and how actions are judged ([`proxy`]).

pub mod proxy;
mod query;
pub mod record;
mod replayer;
mod session;

pub use query::{as_frames, observation, query_frames};
pub use record::{Chunk, EpisodeRecord, StepRecord};
pub use replayer::Replayer;
pub use session::{ReplayArgs, ReplayConfig, Session, check_fits};
