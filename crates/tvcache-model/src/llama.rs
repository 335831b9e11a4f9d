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
use std::ops::Range;
use std::sync::OnceLock;

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use crate::config::LlamaConfig;
use crate::init::Init;
use crate::kernels;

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
    /// Q, K, V and O packed for the inference matmul.
    #[module(skip)]
    pub(crate) packed: Packed,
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
    /// Gate, up and down packed for the inference matmul.
    #[module(skip)]
    pub(crate) packed: Packed,
}

/// A module's linear layers packed for [`kernels::matmul`], made on first use off autodiff.
/// A clone is empty (burn clones skipped fields when it maps a module to a new record or
/// device), so a packed copy never outlives the weights it was made from.
#[derive(Debug, Default)]
pub(crate) struct Packed(OnceLock<Vec<kernels::PackedWeight>>);

impl Clone for Packed {
    fn clone(&self) -> Self {
        Packed::default()
    }
}

impl Packed {
    /// The packed weights of `layers`, in order.
    fn get(&self, layers: &[&Linear]) -> &[kernels::PackedWeight] {
        self.0.get_or_init(|| {
            layers
                .iter()
                .map(|l| {
                    let [d, m] = l.weight.dims();
                    kernels::PackedWeight::new(&host_f32(l.weight.val()), d, m)
                })
                .collect()
        })
    }
}

/// `layer.forward(x)` on host rows: the packed matmul with the bias added after it, as burn's
/// `linear` adds it (the same single rounding per value).
///
/// # Shapes
/// - x: `[rows, d]` → `[rows, m]`
fn project_host(layer: &Linear, w: &kernels::PackedWeight, x: &[f32], rows: usize) -> Vec<f32> {
    let mut out = kernels::matmul(x, rows, w);
    if let Some(bias) = &layer.bias {
        let bias = host_f32(bias.val());
        for row in out.chunks_exact_mut(w.cols()) {
            for (o, &v) in row.iter_mut().zip(&bias) {
                *o += v;
            }
        }
    }
    out
}

