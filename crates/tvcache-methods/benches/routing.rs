//! Routing cost per control step, split by component as the paper's runtime table splits it
//! (§V, "Runtime overhead"): patch similarity, head filtering, token selection, reuse-layer
//! selection, bookkeeping and total, as medians over the measured steps (and the fastest total,
//! which an uncontended core approaches on a shared machine).
//!
//! Inputs are synthetic, generated deterministically here, at OpenVLA-OFT's sizes: 32 layers ×
//! 32 heads × 34 text rows, one 224×224 camera (256 visual tokens) or two (512). About 70% of the
//! patches are unchanged between the frames (up to ±1 sensor noise), the rest perturbed; the
//! attention rows are softmax-normalised over the visual tokens and scaled by a visual share
//! below one, with a few sharp heads and many diffuse ones, and layers of varying focus.
//!
//! Run with `cargo bench -p tvcache-methods --bench routing`. Single-threaded. It prints the
//! vector unit the loops ran on; `TVCACHE_MAX_ISA=avx2` (or `baseline`) runs a narrower CPU's
//! path on a wider one.

use std::hint::black_box;
use std::time::{Duration, Instant};

use ndarray::{Array2, Array3};
use tvcache_methods::{Method, PreviousStep, Router, RouterConfig, RoutingTimings};
use tvcache_types::stats::median;
use tvcache_types::{Capture, Frame, LayerAttention, Retention, VisualGrid};

/// OpenVLA-OFT's Llama-2 7B: 32 layers of 32 heads.
const LAYERS: usize = 32;
const HEADS: usize = 32;
/// Text rows of OpenVLA-OFT's prompt (positions 513..547 with two cameras).
const TEXT: usize = 34;
/// One head in `SHARP_EVERY` is sharp (4 of 32); the rest are diffuse.
const SHARP_EVERY: usize = 8;
/// Fraction of patches left unchanged between the frames.
const UNCHANGED: f32 = 0.7;
/// Steps run before measuring, and steps measured.
const WARM_UP: usize = 30;
const STEPS: usize = 300;
/// Distinct steps of input, cycled through so that the attention is not cache-resident (the
/// model writes fresh attention every step).
const POOL: usize = 6;

/// splitmix64: a small deterministic generator, so every run routes the same inputs.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Roughly standard normal (sum of four uniforms, rescaled).
    fn normal(&mut self) -> f32 {
        let s: f32 = (0..4).map(|_| self.unit()).sum();
        (s - 2.0) * 3f32.sqrt()
    }
}

/// The previous and current frames of every camera: a smooth scene with sensor noise, ~70% of
/// the patches unchanged.
fn frames(grid: &VisualGrid, rng: &mut Rng) -> (Vec<Vec<u8>>, Vec<Vec<u8>>) {
    let (h, w) = grid.image_size();
    let patch = grid.patch();
    let mut prev = Vec::new();
    let mut cur = Vec::new();
    for _ in 0..grid.cameras() {
        let phase = rng.unit() * 50.0;
        let p: Vec<u8> = (0..h * w * 3)
            .map(|i| {
                let (y, x, c) = (i / (w * 3), (i / 3) % w, i % 3);
                let v = 120.0
                    + 60.0 * ((x as f32 + phase) / 17.0).sin() * ((y as f32) / 23.0).cos()
                    + 20.0 * c as f32
                    + 4.0 * rng.normal();
                v.clamp(0.0, 255.0) as u8
            })
            .collect();
        let changed: Vec<bool> = (0..grid.tokens_per_camera())
            .map(|_| rng.unit() >= UNCHANGED)
            .collect();
        let c: Vec<u8> = p
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let (y, x) = (i / (w * 3), (i / 3) % w);
                let token = (y / patch) * grid.cols() + x / patch;
                let delta = if changed[token] {
                    // A moving object: a large change.
                    40.0 * rng.normal()
                } else {
                    // Sensor noise: the patch stays well above τ.
                    (rng.next_u64() % 3) as f32 - 1.0
                };
                (f32::from(v) + delta).clamp(0.0, 255.0) as u8
            })
            .collect();
        prev.push(p);
        cur.push(c);
    }
    (prev, cur)
}

