//! Latency of the planned forward against its FLOPs, on a reference-size backbone.
//!
//! `cargo bench -p tvcache-model --bench forward` prints, for the full forward and for plans
//! reusing 50 / 75 / 87.5 % of the visual tokens from the first layer on and from the middle
//! layer on: median latency, exact FLOPs, the FLOPs reduction and latency speedup against the
//! full forward measured in the same run, and their ratio (latency speedup ÷ FLOPs reduction;
//! the paper's OpenVLA-OFT gets 1.44× from 2.45×, i.e. 0.59).

use std::time::Instant;

use tvcache_model::{Backend, Init, Llama, LlamaConfig, NoProbe, Tensor, TensorData};
use tvcache_types::stats::median;
use tvcache_types::{Plan, TokenLayout};

const WARMUP: usize = 3;
const RUNS: usize = 15;

fn main() {
    let device = Backend::default().device();
    // 12 layers, d = 256, 8 heads: the reference size; m follows LLaMA's ratio 11008/4096.
    let cfg = LlamaConfig {
        hidden: 256,
        intermediate: 688,
        layers: 12,
        heads: 8,
        kv_heads: 8,
        head_dim: 32,
        rms_eps: 1e-5,
        rope_theta: 10_000.0,
        max_positions: 512,
        attention_bias: false,
        mlp_bias: false,
    };
    let layout = TokenLayout {
        bos: 1,
        visual: 256,
        text: 35,
        proprio: 1,
        action: 8,
    };
    let model = Llama::random(cfg, &mut Init::new(1), &device);
    let embeds = Init::new(2).normals(layout.len() * cfg.hidden, 1.0);
    let embeds =
        Tensor::<2>::from_data(TensorData::new(embeds, [layout.len(), cfg.hidden]), &device);
    let mut cache = model
        .new_cache(layout.visual, None, &device)
        .expect("cache");

    let mut plans = vec![(
        "full".to_owned(),
        Plan::compute_all(cfg.layers, layout.visual),
    )];
    for (from, name) in [(0, "first"), (cfg.layers / 2, "middle")] {
        for share in [0.5, 0.75, 0.875] {
            let mut plan = Plan::compute_all(cfg.layers, layout.visual);
            let reused = (share * layout.visual as f64) as usize;
            for j in 0..reused {
                plan.set_reuse_from(j, from).expect("in range");
            }
            plans.push((
                format!("reuse {:.1}% from layer {from} ({name})", share * 100.0),
                plan,
            ));
        }
    }

    println!(
        "planned forward: {} layers, d = {}, {} heads, L = {} tokens ({} visual), {} threads available",
        cfg.layers,
        cfg.hidden,
        cfg.heads,
        layout.len(),
        layout.visual,
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    );
    let mut rows = Vec::new();
    for (name, plan) in &plans {
        // Fill the cache with a full step so every reuse can be served.
        let mut full = Plan::compute_all(cfg.layers, layout.visual);
        model
            .forward_planned(embeds.clone(), &layout, &mut full, &mut cache, &mut NoProbe)
            .expect("forward");
        let mut times = Vec::with_capacity(RUNS);
        let mut flops = 0;
        for i in 0..WARMUP + RUNS {
            let mut p = plan.clone();
            let start = Instant::now();
            let out = model
                .forward_planned(embeds.clone(), &layout, &mut p, &mut cache, &mut NoProbe)
                .expect("forward");
            // Reading the result back waits for the backend to finish.
            let _ = out.hidden.into_data();
            let elapsed = start.elapsed().as_secs_f64() * 1e3;
            assert_eq!(&p, plan, "the cache refused a reuse");
            if i >= WARMUP {
                times.push(elapsed);
            }
            flops = out.flops.total();
        }
        rows.push((name.clone(), median(&times).unwrap_or(f64::NAN), flops));
    }
    let (base_ms, base_flops) = (rows[0].1, rows[0].2 as f64);
    println!(
        "{:<34} {:>11} {:>10} {:>11} {:>9} {:>11}",
        "plan", "median ms", "GFLOPs", "FLOPs red.", "speedup", "efficiency"
    );
    for (name, ms, flops) in &rows {
        let reduction = base_flops / *flops as f64;
        let speedup = base_ms / ms;
        println!(
            "{name:<34} {ms:>11.2} {:>10.3} {:>10.2}× {:>8.2}× {:>11.2}",
            *flops as f64 / 1e9,
            reduction,
            speedup,
            speedup / reduction
        );
    }
    println!(
        "(efficiency = latency speedup ÷ FLOPs reduction; target ≥ 0.9, paper: 1.44 / 2.45 = 0.59)"
    );
}
