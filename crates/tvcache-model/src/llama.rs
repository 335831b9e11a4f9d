//! The LLaMA backbone as Hugging Face defines it: RMSNorm, rotary embeddings in HF's half-split
//! layout, grouped-query attention and a SwiGLU MLP, with a final norm.
//!
//! This file holds the modules and the *plain* forward (every token, every layer, batched),
//! which training and the Hugging Face conformance test use. The plan-driven forward that
//! skips reused tokens lives in `planned.rs` and calls the same per-layer pieces.

use burn::module::Module;
use burn::nn::{Linear, RmsNorm};
use burn::tensor::activation::{silu, softmax};
use std::cell::OnceCell;
use std::sync::Arc;

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use crate::config::LlamaConfig;
use crate::grad::Rotary;
use crate::host::{HostCache, HostModel};
use crate::init::Init;
use crate::kernels;
use crate::train_ops::{self, AttentionSpec};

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
    /// The same tables on the host, `[max_positions, hd]` row-major, for `host.rs`.
    host_cos: Vec<f32>,
    host_sin: Vec<f32>,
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
    /// The weights packed for the host forward (`host.rs`), made on first use off autodiff.
    #[module(skip)]
    host: HostCache,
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
            cos: Tensor::from_data(TensorData::new(cos.clone(), [n, hd]), device),
            sin: Tensor::from_data(TensorData::new(sin.clone(), [n, hd]), device),
            host_cos: cos,
            host_sin: sin,
        }
    }

    /// The cos and sin tables on the host, `[max_positions, hd]` row-major.
    pub(crate) fn host_tables(&self) -> (Vec<f32>, Vec<f32>) {
        (self.host_cos.clone(), self.host_sin.clone())
    }

    /// The host tables' rows at `positions`, for training's attention (`train_ops.rs`).
    pub(crate) fn rows(&self, positions: &[usize]) -> Rotary {
        let hd = self.cos.dims()[1];
        let rows = |table: &[f32]| -> Arc<[f32]> {
            positions
                .iter()
                .flat_map(|&p| table[p * hd..(p + 1) * hd].iter().copied())
                .collect()
        };
        Rotary {
            cos: rows(&self.host_cos),
            sin: rows(&self.host_sin),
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

/// The attention mask, `true` where query `q` may *not* see key `k`: a query sees a key when
/// `pos_k ≤ pos_q`, and a query at or after `bidirectional_from` sees every key (the action
/// queries of OpenVLA-OFT's parallel decoding attend to everything and to each other).
pub(crate) fn attention_mask(
    q_pos: &[usize],
    k_pos: &[usize],
    bidirectional_from: usize,
) -> Vec<bool> {
    let mut mask = Vec::with_capacity(q_pos.len() * k_pos.len());
    for &q in q_pos {
        let all = q >= bidirectional_from;
        mask.extend(k_pos.iter().map(|&k| !(all || k <= q)));
    }
    mask
}

/// A layer's attention mask ([`attention_mask`]) on the host, for the inference kernels, and,
/// made when first asked for, as a `[1, 1, n_q, n_k]` tensor that broadcasts over batch and
/// heads, for burn's ops (autodiff).
#[derive(Debug, Clone)]
pub(crate) struct Mask {
    pub(crate) host: Vec<bool>,
    shape: [usize; 4],
    device: Device,
    /// Made on first use: only burn's ops (autodiff, the tests) read it.
    tensor: OnceCell<Tensor<4, Bool>>,
}

impl Mask {
    pub(crate) fn new(
        q_pos: &[usize],
        k_pos: &[usize],
        bidirectional_from: usize,
        device: &Device,
    ) -> Self {
        Mask {
            host: attention_mask(q_pos, k_pos, bidirectional_from),
            shape: [1, 1, q_pos.len(), k_pos.len()],
            device: device.clone(),
            tensor: OnceCell::new(),
        }
    }

    /// The `[1, 1, n_q, n_k]` tensor.
    pub(crate) fn tensor(&self) -> &Tensor<4, Bool> {
        self.tensor.get_or_init(|| {
            Tensor::from_data(TensorData::new(self.host.clone(), self.shape), &self.device)
        })
    }
}

/// A position list as an index tensor.
pub(crate) fn index_tensor(indices: &[usize], device: &Device) -> Tensor<1, Int> {
    let data: Vec<i64> = indices.iter().map(|&i| i as i64).collect();
    Tensor::from_data(TensorData::new(data, [indices.len()]), device)
}

impl Attention {
    /// The output projection `o_proj(attn)`.
    ///
    /// # Shapes
    /// - attn: `[B, n, N_H·hd]` → `[B, n, d]`
    pub fn output(&self, attn: Tensor<3>) -> Tensor<3> {
        self.o_proj.forward(attn)
    }

    /// Projects `x` to queries `[B, n, N_H, hd]` and keys and values `[B, n, N_KV, hd]`,
    /// before RoPE.
    pub fn project(&self, x: Tensor<3>, cfg: &LlamaConfig) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let [b, n, _] = x.dims();
        let q = self.q_proj.forward(x.clone());
        let k = self.k_proj.forward(x.clone());
        let v = self.v_proj.forward(x);
        (
            q.reshape([b, n, cfg.heads, cfg.head_dim]),
            k.reshape([b, n, cfg.kv_heads, cfg.head_dim]),
            v.reshape([b, n, cfg.kv_heads, cfg.head_dim]),
        )
    }

    /// Projects `x` to rotated queries `[B, n, N_H, hd]` and keys/values `[B, N_KV, n, hd]`.
    pub fn qkv(
        &self,
        x: Tensor<3>,
        cfg: &LlamaConfig,
        cos: &Tensor<4>,
        sin: &Tensor<4>,
    ) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let (q, k, v) = self.project(x, cfg);
        let q = apply_rope(q, cos, sin);
        // [B, n, N_KV, hd] → [B, N_KV, n, hd]: the layout the cache stores.
        let k = apply_rope(k, cos, sin).swap_dims(1, 2);
        let v = v.swap_dims(1, 2);
        (q, k, v)
    }

    /// [`Attention::attend`] as separate differentiable ops, grouping the query heads per
    /// key/value head so keys are never repeated.
    ///
    /// # Shapes
    /// - q: `[B, n_q, N_H, hd]`; k, v: `[B, N_KV, n_k, hd]`; mask: `[1, 1, n_q, n_k]`
    /// - returns `[B, n_q, N_H·hd]`
    pub fn attend_explicit(
        q: Tensor<4>,
        k: Tensor<4>,
        v: Tensor<4>,
        mask: &Tensor<4, Bool>,
        cfg: &LlamaConfig,
    ) -> Tensor<3> {
        let probs = Self::probabilities(q, &k, mask, cfg);
        Self::attend_probabilities(probs, v, cfg)
    }

    /// The attention output from its probabilities: `probs · v` per head, heads concatenated.
    ///
    /// # Shapes
    /// - probs: `[B, N_H, n_q, n_k]`; v: `[B, N_KV, n_k, hd]`
    /// - returns `[B, n_q, N_H·hd]`
    pub fn attend_probabilities(probs: Tensor<4>, v: Tensor<4>, cfg: &LlamaConfig) -> Tensor<3> {
        let [b, _, n_q, n_k] = probs.dims();
        let hd = v.dims()[3];
        let (kv, g) = (cfg.kv_heads, cfg.group());
        // [B, N_H, n_q, n_k] → [B, N_KV, G·n_q, n_k] → [B, N_KV, G·n_q, hd]
        //   → [B, N_KV, G, n_q, hd] → [B, n_q, N_KV, G, hd] → [B, n_q, N_H·hd]
        probs
            .reshape([b, kv, g * n_q, n_k])
            .matmul(v)
            .reshape([b, kv, g, n_q, hd])
            .permute([0, 3, 1, 2, 4])
            .reshape([b, n_q, kv * g * hd])
    }

    /// The attention probabilities `softmax(q·kᵀ/√hd + mask)` of the queries `q` (any subset of
    /// a layer's query rows, with the matching rows of its mask), grouping the query heads per
    /// key/value head.
    ///
    /// # Shapes
    /// - q: `[B, n_q, N_H, hd]`; k: `[B, N_KV, n_k, hd]`; mask: `[1, 1, n_q, n_k]`
    /// - returns `[B, N_H, n_q, n_k]`
    pub fn probabilities(
        q: Tensor<4>,
        k: &Tensor<4>,
        mask: &Tensor<4, Bool>,
        cfg: &LlamaConfig,
    ) -> Tensor<4> {
        let [b, n_q, _, hd] = q.dims();
        let n_k = k.dims()[2];
        let (kv, g) = (cfg.kv_heads, cfg.group());
        // [B, n_q, N_H, hd] → [B, n_q, N_KV, G, hd] → [B, N_KV, G, n_q, hd] → [B, N_KV, G·n_q, hd]
        let q = q
            .reshape([b, n_q, kv, g, hd])
            .permute([0, 2, 3, 1, 4])
            .reshape([b, kv, g * n_q, hd]);
        let scale = 1.0 / (hd as f64).sqrt();
        // [B, N_KV, G·n_q, n_k] → [B, N_H, n_q, n_k]
        let scores = q
            .matmul(k.clone().swap_dims(2, 3))
            .mul_scalar(scale)
            .reshape([b, kv * g, n_q, n_k])
            .mask_fill(mask.clone(), f32::NEG_INFINITY);
        softmax(scores, 3)
    }
}

