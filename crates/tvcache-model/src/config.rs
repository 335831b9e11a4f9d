//! The backbone configuration in two layers: [`HfLlamaConfig`] mirrors Hugging Face's
//! `config.json` as written by `save_pretrained`, and [`LlamaConfig::from_hf`] validates it into
//! the runtime [`LlamaConfig`].

use serde::{Deserialize, Serialize};

use crate::ModelError;

/// `config.json` of a Hugging Face LLaMA checkpoint, field for field (unknown fields ignored).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct HfLlamaConfig {
    /// Model width `d`.
    pub hidden_size: usize,
    /// MLP width `m`.
    pub intermediate_size: usize,
    /// Number of decoder layers `N_L`.
    pub num_hidden_layers: usize,
    /// Query heads `N_H`.
    pub num_attention_heads: usize,
    /// Key/value heads (grouped-query attention); HF's default is `num_attention_heads`.
    #[serde(default)]
    pub num_key_value_heads: Option<usize>,
    /// Per-head width; HF's default is `hidden_size / num_attention_heads`.
    #[serde(default)]
    pub head_dim: Option<usize>,
    /// RMSNorm epsilon; HF's LLaMA default is 1e-6.
    #[serde(default = "default_rms_eps")]
    pub rms_norm_eps: f64,
    /// Older transformers write the RoPE base here (default 10 000).
    #[serde(default)]
    pub rope_theta: Option<f64>,
    /// Newer transformers write `{rope_theta, rope_type}` here instead.
    #[serde(default)]
    pub rope_parameters: Option<HfRopeParameters>,
    /// Older transformers' RoPE scaling block; only `null` is supported.
    #[serde(default)]
    pub rope_scaling: Option<serde_json::Value>,
    /// Longest sequence the position tables are built for.
    #[serde(default = "default_max_positions")]
    pub max_position_embeddings: usize,
    /// Activation of the MLP; LLaMA uses `silu`.
    #[serde(default = "default_act")]
    pub hidden_act: String,
    /// Whether q/k/v/o projections carry a bias (HF default false).
    #[serde(default)]
    pub attention_bias: bool,
    /// Whether the MLP projections carry a bias (HF default false).
    #[serde(default)]
    pub mlp_bias: bool,
    /// Vocabulary of the checkpoint's own embedding (unused: the VLA embeds its own tokens).
    #[serde(default)]
    pub vocab_size: Option<usize>,
}

/// The `rope_parameters` block of newer `config.json` files.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct HfRopeParameters {
    /// RoPE base.
    pub rope_theta: f64,
    /// Only `default` (plain RoPE) is supported.
    #[serde(default = "default_rope_type")]
    pub rope_type: String,
}

fn default_rms_eps() -> f64 {
    1e-6
}
fn default_max_positions() -> usize {
    2048
}
fn default_act() -> String {
    "silu".to_owned()
}
fn default_rope_type() -> String {
    "default".to_owned()
}

/// The validated runtime configuration of the LLaMA backbone.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LlamaConfig {
    /// Model width `d`.
    pub hidden: usize,
    /// MLP width `m`.
    pub intermediate: usize,
    /// Decoder layers `N_L`.
    pub layers: usize,
    /// Query heads `N_H`.
    pub heads: usize,
    /// Key/value heads; divides `heads`.
    pub kv_heads: usize,
    /// Per-head width.
    pub head_dim: usize,
    /// RMSNorm epsilon.
    pub rms_eps: f64,
    /// RoPE base θ.
    pub rope_theta: f64,
    /// Longest supported sequence.
    pub max_positions: usize,
    /// Bias on q/k/v/o.
    pub attention_bias: bool,
    /// Bias on gate/up/down.
    pub mlp_bias: bool,
}

