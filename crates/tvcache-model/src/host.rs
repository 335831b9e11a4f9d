//! The inference forward on the host: every decoder layer as plain loops over `f32` rows, from
//! the hidden state in to the hidden state out, with no burn op in between.
//!
//! Off autodiff, a forward (plain or planned) copies its input embeddings to the host once,
//! runs every layer here, and hands the final-norm rows back as one tensor. The pieces:
//! - [`rms_norm`]: burn's `RmsNorm` (`x / √(mean(x²) + ε) · γ`), the mean in [`LANES`] fixed
//!   partial sums;
//! - Q, K and V as one projection against one packed `[d, N_H·hd + 2·N_KV·hd]` weight, then
//!   RoPE in HF's half-split layout (`x·cos + rotate_half(x)·sin`, rounded as burn's separate
//!   multiplies and add round it), written straight into the head-major layout the attention
//!   kernel and the KV cache read;
//! - the attention kernel of `kernels.rs`;
//! - the output projection and the residual add;
//! - gate and up as one projection against one packed `[d, 2m]` weight, the SwiGLU gate
//!   ([`kernels::swiglu`]) and the down projection, and the residual add.
//!
//! A fused projection computes exactly the outputs of the separate ones (every output is one
//! fused multiply-add chain over `k` in order, [`kernels::matmul`]), so fusing changes no bit.
//! No result depends on the CPU's vector width. Training differentiates burn's ops for the
//! norms and projections and the host operations of `train_ops.rs` for attention and the
//! SwiGLU gate (`llama.rs`); `llama::tests` checks this forward against burn's ops alone.

use std::sync::OnceLock;

use burn::nn::{Linear, RmsNorm};

use crate::config::LlamaConfig;
use crate::kernels::{self, PackedWeight};
use crate::llama::{DecoderLayer, Llama, host_f32};
use tvcache_types::entropy::{LANES, vectorized};

/// A model's weights for the host forward, made on first use off autodiff. A clone is empty
/// (burn clones skipped fields when it maps a module to a new record or device), so a packed
/// copy never outlives the weights it was made from.
#[derive(Debug, Default)]
pub(crate) struct HostCache(OnceLock<HostModel>);

impl Clone for HostCache {
    fn clone(&self) -> Self {
        HostCache::default()
    }
}

impl HostCache {
    /// The host weights of `model`, packed on the first call.
    pub(crate) fn get(&self, model: &Llama) -> &HostModel {
        self.0.get_or_init(|| HostModel::new(model))
    }
}

/// An RMSNorm's weight and ε on the host.
#[derive(Debug, Clone)]
pub(crate) struct Norm {
    gamma: Vec<f32>,
    eps: f32,
}

impl Norm {
    fn new(norm: &RmsNorm) -> Self {
        Norm {
            gamma: host_f32(norm.gamma.val()),
            eps: norm.epsilon as f32,
        }
    }

    /// The normed rows of `x` (`[rows, d]`).
    pub(crate) fn forward(&self, x: &[f32]) -> Vec<f32> {
        rms_norm(x, &self.gamma, self.eps)
    }
}

/// A projection's packed weight and bias.
#[derive(Debug, Clone)]
struct Projection {
    weight: PackedWeight,
    bias: Option<Vec<f32>>,
}

impl Projection {
    /// The linear layers' weights side by side (`[d, m₁ + m₂ + …]`), one bias for all of them
    /// (zeros for a layer without one) if any has one.
    fn fused(layers: &[&Linear]) -> Self {
        let d = layers[0].weight.dims()[0];
        let widths: Vec<usize> = layers.iter().map(|l| l.weight.dims()[1]).collect();
        let m: usize = widths.iter().sum();
        let mut w = vec![0.0f32; d * m];
        let mut bias = layers.iter().any(|l| l.bias.is_some()).then(Vec::new);
        let mut at = 0;
        for (layer, &width) in layers.iter().zip(&widths) {
            let values = host_f32(layer.weight.val());
            for k in 0..d {
                w[k * m + at..k * m + at + width]
                    .copy_from_slice(&values[k * width..(k + 1) * width]);
            }
            if let Some(bias) = &mut bias {
                match &layer.bias {
                    Some(b) => bias.extend(host_f32(b.val())),
                    None => bias.extend(std::iter::repeat_n(0.0, width)),
                }
            }
            at += width;
        }
        Projection {
            weight: PackedWeight::new(&w, d, m),
            bias,
        }
    }

