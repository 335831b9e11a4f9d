//! `tvcache flops`: the FLOPs calculator.

use anyhow::{Result, bail};
use clap::Args;
use tvcache_model::flops::{PRESETS, Preset, schedule_flops};

/// Arguments of `flops`.
#[derive(Debug, Args)]
pub struct FlopsArgs {
    /// Published dimensions to use.
    #[arg(long, default_value = "openvla-oft")]
    preset: String,
    /// Reuse schedule `LAYER:COUNT,…`: from LAYER on, COUNT visual tokens are skipped (counts
    /// must not decrease with depth; each holds until the next entry).
    #[arg(long, value_delimiter = ',')]
    reuse: Vec<String>,
    /// Drop schedule `LAYER:COUNT,…`, as for --reuse: COUNT visual tokens removed from LAYER on.
    #[arg(long, value_delimiter = ',')]
    drop: Vec<String>,
    /// Print machine-readable JSON instead of the table.
    #[arg(long)]
    json: bool,
}

fn parse_schedule(
    flag: &str,
    entries: &[String],
    layers: usize,
    visual: usize,
) -> Result<Vec<usize>> {
    let mut per_layer = vec![0usize; layers];
    let mut last = (0usize, 0usize);
    for (i, e) in entries.iter().enumerate() {
        let Some((l, c)) = e.split_once(':') else {
            bail!("--{flag}: entry {e:?} is not LAYER:COUNT")
        };
        let (Ok(l), Ok(c)) = (l.trim().parse::<usize>(), c.trim().parse::<usize>()) else {
            bail!("--{flag}: entry {e:?} is not LAYER:COUNT with whole numbers")
        };
        if l >= layers {
            bail!("--{flag}: layer {l} in {e:?} is out of range (the model has {layers} layers)");
        }
        if c > visual {
            bail!("--{flag}: count {c} in {e:?} exceeds the {visual} visual tokens");
        }
        if i > 0 && (l <= last.0 || c < last.1) {
            bail!(
                "--{flag}: entry {e:?} must come after layer {} with a count of at least {}",
                last.0,
                last.1
            );
        }
        per_layer[l..].iter_mut().for_each(|x| *x = c);
        last = (l, c);
    }
    Ok(per_layer)
}

/// Runs the calculator.
pub fn run(args: &FlopsArgs) -> Result<()> {
    let Some(preset): Option<&Preset> = PRESETS.iter().find(|p| p.name == args.preset) else {
        let names: Vec<&str> = PRESETS.iter().map(|p| p.name).collect();
        bail!(
            "--preset: unknown preset {:?} (known: {})",
            args.preset,
            names.join(", ")
        );
    };
    let cfg = preset.llama();
    let reused = parse_schedule("reuse", &args.reuse, cfg.layers, preset.visual)?;
    let dropped = parse_schedule("drop", &args.drop, cfg.layers, preset.visual)?;
    if let Some(l) = (0..cfg.layers).find(|&l| reused[l] + dropped[l] > preset.visual) {
        bail!(
            "layer {l}: {} reused + {} dropped exceed the {} visual tokens",
            reused[l],
            dropped[l],
            preset.visual
        );
    }
    let full = schedule_flops(&cfg, preset.tokens(), &[], &[]);
    let plan = schedule_flops(&cfg, preset.tokens(), &reused, &dropped);
    if args.json {
        let value = serde_json::json!({
            "preset": preset.name,
            "tokens": preset.tokens(),
            "paper_full_tflops": preset.paper_tflops,
            "full": {"exact": full.total(), "convention": full.convention_total(),
                     "paper": full.paper_total()},
            "plan": {"exact": plan.total(), "convention": plan.convention_total(),
                     "paper": plan.paper_total(), "queries": plan.queries, "keys": plan.keys},
        });
        println!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(());
    }
    println!(
        "preset {}: d = {}, m = {}, {} layers, L = {} tokens ({} BOS + {} visual + {} text + {} proprio + {} action)",
        preset.name,
        preset.hidden,
        preset.intermediate,
        preset.layers,
        preset.tokens(),
        preset.bos,
        preset.visual,
        preset.text,
        preset.proprio,
        preset.action
    );
    println!(
        "{:>5} {:>7} {:>7} {:>14} {:>16} {:>14}",
        "layer", "queries", "keys", "exact (G)", "VLA-Cache (G)", "paper (G)"
    );
    for l in 0..cfg.layers {
        println!(
            "{l:>5} {:>7} {:>7} {:>14.3} {:>16.3} {:>14.3}",
            plan.queries[l],
            plan.keys[l],
            plan.layers[l] as f64 / 1e9,
            plan.convention[l] / 1e9,
            plan.paper[l] / 1e9
        );
    }
    let t = |x: f64| x / 1e12;
    println!(
        "full tokens: exact {:.4} T, VLA-Cache code {:.4} T (the paper's Table I: {:.4} T), paper App. formula {:.4} T",
        t(full.total() as f64),
        t(full.convention_total()),
        preset.paper_tflops,
        t(full.paper_total())
    );
    println!(
        "this plan:   exact {:.4} T ({:.2}× fewer), VLA-Cache code {:.4} T ({:.2}× fewer), paper App. formula {:.4} T ({:.2}× fewer)",
        t(plan.total() as f64),
        full.total() as f64 / plan.total() as f64,
        t(plan.convention_total()),
        full.convention_total() / plan.convention_total(),
        t(plan.paper_total()),
        full.paper_total() / plan.paper_total()
    );
    println!(
        "VLA-Cache code: 4nd² + 2n²d + 3ndm per layer over the computed tokens; paper App.: (4LD² + 2L²D) − (4L_rD² + 2L·L_rD) per layer, no MLP term"
    );
    Ok(())
}
