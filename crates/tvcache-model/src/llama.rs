//! The LLaMA backbone as Hugging Face defines it: RMSNorm, rotary embeddings in HF's half-split
//! layout, grouped-query attention and a SwiGLU MLP, with a final norm.
//!
//! This file holds the modules and the *plain* forward (every token, every layer, batched),
//! which training and the Hugging Face conformance test use. The plan-driven forward that
//! skips reused tokens lives in `planned.rs` and calls the same per-layer pieces.

use burn::module::Module;
use burn::nn::{Linear, RmsNorm};
use burn::tensor::activation::{silu, softmax};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::config::LlamaConfig;
use crate::init::Init;

/// Multi-head self-attention with grouped key/value heads.
#[derive(Module, Debug)]
pub(crate) struct Attention {
    /// `[d, N_H·hd]`.
    pub(crate) q_proj: Linear,
    /// `[d, N_KV·hd]`.
    pub(crate) k_proj: Linear,
    /// `[d, N_KV·hd]`.
    pub(crate) v_proj: Linear,
    /// `[N_H·hd, d]`.
    pub(crate) o_proj: Linear,
}

/// The SwiGLU MLP: `down(silu(gate(x)) ⊙ up(x))`.
#[derive(Module, Debug)]
pub(crate) struct Mlp {
    /// `[d, m]`.
    pub(crate) gate_proj: Linear,
    /// `[d, m]`.
    pub(crate) up_proj: Linear,
    /// `[m, d]`.
    pub(crate) down_proj: Linear,
}

/// One pre-norm decoder layer.
#[derive(Module, Debug)]
pub(crate) struct DecoderLayer {
    /// Norm before attention.
    pub(crate) input_layernorm: RmsNorm,
    /// Self-attention.
    pub(crate) self_attn: Attention,
    /// Norm before the MLP.
    pub(crate) post_attention_layernorm: RmsNorm,
    /// The MLP.
    pub(crate) mlp: Mlp,
}

/// Rotary tables for positions `0..max_positions`, HF layout: `cos/sin[p] = [f, f]` with
/// `f_i = p · θ^(−2i/hd)`, `i < hd/2`.
#[derive(Debug, Clone)]
pub(crate) struct Rope {
    cos: Tensor<2>,
    sin: Tensor<2>,
}

/// The backbone.
#[derive(Module, Debug)]
pub struct Llama {
    /// Decoder layers, shallow to deep.
    pub(crate) layers: Vec<DecoderLayer>,
    /// Final RMSNorm.
    pub(crate) norm: RmsNorm,
    #[module(skip)]
    config: LlamaConfig,
    #[module(skip)]
    rope: Rope,
}

impl Rope {
    /// Builds the tables in f32, as transformers does (`inv_freq` and `freqs` in float32).
    pub fn new(config: &LlamaConfig, device: &Device) -> Self {
        let hd = config.head_dim;
        let half = hd / 2;
        let inv: Vec<f32> = (0..half)
            .map(|i| 1.0 / (config.rope_theta as f32).powf((2 * i) as f32 / hd as f32))
            .collect();
        let n = config.max_positions;
        let (mut cos, mut sin) = (Vec::with_capacity(n * hd), Vec::with_capacity(n * hd));
        for p in 0..n {
            // HF concatenates the frequencies with themselves: [f, f].
            for _ in 0..2 {
                for &f in &inv {
                    let angle = p as f32 * f;
                    cos.push(angle.cos());
                    sin.push(angle.sin());
                }
            }
        }
        Rope {
            cos: Tensor::from_data(TensorData::new(cos, [n, hd]), device),
            sin: Tensor::from_data(TensorData::new(sin, [n, hd]), device),
        }
    }

    /// The `[1, n, 1, hd]` cos/sin rows for the given positions, ready to broadcast.
    pub fn tables(&self, positions: &Tensor<1, Int>) -> (Tensor<4>, Tensor<4>) {
        let n = positions.dims()[0];
        let hd = self.cos.dims()[1];
        let cos = self
            .cos
            .clone()
            .select(0, positions.clone())
            .reshape([1, n, 1, hd]);
        let sin = self
            .sin
            .clone()
            .select(0, positions.clone())
            .reshape([1, n, 1, hd]);
        (cos, sin)
    }
}