    /// `x·W + b` for the rows of `x` into `out`, on the calling thread, the bias added after
    /// the product as burn's `linear` adds it.
    fn forward_into(&self, x: &[f32], out: &mut [f32]) {
        let rows = x.len() / self.weight.rows();
        kernels::matmul_serial_into(x, rows, &self.weight, out);
        if let Some(bias) = &self.bias {
            for row in out.chunks_exact_mut(self.weight.cols()) {
                for (o, &b) in row.iter_mut().zip(bias) {
                    *o += b;
                }
            }
        }
    }

    /// Multiply-adds per row.
    fn macs(&self) -> usize {
        self.weight.rows() * self.weight.cols()
    }
}

/// One decoder layer on the host.
#[derive(Debug, Clone)]
pub(crate) struct HostLayer {
    input_norm: Norm,
    post_norm: Norm,
    /// `[d, N_H·hd + 2·N_KV·hd]`: Q, K, V side by side.
    qkv: Projection,
    /// `[N_H·hd, d]`.
    o: Projection,
    /// `[d, 2m]`: gate, up side by side.
    gate_up: Projection,
    /// `[m, d]`.
    down: Projection,
}

/// The rotary tables on the host: `cos/sin[p·hd + i]` for positions `p < max_positions`
/// (the same values as `llama::Rope`).
#[derive(Debug, Clone)]
struct RopeTables {
    cos: Vec<f32>,
    sin: Vec<f32>,
}

/// Every layer, the final norm and the rotary tables on the host.
#[derive(Debug, Clone)]
pub(crate) struct HostModel {
    pub(crate) layers: Vec<HostLayer>,
    pub(crate) norm: Norm,
    rope: RopeTables,
    config: LlamaConfig,
}

/// A layer's queries, keys and values in the attention kernel's layout.
pub(crate) struct Qkv {
    /// `[B, N_H, n, hd]`, rotated.
    pub(crate) q: Vec<f32>,
    /// `[B, N_KV, n, hd]`, rotated.
    pub(crate) k: Vec<f32>,
    /// `[B, N_KV, n, hd]`.
    pub(crate) v: Vec<f32>,
}

impl HostModel {
    fn new(model: &Llama) -> Self {
        let config = *model.config();
        let layers = model
            .layers
            .iter()
            .map(|layer: &DecoderLayer| HostLayer {
                input_norm: Norm::new(&layer.input_layernorm),
                post_norm: Norm::new(&layer.post_attention_layernorm),
                qkv: Projection::fused(&[
                    &layer.self_attn.q_proj,
                    &layer.self_attn.k_proj,
                    &layer.self_attn.v_proj,
                ]),
                o: Projection::fused(&[&layer.self_attn.o_proj]),
                gate_up: Projection::fused(&[&layer.mlp.gate_proj, &layer.mlp.up_proj]),
                down: Projection::fused(&[&layer.mlp.down_proj]),
            })
            .collect();
        let (cos, sin) = model.rope().host_tables();
        HostModel {
            layers,
            norm: Norm::new(&model.norm),
            rope: RopeTables { cos, sin },
            config,
        }
    }

    /// Layer `l`'s normed input projected to Q, K, V, rotated at `positions` (the positions of
    /// the `n` rows of each of the `batch` sequences in `h`).
    ///
    /// Norm, projection and rotation are row by row, so the rows are shared among the pool's
    /// threads in one parallel region ([`kernels::rows_per_task`]); only the copy into the
    /// head-major layout follows on one thread.
    ///
    /// # Shapes
    /// - h: `[B·n, d]` → q `[B, N_H, n, hd]`, k and v `[B, N_KV, n, hd]`
    pub(crate) fn qkv(&self, l: usize, h: &[f32], batch: usize, positions: &[usize]) -> Qkv {
        use rayon::prelude::*;
        let cfg = &self.config;
        let (heads, kv, hd, d) = (cfg.heads, cfg.kv_heads, cfg.head_dim, cfg.hidden);
        let n = positions.len();
        let layer = &self.layers[l];
        let width = (heads + 2 * kv) * hd;
        let mut rows = vec![0.0f32; batch * n * width];
        let per = kernels::rows_per_task(batch * n, layer.qkv.macs());
        h.par_chunks(per * d)
            .zip(rows.par_chunks_mut(per * width))
            .enumerate()
            .for_each(|(t, (h, out))| {
                let x = layer.input_norm.forward(h);
                layer.qkv.forward_into(&x, out);
                let mut x = vec![0.0f32; hd];
                for (i, row) in out.chunks_exact_mut(width).enumerate() {
                    let p = positions[(t * per + i) % n];
                    let cos = &self.rope.cos[p * hd..][..hd];
                    let sin = &self.rope.sin[p * hd..][..hd];
                    // Q's heads and K's, each rotated in place.
                    for head in row[..(heads + kv) * hd].chunks_exact_mut(hd) {
                        x.copy_from_slice(head);
                        rope(&x, cos, sin, head);
                    }
                }
            });
        let mut q = vec![0.0f32; batch * heads * n * hd];
        let mut k = vec![0.0f32; batch * kv * n * hd];
        let mut v = vec![0.0f32; batch * kv * n * hd];
        for b in 0..batch {
            for i in 0..n {
                let row = &rows[(b * n + i) * width..][..width];
                for h in 0..heads {
                    let dst = ((b * heads + h) * n + i) * hd;
                    q[dst..dst + hd].copy_from_slice(&row[h * hd..][..hd]);
                }
                for g in 0..kv {
                    let dst = ((b * kv + g) * n + i) * hd;
                    k[dst..dst + hd].copy_from_slice(&row[(heads + g) * hd..][..hd]);
                    v[dst..dst + hd].copy_from_slice(&row[(heads + kv + g) * hd..][..hd]);
                }
            }
        }
        Qkv { q, k, v }
    }