/// Host rows `[B·n, m]` as a `[B, n, m]` tensor.
fn rows_tensor(values: Vec<f32>, [b, n]: [usize; 2], device: &Device) -> Tensor<3> {
    let m = values.len() / (b * n).max(1);
    Tensor::from_data(TensorData::new(values, [b, n, m]), device)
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
    host: Vec<bool>,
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
    /// The packed Q, K, V, O weights, off autodiff.
    fn packed(&self, x: &Tensor<3>) -> Option<&[kernels::PackedWeight]> {
        (!x.device().is_autodiff()).then(|| {
            self.packed
                .get(&[&self.q_proj, &self.k_proj, &self.v_proj, &self.o_proj])
        })
    }

    /// The output projection `o_proj(attn)`.
    ///
    /// # Shapes
    /// - attn: `[B, n, N_H·hd]` → `[B, n, d]`
    pub fn output(&self, attn: Tensor<3>) -> Tensor<3> {
        let Some(p) = self.packed(&attn) else {
            return self.o_proj.forward(attn);
        };
        let (device, [b, n, _]) = (attn.device(), attn.dims());
        let out = project_host(&self.o_proj, &p[3], &host_f32(attn), b * n);
        rows_tensor(out, [b, n], &device)
    }

    /// Projects `x` to rotated queries `[B, n, N_H, hd]` and keys/values `[B, N_KV, n, hd]`.
    pub fn qkv(
        &self,
        x: Tensor<3>,
        cfg: &LlamaConfig,
        cos: &Tensor<4>,
        sin: &Tensor<4>,
    ) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let [b, n, _] = x.dims();
        let (q, k, v) = match self.packed(&x) {
            Some(p) => {
                // The input goes to the host once for all three projections.
                let device = x.device();
                let x = host_f32(x);
                let rows = |layer: &Linear, w| {
                    rows_tensor(project_host(layer, w, &x, b * n), [b, n], &device)
                };
                (
                    rows(&self.q_proj, &p[0]),
                    rows(&self.k_proj, &p[1]),
                    rows(&self.v_proj, &p[2]),
                )
            }
            None => (
                self.q_proj.forward(x.clone()),
                self.k_proj.forward(x.clone()),
                self.v_proj.forward(x),
            ),
        };
        let q = q.reshape([b, n, cfg.heads, cfg.head_dim]);
        let k = k.reshape([b, n, cfg.kv_heads, cfg.head_dim]);
        let v = v.reshape([b, n, cfg.kv_heads, cfg.head_dim]);
        let q = apply_rope(q, cos, sin);
        // [B, n, N_KV, hd] → [B, N_KV, n, hd]: the layout the cache stores.
        let k = apply_rope(k, cos, sin).swap_dims(1, 2);
        let v = v.swap_dims(1, 2);
        (q, k, v)
    }

    /// Scaled dot-product attention of `q` over `k`/`v` under `mask`: the output before
    /// `o_proj`, and the probabilities of the query rows `keep` on the host
    /// (`[B, N_H, keep.len(), n_k]`, row-major) when asked. Off autodiff this runs the host
    /// kernel of `kernels.rs`; under autodiff, the same computation as burn's differentiable ops
    /// ([`Attention::attend_explicit`]).
    ///
    /// # Shapes
    /// - q: `[B, n_q, N_H, hd]`; k, v: `[B, N_KV, n_k, hd]`; mask: `n_q × n_k`
    /// - returns `[B, n_q, N_H·hd]` and `B·N_H·keep.len()·n_k` values
    pub fn attend(
        q: Tensor<4>,
        k: Tensor<4>,
        v: Tensor<4>,
        mask: &Mask,
        cfg: &LlamaConfig,
        keep: Option<Range<usize>>,
    ) -> (Tensor<3>, Option<Vec<f32>>) {
        if q.device().is_autodiff() {
            let probs = keep.as_ref().map(|rows| {
                let q_rows = q.clone().narrow(1, rows.start, rows.len());
                let mask_rows = mask.tensor().clone().narrow(2, rows.start, rows.len());
                host_f32(Self::probabilities(q_rows, &k, &mask_rows, cfg))
            });
            return (Self::attend_explicit(q, k, v, mask.tensor(), cfg), probs);
        }
        let n_k = k.dims()[2];
        let mut probs = Vec::new();
        let out = Self::attend_host(
            q,
            &host_f32(k),
            &host_f32(v),
            n_k,
            mask,
            cfg,
            keep.clone(),
            &mut probs,
        );
        (out, keep.map(|_| probs))
    }

    /// [`Attention::attend`] with the keys and values on the host, `[B, N_KV, n_k, hd]`
    /// row-major, the kept rows' probabilities written into `probs` (a buffer that may be kept
    /// across calls); always the host kernel (no gradient flows through it).
    #[allow(clippy::too_many_arguments)]
    pub fn attend_host(
        q: Tensor<4>,
        k: &[f32],
        v: &[f32],
        n_k: usize,
        mask: &Mask,
        cfg: &LlamaConfig,
        keep: Option<Range<usize>>,
        probs: &mut Vec<f32>,
    ) -> Tensor<3> {
        let device = q.device();
        let [b, n_q, heads, hd] = q.dims();
        // [B, n_q, N_H, hd] → [B, N_H, n_q, hd]
        let q = host_f32(q.swap_dims(1, 2));
        let out = kernels::attention_into(
            &kernels::AttentionInput {
                q: &q,
                k,
                v,
                mask: &mask.host,
                batch: b,
                heads,
                kv_heads: cfg.kv_heads,
                n_q,
                n_k,
                hd,
                keep,
            },
            probs,
        );
        Tensor::from_data(TensorData::new(out, [b, n_q, heads * hd]), &device)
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
    /// `down(silu(gate(x)) ⊙ up(x))`; off autodiff the gate is one host pass
    /// ([`kernels::swiglu`]).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        if x.device().is_autodiff() {
            let gate = self.gate_proj.forward(x.clone());
            return self.down_proj.forward(silu(gate) * self.up_proj.forward(x));
        }
        let packed = self
            .packed
            .get(&[&self.gate_proj, &self.up_proj, &self.down_proj]);
        // One trip to the host and back for the whole MLP.
        let (device, [b, n, _]) = (x.device(), x.dims());
        let x = host_f32(x);
        let gate = project_host(&self.gate_proj, &packed[0], &x, b * n);
        let up = project_host(&self.up_proj, &packed[1], &x, b * n);
        let gated = kernels::swiglu(&gate, &up);
        rows_tensor(
            project_host(&self.down_proj, &packed[2], &gated, b * n),
            [b, n],
            &device,
        )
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
                    packed: Packed::default(),
                },
                post_attention_layernorm: init.norm(d, config.rms_eps, device),
                mlp: Mlp {
                    gate_proj: init.linear(d, config.intermediate, config.mlp_bias, device),
                    up_proj: init.linear(d, config.intermediate, config.mlp_bias, device),
                    down_proj: init.linear(config.intermediate, d, config.mlp_bias, device),
                    packed: Packed::default(),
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
        let device = embeds.device();
        let pos = index_tensor(positions, &device);
        let (cos, sin) = self.rope.tables(&pos);
        let mask = Mask::new(positions, positions, bidirectional_from, &device);
        let mut h = embeds;
        for layer in &self.layers {
            let x = layer.input_layernorm.forward(h.clone());
            let (q, k, v) = layer.self_attn.qkv(x, &self.config, &cos, &sin);
            let (attn, _) = Attention::attend(q, k, v, &mask, &self.config, None);
            h = h + layer.self_attn.output(attn);
            let x = layer.post_attention_layernorm.forward(h.clone());
            h = h + layer.mlp.forward(x);
        }
        self.norm.forward(h)
    }
}

