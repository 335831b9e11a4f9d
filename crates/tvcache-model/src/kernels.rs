//! Host kernels of the inference forward: attention (scores, mask, softmax, value product, and
//! the probabilities of chosen query rows), the SwiGLU gate `silu(g) ⊙ u`, and the projections'
//! matmul against weights packed once per model.
//!
//! burn-flex runs the exponential of softmax and SiLU as a scalar libm call per element and its
//! fused attention as one small `gemm` pair per head; at this repository's sizes (hd = 12–32,
//! a few hundred tokens) that is most of a forward. These kernels work on the tensors' host
//! data instead, loop over keys in blocks the compiler vectorises, take the exponential from a
//! branch-free polynomial ([`exp`]) and spread the heads over burn-flex's own thread pool.
//! Training reaches the attention and SwiGLU kernels through `grad.rs`, whose backward they
//! do not know about; everything else under autodiff is burn's ops (`llama.rs`).
//!
//! **Bit-identical at every vector width.** The loops run compiled for AVX-512 or AVX2 + FMA
//! where the CPU has them and for the SSE2 baseline elsewhere (pulp's run-time dispatch). Every product-sum is a chain of
//! fused multiply-adds (`f32::mul_add`, one rounding, the same in hardware and in libm) in a
//! fixed order: a score accumulates over the head dimension in order; a value-product and a
//! softmax sum accumulate in [`LANES`] partial sums, element `j` into lane `j mod LANES`, added
//! in lane order. No result depends on how many lanes a register holds, so every CPU gives the
//! same numbers and `reproduce --check` can compare them exactly.

use std::ops::Range;
use std::time::{Duration, Instant};

use pulp::{Scalar, Simd, WithSimd};
use tvcache_types::entropy::{
    LANES, mean_x_ln_x_of_heads_before, readable_prefix_len, rows_sum_at, rows_sum_chunk,
    vectorized,
};

/// Query rows per block: the scores of a block share every load of the keys.
const ROWS: usize = 4;
// `Head::with_simd` runs a short last block as a block of 3, 2 or 1 rows.
const _: () = assert!(ROWS == 4);

/// The largest head dimension the attention kernel takes (LLaMA's and OpenVLA's is 128).
pub const MAX_HEAD_DIM: usize = 256;

/// `e^x` for `f32`, branch-free and vectorisable; relative error below 3e-7 (a few ulp).
///
/// Splits `x = n·ln 2 + r`, `|r| ≤ ln 2 / 2`, with `n` rounded to nearest by adding
/// `1.5·2²³` (which leaves `n` in the low bits of the sum), evaluates `e^r` by a degree-6
/// polynomial in Horner form (Cephes' `expf` minimax coefficients; the last is ½ in `f32`), and
/// scales by `2ⁿ` through the exponent bits. Below −87.3 the result is 0 (also for −∞, a masked
/// score); above 88 it stays at `e^88 ≈ 1.65e38`.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    // ln 2 in two parts, so n·LN2_HI is exact for |n| ≤ 2⁸.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const SHIFT: f32 = 12_582_912.0;
    const LOW: f32 = -87.3;
    const HIGH: f32 = 88.0;
    let c = x.clamp(LOW, HIGH);
    let shifted = c * LOG2_E + SHIFT;
    let n = shifted - SHIFT;
    let r = n.mul_add(-LN2_LO, n.mul_add(-LN2_HI, c));
    let mut p = 1.987_569_1e-4_f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    p = p.mul_add(r, 0.5);
    let y = (p * r).mul_add(r, r) + 1.0;
    // 2ⁿ, n ∈ [−126, 127] read from the shifted sum's low bits, as an exponent field; the
    // integer arithmetic wraps nowhere in that range.
    let n_bits = shifted.to_bits().wrapping_sub(SHIFT.to_bits());
    let scale = f32::from_bits(n_bits.wrapping_add(127) << 23);
    if x < LOW { 0.0 } else { y * scale }
}

/// The SwiGLU gate `silu(g)·u = g·σ(g)·u`, `σ(g) = 1 / (1 + e^(−g))`, element by element.
pub fn swiglu(gate: &[f32], up: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0f32; gate.len()];
    swiglu_into(gate, up, &mut out);
    out
}

/// [`swiglu`] written into `out` (the same length as `gate` and `up`).
pub fn swiglu_into(gate: &[f32], up: &[f32], out: &mut [f32]) {
    debug_assert_eq!(gate.len(), up.len());
    debug_assert_eq!(gate.len(), out.len());
    vectorized(
        #[inline(always)]
        || {
            for ((o, &g), &u) in out.iter_mut().zip(gate).zip(up) {
                *o = g / (1.0 + exp(-g)) * u;
            }
        },
    );
}

/// One attention call: queries, keys and values of every head, the mask, and which query rows'
/// probabilities to keep.
#[derive(Debug, Clone)]
pub struct AttentionInput<'a> {
    /// `[B, N_H, n_q, hd]`.
    pub q: &'a [f32],
    /// The keys transposed, `[B, N_KV, hd, padded_keys(n_k)]`, zero beyond `n_k`
    /// ([`transpose_keys`]).
    pub kt: &'a [f32],
    /// The values transposed, `[B, N_KV, hd, padded_keys(n_k)]`, zero beyond `n_k`.
    pub vt: &'a [f32],
    /// `[n_q, n_k]`, `true` where the query may not see the key; the same for every head.
    pub mask: &'a [bool],
    /// Batch `B`.
    pub batch: usize,
    /// Query heads `N_H`.
    pub heads: usize,
    /// Key/value heads `N_KV` (query head `h` reads key/value head `h / (N_H / N_KV)`).
    pub kv_heads: usize,
    /// Query rows `n_q`.
    pub n_q: usize,
    /// Keys `n_k`.
    pub n_k: usize,
    /// Head dimension `hd`.
    pub hd: usize,
    /// The query rows whose probabilities are returned.
    pub keep: Option<Range<usize>>,
}

/// What [`attention`] returns.
#[derive(Debug, Clone)]
pub struct AttentionOutput {
    /// `softmax(q·kᵀ/√hd + mask)·v`, heads concatenated: `[B, n_q, N_H·hd]`.
    pub out: Vec<f32>,
    /// The probabilities of the kept rows, `[B, N_H, keep.len(), n_k]`; empty without `keep`.
    pub probs: Vec<f32>,
}

/// Keys are padded to a multiple of this: two registers of the widest vector unit (AVX-512's
/// 16 lanes), and a whole number of [`LANES`] blocks.
const KEY_PAD: usize = 32;

/// Scaled dot-product attention with grouped key/value heads (keys are never repeated), the
/// `(batch, head)` pairs spread over the thread pool.
pub fn attention(input: &AttentionInput<'_>) -> AttentionOutput {
    let mut probs = Vec::new();
    let out = attention_on(input, &mut probs, Width::Widest, Keys::All);
    AttentionOutput { out, probs }
}

/// [`attention`]'s output for training: the same bits, but each block of query rows reads the
/// keys only up to the last one any of its rows may see ([`Keys::Visible`]).
pub(crate) fn attention_visible(input: &AttentionInput<'_>) -> Vec<f32> {
    attention_on(input, &mut Vec::new(), Width::Widest, Keys::Visible)
}

/// Which keys the kernels compute a query row's scores against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Keys {
    /// Every key, hidden or not: the work the exact FLOP count charges (`crate::flops`), which
    /// inference runs.
    All,
    /// A block's keys only up to the last one any of its rows may see ([`block_keys`]), as
    /// training runs. Past it a row's probabilities are exactly 0 (a masked score's
    /// exponential is 0) and adding `0·v` changes no sum, so the bits are those of [`Keys::All`].
    Visible,
}

/// [`attention`] writing the kept rows' probabilities into `probs` (resized to
/// `B·N_H·keep.len()·n_k`; a buffer kept across calls is not cleared, only overwritten), and
/// returning the output `[B, n_q, N_H·hd]`.
pub fn attention_into(input: &AttentionInput<'_>, probs: &mut Vec<f32>) -> Vec<f32> {
    attention_on(input, probs, Width::Widest, Keys::All)
}

/// Which vector unit the kernels are compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Width {
    /// AVX-512 where the CPU has it, else AVX2 + FMA where it has that.
    Widest,
    /// AVX2 + FMA where the CPU has it, for the tests that compare widths.
    #[cfg_attr(not(test), allow(dead_code))]
    Avx2,
    /// The baseline (SSE2 on x86-64), for the tests that compare widths.
    #[cfg_attr(not(test), allow(dead_code))]
    Baseline,
}

