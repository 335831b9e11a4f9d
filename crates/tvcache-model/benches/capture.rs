//! What VLA-Cache's layer entropy costs inside the attention kernel.
//!
//! `cargo bench -p tvcache-model --bench capture` times, on the 8-layer policy's attention shape
//! (`small`, `fixtures/model-small`: 8 heads of 12, 282 tokens in OpenVLA-OFT's order, the action
//! rows bidirectional), the bundled 32-layer policy's (`deep`, `fixtures/model`: 8 heads of 8,
//! 280 tokens) and the reference-size backbone's (8 heads of 32, 301 tokens),
//! [`kernels::attention_into`] without kept rows (the layer of a step that captures nothing)
//! against [`kernels::attention_with_entropy`] (the layer of a VLA-Cache step: the same output,
//! and every row's `Σ p̄ ln p̄` of the head-averaged probabilities), the two alternating in every
//! round on the same input. It prints each one's median and the median over the rounds of the
//! per-round ratio: what the capture adds to one layer's attention. With
//! `RAYON_NUM_THREADS=1` both run on one thread, which a shared machine disturbs less.

use std::time::Instant;

use tvcache_model::kernels::{self, AttentionInput};
use tvcache_types::stats::median;

/// The allocator the `tvcache` binary runs with (see `cli/src/main.rs`).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

const WARMUP: usize = 20;
/// Rounds timed; odd, so a median is a sample.
const RUNS: usize = 401;

/// One attention shape: tokens in OpenVLA-OFT's order, the last `action` of them bidirectional.
struct Shape {
    name: &'static str,
    heads: usize,
    hd: usize,
    tokens: usize,
    action: usize,
    /// Query rows: the last `rows` tokens (all of them for `tokens`), as at a layer after a
    /// reuse layer, where the reused visual tokens' rows are not computed and every key is read.
    rows: usize,
}

/// Values in `[-1, 1)` from a fixed splitmix64 stream.
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn bench(shape: &Shape) {
    let &Shape {
        name,
        heads,
        hd,
        tokens: n,
        action,
        rows: n_q,
    } = shape;
    let first = n - n_q;
    let q = values(heads * n_q * hd, 1);
    let kt = kernels::transpose_keys(&values(heads * n * hd, 2), heads, n, hd);
    let vt = kernels::transpose_keys(&values(heads * n * hd, 3), heads, n, hd);
    let bidirectional = n - action;
    let mask: Vec<bool> = (first..n)
        .flat_map(|i| (0..n).map(move |j| !(i >= bidirectional || j <= i)))
        .collect();
    let input = AttentionInput {
        q: &q,
        kt: &kt,
        vt: &vt,
        mask: &mask,
        batch: 1,
        heads,
        kv_heads: heads,
        n_q,
        n_k: n,
        hd,
        keep: None,
    };
    let (mut probs, mut kept, mut sums) = (Vec::new(), Vec::new(), Vec::new());
    // The same work: both give the same output, to the bit.
    let plain_out = kernels::attention_into(&input, &mut probs);
    let with_out = kernels::attention_with_entropy(&input, &mut kept, &mut sums).out;
    assert!(
        plain_out
            .iter()
            .zip(&with_out)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "{name}: the two kernels' outputs differ"
    );
    let (mut plain, mut with, mut ratio) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..WARMUP + RUNS {
        let mut time_plain = || {
            let start = Instant::now();
            std::hint::black_box(kernels::attention_into(&input, &mut probs));
            start.elapsed().as_secs_f64()
        };
        let mut time_with = || {
            let start = Instant::now();
            std::hint::black_box(kernels::attention_with_entropy(
                &input, &mut kept, &mut sums,
            ));
            start.elapsed().as_secs_f64()
        };
        let (a, b) = if round % 2 == 0 {
            let a = time_plain();
            (a, time_with())
        } else {
            let b = time_with();
            (time_plain(), b)
        };
        if round >= WARMUP {
            plain.push(a);
            with.push(b);
            ratio.push(b / a);
        }
    }
    println!(
        "{name:8} {heads} heads of {hd}, {n_q:3} of {n} rows: attention_into {:7.1} µs, \
         with entropy {:7.1} µs, ratio {:.3} (median of {RUNS} paired rounds)",
        median(&plain).unwrap_or(f64::NAN) * 1e6,
        median(&with).unwrap_or(f64::NAN) * 1e6,
        median(&ratio).unwrap_or(f64::NAN),
    );
}

fn main() {
    println!("threads: {}", rayon::current_num_threads());
    // (name, heads, head dim, tokens, query rows); 8 action tokens each. "small" is the 8-layer
    // policy, "deep" the bundled 32-layer one at every row, half and a quarter of them (layers
    // after a reuse layer), "bench" the forward benchmark's configuration.
    for (name, heads, hd, tokens, rows) in [
        ("small", 8, 12, 282, 282),
        ("deep", 8, 8, 280, 280),
        ("deep", 8, 8, 280, 140),
        ("deep", 8, 8, 280, 70),
        ("bench", 8, 32, 301, 301),
    ] {
        bench(&Shape {
            name,
            heads,
            hd,
            tokens,
            action: 8,
            rows,
        });
    }
}
