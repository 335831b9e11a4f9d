//! The burn reference transformer: a LLaMA-architecture VLA whose forward pass executes a
//! token-caching [`Plan`](tvcache_types::Plan) for real.
//!
//! - [`Llama`]: the backbone as Hugging Face defines it (RMSNorm, half-split RoPE with
//!   `rope_theta`, grouped-query attention, SwiGLU), loadable from `save_pretrained`
//!   safetensors ([`load_hf_llama`]).
//! - [`Llama::forward_planned`]: per layer, each visual token is computed, reused (skipped —
//!   no projection, no query row, no MLP — its K/V read from the [`KvCache`]) or dropped, with
//!   original RoPE positions; a [`Probe`] captures text→vision attention for the routing
//!   algorithms and may drop tokens for deeper layers (paper §III, VLA-Cache's forward).
//! - [`Vla`]: the OpenVLA-OFT-shaped policy around it (raw-patch embedding, word prompt,
//!   parallel action queries, linear action head).
//! - [`Trainer`]: behaviour cloning with burn's autodiff and AdamW on the L1 loss of normalised
//!   action chunks (OpenVLA-OFT's), over [`Vla::embed_batch`] / [`Vla::predict_batch`]; each
//!   layer's attention (with RoPE) and SwiGLU gate are one host operation with a hand-written
//!   backward (burn's backend-extension API).
//! - [`flops`]: exact matmul FLOPs of what ran, beside the papers' convention.
//!
//! Only this crate knows burn. The backend is burn-flex on the CPU by default; the deprecated
//! burn-ndarray backend is available behind the `ndarray` feature ([`Backend`]).
#![deny(missing_docs)]

mod config;
mod error;
pub mod flops;
mod grad;
mod host;
mod init;
pub mod kernels;
mod llama;
mod nn;
mod planned;
mod tokenizer;
mod train;
mod train_data;
mod train_ops;
mod vla;
mod vla_config;
mod vla_file;
mod weights;

pub use burn::tensor::{Device, Tensor, TensorData};
pub use config::{HfLlamaConfig, HfRopeParameters, LlamaConfig};
pub use error::ModelError;
pub use init::Init;
pub use llama::Llama;
pub use planned::{KvCache, KvStorage, NoProbe, PlannedOutput, Probe, full_attention_entropy};
pub use tokenizer::{PROMPT_TEMPLATE, Tokenizer, prompt, split_words};
pub use train::{Batch, OptimSettings, Trainer, l1_loss, learning_rate};
pub use train_data::{Sample, TrainingData, q99_bounds, q99_privileged_bounds, q99_proprio_bounds};
pub use vla::{Observation, StepOutput, Vla, patchify};
pub use vla_config::{VlaConfig, VlaFile};
pub use weights::{
    NamedTensor, TensorFile, llama_tensors, load_hf_llama, load_llama_tensors, read_hf_config,
    write_safetensors,
};

use std::path::Path;

/// The CPU backends this build can run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    /// burn-flex, burn's own CPU backend (the default).
    #[default]
    Flex,
    /// The deprecated burn-ndarray backend (cargo feature `ndarray`).
    #[cfg(feature = "ndarray")]
    NdArray,
}

impl Backend {
    /// The device of this backend.
    pub fn device(self) -> Device {
        match self {
            Backend::Flex => Device::flex(),
            #[cfg(feature = "ndarray")]
            #[allow(deprecated)]
            Backend::NdArray => Device::ndarray(),
        }
    }
}

/// Makes the calling thread one of the threads of rayon's global pool (the one the kernels and
/// burn-flex run on), with as many threads in all as the machine has cores; call it first thing
/// in `main`. A parallel region started from a thread outside the pool hands its work to a pool
/// thread and sleeps until it is done, a wake-up each way, and a forward starts several per
/// layer; from a pool thread it is a join. Returns whether it took effect (`false` once the
/// pool has been built).
pub fn join_thread_pool() -> bool {
    rayon::ThreadPoolBuilder::new()
        .use_current_thread()
        .build_global()
        .is_ok()
}

/// Writes `bytes` to `path` whole or not at all (`tvcache_fs`), the error naming the file.
pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    tvcache_fs::atomic_write(path, bytes).map_err(|source| ModelError::Io {
        path: path.to_owned(),
        source,
    })
}
