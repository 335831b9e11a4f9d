use std::path::PathBuf;

use thiserror::Error;

/// Everything that can go wrong while configuring, loading or running the model.
#[derive(Debug, Error)]
pub enum ModelError {
    /// A configuration field with an unusable value.
    #[error("{file}: field `{field}` has invalid value {value}: {reason}")]
    Config {
        /// The file (or `<memory>`) the configuration came from.
        file: String,
        /// The offending field.
        field: &'static str,
        /// The value as written.
        value: String,
        /// Why it cannot be used.
        reason: &'static str,
    },
    /// A file that could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A JSON file that does not parse into the expected structure.
    #[error("{}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// A checkpoint tensor that is missing, of the wrong shape or of an unsupported dtype.
    #[error("{}: tensor `{name}`: {reason}", path.display())]
    Tensor {
        /// The checkpoint file.
        path: PathBuf,
        /// The tensor name.
        name: String,
        /// What is wrong with it.
        reason: String,
    },
    /// An input whose shape does not match the model or the plan.
    #[error("input `{what}` has {got}, expected {expected}")]
    Shape {
        /// Which input.
        what: &'static str,
        /// What was given.
        got: String,
        /// What was expected.
        expected: String,
    },
    /// A plan or cache that does not fit the model.
    #[error(transparent)]
    Cache(#[from] tvcache_cache::CacheError),
    /// A recorded episode could not be read.
    #[error(transparent)]
    Episode(#[from] tvcache_episodes::EpisodeError),
    /// An episode recorded at a rate that is not a whole multiple of the control rate.
    #[error("{}: field `fps`: {fps} is not a multiple of the control rate {control_hz} Hz (--control-hz)", file.display())]
    FrameRate {
        /// The episode's `episode.json`.
        file: std::path::PathBuf,
        /// Its frame rate.
        fps: f64,
        /// The policy's control rate.
        control_hz: f64,
    },
    /// A plan edit out of range.
    #[error(transparent)]
    Plan(#[from] tvcache_types::TypesError),
    /// A caller's hook (a [`crate::Probe`]) failed with its own error.
    #[error("hook `{hook}` failed: {source}")]
    Hook {
        /// Which hook.
        hook: &'static str,
        /// The hook's error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A training checkpoint (the optimizer state) could not be written or read.
    #[error("{}: {reason}", path.display())]
    Checkpoint {
        /// The file.
        path: std::path::PathBuf,
        /// What went wrong.
        reason: String,
    },
}