impl Mlp {
    /// `down(silu(gate(x)) ⊙ up(x))`, the gate as burn's ops (the tests' reference).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let gate = self.gate_proj.forward(x.clone());
        self.down_proj.forward(silu(gate) * self.up_proj.forward(x))
    }

    /// [`Mlp::forward`] with the gate one host operation (`train_ops.rs`): what training runs.
    pub(crate) fn forward_host(&self, x: Tensor<3>) -> Tensor<3> {
        let gate = self.gate_proj.forward(x.clone());
        self.down_proj
            .forward(train_ops::swiglu(gate, self.up_proj.forward(x)))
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
            host: HostCache::default(),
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

    /// The weights of the host forward, packed on first use (off autodiff only).
    pub(crate) fn host(&self) -> &HostModel {
        self.host.get(self)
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
        if embeds.device().is_autodiff() {
            return self.forward_plain_ops(embeds, positions, bidirectional_from);
        }
        let device = embeds.device();
        let [b, n, d] = embeds.dims();
        let cfg = &self.config;
        let host = self.host();
        let mask = attention_mask(positions, positions, bidirectional_from);
        let mut h = host_f32(embeds);
        for l in 0..self.layers.len() {
            let qkv = host.qkv(l, &h, b, positions);
            let groups = b * cfg.kv_heads;
            let attn = kernels::attention(&kernels::AttentionInput {
                q: &qkv.q,
                kt: &kernels::transpose_keys(&qkv.k, groups, n, cfg.head_dim),
                vt: &kernels::transpose_keys(&qkv.v, groups, n, cfg.head_dim),
                mask: &mask,
                batch: b,
                heads: cfg.heads,
                kv_heads: cfg.kv_heads,
                n_q: n,
                n_k: n,
                hd: cfg.head_dim,
                keep: None,
            });
            host.finish(l, &mut h, &attn.out, b * n);
        }
        Tensor::from_data(TensorData::new(host.norm.forward(&h), [b, n, d]), &device)
    }

    /// [`Llama::forward_plain_at`] as burn's differentiable ops (what training runs; the tests
    /// check the host forward against it).
    pub(crate) fn forward_plain_ops(
        &self,
        embeds: Tensor<3>,
        positions: &[usize],
        bidirectional_from: usize,
    ) -> Tensor<3> {
        self.forward_ops_with(embeds, positions, bidirectional_from, OpsPath::Host)
    }

    /// [`Llama::forward_plain_ops`] with attention and the SwiGLU gate as `attention` says.
    pub(crate) fn forward_ops_with(
        &self,
        embeds: Tensor<3>,
        positions: &[usize],
        bidirectional_from: usize,
        attention: OpsPath,
    ) -> Tensor<3> {
        // What the path's attention reads, made once for every layer.
        enum Inputs {
            Host(AttentionSpec),
            Burn(Box<(Tensor<4>, Tensor<4>, Mask)>),
        }
        let device = embeds.device();
        let inputs = match attention {
            OpsPath::Host => Inputs::Host(AttentionSpec {
                heads: self.config.heads,
                kv_heads: self.config.kv_heads,
                rope: self.rope.rows(positions),
                mask: attention_mask(positions, positions, bidirectional_from).into(),
            }),
            OpsPath::Burn => {
                let (cos, sin) = self.rope.tables(&index_tensor(positions, &device));
                let mask = Mask::new(positions, positions, bidirectional_from, &device);
                Inputs::Burn(Box::new((cos, sin, mask)))
            }
        };
        let mut h = embeds;
        for layer in &self.layers {
            let x = layer.input_layernorm.forward(h.clone());
            let attn = match &inputs {
                Inputs::Host(spec) => {
                    let (q, k, v) = layer.self_attn.project(x, &self.config);
                    train_ops::attention(q, k, v, spec.clone())
                }
                Inputs::Burn(burn_inputs) => {
                    let (cos, sin, mask) = &**burn_inputs;
                    let (q, k, v) = layer.self_attn.qkv(x, &self.config, cos, sin);
                    Attention::attend_explicit(q, k, v, mask.tensor(), &self.config)
                }
            };
            h = h + layer.self_attn.output(attn);
            let x = layer.post_attention_layernorm.forward(h.clone());
            h = h + match attention {
                OpsPath::Host => layer.mlp.forward_host(x),
                OpsPath::Burn => layer.mlp.forward(x),
            };
        }
        self.norm.forward(h)
    }
}

