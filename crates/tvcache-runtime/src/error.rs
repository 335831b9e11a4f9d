use thiserror::Error;
use tvcache_methods::MethodsError;
use tvcache_model::ModelError;
use tvcache_types::TypesError;

/// Why a session could not be built or a step could not run.
#[derive(Debug, Error)]
pub enum RuntimeError {
    /// The router could not be built or could not route the step.
    #[error(transparent)]
    Methods(#[from] MethodsError),
    /// The model rejected the observation or failed in the forward.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A frame or another value of the shared vocabulary was rejected.
    #[error(transparent)]
    Types(#[from] TypesError),
}