/// A float tensor's values on the host, in row-major order. Every tensor of the backbone is
/// `f32` (checkpoints are widened on load), so another dtype is a bug, not an input error.
pub(crate) fn host_f32<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("the backbone computes in f32")
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;

    fn close(a: Vec<f32>, b: Vec<f32>, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!((x - y).abs() < 1e-5, "{what}[{i}]: {x} vs {y}");
        }
    }

    /// The host kernels against burn's differentiable ops, with grouped heads and a mask whose
    /// action rows see everything.
    #[test]
    fn host_kernels_match_burns_ops() {
        let device = Device::flex();
        let cfg = LlamaConfig {
            hidden: 48,
            intermediate: 40,
            layers: 1,
            heads: 6,
            kv_heads: 2,
            head_dim: 8,
            rms_eps: 1e-5,
            rope_theta: 10_000.0,
            max_positions: 64,
            attention_bias: false,
            mlp_bias: false,
        };
        let (n_q, n_k) = (13, 29);
        let normal = Distribution::Normal(0.0, 1.0);
        let q = Tensor::<4>::random([2, n_q, cfg.heads, cfg.head_dim], normal, &device);
        let k = Tensor::<4>::random([2, cfg.kv_heads, n_k, cfg.head_dim], normal, &device);
        let v = Tensor::<4>::random([2, cfg.kv_heads, n_k, cfg.head_dim], normal, &device);
        let q_pos: Vec<usize> = (n_k - n_q..n_k).collect();
        let k_pos: Vec<usize> = (0..n_k).collect();
        let mask = Mask::new(&q_pos, &k_pos, n_k - 3, &device);
        let keep = 2..7;
        let (out, probs) = Attention::attend(
            q.clone(),
            k.clone(),
            v.clone(),
            &mask,
            &cfg,
            Some(keep.clone()),
        );
        let want = Attention::attend_explicit(q.clone(), k.clone(), v, mask.tensor(), &cfg);
        close(host_f32(out), host_f32(want), "attention");
        let q_rows = q.narrow(1, keep.start, keep.len());
        let mask_rows = mask.tensor().clone().narrow(2, keep.start, keep.len());
        let want = Attention::probabilities(q_rows, &k, &mask_rows, &cfg);
        close(probs.expect("kept rows"), host_f32(want), "probabilities");

        let mut init = Init::new(3);
        let mlp = Mlp {
            gate_proj: init.linear(cfg.hidden, cfg.intermediate, false, &device),
            up_proj: init.linear(cfg.hidden, cfg.intermediate, false, &device),
            down_proj: init.linear(cfg.intermediate, cfg.hidden, false, &device),
            packed: Packed::default(),
        };
        let x = Tensor::<3>::random([2, 5, cfg.hidden], normal, &device);
        let gate = mlp.gate_proj.forward(x.clone());
        let want = mlp
            .down_proj
            .forward(silu(gate) * mlp.up_proj.forward(x.clone()));
        close(host_f32(mlp.forward(x)), host_f32(want), "mlp");
    }
}
