//! `cargo xtask bench-peer`: the burn forward against PyTorch on the same work, in one run.
//!
//! The burn side is the forward benchmark in peer mode (`cargo bench -p tvcache-model --bench
//! forward -- --peer DIR`: the reference-size backbone and the bundled policy's, every plan of
//! the benchmark, and a training step of the bundled shape); the PyTorch side is
//! `tools/peer_bench.py` on what burn wrote there (the same weights, inputs, mask and plans; its
//! outputs are checked against burn's). The two sides alternate, twice each, and one table of
//! medians over both runs is printed and written to `docs/results/peer_timing.md` (a timing file:
//! never compared by `reproduce --check`).

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};
use serde_json::Value;

use crate::cargo::cargo_with_env;

/// Runs of each side, alternating.
const ROUNDS: usize = 2;

/// The burn side's allocator setting (README.md, "Benchmarks").
const PURGE_DELAY: (&str, &str) = ("MIMALLOC_PURGE_DELAY", "-1");

/// The interpreter of the PyTorch environment: `$PEER_PYTHON`, else `python3`.
fn python() -> String {
    std::env::var("PEER_PYTHON").unwrap_or_else(|_| "python3".to_owned())
}

/// How to make the PyTorch environment.
const RECIPE: &str = "python3 -m venv /root/peer-venv && /root/peer-venv/bin/pip install -r tools/requirements-peer.txt, then PEER_PYTHON=/root/peer-venv/bin/python cargo xtask bench-peer";

