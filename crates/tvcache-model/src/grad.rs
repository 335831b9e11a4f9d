//! The attention of training on the host: the forward of [`kernels::attention`] and its
//! gradient, so autodiff sees one node per layer instead of burn's decomposed
//! scores → mask → softmax → value product (every one a `[B, N_H, n, n]` tensor through memory).
//!
//! The gradient recomputes each row's probabilities from the queries and keys (as
//! FlashAttention's backward does) rather than keeping them from the forward: with `P` the
//! probabilities, `O = P·V` and `G = ∂L/∂O`,
//!
//! - `∂L/∂V = Pᵀ·G`,
//! - `∂L/∂P = G·Vᵀ`, `∂L/∂S = P ⊙ (∂L/∂P − rowsum(P ⊙ ∂L/∂P))` (softmax's Jacobian),
//! - `∂L/∂Q = ∂L/∂S·K / √hd`, `∂L/∂K = ∂L/∂Sᵀ·Q / √hd`.
//!
//! Deterministic at every vector width and thread count, as the forward kernels are: a task owns
//! one `(batch, key/value head)` pair and adds its rows into the key and value gradients in row
//! order, each a fused multiply-add; the sums over keys run in [`LANES`] partial sums added in
//! lane order. Forward and backward read a block's keys only up to the last one any of its rows
//! may see ([`Keys::Visible`]): past it every probability, and so `∂L/∂S`, is exactly 0, and
//! skipping it changes no bit.

use std::sync::Arc;

use pulp::{Simd, WithSimd};
use tvcache_types::entropy::LANES;

use crate::kernels::{
    self, AttentionInput, Keys, Width, additive_mask, lane_sum, on_pool, padded_keys,
};

/// One training attention call on the host, kept by autodiff for the backward.
#[derive(Debug, Clone)]
pub(crate) struct HostAttention {
    /// `[B, N_H, n, hd]`.
    q: Vec<f32>,
    /// `[B, N_KV, hd, padded_keys(n)]`.
    kt: Vec<f32>,
    /// `[B, N_KV, hd, padded_keys(n)]`.
    vt: Vec<f32>,
    /// The rows' rotary tables.
    rope: Rotary,
    /// `[n, n]`, `true` where the query may not see the key.
    mask: Arc<[bool]>,
    batch: usize,
    heads: usize,
    kv_heads: usize,
    n: usize,
    hd: usize,
}

/// The rotary tables of a sequence's rows, `[n, hd]` each (`Rope`'s rows at their positions).
#[derive(Debug, Clone)]
pub(crate) struct Rotary {
    pub(crate) cos: Arc<[f32]>,
    pub(crate) sin: Arc<[f32]>,
}

/// The gradient of a row before RoPE from that after it: RoPE is `r₁ = x₁·c₁ − x₂·s₁`,
/// `r₂ = x₂·c₂ + x₁·s₂` on the halves, so `∂x₁ = ∂r₁·c₁ + ∂r₂·s₂`, `∂x₂ = ∂r₂·c₂ − ∂r₁·s₁`.
#[inline(always)]
fn unrotate(dr: &[f32], cos: &[f32], sin: &[f32], dx: &mut [f32]) {
    let half = dr.len() / 2;
    for i in 0..half {
        dx[i] = dr[i] * cos[i] + dr[i + half] * sin[i + half];
        dx[i + half] = dr[i + half] * cos[i + half] - dr[i] * sin[i];
    }
}

/// What [`HostAttention::backward`] returns, in the layouts burn's ops hand in.
#[derive(Debug, Clone)]
pub(crate) struct AttentionGrads {
    /// `[B, n, N_H, hd]`, before RoPE.
    pub(crate) dq: Vec<f32>,
    /// `[B, n, N_KV, hd]`, before RoPE.
    pub(crate) dk: Vec<f32>,
    /// `[B, n, N_KV, hd]`.
    pub(crate) dv: Vec<f32>,
}