/// What both attention kernels derive from their input, checked.
struct Prepared {
    batch: usize,
    heads: usize,
    kv_heads: usize,
    n_q: usize,
    n_k: usize,
    hd: usize,
    /// The kept query rows (empty for none).
    keep: Range<usize>,
    /// Query heads per key/value head.
    group: usize,
    /// Keys padded ([`padded_keys`]); padded keys are masked and their keys and values zero.
    n_kp: usize,
    /// [`additive_mask`].
    mask: Vec<f32>,
    /// Per query row, one past the last key it may see ([`visible_keys`]), for
    /// [`Keys::Visible`]; empty for [`Keys::All`].
    visible: Vec<usize>,
    /// Values of one key/value head's transposed keys: `hd · n_kp`.
    block: usize,
    /// `1/√hd`.
    scale: f32,
}

fn prepare(input: &AttentionInput<'_>, keys: Keys) -> Prepared {
    let &AttentionInput {
        batch,
        heads,
        kv_heads,
        n_q,
        n_k,
        hd,
        ..
    } = input;
    assert!(
        hd <= MAX_HEAD_DIM,
        "head dimension {hd} above {MAX_HEAD_DIM}"
    );
    let n_kp = padded_keys(n_k);
    let block = hd * n_kp;
    assert_eq!(input.kt.len(), batch * kv_heads * block, "transposed keys");
    assert_eq!(
        input.vt.len(),
        batch * kv_heads * block,
        "transposed values"
    );
    Prepared {
        batch,
        heads,
        kv_heads,
        n_q,
        n_k,
        hd,
        keep: input.keep.clone().unwrap_or(0..0),
        group: heads / kv_heads,
        n_kp,
        mask: additive_mask(input.mask, n_q, n_k),
        visible: match keys {
            Keys::All => Vec::new(),
            Keys::Visible => input.mask.chunks_exact(n_k).map(visible_keys).collect(),
        },
        block,
        scale: 1.0 / (hd as f32).sqrt(),
    }
}

/// `probs` resized to `needed` values (a buffer kept across calls is not cleared, only
/// overwritten).
fn size_kept(probs: &mut Vec<f32>, needed: usize) {
    if probs.len() > needed {
        probs.truncate(needed);
    } else {
        probs.resize(needed, 0.0);
    }
}

fn attention_on(
    input: &AttentionInput<'_>,
    probs: &mut Vec<f32>,
    width: Width,
    keys: Keys,
) -> Vec<f32> {
    let p = prepare(input, keys);
    let (batch, heads, kv_heads, n_q, n_k, hd) = (p.batch, p.heads, p.kv_heads, p.n_q, p.n_k, p.hd);
    let (keep, group, n_kp, block, scale) = (p.keep, p.group, p.n_kp, p.block, p.scale);
    let mask = p.mask;
    // Each head writes its kept rows straight into its part of `probs`, every value of it.
    size_kept(probs, batch * heads * keep.len() * n_k);
    let run = |bh: usize, probs: &mut [f32]| {
        let (b, h) = (bh / heads, bh % heads);
        let kv = (b * kv_heads + h / group) * block;
        let (kt, vt) = (&input.kt[kv..kv + block], &input.vt[kv..kv + block]);
        let at = bh * n_q * hd;
        let head = Head {
            q: &input.q[at..at + n_q * hd],
            kt,
            vt,
            mask: &mask,
            visible: (keys == Keys::Visible).then_some(&p.visible[..]),
            n_q,
            n_k,
            n_kp,
            hd,
            scale,
            keep: keep.clone(),
            probs,
        };
        dispatch(head, width)
    };
    let per_head: Vec<Vec<f32>> = if probs.is_empty() {
        on_pool(batch * heads, |bh| run(bh, &mut []))
    } else {
        use rayon::prelude::*;
        probs
            .par_chunks_mut(keep.len() * n_k)
            .enumerate()
            .map(|(bh, p)| run(bh, p))
            .collect()
    };
    // [B, N_H, n_q, hd] per head → [B, n_q, N_H·hd]
    let mut out = vec![0.0f32; batch * n_q * heads * hd];
    for (bh, o) in per_head.into_iter().enumerate() {
        let (b, h) = (bh / heads, bh % heads);
        for i in 0..n_q {
            let dst = (b * n_q + i) * heads * hd + h * hd;
            out[dst..dst + hd].copy_from_slice(&o[i * hd..(i + 1) * hd]);
        }
    }
    out
}

/// The mask as an additive term, `[n_q, padded_keys(n_k)]`, −∞ where masked or padded:
/// `s·scale + m` in one rounding is `s·scale` where `m = 0` and −∞ where `m = −∞`.
pub(crate) fn additive_mask(mask: &[bool], n_q: usize, n_k: usize) -> Vec<f32> {
    let n_kp = padded_keys(n_k);
    let mut out = vec![f32::NEG_INFINITY; n_q * n_kp];
    for (row, seen) in out.chunks_exact_mut(n_kp).zip(mask.chunks_exact(n_k)) {
        for (m, &hidden) in row.iter_mut().zip(seen) {
            *m = if hidden { f32::NEG_INFINITY } else { 0.0 };
        }
    }
    out
}

/// What [`attention_with_entropy`] returns.
#[derive(Debug, Clone)]
pub struct EntropyAttention {
    /// As [`AttentionOutput::out`].
    pub out: Vec<f32>,
    /// Per query row, `Σ_k p̄_k ln p̄_k` of its probabilities averaged over the heads
    /// (`p̄ = (p⁰ + p¹ + …)/N_H`, the heads added in order), `[B, n_q]`.
    pub mean_x_ln_x: Vec<f64>,
    /// CPU time spent outside the head kernels on the sums, over every task: finding each row's
    /// last visible key. The heads' sums and `Σ p̄ ln p̄` are taken inside the kernel
    /// ([`HeadGroup`]), so their time is not in it.
    pub entropy_cpu: Duration,
}

/// About this many query rows per task of [`attention_with_entropy`]. Measured against
/// [`attention_into`] on the 8-layer policy's shape (282 rows and keys, 8 heads of 12, 2
/// threads, AMD EPYC with AVX-512): 32 rows a task cost 3–9 % more time than it, 48–96 rows
/// 0–5 %, two tasks of 141 rows 12–19 % (`docs/method.md`, "Capture cost").
const ENTROPY_ROWS: usize = 64;

/// The query rows of each task of [`attention_with_entropy`]: about `ENTROPY_ROWS` each, as
/// many blocks as a multiple of `threads` so that they share the threads evenly, and each a
/// whole number of the kernel's `ROWS`-row blocks but the last, so that no row runs alone.
fn row_blocks(n_q: usize, threads: usize) -> Vec<Range<usize>> {
    let threads = threads.max(1);
    let units = n_q.div_ceil(ROWS);
    let blocks = n_q.div_ceil(ENTROPY_ROWS * threads).max(1) * threads;
    let blocks = blocks.min(units);
    (0..blocks)
        .map(|b| (b * units / blocks * ROWS).min(n_q)..((b + 1) * units / blocks * ROWS).min(n_q))
        .collect()
}

/// [`attention_into`] that also returns, per query row, `Σ p̄ ln p̄` of the head-averaged
/// probabilities (VLA-Cache's layer entropy is their mean, `planned::full_attention_entropy`).
///
/// The work is split by blocks of query rows instead of by heads: a task runs every head on
/// each block of 4 of its rows, up to [`HEAD_GROUP`] heads one after the other ([`HeadGroup`]),
/// and adds their probabilities of a row while they are in the core's cache, so no
/// `[N_H, n_q, n_k]` block goes through memory. Each row's numbers are those [`attention_into`]
/// computes (a head's rows do not depend on which other rows it runs with), so the output and
/// the kept rows have the same bits; the sums those of `full_attention_entropy` on the kept
/// probabilities.
///
/// `sums` holds the running head sums of every row between groups, `[B, n_q, n_k]`, when there
/// are more heads than one group takes (otherwise it is emptied: the sums stay in registers): a
/// buffer kept across calls (resized, never cleared; the first group overwrites every value of
/// its rows that the sums read), so a call neither allocates nor zeroes it. The last group adds
/// its probabilities and takes the row's sums in one pass, without writing them back.
///
/// Its cost over [`attention_into`] on the same input: `cargo bench -p tvcache-model --bench
/// capture`.
pub fn attention_with_entropy(
    input: &AttentionInput<'_>,
    probs: &mut Vec<f32>,
    sums: &mut Vec<f32>,
) -> EntropyAttention {
    entropy_on(input, probs, sums, Width::Widest)
}