/// One attention row over `visual` tokens: a softmax of logits `noise·N(0, 1)`, plus `peak` on
/// the focus tokens, scaled by a visual share in `[0.2, 0.7)` (the rest goes to BOS and text).
fn attention_row(out: &mut [f32], focus: &[usize], peak: f32, noise: f32, rng: &mut Rng) {
    for v in out.iter_mut() {
        *v = noise * rng.normal();
    }
    for &j in focus {
        out[j] += peak;
    }
    let max = out.iter().copied().fold(f32::MIN, f32::max);
    let mut sum = 0.0;
    for v in out.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    let share = 0.2 + 0.5 * rng.unit();
    for v in out.iter_mut() {
        *v *= share / sum;
    }
}

/// What the previous step left, owned: the frames and, as a forward captures it, the per-head
/// block of the relevance layer and every layer's head mean and full entropy.
struct StepData {
    prev: Vec<Vec<u8>>,
    cur: Vec<Vec<u8>>,
    capture: Capture,
}

fn step_data(grid: &VisualGrid, rng: &mut Rng) -> StepData {
    let visual = grid.num_tokens();
    let (prev, cur) = frames(grid, rng);
    // The object the instruction is about: a few neighbouring tokens.
    let start = (rng.next_u64() as usize) % (visual - 8);
    let object: Vec<usize> = (start..start + 6).collect();
    let mut per_head = Array3::<f32>::zeros((HEADS, TEXT, visual));
    for (n, mut head) in per_head.outer_iter_mut().enumerate() {
        let (focus, peak, noise) = if n % SHARP_EVERY == 0 {
            (&object[..], 6.0, 0.5)
        } else {
            (&[][..], 0.0, 0.8)
        };
        for mut row in head.rows_mut() {
            let slice = row.as_slice_mut().expect("standard layout");
            attention_row(slice, focus, peak, noise, rng);
        }
    }
    let head_mean: Vec<Array2<f32>> = (0..LAYERS)
        .map(|l| {
            // Layers of varying focus: some concentrate on the object, some spread out.
            let peak = 4.0 * (1.0 + ((l * 7) % 11) as f32 / 11.0) * rng.unit();
            let mut block = Array2::<f32>::zeros((TEXT, visual));
            for mut row in block.rows_mut() {
                let slice = row.as_slice_mut().expect("standard layout");
                attention_row(slice, &object, peak, 0.6, rng);
            }
            block
        })
        .collect();
    let full_entropy: Vec<f32> = (0..LAYERS).map(|_| 2.0 + 2.0 * rng.unit()).collect();
    let relevance = RouterConfig::default()
        .relevance_layer
        .resolve(LAYERS)
        .expect("the default relevance layer fits");
    let mut capture = Capture::new(LAYERS);
    for (l, (mean, entropy)) in head_mean.into_iter().zip(full_entropy).enumerate() {
        capture.set(
            l,
            LayerAttention {
                per_head: (l == relevance).then(|| per_head.clone()),
                head_mean: Some(mean),
                action_mean: None,
                full_entropy: Some(entropy),
                ..LayerAttention::default()
            },
        );
    }
    StepData { prev, cur, capture }
}

/// Milliseconds of a duration.
fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// One row of the table: medians of every component and of the set sizes, and the fastest
/// total (what an uncontended core approaches on a shared machine).
struct Measured {
    timings: [f64; 6],
    fastest: f64,
    sizes: [f64; 3],
}