impl HostAttention {
    /// From the projections' layout, `q` `[B, n, N_H, hd]`, `k` and `v` `[B, n, N_KV, hd]`,
    /// before RoPE; `cos` and `sin` `[n, hd]` are the rows' rotary tables. The queries and keys
    /// are rotated here (HF's `apply_rotary_pos_emb`, as the inference forward rotates them).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        rope: &Rotary,
        mask: Arc<[bool]>,
        batch: usize,
        heads: usize,
        kv_heads: usize,
        n: usize,
        hd: usize,
    ) -> Self {
        assert_eq!(q.len(), batch * n * heads * hd, "queries");
        assert_eq!(k.len(), batch * n * kv_heads * hd, "keys");
        assert_eq!(v.len(), batch * n * kv_heads * hd, "values");
        assert_eq!(mask.len(), n * n, "mask");
        assert_eq!(rope.cos.len(), n * hd, "rotary tables");
        assert!(
            kv_heads > 0 && heads.is_multiple_of(kv_heads),
            "grouped heads"
        );
        // [B, n, heads, hd] → [B, heads, n, hd], rotated or not.
        let head_major = |x: &[f32], heads: usize, rotate: bool| {
            let mut out = vec![0.0f32; x.len()];
            for b in 0..batch {
                for i in 0..n {
                    let (cos, sin) = (&rope.cos[i * hd..][..hd], &rope.sin[i * hd..][..hd]);
                    for h in 0..heads {
                        let src = &x[((b * n + i) * heads + h) * hd..][..hd];
                        let dst = &mut out[((b * heads + h) * n + i) * hd..][..hd];
                        if rotate {
                            crate::host::rope(src, cos, sin, dst);
                        } else {
                            dst.copy_from_slice(src);
                        }
                    }
                }
            }
            out
        };
        let groups = batch * kv_heads;
        HostAttention {
            q: head_major(q, heads, true),
            kt: kernels::transpose_keys(&head_major(k, kv_heads, true), groups, n, hd),
            vt: kernels::transpose_keys(&head_major(v, kv_heads, false), groups, n, hd),
            rope: rope.clone(),
            mask,
            batch,
            heads,
            kv_heads,
            n,
            hd,
        }
    }

    /// The output's shape, `[B, n, N_H·hd]`.
    pub(crate) fn out_shape(&self) -> [usize; 3] {
        [self.batch, self.n, self.heads * self.hd]
    }

    /// The shapes of the queries, `[B, n, N_H, hd]`, and of the keys and values, `[B, n, N_KV, hd]`.
    pub(crate) fn input_shapes(&self) -> [[usize; 4]; 2] {
        [
            [self.batch, self.n, self.heads, self.hd],
            [self.batch, self.n, self.kv_heads, self.hd],
        ]
    }

    /// `softmax(q·kᵀ/√hd + mask)·v`, heads concatenated: `[B, n, N_H·hd]`
    /// ([`kernels::attention_visible`]: the bits of [`kernels::attention`]).
    pub(crate) fn forward(&self) -> Vec<f32> {
        kernels::attention_visible(&AttentionInput {
            q: &self.q,
            kt: &self.kt,
            vt: &self.vt,
            mask: &self.mask,
            batch: self.batch,
            heads: self.heads,
            kv_heads: self.kv_heads,
            n_q: self.n,
            n_k: self.n,
            hd: self.hd,
            keep: None,
        })
    }

    /// The gradients of the queries, keys and values from that of the output, `grad`
    /// `[B, n, N_H·hd]`.
    pub(crate) fn backward(&self, grad: &[f32]) -> AttentionGrads {
        self.backward_on(grad, Width::Widest, Keys::Visible)
    }

    fn backward_on(&self, grad: &[f32], width: Width, keys: Keys) -> AttentionGrads {
        let (batch, heads, kv_heads, n, hd) =
            (self.batch, self.heads, self.kv_heads, self.n, self.hd);
        assert_eq!(grad.len(), batch * n * heads * hd, "output gradient");
        let group = heads / kv_heads;
        let n_p = padded_keys(n);
        let block = hd * n_p;
        let mask = additive_mask(&self.mask, n, n);
        let visible: Option<Vec<usize>> = (keys == Keys::Visible).then(|| {
            self.mask
                .chunks_exact(n)
                .map(kernels::visible_keys)
                .collect()
        });
        let scale = 1.0 / (hd as f32).sqrt();
        let tasks = on_pool(batch * kv_heads, |task| {
            let b = task / kv_heads;
            let first_head = (task % kv_heads) * group;
            let at = task * block;
            let pair = Pair {
                kt: &self.kt[at..at + block],
                vt: &self.vt[at..at + block],
                mask: &mask,
                visible: visible.as_deref(),
                n,
                n_p,
                hd,
                scale,
            };
            let mut dq = vec![0.0f32; group * n * hd];
            let mut dkt = vec![0.0f32; block];
            let mut dvt = vec![0.0f32; block];
            for g in 0..group {
                let h = first_head + g;
                let q = &self.q[(b * heads + h) * n * hd..][..n * hd];
                let dq = &mut dq[g * n * hd..][..n * hd];
                pair.head(q, grad, [b, h, heads], dq, &mut dkt, &mut dvt, width);
            }
            (dq, dkt, dvt)
        });
        let mut out = AttentionGrads {
            dq: vec![0.0f32; batch * n * heads * hd],
            dk: vec![0.0f32; batch * kv_heads * n * hd],
            dv: vec![0.0f32; batch * kv_heads * n * hd],
        };
        let rope = &self.rope;
        // One key's gradient gathered from the `[hd, n_p]` columns.
        let mut dk = vec![0.0f32; hd];
        for (task, (dq, dkt, dvt)) in tasks.into_iter().enumerate() {
            let (b, g) = (task / kv_heads, task % kv_heads);
            for i in 0..n {
                let (cos, sin) = (&rope.cos[i * hd..][..hd], &rope.sin[i * hd..][..hd]);
                for h in 0..group {
                    let dst = ((b * n + i) * heads + g * group + h) * hd;
                    let src = &dq[(h * n + i) * hd..][..hd];
                    unrotate(src, cos, sin, &mut out.dq[dst..dst + hd]);
                }
                // [hd, n_p] columns → row i.
                for (d, k) in dk.iter_mut().enumerate() {
                    *k = dkt[d * n_p + i];
                }
                let dst = ((b * n + i) * kv_heads + g) * hd;
                unrotate(&dk, cos, sin, &mut out.dk[dst..dst + hd]);
                for d in 0..hd {
                    out.dv[dst + d] = dvt[d * n_p + i];
                }
            }
        }
        out
    }
}

