//! Latency of the planned forward against its FLOPs, on a reference-size backbone and on the
//! bundled policy's.
//!
//! `cargo bench -p tvcache-model --bench forward` prints, for the reference-size backbone and
//! the bundled policy's, for the full forward and for plans reusing 50 / 75 / 87.5 % of the
//! visual tokens from the first layer on and from the middle layer on: median latency, exact
//! FLOPs, the FLOPs reduction and the latency speedup against the full forward, and their ratio
//! (latency speedup ÷ FLOPs reduction; the paper's OpenVLA-OFT gets 1.44× from 2.45×, i.e.
//! 0.59). Every plan runs once per round, in turn; a plan's speedup is the median over the
//! rounds of the full forward's time ÷ the plan's in the same round.
//!
//! `… --bench forward -- --peer DIR` is the burn half of the peer benchmark
//! (`cargo xtask bench-peer`): for the reference-size backbone (`bench`) and the bundled
//! policy's backbone (`bundled`, `fixtures/model`), it writes into `DIR/<config>/` what the
//! PyTorch side (`tools/peer_bench.py`) needs to do the same work — the backbone as
//! `config.json` + `model.safetensors`, the token layout, the input embeddings, every plan and
//! the hidden states burn computed for it (so the peer's outputs are checked against burn's) —
//! and `burn.json` with every latency sample; plus one training step of the bundled policy's
//! shape at batch 16 (`train.json`). `… -- --train-only DIR` times only that training step (for
//! profiling it).

use std::path::{Path, PathBuf};
use std::time::Instant;

use ndarray::Array2;
use ndarray_npy::write_npy;
use tvcache_model::{
    Backend, Batch, Device, Init, Llama, LlamaConfig, NoProbe, OptimSettings, Tensor, TensorData,
    Trainer, Vla, llama_tensors, write_safetensors,
};
use tvcache_types::stats::median;
use tvcache_types::{Plan, TokenLayout};

/// The allocator the `tvcache` binary runs with (see `cli/src/main.rs`).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

const WARMUP: usize = 3;
/// Rounds timed, every plan once per round (after [`WARMUP`]); odd, so a median is a sample.
const RUNS: usize = 31;
/// Training steps timed (after one warm-up step) for the peer comparison.
const TRAIN_STEPS: usize = 6;
/// OpenVLA-OFT's and the bundled policy's training batch.
const TRAIN_BATCH: usize = 16;

/// One backbone and the layout it is measured on.
struct Setup {
    name: &'static str,
    model: Llama,
    layout: TokenLayout,
}

/// 12 layers, d = 256, 8 heads: the reference size; m follows LLaMA's ratio 11008/4096.
fn bench_setup(device: &Device) -> Setup {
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
    Setup {
        name: "bench",
        model: Llama::random(cfg, &mut Init::new(1), device),
        layout: TokenLayout {
            bos: 1,
            visual: 256,
            text: 35,
            proprio: 1,
            action: 8,
        },
    }
}

/// The repository root (benches run with the crate as the working directory).
fn root() -> PathBuf {
    let manifest = std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from);
    manifest.join("../..")
}

/// The bundled policy (`fixtures/model`) and the layout of a query with the reach fixture's
/// instruction.
fn bundled_vla(device: &Device) -> Vla {
    let dir = root().join("fixtures/model");
    Vla::load(&dir, device).unwrap_or_else(|e| panic!("loading {}: {e}", dir.display()))
}

fn bundled_setup(device: &Device) -> Setup {
    let vla = bundled_vla(device);
    let prompt = vla.encode("reach the goal position");
    let layout = vla.layout(prompt.len());
    Setup {
        name: "bundled",
        model: vla.backbone,
        layout,
    }
}

/// The full forward and plans reusing 50 / 75 / 87.5 % of the visual tokens from the first and
/// from the middle layer on.
fn plans(layers: usize, visual: usize) -> Vec<(String, Plan)> {
    let mut plans = vec![("full".to_owned(), Plan::compute_all(layers, visual))];
    for (from, name) in [(0, "first"), (layers / 2, "middle")] {
        for share in [0.5, 0.75, 0.875] {
            let mut plan = Plan::compute_all(layers, visual);
            let reused = (share * visual as f64) as usize;
            for j in 0..reused {
                plan.set_reuse_from(j, from).expect("in range");
            }
            plans.push((
                format!("reuse {:.1}% from layer {from} ({name})", share * 100.0),
                plan,
            ));
        }
    }
    plans
}

/// One plan's measurement: every latency sample (ms), exact FLOPs and the hidden states.
struct Measured {
    name: String,
    plan: Plan,
    samples: Vec<f64>,
    flops: u64,
    hidden: Vec<f32>,
    rows: usize,
}

