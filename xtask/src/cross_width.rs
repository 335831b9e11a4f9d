//! `cargo xtask cross-width`: the `tvcache` binary's deterministic outputs on CPUs with
//! narrower vector units than this one, against the same outputs run natively.
//!
//! The kernels pick AVX-512, AVX2 + FMA or the SSE2 baseline at run time (`kernels.rs`), and
//! burn-flex's matmul picks its own; `reproduce --check` compares the tables byte for byte, so
//! every path has to give the same bits. This task runs one binary, built once, natively and
//! under QEMU's user-mode emulator (`qemu-x86_64 -cpu MODEL`), whose CPU models report no
//! AVX-512 (`Haswell`: AVX2 + FMA) or nothing past SSE3 (`qemu64`), so the binary takes the
//! narrower paths. On one episode (emulation is about a hundred times slower) it runs what
//! `reproduce` runs: `tvcache sweep` (every method), `tvcache eval` and `tvcache viz`, and
//! compares the sweep's deterministic tables and plots, its per-cell reports with the timing
//! fields left out (every step's actions, FLOPs and reuse counts), the evaluation and the
//! pictures' per-step token decisions. It fails on the first difference. Never part of the tests.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde_json::Value;

use crate::reproduce::copy_files;
use crate::{cargo_stdout, check_generated};

/// The emulator, and how to install it.
const QEMU: &str = "qemu-x86_64";
const QEMU_RECIPE: &str = "apt-get install qemu-user (Debian, Ubuntu)";

/// Arguments of `cargo xtask cross-width`.
#[derive(Debug, Clone)]
pub struct CrossWidthArgs {
    /// QEMU CPU models to emulate.
    pub cpus: Vec<String>,
    /// The episode replayed.
    pub episode: PathBuf,
    /// Retention ratios of the sweep, comma-separated.
    pub retentions: String,
}

/// The step `tvcache viz` draws: the one `reproduce` draws, or the episode's last when shorter.
fn viz_step(episode: &Path) -> Result<usize> {
    let path = episode.join("episode.json");
    let json: Value =
        serde_json::from_slice(&read(&path)?).with_context(|| format!("{}", path.display()))?;
    let steps = json["actions"].as_array().map_or(0, Vec::len);
    if steps == 0 {
        bail!("{}: actions: no steps", path.display());
    }
    Ok((steps - 1).min(6))
}

impl CrossWidthArgs {
    /// Parses `[--cpus A,B] [--episode DIR] [--retentions R]`; defaults `Haswell,qemu64`, the
    /// first reach fixture episode and 0.25 (the grid's middle).
    pub fn parse(root: &Path, args: &[&str]) -> Result<CrossWidthArgs> {
        let mut a = CrossWidthArgs {
            cpus: vec!["Haswell".to_owned(), "qemu64".to_owned()],
            episode: root.join("fixtures/episodes/reach/ep_100"),
            retentions: "0.25".to_owned(),
        };
        let mut it = args.iter();
        while let Some(&flag) = it.next() {
            let Some(&value) = it.next() else {
                bail!("{flag}: expected a value");
            };
            match flag {
                "--cpus" => {
                    a.cpus = value
                        .split(',')
                        .filter(|c| !c.is_empty())
                        .map(str::to_owned)
                        .collect();
                    if a.cpus.is_empty() {
                        bail!("--cpus: expected QEMU CPU models, got {value:?}");
                    }
                }
                "--episode" => a.episode = PathBuf::from(value),
                "--retentions" => a.retentions = value.to_owned(),
                _ => bail!("unknown flag {flag:?} (expected --cpus, --episode, --retentions)"),
            }
        }
        if !a.episode.join("episode.json").is_file() {
            bail!("--episode: {} holds no episode.json", a.episode.display());
        }
        Ok(a)
    }
}