/// Query rows per block of the gradient: every key and value register loaded serves this many.
const ROWS: usize = 4;

/// One `(batch, key/value head)` pair's keys and values, and what every row of it shares.
struct Pair<'a> {
    /// `[hd, n_p]`.
    kt: &'a [f32],
    /// `[hd, n_p]`.
    vt: &'a [f32],
    /// `[n, n_p]`, additive.
    mask: &'a [f32],
    /// `[n]`: per row, one past the last key it may see, to skip the keys past a block's last
    /// visible one ([`Keys::Visible`]); `None` reads every key.
    visible: Option<&'a [usize]>,
    n: usize,
    n_p: usize,
    hd: usize,
    scale: f32,
}

/// One query head of a [`Pair`]: its rows' query gradients into `dq` `[n, hd]`, their parts of
/// the key and value gradients added into `dkt` and `dvt` `[hd, n_p]`, block after block of
/// rows, each block's rows in order.
struct HeadGrad<'a, 'p> {
    pair: &'p Pair<'a>,
    /// `[n, hd]`.
    q: &'p [f32],
    /// The output gradient `[B, n, N_H·hd]`, and where this head's rows are in it.
    grad: &'p [f32],
    grad_at: usize,
    grad_stride: usize,
    dq: &'p mut [f32],
    dkt: &'p mut [f32],
    dvt: &'p mut [f32],
}

impl Pair<'_> {
    /// Query head `h` of batch `b` (of `heads`): see [`HeadGrad`].
    #[allow(clippy::too_many_arguments)]
    fn head(
        &self,
        q: &[f32],
        grad: &[f32],
        [b, h, heads]: [usize; 3],
        dq: &mut [f32],
        dkt: &mut [f32],
        dvt: &mut [f32],
        width: Width,
    ) {
        let op = HeadGrad {
            pair: self,
            q,
            grad,
            grad_at: (b * self.n * heads + h) * self.hd,
            grad_stride: heads * self.hd,
            dq,
            dkt,
            dvt,
        };
        kernels::dispatch(op, width);
    }
}

impl WithSimd for HeadGrad<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(mut self, simd: S) -> Self::Output {
        let (n, n_p) = (self.pair.n, self.pair.n_p);
        // Per row of a block: the probabilities, and ∂L/∂P then ∂L/∂S.
        let mut p = vec![0.0f32; ROWS * n_p];
        let mut ds = vec![0.0f32; ROWS * n_p];
        let mut lanes = vec![0.0f32; ROWS * self.pair.hd * LANES];
        let mut i = 0;
        while i < n {
            if n - i >= ROWS {
                self.block::<S, ROWS>(simd, i, &mut p, &mut ds, &mut lanes);
                i += ROWS;
            } else {
                self.block::<S, 1>(simd, i, &mut p, &mut ds, &mut lanes);
                i += 1;
            }
        }
    }
}