/// How [`Llama::forward_ops_with`] computes attention (with RoPE) and the SwiGLU gate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum OpsPath {
    /// Each one operation with its own backward, on the host (`train_ops.rs`): what training
    /// runs.
    Host,
    /// burn's ops (RoPE's halves, scores → mask → softmax → value product, `silu(g) · u`): the
    /// reference the tests check the host operations against.
    #[cfg_attr(not(test), allow(dead_code))]
    Burn,
}

/// A float tensor's values on the host, in row-major order. Every tensor of the backbone is
/// `f32` (checkpoints are widened on load), so another dtype is a bug, not an input error.
pub(crate) fn host_f32<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("the backbone computes in f32")
}

#[cfg(test)]
pub(crate) mod tests {
    use burn::tensor::Distribution;

    use super::*;

    /// A small backbone with every option the forwards handle: grouped heads (6 over 2) and
    /// biases on every projection.
    pub(crate) fn small_config() -> LlamaConfig {
        LlamaConfig {
            hidden: 48,
            intermediate: 40,
            layers: 2,
            heads: 6,
            kv_heads: 2,
            head_dim: 8,
            rms_eps: 1e-5,
            rope_theta: 10_000.0,
            max_positions: 64,
            attention_bias: true,
            mlp_bias: true,
        }
    }

