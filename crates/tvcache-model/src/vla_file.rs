//! A policy on disk: `config.json` (the backbone, loadable by transformers), `vla.json`,
//! `tokenizer.json` and `model.safetensors`.

use std::path::Path;

use burn::module::Param;
use burn::nn::{Embedding, Linear};
use burn::tensor::{Device, Tensor};
use serde::Serialize;

use crate::ModelError;
use crate::nn::linear_from;
use crate::planned::host;
use crate::tokenizer::Tokenizer;
use crate::vla::Vla;
use crate::vla_config::{VlaConfig, VlaFile};
use crate::weights::{
    NamedTensor, TensorFile, llama_tensors, load_llama_tensors, read_hf_config, write_safetensors,
};

impl Vla {
    /// Saves `config.json` (the backbone, loadable by transformers), `vla.json`,
    /// `tokenizer.json` and `model.safetensors` into `dir`, each file atomically.
    pub fn save(&self, dir: &Path) -> Result<(), ModelError> {
        std::fs::create_dir_all(dir).map_err(|source| ModelError::Io {
            path: dir.to_owned(),
            source,
        })?;
        write_json(&dir.join("config.json"), &self.backbone.config().to_hf())?;
        write_json(&dir.join("vla.json"), &self.config.to_file())?;
        write_json(&dir.join("tokenizer.json"), &self.tokenizer)?;
        let mut tensors = llama_tensors(&self.backbone, "model.")?;
        tensors.extend(self.wrapper_tensors()?);
        write_safetensors(&dir.join("model.safetensors"), &tensors, None)
    }

    fn wrapper_tensors(&self) -> Result<Vec<NamedTensor>, ModelError> {
        fn named<const D: usize>(name: &str, t: Tensor<D>) -> Result<NamedTensor, ModelError> {
            let dims = t.dims().to_vec();
            Ok((name.to_owned(), host(t, "wrapper weights")?, dims))
        }
        let mut out = vec![
            named("vla.patch_embed.weight", self.patch_embed.weight.val())?,
            named("vla.visual_pos", self.visual_pos.val())?,
            named("vla.word_embed", self.word_embed.weight.val())?,
            named("vla.bos", self.bos.val())?,
            named("vla.action_queries", self.action_queries.val())?,
            named("vla.action_head.weight", self.action_head.weight.val())?,
        ];
        let biases = [
            ("vla.patch_embed.bias", &self.patch_embed),
            ("vla.action_head.bias", &self.action_head),
        ];
        for (name, l) in biases {
            if let Some(b) = &l.bias {
                out.push(named(name, b.val())?);
            }
        }
        let optional = [
            ("vla.proprio_proj", &self.proprio_proj),
            ("vla.aux_head", &self.aux_head),
        ];
        for (name, layer) in optional {
            if let Some(p) = layer {
                out.push(named(&format!("{name}.weight"), p.weight.val())?);
                if let Some(b) = &p.bias {
                    out.push(named(&format!("{name}.bias"), b.val())?);
                }
            }
        }
        Ok(out)
    }

    /// Loads a policy saved by [`Vla::save`].
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let backbone_cfg = read_hf_config(dir)?;
        let vla_path = dir.join("vla.json");
        let text = std::fs::read_to_string(&vla_path).map_err(|source| ModelError::Io {
            path: vla_path.clone(),
            source,
        })?;
        let file: VlaFile = serde_json::from_str(&text).map_err(|source| ModelError::Json {
            path: vla_path.clone(),
            source,
        })?;
        let config = VlaConfig::from_file(&file, &vla_path.display().to_string())?;
        let tokenizer = Tokenizer::load(&dir.join("tokenizer.json"))?;
        let tf = TensorFile::open(&dir.join("model.safetensors"))?;
        let backbone = load_llama_tensors(&tf, "model.", backbone_cfg, device)?;
        let d = backbone_cfg.hidden;
        let pv = config.grid.patch_values();
        let n = config.grid.num_tokens();
        let linear = |name: &str, d_in: usize, d_out: usize| -> Result<Linear, ModelError> {
            let w = tf.tensor(&format!("{name}.weight"), [d_in, d_out], device)?;
            let b = tf.tensor(&format!("{name}.bias"), [d_out], device)?;
            Ok(linear_from(w, Some(b)))
        };
        Ok(Vla {
            patch_embed: linear("vla.patch_embed", pv, d)?,
            visual_pos: Param::from_tensor(tf.tensor("vla.visual_pos", [n, d], device)?),
            word_embed: Embedding {
                weight: Param::from_tensor(tf.tensor(
                    "vla.word_embed",
                    [tokenizer.len(), d],
                    device,
                )?),
            },
            bos: Param::from_tensor(tf.tensor("vla.bos", [1, d], device)?),
            proprio_proj: if config.proprio_dim > 0 {
                Some(linear("vla.proprio_proj", config.proprio_dim, d)?)
            } else {
                None
            },
            action_queries: Param::from_tensor(tf.tensor(
                "vla.action_queries",
                [config.chunk, d],
                device,
            )?),
            action_head: linear("vla.action_head", d, config.action_dim)?,
            aux_head: if config.aux_dim > 0 {
                Some(linear("vla.aux_head", d, config.aux_dim)?)
            } else {
                None
            },
            backbone,
            config,
            tokenizer,
        })
    }
}

/// Writes `value` as pretty JSON with a final newline, atomically.
fn write_json(path: &Path, value: &impl Serialize) -> Result<(), ModelError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| ModelError::Json {
        path: path.to_owned(),
        source,
    })?;
    crate::write_file(path, (text + "\n").as_bytes())
}