impl HeadGrad<'_, '_> {
    /// Rows `first..first + R`.
    #[inline(always)]
    fn block<S: Simd, const R: usize>(
        &mut self,
        simd: S,
        first: usize,
        p: &mut [f32],
        ds: &mut [f32],
        lanes: &mut [f32],
    ) {
        let pair = self.pair;
        let (n_p, hd, scale) = (pair.n_p, pair.hd, pair.scale);
        let w = S::F32_LANES;
        let row_regs = n_p / w;
        // Past the block's last visible key the probabilities, and so ∂L/∂S, are exactly 0:
        // those keys would add 0 to every sum and gradient, and are skipped.
        let seen = pair
            .visible
            .map_or(n_p, |v| kernels::block_keys(&v[first..first + R], n_p));
        let seen_regs = seen / w;
        let (kt, _) = S::as_simd_f32s(pair.kt);
        let (vt, _) = S::as_simd_f32s(pair.vt);
        let q: [&[f32]; R] = std::array::from_fn(|r| &self.q[(first + r) * hd..][..hd]);
        let g: [&[f32]; R] = std::array::from_fn(|r| {
            &self.grad[self.grad_at + (first + r) * self.grad_stride..][..hd]
        });
        let zero = simd.splat_f32s(0.0);
        // Scores (as the forward kernel sums them) and ∂L/∂P = G·Vᵀ, a register of keys at a
        // time, both chains of FMAs over the head dimension in order.
        for jc in 0..seen_regs {
            let mut s = [zero; R];
            let mut dp = [zero; R];
            for d in 0..hd {
                let k = kt[d * row_regs + jc];
                let v = vt[d * row_regs + jc];
                for r in 0..R {
                    s[r] = simd.mul_add_f32s(simd.splat_f32s(q[r][d]), k, s[r]);
                    dp[r] = simd.mul_add_f32s(simd.splat_f32s(g[r][d]), v, dp[r]);
                }
            }
            for r in 0..R {
                let (row, _) = S::as_mut_simd_f32s(&mut p[r * n_p..(r + 1) * n_p]);
                row[jc] = s[r];
                let (row, _) = S::as_mut_simd_f32s(&mut ds[r * n_p..(r + 1) * n_p]);
                row[jc] = dp[r];
            }
        }
        for r in 0..R {
            let row = first + r;
            let p = &mut p[r * n_p..][..seen];
            kernels::softmax(simd, p, &pair.mask[row * n_p..][..seen], scale);
            let ds = &mut ds[r * n_p..][..seen];
            // rowsum(P ⊙ ∂L/∂P), then ∂L/∂S in place of ∂L/∂P.
            let mut acc = [0.0f32; LANES];
            for (pc, dc) in p.chunks_exact(LANES).zip(ds.chunks_exact(LANES)) {
                for l in 0..LANES {
                    acc[l] = pc[l].mul_add(dc[l], acc[l]);
                }
            }
            let total = lane_sum(&acc);
            for (d, &pj) in ds.iter_mut().zip(p.iter()) {
                *d = pj * (*d - total);
            }
        }
        // ∂L/∂Q = ∂L/∂S·K/√hd in LANES partial sums (key j into sum j mod LANES); the key and
        // value gradients take the block's rows in order, each an FMA.
        let regs = LANES / w;
        let (dkt, _) = S::as_mut_simd_f32s(self.dkt);
        let (dvt, _) = S::as_mut_simd_f32s(self.dvt);
        for d in 0..hd {
            let qd: [S::f32s; R] = std::array::from_fn(|r| simd.splat_f32s(q[r][d] * scale));
            let gd: [S::f32s; R] = std::array::from_fn(|r| simd.splat_f32s(g[r][d]));
            let mut acc = [[zero; LANES]; R];
            for jc in (0..seen_regs).step_by(regs) {
                for k in 0..regs {
                    let at = d * row_regs + jc + k;
                    let key = kt[at];
                    let mut dk = dkt[at];
                    let mut dv = dvt[at];
                    for r in 0..R {
                        let (s_row, _) = S::as_simd_f32s(&ds[r * n_p..(r + 1) * n_p]);
                        let (p_row, _) = S::as_simd_f32s(&p[r * n_p..(r + 1) * n_p]);
                        acc[r][k] = simd.mul_add_f32s(s_row[jc + k], key, acc[r][k]);
                        dk = simd.mul_add_f32s(qd[r], s_row[jc + k], dk);
                        dv = simd.mul_add_f32s(gd[r], p_row[jc + k], dv);
                    }
                    dkt[at] = dk;
                    dvt[at] = dv;
                }
            }
            for (r, sums) in acc.iter().enumerate() {
                let at = (r * hd + d) * LANES;
                let (lane_regs, _) = S::as_mut_simd_f32s(&mut lanes[at..at + LANES]);
                lane_regs.copy_from_slice(&sums[..regs]);
            }
        }
        for r in 0..R {
            for d in 0..hd {
                let at = (r * hd + d) * LANES;
                let sums: &[f32; LANES] = lanes[at..at + LANES].try_into().expect("LANES");
                self.dq[(first + r) * hd + d] = lane_sum(sums) * scale;
            }
        }
    }
}