impl LlamaConfig {
    /// Validates a parsed `config.json`; `file` names it in errors.
    pub fn from_hf(hf: &HfLlamaConfig, file: &str) -> Result<Self, ModelError> {
        let bad = |field: &'static str, value: String, reason: &'static str| ModelError::Config {
            file: file.to_owned(),
            field,
            value,
            reason,
        };
        for (field, value) in [
            ("hidden_size", hf.hidden_size),
            ("intermediate_size", hf.intermediate_size),
            ("num_hidden_layers", hf.num_hidden_layers),
            ("num_attention_heads", hf.num_attention_heads),
            ("max_position_embeddings", hf.max_position_embeddings),
        ] {
            if value == 0 {
                return Err(bad(field, value.to_string(), "must be positive"));
            }
        }
        let heads = hf.num_attention_heads;
        let kv_heads = hf.num_key_value_heads.unwrap_or(heads);
        if kv_heads == 0 || !heads.is_multiple_of(kv_heads) {
            return Err(bad(
                "num_key_value_heads",
                kv_heads.to_string(),
                "must divide num_attention_heads",
            ));
        }
        let head_dim = match hf.head_dim {
            Some(h) => h,
            None if hf.hidden_size.is_multiple_of(heads) => hf.hidden_size / heads,
            None => {
                return Err(bad(
                    "hidden_size",
                    hf.hidden_size.to_string(),
                    "not divisible by num_attention_heads",
                ));
            }
        };
        if head_dim == 0 || !head_dim.is_multiple_of(2) {
            return Err(bad(
                "head_dim",
                head_dim.to_string(),
                "must be positive and even for rotary embeddings",
            ));
        }
        if head_dim > crate::kernels::MAX_HEAD_DIM {
            return Err(bad(
                "head_dim",
                head_dim.to_string(),
                "is above the attention kernel's largest head dimension, 256",
            ));
        }
        if hf.hidden_act != "silu" {
            return Err(bad(
                "hidden_act",
                format!("{:?}", hf.hidden_act),
                "only silu (LLaMA's SwiGLU) is supported",
            ));
        }
        if !(hf.rms_norm_eps.is_finite() && hf.rms_norm_eps > 0.0) {
            return Err(bad(
                "rms_norm_eps",
                hf.rms_norm_eps.to_string(),
                "must be a positive number",
            ));
        }
        if let Some(scaling) = hf.rope_scaling.as_ref().filter(|v| !v.is_null()) {
            return Err(bad(
                "rope_scaling",
                scaling.to_string(),
                "only plain RoPE (null) is supported",
            ));
        }
        let rope_theta = match (&hf.rope_parameters, hf.rope_theta) {
            (Some(p), _) => {
                if p.rope_type != "default" {
                    return Err(bad(
                        "rope_parameters.rope_type",
                        format!("{:?}", p.rope_type),
                        "only \"default\" is supported",
                    ));
                }
                p.rope_theta
            }
            (None, Some(theta)) => theta,
            // transformers' LlamaConfig default.
            (None, None) => 10_000.0,
        };
        if !(rope_theta.is_finite() && rope_theta > 1.0) {
            return Err(bad(
                "rope_theta",
                rope_theta.to_string(),
                "must be a number above 1",
            ));
        }
        Ok(LlamaConfig {
            hidden: hf.hidden_size,
            intermediate: hf.intermediate_size,
            layers: hf.num_hidden_layers,
            heads,
            kv_heads,
            head_dim,
            rms_eps: hf.rms_norm_eps,
            rope_theta,
            max_positions: hf.max_position_embeddings,
            attention_bias: hf.attention_bias,
            mlp_bias: hf.mlp_bias,
        })
    }

    /// The `config.json` that describes this configuration (new-style `rope_parameters`).
    pub fn to_hf(&self) -> HfLlamaConfig {
        HfLlamaConfig {
            hidden_size: self.hidden,
            intermediate_size: self.intermediate,
            num_hidden_layers: self.layers,
            num_attention_heads: self.heads,
            num_key_value_heads: Some(self.kv_heads),
            head_dim: Some(self.head_dim),
            rms_norm_eps: self.rms_eps,
            rope_theta: None,
            rope_parameters: Some(HfRopeParameters {
                rope_theta: self.rope_theta,
                rope_type: default_rope_type(),
            }),
            rope_scaling: None,
            max_position_embeddings: self.max_positions,
            hidden_act: default_act(),
            attention_bias: self.attention_bias,
            mlp_bias: self.mlp_bias,
            vocab_size: None,
        }
    }

    /// Query heads sharing one key/value head.
    pub fn group(&self) -> usize {
        self.heads / self.kv_heads
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(json: &str) -> Result<LlamaConfig, ModelError> {
        let hf: HfLlamaConfig = serde_json::from_str(json).expect("json");
        LlamaConfig::from_hf(&hf, "config.json")
    }

    const BASE: &str = r#""hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4"#;

    #[test]
    fn both_rope_forms() {
        let old = parse(&format!("{{{BASE}, \"rope_theta\": 500000.0}}")).unwrap();
        let new = parse(&format!("{{{BASE}, \"rope_parameters\": {{\"rope_theta\": 500000.0, \"rope_type\": \"default\"}}}}")).unwrap();
        assert_eq!(old, new);
        assert_eq!(old.rope_theta, 500000.0);
        assert_eq!((old.kv_heads, old.head_dim), (4, 16));
        assert_eq!(parse(&format!("{{{BASE}}}")).unwrap().rope_theta, 10_000.0);
    }

    #[test]
    fn errors_name_field_and_value() {
        let err = parse(&format!("{{{BASE}, \"num_key_value_heads\": 3}}"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("num_key_value_heads") && err.contains('3') && err.contains("config.json"),
            "{err}"
        );
        let err = parse(&format!("{{{BASE}, \"hidden_act\": \"gelu\"}}"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("hidden_act") && err.contains("gelu"), "{err}");
        let err = parse(&format!(
            "{{{BASE}, \"rope_parameters\": {{\"rope_theta\": 1e4, \"rope_type\": \"yarn\"}}}}"
        ))
        .unwrap_err()
        .to_string();
        assert!(err.contains("rope_type") && err.contains("yarn"), "{err}");
        let err = parse(&format!("{{{BASE}, \"head_dim\": 512}}"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("head_dim") && err.contains("512"), "{err}");
    }

    #[test]
    fn round_trips_through_hf() {
        let c = parse(&format!(
            "{{{BASE}, \"num_key_value_heads\": 2, \"rope_theta\": 1e4}}"
        ))
        .unwrap();
        assert_eq!(LlamaConfig::from_hf(&c.to_hf(), "x").unwrap(), c);
    }
}