/// Runs the check; see the module's description.
pub fn cross_width(root: &Path, args: &CrossWidthArgs) -> Result<()> {
    if !cfg!(target_arch = "x86_64") {
        bail!("cross-width emulates x86-64 CPU models: run it on an x86-64 machine");
    }
    match Command::new(QEMU).arg("--version").output() {
        Ok(out) if out.status.success() => {}
        _ => bail!("no `{QEMU}` on PATH: {QEMU_RECIPE}"),
    }
    let binary = build(root)?;
    let scratch = std::env::temp_dir().join(format!("tvcache-cross-width-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    let result = run_all(root, args, &binary, &scratch);
    let _ = std::fs::remove_dir_all(&scratch);
    result
}

fn run_all(root: &Path, args: &CrossWidthArgs, binary: &Path, scratch: &Path) -> Result<()> {
    // One dataset of one episode, the same path for every run (the tables name it).
    let name = args
        .episode
        .file_name()
        .map_or_else(|| "episode".into(), |n| n.to_string_lossy().into_owned());
    let episodes = scratch.join("episodes");
    copy_files(&args.episode, &episodes.join(&name))?;
    let native = scratch.join("native");
    outputs(root, args, binary, &[], &episodes, &native, "native")?;
    for cpu in &args.cpus {
        let out = scratch.join(cpu);
        let wrapper = [QEMU.to_owned(), "-cpu".to_owned(), cpu.clone()];
        outputs(root, args, binary, &wrapper, &episodes, &out, cpu)?;
        let files = compare(&native, &out).with_context(|| {
            format!("-cpu {cpu} against native (\"committed\" below is the native run, \"fresh\" the emulated one)")
        })?;
        println!("-cpu {cpu}: {files} deterministic outputs identical to the native run's");
    }
    Ok(())
}

/// Builds the `tvcache` binary (release) and returns its path.
fn build(root: &Path) -> Result<PathBuf> {
    let text = cargo_stdout(
        root,
        &[
            "build",
            "--release",
            "--quiet",
            "-p",
            "tvcache-cli",
            "--message-format=json-render-diagnostics",
        ],
    )?;
    text.lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["target"]["name"] == "tvcache")
        .find_map(|m| m["executable"].as_str().map(PathBuf::from))
        .context("cargo build: no `tvcache` executable reported")
}

/// Runs sweep, eval and viz through `wrapper` (empty: natively) into `out`.
fn outputs(
    root: &Path,
    args: &CrossWidthArgs,
    binary: &Path,
    wrapper: &[String],
    episodes: &Path,
    out: &Path,
    label: &str,
) -> Result<()> {
    let model = root.join("fixtures/model");
    let paraphrases = root.join("fixtures/instructions/paraphrases.json");
    let (episodes, model) = (episodes.to_string_lossy(), model.to_string_lossy());
    let dataset = ["--episodes", &episodes, "--model", &model];
    let sweep_out = out.join("sweep").to_string_lossy().into_owned();
    let policy = out.join("policy.md").to_string_lossy().into_owned();
    let viz_out = out.join("viz").to_string_lossy().into_owned();
    let mut sweep = vec!["sweep"];
    sweep.extend_from_slice(&dataset);
    sweep.extend_from_slice(&["--retentions", &args.retentions, "--out", &sweep_out]);
    let mut eval = vec!["eval"];
    eval.extend_from_slice(&dataset);
    let paraphrases = paraphrases.to_string_lossy();
    eval.extend_from_slice(&["--paraphrases", &paraphrases, "--out", &policy]);
    let step = viz_step(&args.episode)?.to_string();
    let mut viz = vec!["viz"];
    viz.extend_from_slice(&dataset);
    viz.extend_from_slice(&[
        "--method",
        "tvcache,vla-cache",
        "--retention",
        "0.25",
        "--steps",
        &step,
        "--out",
        &viz_out,
    ]);
    for command in [sweep, eval, viz] {
        let started = Instant::now();
        let (program, pre) = match wrapper.split_first() {
            Some((qemu, rest)) => (PathBuf::from(qemu), {
                let mut pre: Vec<String> = rest.to_vec();
                pre.push(binary.to_string_lossy().into_owned());
                pre
            }),
            None => (binary.to_path_buf(), Vec::new()),
        };
        let output = Command::new(&program)
            .args(&pre)
            .args(&command)
            .current_dir(root)
            .output()
            .with_context(|| format!("running {}", program.display()))?;
        if !output.status.success() {
            let stderr = String::from_utf8_lossy(&output.stderr);
            let tail: Vec<&str> = stderr
                .lines()
                .filter(|l| !l.contains("TCG doesn't support"))
                .collect();
            bail!(
                "{label}: tvcache {} failed ({}):\n{}",
                command[0],
                output.status,
                tail[tail.len().saturating_sub(20)..].join("\n")
            );
        }
        println!(
            "{label}: tvcache {} ({:.0} s)",
            command[0],
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// Compares the outputs of two runs; returns how many files matched.
fn compare(native: &Path, emulated: &Path) -> Result<usize> {
    let sweep = |run: &Path, dir: &str| run.join("sweep").join(dir);
    let mut n = check_generated(&sweep(native, "tables"), &sweep(emulated, "tables"))?;
    n += check_generated(&sweep(native, "plots"), &sweep(emulated, "plots"))?;
    n += check_generated(&native.join("viz"), &emulated.join("viz"))?;
    let policy = |run: &Path| run.join("policy.md");
    let (a, b) = (
        read(&policy(native))?,
        std::fs::read(policy(emulated)).with_context(|| "reading the emulated policy.md")?,
    );
    if a != b {
        bail!("policy.md (tvcache eval) differs");
    }
    n += 1;
    let cells = sweep(native, "cells");
    let mut names: Vec<String> = std::fs::read_dir(&cells)
        .with_context(|| format!("reading {}", cells.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".json"))
        .collect();
    names.sort();
    for name in &names {
        let parse = |dir: &Path| -> Result<Value> {
            let path = dir.join(name);
            serde_json::from_slice(&read(&path)?).with_context(|| format!("{}", path.display()))
        };
        let (a, b) = (parse(&cells)?, parse(&sweep(emulated, "cells"))?);
        if let Some(at) = first_difference(&without_timing(a), &without_timing(b), "") {
            bail!("cells/{name}: differs at {at}");
        }
        n += 1;
    }
    Ok(n)
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

/// A cell report without what differs from run to run: the `timing` summary and every field
/// named `*_ms`.
pub fn without_timing(value: Value) -> Value {
    match value {
        Value::Object(map) => Value::Object(
            map.into_iter()
                .filter(|(k, _)| k != "timing" && !k.ends_with("_ms"))
                .map(|(k, v)| (k, without_timing(v)))
                .collect(),
        ),
        Value::Array(items) => Value::Array(items.into_iter().map(without_timing).collect()),
        other => other,
    }
}

/// The path of the first place two JSON values differ (`None` when they are equal).
pub fn first_difference(a: &Value, b: &Value, at: &str) -> Option<String> {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for (k, v) in x {
                let here = format!("{at}.{k}");
                match y.get(k) {
                    Some(w) => {
                        if let Some(d) = first_difference(v, w, &here) {
                            return Some(d);
                        }
                    }
                    None => return Some(format!("{here} (absent on one side)")),
                }
            }
            y.keys()
                .find(|k| !x.contains_key(*k))
                .map(|k| format!("{at}.{k} (absent on one side)"))
        }
        (Value::Array(x), Value::Array(y)) => {
            if x.len() != y.len() {
                return Some(format!("{at} (lengths {} and {})", x.len(), y.len()));
            }
            x.iter()
                .zip(y)
                .enumerate()
                .find_map(|(i, (v, w))| first_difference(v, w, &format!("{at}[{i}]")))
        }
        _ if a == b => None,
        _ => Some(format!("{at} ({a} and {b})")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn timing_is_left_out_and_everything_else_compared() {
        let cell = |model_ms: f64, action: f64| {
            json!({
                "summary": {"timing": {"control_hz": model_ms}, "overall": {"gflops": 0.5}},
                "episodes": [{"steps": [
                    {"t": 0, "model_ms": model_ms, "routing_ms": {"total": model_ms},
                     "actions": [[action, 1.0]]}
                ]}]
            })
        };
        let (a, b) = (
            without_timing(cell(3.0, 0.25)),
            without_timing(cell(9.0, 0.25)),
        );
        assert_eq!(first_difference(&a, &b, ""), None);
        let c = without_timing(cell(3.0, 0.2500001));
        let at = first_difference(&a, &c, "").expect("differs");
        assert_eq!(
            at,
            ".episodes[0].steps[0].actions[0][0] (0.25 and 0.2500001)"
        );
        let mut d = a.clone();
        d["summary"]["overall"]["extra"] = json!(1);
        assert_eq!(
            first_difference(&a, &d, "").as_deref(),
            Some(".summary.overall.extra (absent on one side)")
        );
    }
}