    /// The rest of layer `l` after attention: `h += o_proj(attn)`, then
    /// `h += down(silu(gate(x)) ⊙ up(x))` with `x` the post-attention norm of `h`. Returns the
    /// attention sub-layer's output `o_proj(attn)`.
    ///
    /// Every step is row by row, so the rows are shared among the pool's threads in one
    /// parallel region ([`kernels::rows_per_task`]): one wake-up of the other thread per layer
    /// for all four projections, not one per projection.
    ///
    /// # Shapes
    /// - h: `[rows, d]`, attn: `[rows, N_H·hd]` → `[rows, d]`
    pub(crate) fn finish(&self, l: usize, h: &mut [f32], attn: &[f32], rows: usize) -> Vec<f32> {
        use rayon::prelude::*;
        let layer = &self.layers[l];
        let (d, m) = (self.config.hidden, self.config.intermediate);
        let mut attn_out = vec![0.0f32; rows * d];
        if rows == 0 {
            return attn_out;
        }
        let a = attn.len() / rows;
        let macs = layer.o.macs() + layer.gate_up.macs() + layer.down.macs();
        let per = kernels::rows_per_task(rows, macs);
        h.par_chunks_mut(per * d)
            .zip(attn.par_chunks(per * a))
            .zip(attn_out.par_chunks_mut(per * d))
            .for_each(|((h, attn), attn_out)| {
                let n = h.len() / d;
                layer.o.forward_into(attn, attn_out);
                add_assign(h, attn_out);
                let x = layer.post_norm.forward(h);
                let mut gate_up = vec![0.0f32; n * 2 * m];
                layer.gate_up.forward_into(&x, &mut gate_up);
                let mut gated = vec![0.0f32; n * m];
                for (row, o) in gate_up.chunks_exact(2 * m).zip(gated.chunks_exact_mut(m)) {
                    kernels::swiglu_into(&row[..m], &row[m..], o);
                }
                let mut down = vec![0.0f32; n * d];
                layer.down.forward_into(&gated, &mut down);
                add_assign(h, &down);
            });
        attn_out
    }
}

/// HF's `apply_rotary_pos_emb` on one head's row: `x·cos + rotate_half(x)·sin` with
/// `rotate_half([x₁, x₂]) = [−x₂, x₁]`, each product and the sum rounded separately (as
/// burn's element-wise ops round them, so the two give the same bits).
#[inline(always)]
pub(crate) fn rope(x: &[f32], cos: &[f32], sin: &[f32], out: &mut [f32]) {
    let half = x.len() / 2;
    for i in 0..half {
        out[i] = x[i] * cos[i] + (-x[i + half]) * sin[i];
        out[i + half] = x[i + half] * cos[i + half] + x[i] * sin[i + half];
    }
}

/// `a += b`, element by element.
fn add_assign(a: &mut [f32], b: &[f32]) {
    debug_assert_eq!(a.len(), b.len());
    for (x, &y) in a.iter_mut().zip(b) {
        *x += y;
    }
}