/// `x·cos + rotate_half(x)·sin`, `rotate_half([x₁, x₂]) = [−x₂, x₁]` (HF's `apply_rotary_pos_emb`).
///
/// # Shapes
/// - x: `[B, n, heads, hd]`; cos, sin: `[1, n, 1, hd]`
pub(crate) fn apply_rope(x: Tensor<4>, cos: &Tensor<4>, sin: &Tensor<4>) -> Tensor<4> {
    let hd = x.dims()[3];
    let half = hd / 2;
    let x1 = x.clone().narrow(3, 0, half);
    let x2 = x.clone().narrow(3, half, half);
    let rotated = Tensor::cat(vec![x2.neg(), x1], 3);
    x * cos.clone() + rotated * sin.clone()
}

/// The additive attention mask: query `q` may see key `k` when `pos_k ≤ pos_q`, and a query at
/// or after `bidirectional_from` sees every key (the action queries of OpenVLA-OFT's parallel
/// decoding attend to everything and to each other).
pub(crate) fn attention_mask(
    q_pos: &[usize],
    k_pos: &[usize],
    bidirectional_from: usize,
) -> Vec<f32> {
    let mut mask = Vec::with_capacity(q_pos.len() * k_pos.len());
    for &q in q_pos {
        let all = q >= bidirectional_from;
        mask.extend(k_pos.iter().map(|&k| {
            if all || k <= q {
                0.0
            } else {
                f32::NEG_INFINITY
            }
        }));
    }
    mask
}

/// A position list as an index tensor.
pub(crate) fn index_tensor(indices: &[usize], device: &Device) -> Tensor<1, Int> {
    let data: Vec<i64> = indices.iter().map(|&i| i as i64).collect();
    Tensor::from_data(TensorData::new(data, [indices.len()]), device)
}

impl Attention {
    /// Projects `x` to rotated queries `[B, n, N_H, hd]` and keys/values `[B, N_KV, n, hd]`.
    pub fn qkv(
        &self,
        x: Tensor<3>,
        cfg: &LlamaConfig,
        cos: &Tensor<4>,
        sin: &Tensor<4>,
    ) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let [b, n, _] = x.dims();
        let q = self
            .q_proj
            .forward(x.clone())
            .reshape([b, n, cfg.heads, cfg.head_dim]);
        let k = self
            .k_proj
            .forward(x.clone())
            .reshape([b, n, cfg.kv_heads, cfg.head_dim]);
        let v = self
            .v_proj
            .forward(x)
            .reshape([b, n, cfg.kv_heads, cfg.head_dim]);
        let q = apply_rope(q, cos, sin);
        // [B, n, N_KV, hd] → [B, N_KV, n, hd]: the layout the cache stores.
        let k = apply_rope(k, cos, sin).swap_dims(1, 2);
        let v = v.swap_dims(1, 2);
        (q, k, v)
    }

    /// Scaled dot-product attention of `q` over `k`/`v` under an additive `mask`, grouping the
    /// query heads per key/value head so keys are never repeated. Returns the output before
    /// `o_proj` and the attention probabilities.
    ///
    /// # Shapes
    /// - q: `[B, n_q, N_H, hd]`; k, v: `[B, N_KV, n_k, hd]`; mask: `[n_q, n_k]`
    /// - returns `[B, n_q, N_H·hd]` and probabilities `[B, N_H, n_q, n_k]`
    pub fn attend(
        q: Tensor<4>,
        k: Tensor<4>,
        v: Tensor<4>,
        mask: Tensor<2>,
        cfg: &LlamaConfig,
    ) -> (Tensor<3>, Tensor<4>) {
        let [b, n_q, _, hd] = q.dims();
        let n_k = k.dims()[2];
        let (kv, g) = (cfg.kv_heads, cfg.group());
        // [B, n_q, N_H, hd] → [B, n_q, N_KV, G, hd] → [B, N_KV, G, n_q, hd] → [B, N_KV, G·n_q, hd]
        let q = q
            .reshape([b, n_q, kv, g, hd])
            .permute([0, 2, 3, 1, 4])
            .reshape([b, kv, g * n_q, hd]);
        let scale = 1.0 / (hd as f64).sqrt();
        // [B, N_KV, G·n_q, n_k] → [B, N_KV, G, n_q, n_k]
        let scores = q
            .matmul(k.swap_dims(2, 3))
            .mul_scalar(scale)
            .reshape([b, kv, g, n_q, n_k]);
        let scores = scores + mask.reshape([1, 1, 1, n_q, n_k]);
        let probs = softmax(scores, 4);
        // [B, N_KV, G·n_q, hd] → [B, N_KV, G, n_q, hd] → [B, n_q, N_KV, G, hd] → [B, n_q, N_H·hd]
        let out = probs
            .clone()
            .reshape([b, kv, g * n_q, n_k])
            .matmul(v)
            .reshape([b, kv, g, n_q, hd])
            .permute([0, 3, 1, 2, 4])
            .reshape([b, n_q, kv * g * hd]);
        (out, probs.reshape([b, kv * g, n_q, n_k]))
    }
}

