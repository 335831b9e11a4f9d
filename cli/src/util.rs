//! Small helpers the commands share.

pub mod files;
pub mod model_shape;
pub mod progress;
