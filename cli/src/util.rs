//! Small helpers the commands share.

pub mod files;
pub mod flags;
pub mod model_shape;
pub mod paraphrases;
pub mod progress;