fn entropy_on(
    input: &AttentionInput<'_>,
    probs: &mut Vec<f32>,
    sums: &mut Vec<f32>,
    width: Width,
) -> EntropyAttention {
    let p = prepare(input, Keys::All);
    let (batch, heads, kv_heads, n_q, n_k, hd) = (p.batch, p.heads, p.kv_heads, p.n_q, p.n_k, p.hd);
    let (keep, group, n_kp, block, scale) = (p.keep, p.group, p.n_kp, p.block, p.scale);
    let mask = p.mask;
    let ranges = row_blocks(n_q, rayon::current_num_threads());
    let blocks = ranges.len();
    struct Done {
        x_ln_x: Vec<f64>,
        kept: Vec<f32>,
        kept_rows: Range<usize>,
        cpu: Duration,
    }
    // Each task's rows of the output and of the head sums, in task order: the rows of a task
    // are contiguous in both, `[B, n_q, N_H·hd]` and `[B, n_q, n_k]`. Heads that fit one group
    // need no sums.
    let sum_row = if heads > HEAD_GROUP { n_k } else { 0 };
    size_kept(sums, batch * n_q * sum_row);
    let mut out = vec![0.0f32; batch * n_q * heads * hd];
    let mut parts: Vec<(&mut [f32], &mut [f32])> = Vec::with_capacity(batch * blocks);
    let (mut out_rest, mut sums_rest) = (&mut out[..], &mut sums[..]);
    for _ in 0..batch {
        for rows in &ranges {
            let (o, o_rest) = std::mem::take(&mut out_rest).split_at_mut(rows.len() * heads * hd);
            let (s, s_rest) = std::mem::take(&mut sums_rest).split_at_mut(rows.len() * sum_row);
            parts.push((o, s));
            (out_rest, sums_rest) = (o_rest, s_rest);
        }
    }
    let run = |task: usize, out: &mut [f32], sum: &mut [f32]| {
        let (b, rows) = (task / blocks, ranges[task % blocks].clone());
        let len = rows.len();
        let kept_rows =
            keep.start.max(rows.start)..keep.end.min(rows.end).max(keep.start.max(rows.start));
        // Past its last visible key a row's probabilities are zero in every head (a masked
        // score's exponential is exactly 0): the sums skip them, to the same bits.
        let start = Instant::now();
        let visible: Vec<usize> = rows
            .clone()
            .map(|i| visible_keys(&input.mask[i * n_k..(i + 1) * n_k]))
            .collect();
        let cpu = start.elapsed();
        let head = |h: usize| {
            let bh = b * heads + h;
            let kv = (b * kv_heads + h / group) * block;
            let at = (bh * n_q + rows.start) * hd;
            Head {
                q: &input.q[at..at + len * hd],
                kt: &input.kt[kv..kv + block],
                vt: &input.vt[kv..kv + block],
                mask: &mask[rows.start * n_kp..rows.end * n_kp],
                visible: None,
                n_q: len,
                n_k,
                n_kp,
                hd,
                scale,
                keep: 0..0,
                probs: &mut [],
            }
        };
        // The heads' probabilities are added where they are made, a group of heads at a time
        // (`HeadGroup`): the same additions in the same head order as one head after another.
        let mut x_ln_x = vec![0.0f32; len];
        let local_kept = kept_rows.start - rows.start..kept_rows.end - rows.start;
        let mut kept = vec![0.0f32; heads * local_kept.len() * n_k];
        for g in (0..heads).step_by(HEAD_GROUP) {
            let g = g..(g + HEAD_GROUP).min(heads);
            let group = HeadGroup {
                heads: g.clone().map(head).collect(),
                first: g.start,
                last: g.end == heads,
                sums: &mut *sum,
                visible: &visible,
                count: heads as f32,
                x_ln_x: &mut x_ln_x,
                kept_rows: local_kept.clone(),
                kept: &mut kept,
            };
            for (h, o) in g.zip(dispatch(group, width)) {
                for r in 0..len {
                    out[(r * heads + h) * hd..][..hd].copy_from_slice(&o[r * hd..(r + 1) * hd]);
                }
            }
        }
        Done {
            x_ln_x: x_ln_x.into_iter().map(f64::from).collect(),
            kept,
            kept_rows,
            cpu,
        }
    };
    // The global pool, as `on_pool`, which cannot hand each task its own rows.
    let done: Vec<Done> = {
        use rayon::prelude::*;
        parts
            .into_par_iter()
            .enumerate()
            .map(|(task, (out, sum))| run(task, out, sum))
            .collect()
    };
    size_kept(probs, batch * heads * keep.len() * n_k);
    let mut mean_x_ln_x = Vec::with_capacity(batch * n_q);
    let mut entropy_cpu = Duration::ZERO;
    for (task, d) in done.into_iter().enumerate() {
        let b = task / blocks;
        mean_x_ln_x.extend_from_slice(&d.x_ln_x);
        entropy_cpu += d.cpu;
        let n = d.kept_rows.len();
        for h in 0..heads {
            for (i, r) in d.kept_rows.clone().enumerate() {
                let dst = ((b * heads + h) * keep.len() + r - keep.start) * n_k;
                let src = (h * n + i) * n_k;
                probs[dst..dst + n_k].copy_from_slice(&d.kept[src..src + n_k]);
            }
        }
    }
    EntropyAttention {
        out,
        mean_x_ln_x,
        entropy_cpu,
    }
}

/// One past the last key a query row may see (`mask` is its row of [`AttentionInput::mask`],
/// `true` where hidden); 0 for a row that sees none. Whole blocks of hidden keys at the end are
/// compared at once.
pub(crate) fn visible_keys(mask: &[bool]) -> usize {
    const BLOCK: usize = 16;
    let mut end = mask.len();
    while end >= BLOCK && mask[end - BLOCK..end] == [true; BLOCK] {
        end -= BLOCK;
    }
    while end > 0 && mask[end - 1] {
        end -= 1;
    }
    end
}

/// Runs `op` compiled for the widest vector unit the CPU has that `width` and
/// `TVCACHE_MAX_ISA` (`tvcache_types::simd::ceiling`) allow, else for the baseline.
#[inline(always)]
pub(crate) fn dispatch<Op: WithSimd>(op: Op, width: Width) -> Op::Output {
    #[cfg(target_arch = "x86_64")]
    {
        use tvcache_types::simd::{Isa, ceiling};
        let top = ceiling();
        if width == Width::Widest
            && top >= Isa::Avx512
            && let Some(simd) = pulp::x86::V4::try_new()
        {
            return Simd::vectorize(simd, op);
        }
        if width != Width::Baseline
            && top >= Isa::Avx2
            && let Some(simd) = pulp::x86::V3::try_new()
        {
            return Simd::vectorize(simd, op);
        }
    }
    Simd::vectorize(Scalar::new(), op)
}

/// `f(i)` for `i < n`, in order, on rayon's global pool: the one burn-flex runs its kernels
/// on, so the two never oversubscribe the cores.
pub(crate) fn on_pool<T: Send>(n: usize, f: impl Fn(usize) -> T + Sync + Send) -> Vec<T> {
    use rayon::prelude::*;
    (0..n).into_par_iter().map(f).collect()
}

/// The key count `n_k` padded to a multiple of [`KEY_PAD`]: the row length of the transposed
/// keys and values [`attention`] reads.
pub fn padded_keys(n_k: usize) -> usize {
    n_k.div_ceil(KEY_PAD) * KEY_PAD
}

/// Keys (or values) of `groups` heads, `[groups, n, hd]` rows → `[groups, hd, padded_keys(n)]`
/// columns, zero beyond `n`: the layout [`attention`] reads.
pub fn transpose_keys(x: &[f32], groups: usize, n: usize, hd: usize) -> Vec<f32> {
    let n_p = padded_keys(n);
    let mut t = vec![0.0f32; groups * hd * n_p];
    for g in 0..groups {
        let (x, t) = (&x[g * n * hd..(g + 1) * n * hd], &mut t[g * hd * n_p..]);
        for j in 0..n {
            for d in 0..hd {
                t[d * n_p + j] = x[j * hd + d];
            }
        }
    }
    t
}

/// One head's attention.
struct Head<'a> {
    /// `[n_q, hd]`.
    q: &'a [f32],
    /// `[hd, n_kp]`.
    kt: &'a [f32],
    /// `[hd, n_kp]`.
    vt: &'a [f32],
    /// `[n_q, n_kp]`, additive.
    mask: &'a [f32],
    /// `[n_q]`: per row, one past the last key it may see, to skip the keys past a block's
    /// last visible one ([`Keys::Visible`]); `None` reads every key.
    visible: Option<&'a [usize]>,
    n_q: usize,
    n_k: usize,
    n_kp: usize,
    hd: usize,
    scale: f32,
    keep: Range<usize>,
    /// The kept rows' probabilities, `[keep.len(), n_k]`, every value overwritten.
    probs: &'a mut [f32],
}