impl Mlp {
    /// `down(silu(gate(x)) ⊙ up(x))`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let gate = silu(self.gate_proj.forward(x.clone()));
        self.down_proj.forward(gate * self.up_proj.forward(x))
    }
}

impl Llama {
    /// A backbone with deterministic pseudo-random weights (see [`Init`]).
    pub fn random(config: LlamaConfig, init: &mut Init, device: &Device) -> Self {
        let d = config.hidden;
        let qd = config.heads * config.head_dim;
        let kvd = config.kv_heads * config.head_dim;
        let layers = (0..config.layers)
            .map(|_| DecoderLayer {
                input_layernorm: init.norm(d, config.rms_eps, device),
                self_attn: Attention {
                    q_proj: init.linear(d, qd, config.attention_bias, device),
                    k_proj: init.linear(d, kvd, config.attention_bias, device),
                    v_proj: init.linear(d, kvd, config.attention_bias, device),
                    o_proj: init.linear(qd, d, config.attention_bias, device),
                },
                post_attention_layernorm: init.norm(d, config.rms_eps, device),
                mlp: Mlp {
                    gate_proj: init.linear(d, config.intermediate, config.mlp_bias, device),
                    up_proj: init.linear(d, config.intermediate, config.mlp_bias, device),
                    down_proj: init.linear(config.intermediate, d, config.mlp_bias, device),
                },
            })
            .collect();
        Self::from_parts(config, layers, init.norm(d, config.rms_eps, device), device)
    }

    /// Assembles a backbone from loaded layers (the checkpoint loaders use this).
    pub(crate) fn from_parts(
        config: LlamaConfig,
        layers: Vec<DecoderLayer>,
        norm: RmsNorm,
        device: &Device,
    ) -> Self {
        Llama {
            layers,
            norm,
            config,
            rope: Rope::new(&config, device),
        }
    }

    /// The runtime configuration.
    pub fn config(&self) -> &LlamaConfig {
        &self.config
    }

    /// The rotary tables.
    pub(crate) fn rope(&self) -> &Rope {
        &self.rope
    }

    /// The plain forward: every token at every layer, positions `0..n`, queries at or after
    /// `bidirectional_from` seeing every key. Returns the final-norm hidden states.
    ///
    /// # Shapes
    /// - embeds: `[B, n, d]` → `[B, n, d]`
    pub fn forward_plain(&self, embeds: Tensor<3>, bidirectional_from: usize) -> Tensor<3> {
        let positions: Vec<usize> = (0..embeds.dims()[1]).collect();
        self.forward_plain_at(embeds, &positions, bidirectional_from)
    }

    /// [`Llama::forward_plain`] with explicit, ascending sequence `positions` (a sequence with
    /// tokens removed keeps the positions of those that remain).
    ///
    /// # Shapes
    /// - embeds: `[B, n, d]`, positions: `n` → `[B, n, d]`
    pub fn forward_plain_at(
        &self,
        embeds: Tensor<3>,
        positions: &[usize],
        bidirectional_from: usize,
    ) -> Tensor<3> {
        let n = positions.len();
        let device = embeds.device();
        let pos = index_tensor(positions, &device);
        let (cos, sin) = self.rope.tables(&pos);
        let mask = attention_mask(positions, positions, bidirectional_from);
        let mask = Tensor::<2>::from_data(TensorData::new(mask, [n, n]), &device);
        let mut h = embeds;
        for layer in &self.layers {
            let x = layer.input_layernorm.forward(h.clone());
            let (q, k, v) = layer.self_attn.qkv(x, &self.config, &cos, &sin);
            let (attn, _) = Attention::attend(q, k, v, mask.clone(), &self.config);
            h = h + layer.self_attn.o_proj.forward(attn);
            let x = layer.post_attention_layernorm.forward(h.clone());
            h = h + layer.mlp.forward(x);
        }
        self.norm.forward(h)
    }
}
