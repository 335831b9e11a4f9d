//! Loading and saving backbone weights as safetensors under Hugging Face's LLaMA names.
//!
//! Both `LlamaModel` names (`layers.0.self_attn.q_proj.weight`) and `LlamaForCausalLM` names
//! (`model.layers.0…`) load; the prefix is detected from the file. HF stores a linear weight as
//! `[out, in]`; burn's [`Linear`](burn::nn::Linear) holds `[in, out]`, so weights are transposed
//! on the host while loading and back while saving. f16 and bf16 tensors are widened to f32.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use safetensors::{Dtype, SafeTensors};

use crate::ModelError;
use crate::config::{HfLlamaConfig, LlamaConfig};
use crate::llama::{Attention, DecoderLayer, Llama, Mlp};
use crate::nn::{linear_from, norm_from};
use crate::planned::host;

/// A safetensors file read into memory.
#[derive(Debug)]
pub struct TensorFile {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl TensorFile {
    /// Reads `path`.
    pub fn open(path: &Path) -> Result<Self, ModelError> {
        let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
            path: path.to_owned(),
            source,
        })?;
        let file = TensorFile {
            path: path.to_owned(),
            bytes,
        };
        file.parse()?;
        Ok(file)
    }

    fn parse(&self) -> Result<SafeTensors<'_>, ModelError> {
        SafeTensors::deserialize(&self.bytes).map_err(|e| ModelError::Tensor {
            path: self.path.clone(),
            name: "<header>".to_owned(),
            reason: e.to_string(),
        })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether a tensor of this name exists.
    pub fn contains(&self, name: &str) -> bool {
        self.parse()
            .map(|st| st.tensor(name).is_ok())
            .unwrap_or(false)
    }

    /// Tensor `name` as f32 values, checked against `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, ModelError> {
        let bad = |reason: String| ModelError::Tensor {
            path: self.path.clone(),
            name: name.to_owned(),
            reason,
        };
        let st = self.parse()?;
        let view = st.tensor(name).map_err(|_| bad("missing".to_owned()))?;
        if view.shape() != shape {
            return Err(bad(format!(
                "shape {:?}, expected {:?}",
                view.shape(),
                shape
            )));
        }
        let data = view.data();
        let values: Vec<f32> = match view.dtype() {
            Dtype::F32 => data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            Dtype::F16 => data
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            Dtype::BF16 => data
                .chunks_exact(2)
                .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            other => {
                return Err(bad(format!(
                    "dtype {other:?} is not supported (f32, f16, bf16)"
                )));
            }
        };
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "value {} at flat index {i} is not finite",
                values[i]
            )));
        }
        Ok(values)
    }

    /// Tensor `name` as a burn tensor of `shape`.
    pub fn tensor<const D: usize>(
        &self,
        name: &str,
        shape: [usize; D],
        device: &Device,
    ) -> Result<Tensor<D>, ModelError> {
        let values = self.get(name, &shape)?;
        Ok(Tensor::from_data(TensorData::new(values, shape), device))
    }

    /// An HF `[out, in]` linear weight as burn's `[in, out]`.
    pub fn linear_weight(
        &self,
        name: &str,
        d_in: usize,
        d_out: usize,
        device: &Device,
    ) -> Result<Tensor<2>, ModelError> {
        let w = self.get(name, &[d_out, d_in])?;
        let mut t = vec![0.0f32; w.len()];
        for o in 0..d_out {
            for i in 0..d_in {
                t[i * d_out + o] = w[o * d_in + i];
            }
        }
        Ok(Tensor::from_data(TensorData::new(t, [d_in, d_out]), device))
    }
}

/// Reads and validates `config.json` of a Hugging Face checkpoint directory.
pub fn read_hf_config(dir: &Path) -> Result<LlamaConfig, ModelError> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(|source| ModelError::Io {
        path: path.clone(),
        source,
    })?;
    let hf: HfLlamaConfig = serde_json::from_str(&text).map_err(|source| ModelError::Json {
        path: path.clone(),
        source,
    })?;
    LlamaConfig::from_hf(&hf, &path.display().to_string())
}

/// Loads a backbone from a directory written by transformers' `save_pretrained`
/// (`config.json` + `model.safetensors`).
pub fn load_hf_llama(dir: &Path, device: &Device) -> Result<Llama, ModelError> {
    let config = read_hf_config(dir)?;
    let file = TensorFile::open(&dir.join("model.safetensors"))?;
    let prefix = if file.contains("model.norm.weight") {
        "model."
    } else {
        ""
    };
    load_llama_tensors(&file, prefix, config, device)
}