impl WithSimd for Head<'_> {
    /// The head's output `[n_q, hd]` (the kept rows' probabilities go to `probs`).
    type Output = Vec<f32>;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> Self::Output {
        let (n_q, n_k, n_kp, hd) = (self.n_q, self.n_k, self.n_kp, self.hd);
        let mut out = vec![0.0f32; n_q * hd];
        let mut scores = vec![0.0f32; ROWS * n_kp];
        let mut lanes = vec![0.0f32; ROWS * hd * LANES];
        let mut i = 0;
        while i < n_q {
            let rows = (n_q - i).min(ROWS);
            self.rows(simd, i, rows, &mut scores, &mut lanes, &mut out);
            for r in 0..rows {
                if !self.keep.contains(&(i + r)) {
                    continue;
                }
                let (at, row) = ((i + r - self.keep.start) * n_k, &scores[r * n_kp..][..n_kp]);
                self.probs[at..at + n_k].copy_from_slice(&row[..n_k]);
            }
            i += rows;
        }
        out
    }
}

impl Head<'_> {
    /// Rows `first..first + rows`, `rows ≤ ROWS`, as [`Head::block`]. A short last block runs as
    /// one block of its size: each row's numbers are the same whatever block it is in, and a
    /// block shares every key load among its rows.
    #[inline(always)]
    fn rows<S: Simd>(
        &self,
        simd: S,
        first: usize,
        rows: usize,
        scores: &mut [f32],
        lanes: &mut [f32],
        out: &mut [f32],
    ) {
        match rows {
            ROWS => self.block::<S, ROWS>(simd, first, scores, lanes, out),
            3 => self.block::<S, 3>(simd, first, scores, lanes, out),
            2 => self.block::<S, 2>(simd, first, scores, lanes, out),
            _ => self.block::<S, 1>(simd, first, scores, lanes, out),
        }
    }

    /// Rows `first..first + R`: their probabilities into `scores[r·n_kp..]`, their outputs
    /// into `out`.
    #[inline(always)]
    fn block<S: Simd, const R: usize>(
        &self,
        simd: S,
        first: usize,
        scores: &mut [f32],
        lanes: &mut [f32],
        out: &mut [f32],
    ) {
        let (hd, n_kp) = (self.hd, self.n_kp);
        let w = S::F32_LANES;
        let (kt, _) = S::as_simd_f32s(self.kt);
        let (vt, _) = S::as_simd_f32s(self.vt);
        let row_regs = n_kp / w;
        // Keys past the block's last visible one get probability exactly 0 (a masked score's
        // exponential is 0), and adding 0·v leaves every sum as it was: training skips them.
        let seen = self
            .visible
            .map_or(n_kp, |v| block_keys(&v[first..first + R], n_kp));
        let seen_regs = seen / w;
        let q: [&[f32]; R] = std::array::from_fn(|r| &self.q[(first + r) * hd..][..hd]);
        let zero = simd.splat_f32s(0.0);
        // Scores, two registers of keys at a time: the R × 2 sums stay in registers over the
        // head dimension, each a chain of FMAs in the order of d.
        for jc in (0..seen_regs).step_by(2) {
            let mut acc = [[zero; 2]; R];
            for d in 0..hd {
                let k0 = kt[d * row_regs + jc];
                let k1 = kt[d * row_regs + jc + 1];
                for r in 0..R {
                    let qd = simd.splat_f32s(q[r][d]);
                    acc[r][0] = simd.mul_add_f32s(qd, k0, acc[r][0]);
                    acc[r][1] = simd.mul_add_f32s(qd, k1, acc[r][1]);
                }
            }
            for (r, sums) in acc.iter().enumerate() {
                let (row, _) = S::as_mut_simd_f32s(&mut scores[r * n_kp..(r + 1) * n_kp]);
                row[jc] = sums[0];
                row[jc + 1] = sums[1];
            }
        }
        for r in 0..R {
            let mask = &self.mask[(first + r) * n_kp..][..seen];
            let row = &mut scores[r * n_kp..(r + 1) * n_kp];
            softmax(simd, &mut row[..seen], mask, self.scale);
            row[seen..].fill(0.0);
        }
        // Values: out[r][d] = Σ_j p[r][j]·v[j][d] in LANES partial sums (key j into sum
        // j mod LANES, in the order of j), `LANES / w` registers per sum set; the partial sums
        // of output `o = r·hd + d` go to `lanes[o·LANES..]` and are added in lane order.
        let regs = LANES / w;
        let p: [&[S::f32s]; R] =
            std::array::from_fn(|r| S::as_simd_f32s(&scores[r * n_kp..(r + 1) * n_kp]).0);
        let mut d = 0;
        // With one register per sum set, four head dimensions at a time: 4·R chains of FMAs
        // instead of R, so the FMAs are not held up by each other's latency, and every
        // probability loaded serves four of them. The sums are the same, in the same order.
        if regs == 1 {
            while d + 4 <= hd {
                values::<S, R, 4>(simd, &p, vt, [d, hd, row_regs, seen_regs, regs], lanes);
                d += 4;
            }
        }
        while d < hd {
            values::<S, R, 1>(simd, &p, vt, [d, hd, row_regs, seen_regs, regs], lanes);
            d += 1;
        }
        // Output `o = r·hd + d` of the block is `out[first·hd + o]`: the block's rows are
        // contiguous, so the partial sums are added there directly, one output's in lane order
        // after another's.
        let sums = &mut out[first * hd..first * hd + R * hd];
        for (s, part) in sums.iter_mut().zip(lanes.chunks_exact(LANES)) {
            *s = part.iter().fold(0.0, |a, &x| a + x);
        }
    }
}

/// Query heads a task of [`attention_with_entropy`] runs together on each block of rows when it
/// keeps no row ([`HeadGroup`]): every head of the 32-layer and the 8-layer policies and of the
/// reference-size backbone. Their keys and values then stream from the second-level cache for
/// every block (147 KB for the 32-layer policy, 655 KB at reference size), and the head sum
/// never goes through memory; measured better than groups of 1, 2 and 4 on all three shapes
/// (`cargo bench -p tvcache-model --bench capture`; `docs/method.md`, "Capture cost").
const HEAD_GROUP: usize = 8;

/// A group of consecutive heads of one task of [`attention_with_entropy`], over the task's rows:
/// for each block of `ROWS` rows each head computes its probabilities and output ([`Head::rows`]),
/// then the group's probabilities are added to the rows' head sum in head order: the first
/// group writes the sum (as far as `entropy::mean_x_ln_x_before` reads it), a middle group adds
/// to it, the last takes each row's `Σ p̄ ln p̄` without writing it
/// (`entropy::mean_x_ln_x_of_heads_before`); one group that holds every head needs no sum at
/// all. Each value is the same additions in the same order as adding the heads one by one.
struct HeadGroup<'a> {
    /// The group's heads, in order (at most [`HEAD_GROUP`]); their `keep` and `probs` are not
    /// used.
    heads: Vec<Head<'a>>,
    /// The index of the group's first head among all heads (0: the group starts the sums).
    first: usize,
    /// Whether it holds the last head (it finishes them).
    last: bool,
    /// The running head sums of the task's rows, `[n_q, n_k]`; unread with `first` and
    /// unwritten with `last`.
    sums: &'a mut [f32],
    /// Per row, one past its last visible key.
    visible: &'a [usize],
    /// The number of heads the sums average.
    count: f32,
    /// Per row, `Σ p̄ ln p̄`, written by the last group.
    x_ln_x: &'a mut [f32],
    /// The rows whose probabilities are kept, per head.
    kept_rows: Range<usize>,
    /// Their probabilities, `[N_H, kept_rows.len(), n_k]` (every head's, not only the group's).
    kept: &'a mut [f32],
}

impl WithSimd for HeadGroup<'_> {
    /// Each head's output `[n_q, hd]`, in order.
    type Output = Vec<Vec<f32>>;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> Self::Output {
        let g = self.heads.len();
        assert!((1..=HEAD_GROUP).contains(&g), "a group of {g} heads");
        let (n_q, n_k, n_kp, hd) = {
            let h = &self.heads[0];
            (h.n_q, h.n_k, h.n_kp, h.hd)
        };
        let mut outs = vec![vec![0.0f32; n_q * hd]; g];
        let mut scores = vec![0.0f32; g * ROWS * n_kp];
        let mut lanes = vec![0.0f32; ROWS * hd * LANES];
        let mut i = 0;
        while i < n_q {
            let rows = (n_q - i).min(ROWS);
            for ((head, part), out) in self
                .heads
                .iter()
                .zip(scores.chunks_exact_mut(ROWS * n_kp))
                .zip(&mut outs)
            {
                head.rows(simd, i, rows, part, &mut lanes, out);
            }
            for r in 0..rows {
                let mut probs: [&[f32]; HEAD_GROUP] = [&[]; HEAD_GROUP];
                for (h, p) in probs.iter_mut().take(g).enumerate() {
                    *p = &scores[(h * ROWS + r) * n_kp..][..n_k];
                }
                let probs = &probs[..g];
                if self.kept_rows.contains(&(i + r)) {
                    let (rows, row) = (self.kept_rows.len(), i + r - self.kept_rows.start);
                    for (h, p) in probs.iter().enumerate() {
                        let at = ((self.first + h) * rows + row) * n_k;
                        self.kept[at..at + n_k].copy_from_slice(p);
                    }
                }
                let (seen, at) = (self.visible[i + r], (i + r) * n_k);
                let first = self.first == 0;
                if self.last {
                    let sum = (!first).then(|| &self.sums[at..at + n_k]);
                    self.x_ln_x[i + r] =
                        mean_x_ln_x_of_heads_before(sum, probs, n_k, seen, self.count);
                } else if first {
                    // As far as the sums are read, the zeros past the last visible key
                    // included: the buffer holds whatever the last call left.
                    let len = readable_prefix_len(n_k, seen);
                    add_heads(&mut self.sums[at..at + len], true, probs);
                } else {
                    add_heads(&mut self.sums[at..at + seen], false, probs);
                }
            }
            i += rows;
        }
        outs
    }
}