fn measure(router: &Router, pool: &[StepData]) -> Measured {
    let (h, w) = router.grid().image_size();
    let mut samples: [Vec<f64>; 6] = Default::default();
    let mut sizes: [Vec<f64>; 3] = Default::default();
    for step in 0..WARM_UP + STEPS {
        let data = &pool[step % pool.len()];
        let prev: Vec<Frame<'_>> = data
            .prev
            .iter()
            .map(|p| Frame::new(h, w, p).expect("sized frame"))
            .collect();
        let cur: Vec<Frame<'_>> = data
            .cur
            .iter()
            .map(|p| Frame::new(h, w, p).expect("sized frame"))
            .collect();
        let previous = PreviousStep {
            frames: &prev,
            capture: &data.capture,
        };
        let routed = router
            .route(Some(black_box(&previous)), black_box(&cur))
            .expect("valid synthetic step");
        let routed = black_box(routed);
        if step < WARM_UP {
            continue;
        }
        let t: RoutingTimings = routed.timings;
        for (s, (_, d)) in samples.iter_mut().zip(t.components()) {
            s.push(ms(d));
        }
        let st = &routed.stats;
        for (s, n) in sizes
            .iter_mut()
            .zip([st.static_count(), st.task_count(), st.reuse_count()])
        {
            s.push(n as f64);
        }
    }
    let med = |s: &Vec<f64>| median(s).unwrap_or(f64::NAN);
    Measured {
        timings: samples.each_ref().map(med),
        fastest: samples[5].iter().copied().fold(f64::INFINITY, f64::min),
        sizes: sizes.each_ref().map(med),
    }
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown".to_owned())
}

fn main() {
    let started = Instant::now();
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!("routing cost per control step, ms (median of {STEPS} steps after {WARM_UP} warm-up)");
    let isa = match tvcache_types::simd::cap_from_env() {
        Ok(cap) => (tvcache_types::simd::active(), cap),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    println!(
        "machine: {cores} cores available, CPU {}; the routing runs on one thread",
        cpu_model()
    );
    println!(
        "vector unit: {} (the CPU's widest: {}{})",
        isa.0.name(),
        tvcache_types::simd::Isa::detected().name(),
        isa.1.map_or(String::new(), |c| format!(
            "; capped by TVCACHE_MAX_ISA={}",
            c.name()
        ))
    );
    println!(
        "inputs: {LAYERS} layers × {HEADS} heads × {TEXT} text rows, ~{:.0}% of patches unchanged, \
         {POOL} distinct steps cycled",
        UNCHANGED * 100.0
    );
    println!();
    println!(
        "{:<10} {:>4} {:>6} | {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} | {:>8} {:>6} {:>7}",
        "method",
        "L_v",
        "ret",
        "patch sim",
        "head filt",
        "token sel",
        "layer sel",
        "bookkeep",
        "total",
        "min total",
        "|P_stat|",
        "|P_tk|",
        "|P_reu|"
    );
    let mut totals: Vec<(Method, usize, f64)> = Vec::new();
    for cameras in [1, 2] {
        let grid = VisualGrid::new(16, 16, 14, cameras).expect("OpenVLA grid");
        let mut rng = Rng(0x7c_ac4e + cameras as u64);
        let pool: Vec<StepData> = (0..POOL).map(|_| step_data(&grid, &mut rng)).collect();
        for method in [Method::TvCache, Method::VlaCache] {
            for r in [0.5, 0.25, 0.125] {
                let retention = Retention::new(r).expect("ratio");
                let router = Router::new(method, &RouterConfig::default(), grid, LAYERS, retention)
                    .expect("default configuration");
                let m = measure(&router, &pool);
                let t = m.timings;
                println!(
                    "{:<10} {:>4} {:>5.1}% | {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} | {:>8.0} {:>6.0} {:>7.0}",
                    method.name(),
                    grid.num_tokens(),
                    r * 100.0,
                    t[0],
                    t[1],
                    t[2],
                    t[3],
                    t[4],
                    t[5],
                    m.fastest,
                    m.sizes[0],
                    m.sizes[1],
                    m.sizes[2]
                );
                totals.push((method, grid.num_tokens(), t[5]));
            }
        }
    }
    println!();
    for method in [Method::TvCache, Method::VlaCache] {
        for visual in [256, 512] {
            let ts: Vec<f64> = totals
                .iter()
                .filter(|(m, v, _)| *m == method && *v == visual)
                .map(|(_, _, t)| *t)
                .collect();
            let (lo, hi) = ts
                .iter()
                .fold((f64::MAX, f64::MIN), |(lo, hi), &t| (lo.min(t), hi.max(t)));
            println!(
                "measured total {:<9} L_v = {visual}: {lo:.3}–{hi:.3} ms",
                method.name()
            );
        }
    }
    println!("target: total < 1 ms on one core; paper (RTX 4090): 2.84 ms");
    println!("(bench ran {:.1} s)", started.elapsed().as_secs_f64());
}