/// Runs the peer benchmark and prints (and writes) its table.
pub fn bench_peer(root: &Path) -> Result<()> {
    let python = python();
    let probe = Command::new(&python)
        .args([
            "-c",
            "import torch, transformers, safetensors, numpy; print(torch.__version__, transformers.__version__)",
        ])
        .output();
    let versions = match probe {
        Ok(out) if out.status.success() => String::from_utf8_lossy(&out.stdout).trim().to_owned(),
        _ => bail!(
            "no PyTorch environment at `{python}` (torch, transformers, safetensors, numpy): {RECIPE}"
        ),
    };
    let scratch = std::env::temp_dir().join(format!("tvcache-peer-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    let mut runs = Vec::new();
    for round in 0..ROUNDS {
        let dir = scratch.join(format!("run{round}"));
        let dir_text = dir.to_string_lossy().into_owned();
        // The allocator setting README.md gives for training (`tvcache train`): mimalloc keeps
        // the memory a step frees for the next instead of returning it to the kernel.
        cargo_with_env(
            root,
            &[
                "bench",
                "-p",
                "tvcache-model",
                "--bench",
                "forward",
                "--",
                "--peer",
                &dir_text,
            ],
            &[(PURGE_DELAY.0, PURGE_DELAY.1)],
        )?;
        let status = Command::new(&python)
            .arg(root.join("tools/peer_bench.py"))
            .arg(&dir)
            .current_dir(root)
            .status()
            .with_context(|| format!("running {python} tools/peer_bench.py"))?;
        if !status.success() {
            bail!("tools/peer_bench.py failed ({status})");
        }
        runs.push(dir);
    }
    let table = report(&runs, &versions)?;
    print!("{table}");
    let out = root.join("docs/results/peer_timing.md");
    tvcache_fs::atomic_write(&out, table.as_bytes())
        .with_context(|| format!("writing {}", out.display()))?;
    println!("written to {}", out.display());
    let _ = std::fs::remove_dir_all(&scratch);
    Ok(())
}

fn read(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// The numbers of a JSON array.
fn numbers(v: &Value) -> Vec<f64> {
    v.as_array()
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .unwrap_or_default()
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Pools a sample list over the runs: `get(run value) → samples`.
fn pooled(values: &[Value], get: impl Fn(&Value) -> &Value) -> f64 {
    median(values.iter().flat_map(|v| numbers(get(v))).collect())
}

/// The median, over every round of every run, of the full forward's time ÷ plan `i`'s in the
/// same round (burn times each plan once per round, in turn).
fn paired_speedup(burn: &[Value], i: usize) -> f64 {
    median(
        burn.iter()
            .flat_map(|v| {
                let (full, plan) = (numbers(&v["samples_ms"][0]), numbers(&v["samples_ms"][i]));
                full.into_iter()
                    .zip(plan)
                    .map(|(f, p)| f / p)
                    .collect::<Vec<_>>()
            })
            .collect(),
    )
}

/// Samples per run of the first burn plan and of the first PyTorch plan.
fn sample_counts(burn: &Value, torch: &Value) -> (usize, usize) {
    (
        numbers(&burn["samples_ms"][0]).len(),
        numbers(&torch["planned"][0]["samples_ms"]).len(),
    )
}

/// The Markdown report of `runs` (each a `--peer` directory the PyTorch side has filled).
fn report(runs: &[PathBuf], versions: &str) -> Result<String> {
    let first = |name: &str| -> Result<Value> {
        let dir = runs.first().context("no runs")?;
        read(&dir.join("bench").join(name))
    };
    let counts = sample_counts(&first("burn.json")?, &first("torch.json")?);
    let mut out = String::from("<!-- generated by `cargo xtask bench-peer`, do not edit -->\n\n");
    out += "# The burn forward against PyTorch, same work, same run\n\n";
    out += &format!(
        "{} runs of each side, alternating; medians over both runs' samples ({} per run and \
         plan for burn, {} for PyTorch, after 3 warm-up; 6 training steps after 1). burn times \
         every plan once per round, in turn, and its speedup is the median over the rounds of \
         the full forward's time ÷ the plan's in the same round. CPU: {}; {} threads each side; PyTorch {}, \
         transformers {}. `peer` is a plain-torch LLaMA forward that skips the reused \
         tokens exactly as burn does (scaled_dot_product_attention); `LlamaModel` is \
         transformers' on the full sequence. The largest absolute difference of each peer's \
         hidden states to burn's shows it did the same computation. The burn side runs with \
         `{}={}`, the allocator setting README.md gives for training.\n\n",
        runs.len(),
        counts.0,
        counts.1,
        cpu_model(),
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        versions.split(' ').next().unwrap_or("?"),
        versions.split(' ').nth(1).unwrap_or("?"),
        PURGE_DELAY.0,
        PURGE_DELAY.1,
    );
    for config in ["bench", "bundled"] {
        let burn: Vec<Value> = runs
            .iter()
            .map(|r| read(&r.join(config).join("burn.json")))
            .collect::<Result<_>>()?;
        let torch: Vec<Value> = runs
            .iter()
            .map(|r| read(&r.join(config).join("torch.json")))
            .collect::<Result<_>>()?;
        let plans = burn[0]["plans"].as_array().cloned().unwrap_or_default();
        let layout = &burn[0]["layout"];
        out += &format!(
            "## `{config}` (L_v = {}, text {}, action {})\n\n",
            layout["visual"], layout["text"], layout["action"]
        );
        out += "| plan | GFLOPs | burn ms | peer ms | burn ÷ peer | burn GFLOP/s | peer GFLOP/s | burn speedup ÷ FLOPs red. | peer \\|diff\\| |\n";
        out += "|:--|--:|--:|--:|--:|--:|--:|--:|--:|\n";
        let full_flops = plans
            .first()
            .and_then(|p| p["flops"].as_f64())
            .unwrap_or(f64::NAN);
        let burn_full = pooled(&burn, |v| &v["samples_ms"][0]);
        for (i, plan) in plans.iter().enumerate() {
            let flops = plan["flops"].as_f64().unwrap_or(f64::NAN);
            let b = pooled(&burn, |v| &v["samples_ms"][i]);
            let p = pooled(&torch, |v| &v["planned"][i]["samples_ms"]);
            let diff = torch
                .iter()
                .filter_map(|v| v["planned"][i]["max_abs_diff"].as_f64())
                .fold(0.0, f64::max);
            let efficiency = paired_speedup(&burn, i) / (full_flops / flops);
            out += &format!(
                "| {} | {:.3} | {b:.2} | {p:.2} | {:.2}× | {:.1} | {:.1} | {efficiency:.2} | {diff:.1e} |\n",
                plan["name"].as_str().unwrap_or("?"),
                flops / 1e9,
                b / p,
                flops / b / 1e6,
                flops / p / 1e6,
            );
        }
        let hf = pooled(&torch, |v| &v["hf_full"]["samples_ms"]);
        let hf_diff = torch
            .iter()
            .filter_map(|v| v["hf_full"]["max_abs_diff"].as_f64())
            .fold(0.0, f64::max);
        out += &format!(
            "| full, transformers `LlamaModel` | {:.3} | {burn_full:.2} | {hf:.2} | {:.2}× | {:.1} | {:.1} | | {hf_diff:.1e} |\n\n",
            full_flops / 1e9,
            burn_full / hf,
            full_flops / burn_full / 1e6,
            full_flops / hf / 1e6,
        );
    }
    let burn_train: Vec<Value> = runs
        .iter()
        .map(|r| read(&r.join("train.json")))
        .collect::<Result<_>>()?;
    let torch_train: Vec<Value> = runs
        .iter()
        .map(|r| read(&r.join("torch_train.json")))
        .collect::<Result<_>>()?;
    let b = pooled(&burn_train, |v| &v["samples_ms"]);
    let p = pooled(&torch_train, |v| &v["samples_ms"]);
    out += "## Training step (the bundled policy's shape, batch 16, L1 loss, AdamW, clip 1)\n\n";
    out += "| | burn ms | PyTorch ms | burn ÷ PyTorch | burn steps/s | PyTorch steps/s |\n";
    out += "|:--|--:|--:|--:|--:|--:|\n";
    out += &format!(
        "| step | {b:.1} | {p:.1} | {:.2}× | {:.2} | {:.2} |\n",
        b / p,
        1e3 / b,
        1e3 / p
    );
    Ok(out)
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

#[cfg(test)]
mod tests {
    use super::*;

    fn write(path: &Path, value: &Value) {
        std::fs::create_dir_all(path.parent().expect("a parent")).expect("directory");
        std::fs::write(path, value.to_string()).expect("written");
    }

    /// Two runs of one plan at 2 GFLOPs: burn 40 / 60 ms and 50 ms, the peer 10 / 30 ms and 20 ms;
    /// pooled medians 50 and 20 ms.
    #[test]
    fn the_table_pools_both_runs_and_divides_by_hand() {
        let dir = std::env::temp_dir().join(format!("tvcache-peer-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let runs: Vec<PathBuf> = (0..2).map(|r| dir.join(format!("run{r}"))).collect();
        let burn_samples = [vec![40.0, 60.0], vec![50.0]];
        let peer_samples = [vec![10.0, 30.0], vec![20.0]];
        for (r, run) in runs.iter().enumerate() {
            for config in ["bench", "bundled"] {
                let plans = serde_json::json!([{"name": "full", "flops": 2e9, "hidden": "h.npy"}]);
                let layout = serde_json::json!({"visual": 4, "text": 2, "action": 1});
                write(
                    &run.join(config).join("burn.json"),
                    &serde_json::json!({"plans": plans, "layout": layout, "samples_ms": [burn_samples[r]]}),
                );
                write(
                    &run.join(config).join("torch.json"),
                    &serde_json::json!({
                        "planned": [{"samples_ms": peer_samples[r], "max_abs_diff": 1e-6}],
                        "hf_full": {"samples_ms": [25.0], "max_abs_diff": 2e-6},
                    }),
                );
            }
            write(
                &run.join("train.json"),
                &serde_json::json!({"samples_ms": [400.0]}),
            );
            write(
                &run.join("torch_train.json"),
                &serde_json::json!({"samples_ms": [100.0]}),
            );
        }
        let table = report(&runs, "2.0 5.0").expect("a report");
        // 2 GFLOP in 50 ms = 40 GFLOP/s; in 20 ms = 100 GFLOP/s; 50 / 20 = 2.5×.
        assert!(
            table.contains(
                "| full | 2.000 | 50.00 | 20.00 | 2.50× | 40.0 | 100.0 | 1.00 | 1.0e-6 |"
            ),
            "{table}"
        );
        assert!(table.contains("| 50.00 | 25.00 | 2.00× |"), "{table}");
        assert!(
            table.contains("| step | 400.0 | 100.0 | 4.00× | 2.50 | 10.00 |"),
            "{table}"
        );
        assert!(table.starts_with("<!-- generated by `cargo xtask bench-peer`"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_plan_is_timed_against_the_full_forward_of_its_own_round() {
        // Rounds 1 and 3 at 2×; round 2 a slow full forward. Unpaired medians would give
        // 12 / 20 = 0.6×.
        let run = serde_json::json!({"samples_ms": [[10.0, 12.0, 40.0], [5.0, 30.0, 20.0]]});
        assert_eq!(paired_speedup(std::slice::from_ref(&run), 1), 2.0);
        assert_eq!(paired_speedup(&[run], 0), 1.0);
    }

    #[test]
    fn medians_by_hand() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(Vec::new()).is_nan());
    }
}
