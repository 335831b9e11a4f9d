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
//!   action chunks (OpenVLA-OFT's), over [`Vla::embed_batch`] / [`Vla::predict_batch`].
//! - [`flops`]: exact matmul FLOPs of what ran, beside the papers' convention.
//!
//! Only this crate knows burn. The backend is burn-flex on the CPU by default; the deprecated
//! burn-ndarray backend is available behind the `ndarray` feature ([`Backend`]).
#![deny(missing_docs)]

mod config;
mod error;
pub mod flops;
mod init;
mod llama;
mod planned;
mod tokenizer;
mod train;
mod vla;
mod weights;

pub use burn::tensor::{Device, Tensor, TensorData};
pub use config::{HfLlamaConfig, HfRopeParameters, LlamaConfig};
pub use error::ModelError;
pub use init::Init;
pub use llama::{
    Attention, DecoderLayer, Llama, Mlp, Rope, apply_rope, attention_mask, index_tensor,
};
pub use planned::{
    CaptureRequest, KvCache, KvStorage, LayerAttention, NoProbe, PlannedOutput, Probe,
    full_attention_entropy,
};
pub use tokenizer::{PROMPT_TEMPLATE, Tokenizer, prompt, split_words};
pub use train::{Batch, OptimSettings, Trainer, l1_loss, learning_rate};
pub use vla::{Observation, Prepare, StepOutput, Vla, VlaConfig, VlaFile, patchify};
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

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename, so a
/// reader never sees a half-written file.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    let io = |source| ModelError::Io {
        path: path.to_owned(),
        source,
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