/// burn's RMSNorm on every `d = γ.len()` row of `x`: `x / √(mean(x²) + ε) · γ`, the sum of
/// squares in [`LANES`] partial sums (element `j` into sum `j mod LANES`, each a chain of fused
/// multiply-adds) added in order, so the result is the same at every vector width.
pub(crate) fn rms_norm(x: &[f32], gamma: &[f32], eps: f32) -> Vec<f32> {
    let d = gamma.len();
    let mut out = vec![0.0f32; x.len()];
    vectorized(
        #[inline(always)]
        || {
            for (row, o) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
                let mut acc = [0.0f32; LANES];
                for chunk in row.chunks(LANES) {
                    for (a, &v) in acc.iter_mut().zip(chunk) {
                        *a = v.mul_add(v, *a);
                    }
                }
                let mean = acc.iter().fold(0.0f32, |s, &a| s + a) / d as f32;
                let rms = (mean + eps).sqrt();
                for ((o, &v), &g) in o.iter_mut().zip(row).zip(gamma) {
                    *o = v / rms * g;
                }
            }
        },
    );
    out
}

/// Rows `keep` of `x` (`[rows, d]`), in order.
pub(crate) fn gather(x: &[f32], d: usize, keep: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(keep.len() * d);
    for &r in keep {
        out.extend_from_slice(&x[r * d..(r + 1) * d]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rms_norm_is_the_definition() {
        let d = 37;
        let x: Vec<f32> = (0..2 * d).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
        let gamma: Vec<f32> = (0..d).map(|i| 0.5 + i as f32 * 0.01).collect();
        let got = rms_norm(&x, &gamma, 1e-5);
        for (r, row) in x.chunks(d).enumerate() {
            let ms: f64 = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / d as f64;
            for j in 0..d {
                let want = row[j] as f64 / (ms + 1e-5).sqrt() * gamma[j] as f64;
                let g = got[r * d + j] as f64;
                assert!(
                    (g - want).abs() < 1e-5 * want.abs().max(1.0),
                    "{g} vs {want}"
                );
            }
        }
    }

    /// The row regions split rows across sequences and across threads (here 54 rows of two
    /// sequences of 27 in tasks of 24, 24 and 6, so a task starts inside a sequence); on one
    /// thread or three, the hidden states are the same bits, and they match burn's ops.
    #[test]
    fn row_regions_give_the_same_bits_on_any_thread_count() {
        use burn::tensor::{Device, Distribution, Tensor};

        use crate::init::Init;
        use crate::llama::OpsPath;

        let cfg = LlamaConfig {
            hidden: 96,
            intermediate: 200,
            head_dim: 16,
            ..crate::llama::tests::small_config()
        };
        let device = Device::flex();
        let model = Llama::random(cfg, &mut Init::new(5), &device);
        let positions: Vec<usize> = (0..40).filter(|p| p % 3 != 1).collect();
        assert_eq!(positions.len(), 27);
        let embeds = Tensor::<3>::random(
            [2, positions.len(), cfg.hidden],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a thread pool");
            pool.install(|| {
                // Both regions of a layer split at three threads, neither at one.
                let layer = &model.host().layers[0];
                let after = layer.o.macs() + layer.gate_up.macs() + layer.down.macs();
                let per = if threads == 1 { 54 } else { 24 };
                assert_eq!(kernels::rows_per_task(54, layer.qkv.macs()), per);
                assert_eq!(kernels::rows_per_task(54, after), per);
                host_f32(model.forward_plain_at(embeds.clone(), &positions, 30))
            })
        };
        let one = on(1);
        let three = on(3);
        assert_eq!(
            one.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            three.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        let want = host_f32(model.forward_ops_with(embeds, &positions, 30, OpsPath::Burn));
        for (i, (x, y)) in three.iter().zip(&want).enumerate() {
            assert!((x - y).abs() < 1e-5, "hidden[{i}]: {x} vs {y}");
        }
    }

    #[test]
    fn rope_rotates_the_halves() {
        let x = [1.0f32, 2.0, 3.0, 4.0];
        let (cos, sin) = ([0.5f32, 0.25, 0.5, 0.25], [2.0f32, 4.0, 2.0, 4.0]);
        let mut out = [0.0f32; 4];
        rope(&x, &cos, &sin, &mut out);
        // [x₁, x₂]·cos + [−x₂, x₁]·sin with x₁ = [1, 2], x₂ = [3, 4]
        assert_eq!(out, [0.5 - 6.0, 0.5 - 16.0, 1.5 + 2.0, 1.0 + 8.0]);
    }
}