/// Elements per task of the element-wise kernels: every task's share is fixed by the length
/// alone (the results do not depend on it anyway: no sums).
const CHUNK: usize = 1 << 14;

/// The SwiGLU gate `silu(g)·u` element by element ([`kernels::swiglu_into`]), on the pool.
pub(crate) fn swiglu(gate: &[f32], up: &[f32]) -> Vec<f32> {
    use rayon::prelude::*;
    assert_eq!(gate.len(), up.len(), "gate and up");
    let mut out = vec![0.0f32; gate.len()];
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, o)| {
        let at = c * CHUNK;
        kernels::swiglu_into(&gate[at..at + o.len()], &up[at..at + o.len()], o);
    });
    out
}

/// The gradients of [`swiglu`]'s inputs from that of its output `dy`, in one pass: with
/// `σ = σ(g)`, `∂g = dy·u·σ·(1 + g·(1 − σ))` and `∂u = dy·g·σ`.
pub(crate) fn swiglu_backward(gate: &[f32], up: &[f32], dy: &[f32]) -> (Vec<f32>, Vec<f32>) {
    use rayon::prelude::*;
    assert_eq!(gate.len(), up.len(), "gate and up");
    assert_eq!(gate.len(), dy.len(), "output gradient");
    let mut dg = vec![0.0f32; gate.len()];
    let mut du = vec![0.0f32; gate.len()];
    dg.par_chunks_mut(CHUNK)
        .zip(du.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(c, (dg, du))| {
            let at = c * CHUNK;
            let len = dg.len();
            let (g, u, dy) = (&gate[at..at + len], &up[at..at + len], &dy[at..at + len]);
            tvcache_types::entropy::vectorized(
                #[inline(always)]
                || {
                    for i in 0..len {
                        let denominator = 1.0 + kernels::exp(-g[i]);
                        let s = 1.0 / denominator;
                        dg[i] = dy[i] * u[i] * s * (1.0 + g[i] * (1.0 - s));
                        du[i] = dy[i] * (g[i] / denominator);
                    }
                },
            );
        });
    (dg, du)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::Init;

    fn input(batch: usize, heads: usize, kv_heads: usize, n: usize, hd: usize) -> HostAttention {
        let mut init = Init::new(11);
        let q = init.normals(batch * n * heads * hd, 1.0);
        let k = init.normals(batch * n * kv_heads * hd, 1.0);
        let v = init.normals(batch * n * kv_heads * hd, 1.0);
        let rope = Rotary {
            cos: init.normals(n * hd, 1.0).into(),
            sin: init.normals(n * hd, 1.0).into(),
        };
        let positions: Vec<usize> = (0..n).collect();
        let mask = crate::llama::attention_mask(&positions, &positions, n - 3).into();
        HostAttention::new(&q, &k, &v, &rope, mask, batch, heads, kv_heads, n, hd)
    }

    /// The gradient has the same bits at every vector width the CPU has.
    #[test]
    fn every_width_gives_the_same_gradient_bits() {
        let attention = input(2, 4, 2, 37, 12);
        let grad = Init::new(12).normals(2 * 37 * 4 * 12, 1.0);
        let base = attention.backward_on(&grad, Width::Baseline, Keys::Visible);
        for width in [Width::Widest, Width::Avx2] {
            let got = attention.backward_on(&grad, width, Keys::Visible);
            assert_same_bits(&got, &base, &format!("{width:?}"));
        }
    }

    /// Every gradient of `got` has the bits of `want`'s.
    fn assert_same_bits(got: &AttentionGrads, want: &AttentionGrads, what: &str) {
        for (name, a, b) in [
            ("dq", &got.dq, &want.dq),
            ("dk", &got.dk, &want.dk),
            ("dv", &got.dv, &want.dv),
        ] {
            assert_eq!(a.len(), b.len(), "{name} at {what}");
            let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "{name} at {what}");
        }
    }

    /// Skipping the keys past a block's last visible one changes no bit of the gradient.
    #[test]
    fn skipping_hidden_keys_changes_no_gradient_bit() {
        let attention = input(2, 4, 2, 70, 8);
        let grad = Init::new(13).normals(2 * 70 * 4 * 8, 1.0);
        for width in [Width::Widest, Width::Avx2, Width::Baseline] {
            let every = attention.backward_on(&grad, width, Keys::All);
            let visible = attention.backward_on(&grad, width, Keys::Visible);
            assert_same_bits(&visible, &every, &format!("{width:?}"));
        }
    }

    /// The gradient against central differences of `Σ out ⊙ grad` in the queries, keys and
    /// values, on the host kernel alone (f64 loss, step 1e-2 on unit-scale inputs).
    #[test]
    fn gradient_matches_finite_differences() {
        let (batch, heads, kv_heads, n, hd) = (1, 2, 1, 9, 4);
        let mut init = Init::new(21);
        let q = init.normals(batch * n * heads * hd, 1.0);
        let k = init.normals(batch * n * kv_heads * hd, 1.0);
        let v = init.normals(batch * n * kv_heads * hd, 1.0);
        let angles: Vec<f32> = init.normals(n * hd, 1.0);
        let rope = Rotary {
            cos: angles.iter().map(|a| a.cos()).collect(),
            sin: angles.iter().map(|a| a.sin()).collect(),
        };
        let positions: Vec<usize> = (0..n).collect();
        let mask: Arc<[bool]> = crate::llama::attention_mask(&positions, &positions, 6).into();
        let grad = init.normals(batch * n * heads * hd, 1.0);
        let loss = |q: &[f32], k: &[f32], v: &[f32]| -> f64 {
            let a = HostAttention::new(q, k, v, &rope, mask.clone(), batch, heads, kv_heads, n, hd);
            a.forward()
                .iter()
                .zip(&grad)
                .map(|(&o, &g)| f64::from(o) * f64::from(g))
                .sum()
        };
        let got = HostAttention::new(
            &q,
            &k,
            &v,
            &rope,
            mask.clone(),
            batch,
            heads,
            kv_heads,
            n,
            hd,
        )
        .backward(&grad);
        let h = 1e-2f32;
        let check = |which: usize, analytic: &[f32]| {
            for i in 0..analytic.len() {
                let mut inputs = [q.clone(), k.clone(), v.clone()];
                inputs[which][i] += h;
                let up = loss(&inputs[0], &inputs[1], &inputs[2]);
                inputs[which][i] -= 2.0 * h;
                let down = loss(&inputs[0], &inputs[1], &inputs[2]);
                let numeric = (up - down) / (2.0 * f64::from(h));
                let diff = (numeric - f64::from(analytic[i])).abs();
                assert!(
                    diff < 2e-3,
                    "input {which}[{i}]: {numeric} vs {}",
                    analytic[i]
                );
            }
        };
        check(0, &got.dq);
        check(1, &got.dk);
        check(2, &got.dv);
    }

    /// SwiGLU's gradient against central differences.
    #[test]
    fn swiglu_gradient_matches_finite_differences() {
        let mut init = Init::new(31);
        let gate = init.normals(40, 2.0);
        let up = init.normals(40, 1.0);
        let dy = init.normals(40, 1.0);
        let (dg, du) = swiglu_backward(&gate, &up, &dy);
        let h = 1e-2f32;
        let f = |g: f32, u: f32| f64::from(g) / (1.0 + (-f64::from(g)).exp()) * f64::from(u);
        for i in 0..40 {
            let d = f64::from(dy[i]);
            let num_g = (f(gate[i] + h, up[i]) - f(gate[i] - h, up[i])) / (2.0 * f64::from(h)) * d;
            let num_u = (f(gate[i], up[i] + h) - f(gate[i], up[i] - h)) / (2.0 * f64::from(h)) * d;
            assert!((num_g - f64::from(dg[i])).abs() < 1e-3, "gate[{i}]");
            assert!((num_u - f64::from(du[i])).abs() < 1e-3, "up[{i}]");
        }
    }
}
