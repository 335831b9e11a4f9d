/// Why the server could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address, as given.
        addr: String,
        /// The system's reason.
        source: std::io::Error,
    },
    /// The model cannot run the method.
    #[error(transparent)]
    Runtime(#[from] tvcache_runtime::RuntimeError),
    /// The listening socket failed.
    #[error("the listening socket failed: {0}")]
    Io(#[from] std::io::Error),
}