/// `sum[j] = sum[j] + p₀[j] + p₁[j] + …` in that order (with `start`, `p₀[j] + p₁[j] + …`, the
/// old value unread), [`LANES`] values at a time.
#[inline(always)]
fn add_heads(sum: &mut [f32], start: bool, probs: &[&[f32]]) {
    let n = sum.len();
    let whole = n - n % LANES;
    for at in (0..whole).step_by(LANES) {
        let t = if start {
            rows_sum_chunk(probs[0], &probs[1..], at)
        } else {
            rows_sum_chunk(sum, probs, at)
        };
        sum[at..at + LANES].copy_from_slice(&t);
    }
    for j in whole..n {
        sum[j] = if start {
            rows_sum_at(probs[0], &probs[1..], j)
        } else {
            rows_sum_at(sum, probs, j)
        };
    }
}

/// The value sums of head dimensions `d..d + D` for a block of `R` query rows: for each output
/// `o = r·hd + d`, its [`LANES`] partial sums `Σ_{j ≡ l (mod LANES)} p[r][j]·v[j][d]`, keys in
/// order, into `lanes[o·LANES..]`. `p` holds the rows' probabilities, `vt` the values
/// transposed (`[hd, row_regs]` registers); `regs` registers make one set of partial sums.
#[inline(always)]
fn values<S: Simd, const R: usize, const D: usize>(
    simd: S,
    p: &[&[S::f32s]; R],
    vt: &[S::f32s],
    [d, hd, row_regs, seen_regs, regs]: [usize; 5],
    lanes: &mut [f32],
) {
    let zero = simd.splat_f32s(0.0);
    let mut acc = [[[zero; LANES]; D]; R];
    for jc in (0..seen_regs).step_by(regs) {
        for k in 0..regs {
            let v: [S::f32s; D] = std::array::from_fn(|e| vt[(d + e) * row_regs + jc + k]);
            for r in 0..R {
                let pr = p[r][jc + k];
                for e in 0..D {
                    acc[r][e][k] = simd.mul_add_f32s(pr, v[e], acc[r][e][k]);
                }
            }
        }
    }
    for (r, sets) in acc.iter().enumerate() {
        for (e, sums) in sets.iter().enumerate() {
            let at = (r * hd + d + e) * LANES;
            let (lane_regs, _) = S::as_mut_simd_f32s(&mut lanes[at..at + LANES]);
            lane_regs.copy_from_slice(&sums[..regs]);
        }
    }
}

/// The keys a block of query rows reads: one past the last any of them may see (`visible`),
/// rounded up to whole [`KEY_PAD`] blocks, at most `n_kp`. Every loop over keys steps by at most
/// `KEY_PAD` keys, so it ends there exactly.
#[inline(always)]
pub(crate) fn block_keys(visible: &[usize], n_kp: usize) -> usize {
    let last = visible.iter().copied().max().unwrap_or(0);
    (last.div_ceil(KEY_PAD) * KEY_PAD).min(n_kp)
}

/// One row's scores → probabilities, in place: `s·scale + m` (the additive mask), `e^(s − max)`,
/// normalised; the sum in [`LANES`] partial sums. A row that sees no key is all zeros. The row's
/// length is a multiple of [`LANES`] (whole [`KEY_PAD`] blocks of keys).
///
/// The scaled scores and their maximum are taken a register at a time: written lane by lane
/// (`f32::max` in an array of partial maxima) the compiler kept that loop scalar, and it cost as
/// much as the exponentials. A maximum is exact in any order; `max_f32s(v, m)` is `v` where
/// `v > m`, else `m` (the `maxps` rule), which passes over a NaN score as `f32::max` does, and
/// may differ from it only in the sign of a zero maximum, which changes no `e^(s − max)`.
#[inline(always)]
pub(crate) fn softmax<S: Simd>(simd: S, row: &mut [f32], mask: &[f32], scale: f32) {
    debug_assert_eq!(row.len() % LANES, 0, "whole blocks of keys");
    let (scores, _) = S::as_mut_simd_f32s(row);
    let (masks, _) = S::as_simd_f32s(&mask[..scores.len() * S::F32_LANES]);
    let factor = simd.splat_f32s(scale);
    let mut top = simd.splat_f32s(f32::NEG_INFINITY);
    for (s, &m) in scores.iter_mut().zip(masks) {
        let v = simd.mul_add_f32s(*s, factor, m);
        *s = v;
        top = simd.max_f32s(v, top);
    }
    let max = simd.reduce_max_f32s(top);
    if max == f32::NEG_INFINITY {
        row.fill(0.0);
        return;
    }
    let mut sum = [0.0f32; LANES];
    for chunk in row.chunks_exact_mut(LANES) {
        for l in 0..LANES {
            let e = exp(chunk[l] - max);
            chunk[l] = e;
            sum[l] += e;
        }
    }
    let inv = 1.0 / lane_sum(&sum);
    for s in row.iter_mut() {
        *s *= inv;
    }
}

/// The LANES partial sums added in lane order.
#[inline(always)]
pub(crate) fn lane_sum(acc: &[f32; LANES]) -> f32 {
    acc.iter().fold(0.0, |s, &x| s + x)
}

/// Columns of one weight panel: two AVX-512 registers.
const PANEL: usize = 32;

/// Input rows per block of the matmul at 16 lanes: every weight register loaded serves this many
/// rows.
const MATMUL_ROWS: usize = 8;

/// A weight `[d, m]` (burn's `Linear` layout, `y = x·W`) in column panels of [`PANEL`]: panel
/// `p` holds columns `32p..32p + 32` of every row, zero beyond `m`, so a matmul streams it in
/// order. Packed once per model; the packed copy is the size of the weight.
#[derive(Debug, Clone)]
pub struct PackedWeight {
    data: Vec<f32>,
    d: usize,
    m: usize,
}

impl PackedWeight {
    /// Packs `w`, `[d, m]` row-major.
    pub fn new(w: &[f32], d: usize, m: usize) -> Self {
        assert_eq!(w.len(), d * m, "a [{d}, {m}] weight");
        let panels = m.div_ceil(PANEL);
        let mut data = vec![0.0f32; panels * d * PANEL];
        for p in 0..panels {
            let width = (m - p * PANEL).min(PANEL);
            for k in 0..d {
                let dst = (p * d + k) * PANEL;
                let src = k * m + p * PANEL;
                data[dst..dst + width].copy_from_slice(&w[src..src + width]);
            }
        }
        PackedWeight { data, d, m }
    }

    /// Input width `d`.
    pub fn rows(&self) -> usize {
        self.d
    }

    /// Output width `m`.
    pub fn cols(&self) -> usize {
        self.m
    }
}

/// `x·W` for `x` `[n, d]` row-major: `[n, m]`, on the calling thread. Every output is one
/// chain of fused multiply-adds over `k = 0..d` in order, whatever the vector width (burn-flex's
/// gemm sums the same way while `d` fits one of its blocks, so at this repository's sizes the
/// two agree to the bit). The forward shares rows among threads around it
/// ([`rows_per_task`]).
pub fn matmul(x: &[f32], n: usize, w: &PackedWeight) -> Vec<f32> {
    let mut out = vec![0.0f32; n * w.m];
    matmul_on(x, n, w, &mut out, Width::Widest);
    out
}

/// Work too small to pay for handing part of it to another thread stays on one: below 2¹⁹
/// multiply-adds (our choice: measured on the 8-layer model's projections with the forward
/// inside the pool, where a split costs a join rather than a wake-up).
const SPLIT_MIN_MACS: usize = 1 << 19;