    fn close(a: Vec<f32>, b: Vec<f32>, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!((x - y).abs() < 1e-5, "{what}[{i}]: {x} vs {y}");
        }
    }

    /// The host forward against burn's differentiable ops, with grouped heads, biases,
    /// batch 2, positions with gaps and action rows that see everything; and the attention
    /// kernel's kept rows against burn's probabilities.
    #[test]
    fn host_forward_matches_burns_ops() {
        let device = Device::flex();
        let cfg = small_config();
        let model = Llama::random(cfg, &mut Init::new(3), &device);
        let normal = Distribution::Normal(0.0, 1.0);
        let positions: Vec<usize> = (0..40).filter(|p| p % 3 != 1).collect();
        let n = positions.len();
        let embeds = Tensor::<3>::random([2, n, cfg.hidden], normal, &device);
        let got = model.forward_plain_at(embeds.clone(), &positions, 30);
        let want = model.forward_ops_with(embeds, &positions, 30, OpsPath::Burn);
        close(host_f32(got), host_f32(want), "hidden states");

        let (n_q, n_k) = (13, 29);
        let q = Tensor::<4>::random([2, n_q, cfg.heads, cfg.head_dim], normal, &device);
        let k = Tensor::<4>::random([2, cfg.kv_heads, n_k, cfg.head_dim], normal, &device);
        let v = Tensor::<4>::random([2, cfg.kv_heads, n_k, cfg.head_dim], normal, &device);
        let q_pos: Vec<usize> = (n_k - n_q..n_k).collect();
        let k_pos: Vec<usize> = (0..n_k).collect();
        let mask = Mask::new(&q_pos, &k_pos, n_k - 3, &device);
        let keep = 2..7;
        let q_host = host_f32(q.clone().swap_dims(1, 2));
        let (k_host, v_host) = (host_f32(k.clone()), host_f32(v.clone()));
        let groups = 2 * cfg.kv_heads;
        let out = kernels::attention(&kernels::AttentionInput {
            q: &q_host,
            kt: &kernels::transpose_keys(&k_host, groups, n_k, cfg.head_dim),
            vt: &kernels::transpose_keys(&v_host, groups, n_k, cfg.head_dim),
            mask: &mask.host,
            batch: 2,
            heads: cfg.heads,
            kv_heads: cfg.kv_heads,
            n_q,
            n_k,
            hd: cfg.head_dim,
            keep: Some(keep.clone()),
        });
        let want = Attention::attend_explicit(q.clone(), k.clone(), v, mask.tensor(), &cfg);
        close(out.out, host_f32(want), "attention");
        let q_rows = q.narrow(1, keep.start, keep.len());
        let mask_rows = mask.tensor().clone().narrow(2, keep.start, keep.len());
        let want = Attention::probabilities(q_rows, &k, &mask_rows, &cfg);
        close(out.probs, host_f32(want), "probabilities");
    }
}