/// Every plan's samples, the plans taken in turn (one forward of each per round), so a slow
/// stretch of a shared machine falls on every plan alike rather than on whichever ran then.
fn measure(setup: &Setup, embeds: &Tensor<2>) -> Vec<Measured> {
    let cfg = *setup.model.config();
    let layout = &setup.layout;
    let mut cache = setup.model.new_cache(layout.visual, None).expect("cache");
    let mut out: Vec<Measured> = plans(cfg.layers, layout.visual)
        .into_iter()
        .map(|(name, plan)| Measured {
            name,
            plan,
            samples: Vec::with_capacity(RUNS),
            flops: 0,
            hidden: Vec::new(),
            rows: 0,
        })
        .collect();
    // Fill the cache with a full step so every reuse can be served; a plan's forward rewrites
    // only entries of the same input, so the cache stays servable for the next plan.
    let mut full = Plan::compute_all(cfg.layers, layout.visual);
    setup
        .model
        .forward_planned(embeds.clone(), layout, &mut full, &mut cache, &mut NoProbe)
        .expect("forward");
    for i in 0..WARMUP + RUNS {
        for m in out.iter_mut() {
            let mut p = m.plan.clone();
            let start = Instant::now();
            let result = setup
                .model
                .forward_planned(embeds.clone(), layout, &mut p, &mut cache, &mut NoProbe)
                .expect("forward");
            // Reading the result back waits for the backend to finish.
            let data = result.hidden.into_data();
            let elapsed = start.elapsed().as_secs_f64() * 1e3;
            assert_eq!(p, m.plan, "the cache refused a reuse");
            if i >= WARMUP {
                m.samples.push(elapsed);
            }
            m.flops = result.flops.total();
            m.rows = result.positions.len();
            m.hidden = data.try_to_vec::<f32>().expect("f32 hidden states");
        }
    }
    out
}

fn input_embeds(setup: &Setup, device: &Device) -> (Vec<f32>, Tensor<2>) {
    let d = setup.model.config().hidden;
    let values = Init::new(2).normals(setup.layout.len() * d, 1.0);
    let tensor = Tensor::<2>::from_data(
        TensorData::new(values.clone(), [setup.layout.len(), d]),
        device,
    );
    (values, tensor)
}

fn print_table(setup: &Setup, rows: &[Measured]) {
    let cfg = setup.model.config();
    println!(
        "planned forward ({}): {} layers, d = {}, {} heads, L = {} tokens ({} visual), {} threads available",
        setup.name,
        cfg.layers,
        cfg.hidden,
        cfg.heads,
        setup.layout.len(),
        setup.layout.visual,
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    );
    let med = |m: &Measured| median(&m.samples).unwrap_or(f64::NAN);
    let base_flops = rows[0].flops as f64;
    println!(
        "{:<34} {:>11} {:>10} {:>11} {:>9} {:>11}",
        "plan", "median ms", "GFLOPs", "FLOPs red.", "speedup", "efficiency"
    );
    for m in rows {
        let reduction = base_flops / m.flops as f64;
        let speedup = paired_speedup(&rows[0].samples, &m.samples);
        println!(
            "{:<34} {:>11.2} {:>10.3} {:>10.2}× {:>8.2}× {:>11.2}",
            m.name,
            med(m),
            m.flops as f64 / 1e9,
            reduction,
            speedup,
            speedup / reduction
        );
    }
    println!(
        "(speedup = median over the rounds of the full forward's time ÷ the plan's in the same round; efficiency = speedup ÷ FLOPs reduction; target ≥ 0.9, paper: 1.44 / 2.45 = 0.59)"
    );
}

/// The median over the rounds of `full[i] / plan[i]`: each plan against the full forward of
/// its own round, a fraction of a second earlier, so a slow stretch of a shared machine that
/// spans the round divides out.
fn paired_speedup(full: &[f64], plan: &[f64]) -> f64 {
    let ratios: Vec<f64> = full.iter().zip(plan).map(|(f, p)| f / p).collect();
    median(&ratios).unwrap_or(f64::NAN)
}