/// Builds the backbone from `file`, whose tensor names start with `prefix`.
pub fn load_llama_tensors(
    file: &TensorFile,
    prefix: &str,
    cfg: LlamaConfig,
    device: &Device,
) -> Result<Llama, ModelError> {
    let d = cfg.hidden;
    let qd = cfg.heads * cfg.head_dim;
    let kvd = cfg.kv_heads * cfg.head_dim;
    let linear = |name: String,
                  d_in: usize,
                  d_out: usize,
                  bias: bool|
     -> Result<burn::nn::Linear, ModelError> {
        let w = file.linear_weight(&format!("{name}.weight"), d_in, d_out, device)?;
        let b = if bias {
            Some(file.tensor(&format!("{name}.bias"), [d_out], device)?)
        } else {
            None
        };
        Ok(linear_from(w, b))
    };
    let norm = |name: String| -> Result<burn::nn::RmsNorm, ModelError> {
        Ok(norm_from(
            file.tensor(&format!("{name}.weight"), [d], device)?,
            cfg.rms_eps,
        ))
    };
    let mut layers = Vec::with_capacity(cfg.layers);
    for i in 0..cfg.layers {
        let p = format!("{prefix}layers.{i}");
        let ab = cfg.attention_bias;
        let mb = cfg.mlp_bias;
        layers.push(DecoderLayer {
            input_layernorm: norm(format!("{p}.input_layernorm"))?,
            self_attn: Attention {
                q_proj: linear(format!("{p}.self_attn.q_proj"), d, qd, ab)?,
                k_proj: linear(format!("{p}.self_attn.k_proj"), d, kvd, ab)?,
                v_proj: linear(format!("{p}.self_attn.v_proj"), d, kvd, ab)?,
                o_proj: linear(format!("{p}.self_attn.o_proj"), qd, d, ab)?,
            },
            post_attention_layernorm: norm(format!("{p}.post_attention_layernorm"))?,
            mlp: Mlp {
                gate_proj: linear(format!("{p}.mlp.gate_proj"), d, cfg.intermediate, mb)?,
                up_proj: linear(format!("{p}.mlp.up_proj"), d, cfg.intermediate, mb)?,
                down_proj: linear(format!("{p}.mlp.down_proj"), cfg.intermediate, d, mb)?,
            },
        });
    }
    Ok(Llama::from_parts(
        cfg,
        layers,
        norm(format!("{prefix}norm"))?,
        device,
    ))
}

/// A named host tensor ready to be written: values in row-major order and the shape.
pub type NamedTensor = (String, Vec<f32>, Vec<usize>);

/// The backbone's tensors under HF `LlamaModel` names with `prefix`, linear weights `[out, in]`.
pub fn llama_tensors(llama: &Llama, prefix: &str) -> Result<Vec<NamedTensor>, ModelError> {
    let values = |t| host(t, "backbone weights");
    let mut out = Vec::new();
    let mut linear = |name: String, l: &burn::nn::Linear| -> Result<(), ModelError> {
        let w = l.weight.val();
        let [d_in, d_out] = w.dims();
        out.push((
            format!("{name}.weight"),
            host(w.transpose(), "backbone weights")?,
            vec![d_out, d_in],
        ));
        if let Some(b) = &l.bias {
            out.push((format!("{name}.bias"), values(b.val())?, vec![d_out]));
        }
        Ok(())
    };
    for (i, layer) in llama.layers.iter().enumerate() {
        let p = format!("{prefix}layers.{i}");
        linear(format!("{p}.self_attn.q_proj"), &layer.self_attn.q_proj)?;
        linear(format!("{p}.self_attn.k_proj"), &layer.self_attn.k_proj)?;
        linear(format!("{p}.self_attn.v_proj"), &layer.self_attn.v_proj)?;
        linear(format!("{p}.self_attn.o_proj"), &layer.self_attn.o_proj)?;
        linear(format!("{p}.mlp.gate_proj"), &layer.mlp.gate_proj)?;
        linear(format!("{p}.mlp.up_proj"), &layer.mlp.up_proj)?;
        linear(format!("{p}.mlp.down_proj"), &layer.mlp.down_proj)?;
    }
    let d = llama.config().hidden;
    for (i, layer) in llama.layers.iter().enumerate() {
        let p = format!("{prefix}layers.{i}");
        out.push((
            format!("{p}.input_layernorm.weight"),
            values(layer.input_layernorm.gamma.val())?,
            vec![d],
        ));
        out.push((
            format!("{p}.post_attention_layernorm.weight"),
            values(layer.post_attention_layernorm.gamma.val())?,
            vec![d],
        ));
    }
    out.push((
        format!("{prefix}norm.weight"),
        values(llama.norm.gamma.val())?,
        vec![d],
    ));
    Ok(out)
}

/// Writes named f32 tensors to a safetensors file, atomically (temporary file, then rename).
pub fn write_safetensors(
    path: &Path,
    tensors: &[NamedTensor],
    metadata: Option<HashMap<String, String>>,
) -> Result<(), ModelError> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, v, _)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, _, shape), b)| {
            safetensors::tensor::TensorView::new(Dtype::F32, shape.clone(), b)
                .map(|view| (name.clone(), view))
                .map_err(|e| ModelError::Tensor {
                    path: path.to_owned(),
                    name: name.clone(),
                    reason: e.to_string(),
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let data = safetensors::serialize(views, metadata).map_err(|e| ModelError::Tensor {
        path: path.to_owned(),
        name: "<file>".to_owned(),
        reason: e.to_string(),
    })?;
    crate::write_file(path, &data)
}