/// Rows per task when `n` rows of `macs_per_row` multiply-adds each are shared among the pool's
/// threads: whole blocks of [`MATMUL_ROWS`], as even as they go, or all `n` on one task when
/// the work is below [`SPLIT_MIN_MACS`] (at least 1, so it can size chunks).
pub(crate) fn rows_per_task(n: usize, macs_per_row: usize) -> usize {
    rows_per_task_among(n, macs_per_row, rayon::current_num_threads().max(1))
}

/// [`rows_per_task`] for `threads` threads.
fn rows_per_task_among(n: usize, macs_per_row: usize, threads: usize) -> usize {
    if threads == 1 || n * macs_per_row < SPLIT_MIN_MACS {
        return n.max(1);
    }
    n.div_ceil(MATMUL_ROWS).div_ceil(threads).max(1) * MATMUL_ROWS
}

/// [`matmul`] into `out` (`[n, m]`): for a parallel region that has already shared the rows
/// out. The same sums, so the same bits.
pub(crate) fn matmul_serial_into(x: &[f32], n: usize, w: &PackedWeight, out: &mut [f32]) {
    matmul_on(x, n, w, out, Width::Widest);
}

fn matmul_on(x: &[f32], n: usize, w: &PackedWeight, out: &mut [f32], width: Width) {
    assert_eq!(x.len(), n * w.d, "[{n}, {}] inputs", w.d);
    assert_eq!(out.len(), n * w.m, "[{n}, {}] outputs", w.m);
    if out.is_empty() {
        return;
    }
    dispatch(
        MatmulRows {
            x,
            w,
            out: out.chunks_exact_mut(w.m).collect(),
            hint: Hint::detect(),
        },
        width,
    );
}

/// Rows of a matmul against every column panel of the weight: `out[i]` is row `i` of the
/// product.
struct MatmulRows<'a> {
    x: &'a [f32],
    w: &'a PackedWeight,
    out: Vec<&'a mut [f32]>,
    hint: Hint,
}

impl WithSimd for MatmulRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        // 16 accumulators at 16 lanes (8 rows × 2 registers, of AVX-512's 32), 8 at 8 lanes
        // (2 rows × 4 registers, of AVX2's 16).
        if S::F32_LANES >= 16 {
            self.run::<S, MATMUL_ROWS>(simd);
        } else {
            self.run::<S, 2>(simd);
        }
    }
}

impl MatmulRows<'_> {
    #[inline(always)]
    fn run<S: Simd, const R: usize>(mut self, simd: S) {
        let (d, m) = (self.w.d, self.w.m);
        let n = self.out.len();
        let regs = PANEL / S::F32_LANES;
        let zero = simd.splat_f32s(0.0);
        let mut lanes = [0.0f32; PANEL];
        let panels = m.div_ceil(PANEL);
        let blocks = n.div_ceil(R);
        for p in 0..panels {
            let (panel, _) = S::as_simd_f32s(&self.w.data[p * d * PANEL..(p + 1) * d * PANEL]);
            let next =
                (p + 1 < panels).then(|| &self.w.data[(p + 1) * d * PANEL..(p + 2) * d * PANEL]);
            let width = (m - p * PANEL).min(PANEL);
            let at = p * PANEL;
            let mut i = 0;
            let mut block = 0;
            while i < n {
                let rows = (n - i).min(R);
                // A short last block repeats its last row; only real rows are written.
                let x: [&[f32]; R] = std::array::from_fn(|r| {
                    let row = i + r.min(rows - 1);
                    &self.x[row * d..(row + 1) * d]
                });
                let mut acc = [[zero; PANEL]; R];
                let ahead = next.map(|next| Prefetch::share(next, block, blocks, d));
                let mut issued = 0;
                for k in 0..d {
                    if let Some(ahead) = ahead {
                        ahead.step(self.hint, k, &mut issued);
                    }
                    let wk = &panel[k * regs..(k + 1) * regs];
                    for r in 0..R {
                        let xv = simd.splat_f32s(x[r][k]);
                        for (a, &wv) in acc[r].iter_mut().zip(wk) {
                            *a = simd.mul_add_f32s(xv, wv, *a);
                        }
                    }
                }
                for (r, sums) in acc.iter().enumerate().take(rows) {
                    let (out_regs, _) = S::as_mut_simd_f32s(&mut lanes);
                    out_regs.copy_from_slice(&sums[..regs]);
                    self.out[i + r][at..at + width].copy_from_slice(&lanes[..width]);
                }
                i += rows;
                block += 1;
            }
        }
    }
}

/// Bytes the hardware moves per cache line.
const LINE: usize = 64;

/// The cache lines of the next weight panel that one row block asks for ahead of use, spread
/// over its `d` steps: every row block of a panel asks for an equal share, so the next panel
/// arrives from memory while this one is computed on instead of stalling the next panel's first
/// row block. A prefetch only hints; it changes no value.
#[derive(Clone, Copy)]
struct Prefetch<'a> {
    next: &'a [f32],
    from: usize,
    count: usize,
    d: usize,
}

impl<'a> Prefetch<'a> {
    /// Row block `block`'s share (of `blocks`) of `next`'s lines, for `d` steps.
    fn share(next: &'a [f32], block: usize, blocks: usize, d: usize) -> Self {
        let lines = size_of_val(next).div_ceil(LINE);
        let share = lines.div_ceil(blocks);
        let from = (block * share).min(lines);
        Prefetch {
            next,
            from,
            count: share.min(lines - from),
            d,
        }
    }

    /// Asks `hint`, at step `k`, for the lines due by the end of step `k`; `issued` counts
    /// those already asked for.
    #[inline(always)]
    fn step(self, hint: Hint, k: usize, issued: &mut usize) {
        self.due(k, issued, |at| hint.prefetch(&self.next[at..]));
    }

    /// The first element of every line due by the end of step `k` and not yet `issued`, in
    /// order, to `ask`.
    #[inline(always)]
    fn due(self, k: usize, issued: &mut usize, mut ask: impl FnMut(usize)) {
        while *issued < self.count && *issued * self.d < (k + 1) * self.count {
            ask((self.from + *issued) * (LINE / size_of::<f32>()));
            *issued += 1;
        }
    }
}

/// The instruction that asks for a cache line ahead of use (x86-64's `prefetcht1`, into the
/// second-level cache: the first holds the panel in use); elsewhere nothing.
#[derive(Clone, Copy)]
struct Hint {
    #[cfg(target_arch = "x86_64")]
    sse: Option<pulp::core_arch::x86::Sse>,
}

impl Hint {
    fn detect() -> Self {
        Hint {
            #[cfg(target_arch = "x86_64")]
            sse: pulp::core_arch::x86::Sse::try_new(),
        }
    }

    #[inline(always)]
    fn prefetch(self, at: &[f32]) {
        #[cfg(target_arch = "x86_64")]
        if let Some(sse) = self.sse {
            use std::arch::x86_64::_MM_HINT_T1;
            sse._mm_prefetch::<_MM_HINT_T1>(at.as_ptr().cast());
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = at;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tvcache_types::entropy::sum_x_ln_x;

    #[test]
    fn skipping_the_keys_no_row_of_a_block_sees_changes_no_bit() {
        // Causal over the last n_q keys with a prefix of 40, plus every ninth key hidden; rows
        // that see nothing at the start.
        let (heads, kv_heads, n_q, n_k, hd) = (4, 2, 70, 110, 8);
        let q = values(2 * heads * n_q * hd, 14);
        let k = values(2 * kv_heads * n_k * hd, 15);
        let v = values(2 * kv_heads * n_k * hd, 16);
        let mask: Vec<bool> = (0..n_q * n_k)
            .map(|x| {
                let (i, j) = (x / n_k, x % n_k);
                i < 3 || j > i + 40 || j % 9 == 4
            })
            .collect();
        let input = AttentionInput {
            q: &q,
            kt: &transpose_keys(&k, 2 * kv_heads, n_k, hd),
            vt: &transpose_keys(&v, 2 * kv_heads, n_k, hd),
            mask: &mask,
            batch: 2,
            heads,
            kv_heads,
            n_q,
            n_k,
            hd,
            keep: None,
        };
        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        for width in [Width::Widest, Width::Avx2, Width::Baseline] {
            let every = attention_on(&input, &mut Vec::new(), width, Keys::All);
            let visible = attention_on(&input, &mut Vec::new(), width, Keys::Visible);
            assert_eq!(bits(&every), bits(&visible), "{width:?}");
        }
    }

    #[test]
    fn exp_matches_libm() {
        let mut x = -87.0f32;
        while x < 88.0 {
            let (fast, exact) = (exp(x), x.exp());
            assert!(
                (fast - exact).abs() <= 3e-7 * exact,
                "exp({x}): {fast} vs {exact}"
            );
            x += 0.0137;
        }
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-100.0), 0.0);
        assert!(exp(100.0) > 1.6e38);
        assert_eq!(exp(0.0), 1.0);
    }