/// Writes what the PyTorch side needs for `setup` into `dir`.
fn export(setup: &Setup, embeds: &[f32], rows: &[Measured], dir: &Path) {
    std::fs::create_dir_all(dir).unwrap_or_else(|e| panic!("creating {}: {e}", dir.display()));
    let cfg = setup.model.config();
    let json = |name: &str, value: serde_json::Value| {
        let path = dir.join(name);
        let text = serde_json::to_string_pretty(&value).expect("JSON") + "\n";
        std::fs::write(&path, text).unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
    };
    json(
        "config.json",
        serde_json::to_value(cfg.to_hf()).expect("HF config"),
    );
    let tensors = llama_tensors(&setup.model, "model.").expect("backbone tensors");
    write_safetensors(&dir.join("model.safetensors"), &tensors, None).expect("safetensors");
    let l = &setup.layout;
    let layout = serde_json::json!({
        "bos": l.bos, "visual": l.visual, "text": l.text, "proprio": l.proprio, "action": l.action,
    });
    let d = cfg.hidden;
    let array = |values: Vec<f32>, rows: usize| {
        Array2::from_shape_vec((rows, d), values).expect("rows of d values")
    };
    write_npy(dir.join("embeds.npy"), &array(embeds.to_vec(), l.len())).expect("embeds.npy");
    let mut plans = Vec::new();
    for (i, m) in rows.iter().enumerate() {
        let file = format!("hidden_{i}.npy");
        write_npy(dir.join(&file), &array(m.hidden.clone(), m.rows)).expect("hidden npy");
        let reuse_from: Vec<Option<usize>> = (0..l.visual).map(|j| m.plan.reuse_start(j)).collect();
        plans.push(serde_json::json!({
            "name": m.name,
            "reuse_from": reuse_from,
            "flops": m.flops,
            "hidden": file,
        }));
    }
    json(
        "burn.json",
        serde_json::json!({
            "config": setup.name,
            "layout": layout,
            "plans": plans,
            "samples_ms": rows.iter().map(|m| m.samples.clone()).collect::<Vec<_>>(),
        }),
    );
}

/// One training step of the bundled policy's shape at batch [`TRAIN_BATCH`], timed; the
/// shapes and samples go to `dir/train.json`.
fn train_step(dir: &Path) {
    let device = Trainer::device(Backend::default().device());
    let vla = bundled_vla(&device);
    let cfg = vla.config().clone();
    let prompt = vla.encode("reach the goal position");
    let mut init = Init::new(3);
    let n = TRAIN_BATCH;
    let batch = Batch {
        size: n,
        patches: init.normals(n * cfg.grid.num_tokens() * cfg.grid.patch_values(), 0.5),
        prompts: prompt.repeat(n),
        proprio: (cfg.proprio_dim > 0).then(|| init.normals(n * cfg.proprio_dim, 0.5)),
        targets: init.normals(n * cfg.chunk * cfg.action_dim, 0.3),
        aux: None,
    };
    let backbone = *vla.backbone.config();
    let settings = OptimSettings {
        lr: 1e-4,
        warmup: 0,
        steps: TRAIN_STEPS + 1,
        final_lr_fraction: 0.1,
        weight_decay: 0.01,
        grad_clip: 1.0,
        aux_weight: 0.0,
    };
    let mut trainer = Trainer::new(vla, settings);
    let mut samples = Vec::new();
    for step in 0..=TRAIN_STEPS {
        let start = Instant::now();
        trainer.step(&batch, step).expect("training step");
        if step > 0 {
            samples.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    let value = serde_json::json!({
        "batch": n,
        "visual": cfg.grid.num_tokens(),
        "patch_values": cfg.grid.patch_values(),
        "prompt": prompt.len(),
        "vocab": trainer.model().tokenizer().len(),
        "proprio": cfg.proprio_dim,
        "chunk": cfg.chunk,
        "action": cfg.action_dim,
        "backbone": backbone.to_hf(),
        "samples_ms": samples,
    });
    let path = dir.join("train.json");
    std::fs::write(
        &path,
        serde_json::to_string_pretty(&value).expect("JSON") + "\n",
    )
    .unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
    println!(
        "training step (bundled shape, batch {n}): median {:.1} ms",
        median(&samples).unwrap_or(f64::NAN)
    );
}

fn main() {
    // As the `tvcache` binary runs (`cli/src/main.rs`).
    tvcache_model::join_thread_pool();
    let args: Vec<String> = std::env::args().collect();
    let peer = args
        .iter()
        .position(|a| a == "--peer")
        .map(|i| PathBuf::from(args.get(i + 1).expect("--peer DIR")));
    if let Some(i) = args.iter().position(|a| a == "--train-only") {
        train_step(&PathBuf::from(args.get(i + 1).expect("--train-only DIR")));
        return;
    }
    let device = Backend::default().device();
    let setups = vec![bench_setup(&device), bundled_setup(&device)];
    for setup in &setups {
        let (values, embeds) = input_embeds(setup, &device);
        let rows = measure(setup, &embeds);
        print_table(setup, &rows);
        if let Some(dir) = &peer {
            export(setup, &values, &rows, &dir.join(setup.name));
        }
    }
    if let Some(dir) = &peer {
        train_step(dir);
    }
}