    /// The straightforward attention in f64: per head, per row.
    fn reference(input: &AttentionInput<'_>, k: &[f32], v: &[f32]) -> Vec<f64> {
        let (b_n, h_n, n_q, n_k, hd) = (input.batch, input.heads, input.n_q, input.n_k, input.hd);
        let g = h_n / input.kv_heads;
        let mut out = vec![0.0; b_n * n_q * h_n * hd];
        for b in 0..b_n {
            for h in 0..h_n {
                let kvh = b * input.kv_heads + h / g;
                for i in 0..n_q {
                    let q = &input.q[((b * h_n + h) * n_q + i) * hd..][..hd];
                    let s: Vec<f64> = (0..n_k)
                        .map(|j| {
                            let k = &k[(kvh * n_k + j) * hd..][..hd];
                            let dot: f64 = (0..hd).map(|d| q[d] as f64 * k[d] as f64).sum();
                            if input.mask[i * n_k + j] {
                                f64::NEG_INFINITY
                            } else {
                                dot / (hd as f64).sqrt()
                            }
                        })
                        .collect();
                    let max = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s.iter().map(|&x| (x - max).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for d in 0..hd {
                        let o: f64 = (0..n_k)
                            .map(|j| e[j] / z * v[(kvh * n_k + j) * hd + d] as f64)
                            .sum();
                        out[(b * n_q + i) * h_n * hd + h * hd + d] = o;
                    }
                }
            }
        }
        out
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let x = (i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed);
                (x >> 8) as f32 / (1u32 << 24) as f32 * 4.0 - 2.0
            })
            .collect()
    }

    fn check(batch: usize, heads: usize, kv_heads: usize, n_q: usize, n_k: usize, hd: usize) {
        let q = values(batch * heads * n_q * hd, 1);
        let k = values(batch * kv_heads * n_k * hd, 2);
        let v = values(batch * kv_heads * n_k * hd, 3);
        // Causal over the last n_q keys, plus every seventh key hidden from everyone.
        let mask: Vec<bool> = (0..n_q * n_k)
            .map(|x| {
                let (i, j) = (x / n_k, x % n_k);
                j > i + (n_k - n_q) || (j % 7 == 3 && j != 0)
            })
            .collect();
        let input = AttentionInput {
            q: &q,
            kt: &transpose_keys(&k, batch * kv_heads, n_k, hd),
            vt: &transpose_keys(&v, batch * kv_heads, n_k, hd),
            mask: &mask,
            batch,
            heads,
            kv_heads,
            n_q,
            n_k,
            hd,
            keep: Some(1..n_q.min(4)),
        };
        let got = attention(&input);
        let want = reference(&input, &k, &v);
        for (i, (&g, &w)) in got.out.iter().zip(&want).enumerate() {
            assert!((g as f64 - w).abs() < 1e-5, "out[{i}]: {g} vs {w}");
        }
        // Kept probabilities: rows sum to one, masked keys are zero.
        let kept = n_q.min(4) - 1;
        assert_eq!(got.probs.len(), batch * heads * kept * n_k);
        for (r, row) in got.probs.chunks(n_k).enumerate() {
            let i = 1 + r % kept;
            let sum: f32 = row.iter().sum();
            assert!((sum - 1.0).abs() < 1e-5, "row {r} sums to {sum}");
            for j in 0..n_k {
                if mask[i * n_k + j] {
                    assert_eq!(row[j], 0.0);
                }
            }
        }
    }

    #[test]
    fn every_width_gives_the_same_bits() {
        // 12 head dimensions run as blocks of four at 16 lanes, 7 as one block and three alone.
        for hd in [12, 7] {
            widths_agree(hd);
        }
        let gate = values(1000, 7);
        let up = values(1000, 4);
        let plain: Vec<f32> = gate
            .iter()
            .zip(&up)
            .map(|(&g, &u)| g / (1.0 + exp(-g)) * u)
            .collect();
        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&swiglu(&gate, &up)), bits(&plain));
    }

    fn widths_agree(hd: usize) {
        let (heads, kv_heads, n_q, n_k) = (4, 2, 23, 45);
        let q = values(heads * n_q * hd, 4);
        let k = values(kv_heads * n_k * hd, 5);
        let v = values(kv_heads * n_k * hd, 6);
        let mask: Vec<bool> = (0..n_q * n_k).map(|x| x % n_k > x / n_k + 22).collect();
        let input = AttentionInput {
            q: &q,
            kt: &transpose_keys(&k, kv_heads, n_k, hd),
            vt: &transpose_keys(&v, kv_heads, n_k, hd),
            mask: &mask,
            batch: 1,
            heads,
            kv_heads,
            n_q,
            n_k,
            hd,
            keep: Some(0..n_q),
        };
        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        let mut base_probs = Vec::new();
        let base_out = attention_on(&input, &mut base_probs, Width::Baseline, Keys::All);
        for width in [Width::Widest, Width::Avx2] {
            let mut probs = vec![1.0; 3];
            let out = attention_on(&input, &mut probs, width, Keys::All);
            assert_eq!(bits(&out), bits(&base_out), "{width:?}, hd {hd}");
            assert_eq!(bits(&probs), bits(&base_probs), "{width:?}, hd {hd}");
        }
    }

    /// [`softmax`] as its documentation states it, one key at a time: the scaled, masked scores,
    /// their maximum by `f32::max`, `e^(s − max)` with key `j` into partial sum `j mod LANES`,
    /// the partial sums added in lane order, one reciprocal.
    fn softmax_by_keys(row: &[f32], mask: &[f32], scale: f32) -> Vec<f32> {
        let scores: Vec<f32> = row
            .iter()
            .zip(mask)
            .map(|(&s, &m)| s.mul_add(scale, m))
            .collect();
        let top = scores.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        if top == f32::NEG_INFINITY {
            return vec![0.0; row.len()];
        }
        let e: Vec<f32> = scores.iter().map(|&s| exp(s - top)).collect();
        let mut partial = [0.0f32; LANES];
        for (j, &x) in e.iter().enumerate() {
            partial[j % LANES] += x;
        }
        let inv = 1.0 / lane_sum(&partial);
        e.iter().map(|&x| x * inv).collect()
    }

    struct Softmax<'a> {
        rows: &'a mut [f32],
        mask: &'a [f32],
        n: usize,
    }

    impl WithSimd for Softmax<'_> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: Simd>(self, simd: S) {
            for (row, mask) in self
                .rows
                .chunks_exact_mut(self.n)
                .zip(self.mask.chunks_exact(self.n))
            {
                softmax(simd, row, mask, 0.3);
            }
        }
    }

    #[test]
    fn softmax_is_its_key_by_key_definition_at_every_width() {
        let n = 64;
        let mut scores = values(6 * n, 9);
        let mut mask = vec![0.0f32; 6 * n];
        // Row 1 hides its second half, row 2 everything, row 3 holds a NaN score, row 4 only
        // zeros of both signs (a zero maximum) and negative scores, row 5 huge scores.
        mask[n + n / 2..2 * n].fill(f32::NEG_INFINITY);
        mask[2 * n..3 * n].fill(f32::NEG_INFINITY);
        scores[3 * n + 5] = f32::NAN;
        for (j, s) in scores[4 * n..5 * n].iter_mut().enumerate() {
            *s = match j % 3 {
                0 => 0.0,
                1 => -0.0,
                _ => -(j as f32),
            };
        }
        for s in &mut scores[5 * n..] {
            *s *= 1e3;
        }
        let want: Vec<f32> = scores
            .chunks_exact(n)
            .zip(mask.chunks_exact(n))
            .flat_map(|(row, m)| softmax_by_keys(row, m, 0.3))
            .collect();
        for width in [Width::Widest, Width::Avx2, Width::Baseline] {
            let mut got = scores.clone();
            dispatch(
                Softmax {
                    rows: &mut got,
                    mask: &mask,
                    n,
                },
                width,
            );
            for (j, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!(
                    g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()),
                    "{width:?}, row {}, key {}: {g} against {w}",
                    j / n,
                    j % n
                );
            }
        }
        assert!(want[3 * n..4 * n].iter().all(|p| p.is_nan()));
        assert!(want[2 * n..3 * n].iter().all(|&p| p == 0.0));
    }

    #[test]
    fn matmul_is_the_k_ordered_sum_at_every_width() {
        // Short last row blocks and short last panels.
        for (n, d, m) in [
            (13, 37, 70),
            (1, 5, 3),
            (8, 96, 32),
            (9, 16, 33),
            (76, 256, 688),
            (301, 96, 96),
            (40, 128, 330),
        ] {
            let x = values(n * d, 8);
            let w = values(d * m, 9);
            let packed = PackedWeight::new(&w, d, m);
            assert_eq!((packed.rows(), packed.cols()), (d, m));
            // The definition: one fused multiply-add chain per output, k in order.
            let want: Vec<u32> = (0..n * m)
                .map(|o| {
                    let (i, j) = (o / m, o % m);
                    (0..d)
                        .fold(0.0f32, |a, k| x[i * d + k].mul_add(w[k * m + j], a))
                        .to_bits()
                })
                .collect();
            for width in [Width::Widest, Width::Avx2, Width::Baseline] {
                let mut out = vec![0.0f32; n * m];
                matmul_on(&x, n, &packed, &mut out, width);
                let got: Vec<u32> = out.iter().map(|v| v.to_bits()).collect();
                assert_eq!(got, want, "{n}×{d}×{m} at {width:?}");
            }
        }
    }

    #[test]
    fn the_row_blocks_ask_for_every_line_of_the_next_panel_once() {
        let per_line = LINE / size_of::<f32>();
        for (len, blocks, d) in [
            (96 * PANEL, 1, 96),
            (256 * PANEL, 10, 256),
            (256 * PANEL, 38, 256),
            (40, 3, 7),
            (17, 5, 2),
        ] {
            let next = vec![0.0f32; len];
            let mut asked = Vec::new();
            for block in 0..blocks {
                let ahead = Prefetch::share(&next, block, blocks, d);
                let mut issued = 0;
                for k in 0..d {
                    ahead.due(k, &mut issued, |at| asked.push(at));
                }
                assert_eq!(
                    issued, ahead.count,
                    "block {block} of {blocks} asks for its whole share by step {d}"
                );
            }
            let lines: Vec<usize> = (0..len.div_ceil(per_line)).map(|l| l * per_line).collect();
            assert_eq!(asked, lines, "{len} values, {blocks} blocks, {d} steps");
        }
    }

    #[test]
    fn a_region_shares_whole_blocks_of_rows() {
        // 78 rows (a plan's 1 + 32 + 45) of 0.77 M multiply-adds on two threads: 5 and 5 blocks.
        assert_eq!(rows_per_task_among(78, 770_000, 2), 40);
        // 301 rows: 38 blocks, 19 each.
        assert_eq!(rows_per_task_among(301, 770_000, 2), 152);
        // 9 rows: two blocks, one each, the second of 1 row.
        assert_eq!(rows_per_task_among(9, 1 << 17, 2), 8);
        // Below 2¹⁹ multiply-adds, or on one thread: one task of every row.
        assert_eq!(rows_per_task_among(78, 6_000, 2), 78);
        assert_eq!(rows_per_task_among(301, 770_000, 1), 301);
        // No rows: a chunk size of 1 (a parallel region over nothing).
        assert_eq!(rows_per_task_among(0, 770_000, 2), 1);
    }

    /// Split by row blocks, with the head-averaged sums: the same output and kept rows, to the
    /// bit, as the head-parallel kernel, and the sums of its probabilities averaged over the
    /// heads in order, at every width; over more rows than one task takes, in two batches; with
    /// the heads in one group, and in three (first, middle, last: `HEAD_GROUP`).
    #[test]
    fn entropy_attention_is_the_head_parallel_one() {
        const _: () = assert!(4 <= HEAD_GROUP && 2 * HEAD_GROUP < 20);
        entropy_attention_matches(4, 2);
        entropy_attention_matches(20, 4);
    }

    fn entropy_attention_matches(heads: usize, kv_heads: usize) {
        let (batch, n_q, n_k, hd) = (2, 150, 75, 12);
        let q = values(batch * heads * n_q * hd, 11);
        let k = values(batch * kv_heads * n_k * hd, 12);
        let v = values(batch * kv_heads * n_k * hd, 13);
        // Causal with an offset, holes (every seventh key), and a row that sees no key.
        let mask: Vec<bool> = (0..n_q * n_k)
            .map(|x| {
                let (i, j) = (x / n_k, x % n_k);
                j > i + 10 || j % 7 == 3 || i == 5
            })
            .collect();
        let (kt, vt) = (
            transpose_keys(&k, batch * kv_heads, n_k, hd),
            transpose_keys(&v, batch * kv_heads, n_k, hd),
        );
        let input = |keep| AttentionInput {
            q: &q,
            kt: &kt,
            vt: &vt,
            mask: &mask,
            batch,
            heads,
            kv_heads,
            n_q,
            n_k,
            hd,
            keep,
        };
        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        let mut all = Vec::new();
        let out = attention_on(&input(Some(0..n_q)), &mut all, Width::Baseline, Keys::All);
        let mut want = Vec::new();
        for b in 0..batch {
            for i in 0..n_q {
                let row = |h: usize| &all[((b * heads + h) * n_q + i) * n_k..][..n_k];
                let mut mean = row(0).to_vec();
                for h in 1..heads {
                    for (m, &p) in mean.iter_mut().zip(row(h)) {
                        *m += p;
                    }
                }
                for m in mean.iter_mut() {
                    *m /= heads as f32;
                }
                want.push(f64::from(sum_x_ln_x(&mean)).to_bits());
            }
        }
        let keep = 20..45;
        let mut kept_want = Vec::new();
        attention_on(
            &input(Some(keep.clone())),
            &mut kept_want,
            Width::Baseline,
            Keys::All,
        );
        // The head-sum buffer is kept across calls and never cleared: NaN left in it anywhere
        // a call does not overwrite would reach the sums.
        let mut scratch = vec![f32::NAN; batch * n_q * n_k + 5];
        for width in [Width::Widest, Width::Avx2, Width::Baseline] {
            let mut kept = vec![7.0; 5];
            let got = entropy_on(&input(Some(keep.clone())), &mut kept, &mut scratch, width);
            assert_eq!(bits(&got.out), bits(&out), "{heads} heads, {width:?}");
            assert_eq!(bits(&kept), bits(&kept_want), "{heads} heads, {width:?}");
            let sums: Vec<u64> = got.mean_x_ln_x.iter().map(|x| x.to_bits()).collect();
            assert_eq!(sums, want, "{heads} heads, {width:?}");
            // No kept rows: the heads are added where they are made, a group at a time.
            scratch.fill(f32::NAN);
            let fused = entropy_on(&input(None), &mut Vec::new(), &mut scratch, width);
            assert_eq!(
                bits(&fused.out),
                bits(&out),
                "{heads} heads, {width:?}, fused"
            );
            let sums: Vec<u64> = fused.mean_x_ln_x.iter().map(|x| x.to_bits()).collect();
            assert_eq!(sums, want, "{heads} heads, {width:?}, fused");
        }
    }

    /// Every row once, in order; whole kernel blocks but the last; a multiple of the threads
    /// where there are rows enough.
    #[test]
    fn row_blocks_cover_the_rows_in_whole_kernel_blocks() {
        for n_q in [0, 1, 3, 4, 5, 63, 64, 150, 282, 1000] {
            for threads in [1, 2, 3, 16] {
                let blocks = row_blocks(n_q, threads);
                let mut next = 0;
                for (i, r) in blocks.iter().enumerate() {
                    assert_eq!(r.start, next, "{n_q} rows, {threads} threads: {blocks:?}");
                    assert!(!r.is_empty(), "{n_q}, {threads}: {blocks:?}");
                    if i + 1 < blocks.len() {
                        assert_eq!(r.len() % ROWS, 0, "{n_q}, {threads}: {blocks:?}");
                    }
                    next = r.end;
                }
                assert_eq!(next, n_q, "{n_q}, {threads}: {blocks:?}");
                if n_q.div_ceil(ROWS) >= threads {
                    assert_eq!(blocks.len() % threads, 0, "{n_q}, {threads}: {blocks:?}");
                }
            }
        }
    }

    #[test]
    fn attention_matches_the_definition() {
        check(1, 8, 8, 37, 37, 12);
        check(2, 4, 2, 5, 19, 32);
        check(1, 6, 1, 16, 33, 8);
        check(1, 2, 2, 1, 1, 4);
    }

    #[test]
    fn a_row_that_sees_nothing_is_zero() {
        let (q, k, v) = (vec![1.0; 4], vec![1.0; 8], vec![1.0; 8]);
        let mask = vec![true, true];
        let got = attention(&AttentionInput {
            q: &q,
            kt: &transpose_keys(&k, 1, 2, 4),
            vt: &transpose_keys(&v, 1, 2, 4),
            mask: &mask,
            batch: 1,
            heads: 1,
            kv_heads: 1,
            n_q: 1,
            n_k: 2,
            hd: 4,
            keep: Some(0..1),
        });
        assert_eq!(got.out, vec![0.0; 4]);
        assert_eq!(got.probs, vec![0.0; 2]);
    }
}
