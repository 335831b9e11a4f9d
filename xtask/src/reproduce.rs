//! `cargo xtask ci` and `cargo xtask reproduce [--check]`.

use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde_json::Value;

use crate::cargo::spawn_cargo_with_env;
use crate::{cargo, cargo_stdout, check_generated, flops_tables};

/// The checks `.ci/run` runs: formatting, clippy, the README's test command, then the drift
/// check of `docs/results/`.
pub fn ci(root: &Path) -> Result<()> {
    cargo(root, &["fmt", "--all", "--", "--check"])?;
    cargo(
        root,
        &[
            "clippy",
            "--workspace",
            "--all-targets",
            "--release",
            "--",
            "-D",
            "warnings",
        ],
    )?;
    cargo(root, &["test", "--workspace", "--release"])?;
    reproduce(root, true)
}

/// A scratch directory removed when dropped.
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// `cargo run --release -p tvcache-cli -- ARGS`.
fn tvcache<'a>(args: &[&'a str]) -> Vec<&'a str> {
    let mut all = vec!["run", "--release", "--quiet", "-p", "tvcache-cli", "--"];
    all.extend_from_slice(args);
    all
}

/// The fixture episodes `tvcache viz` draws into `docs/results/figures/<name>/`, with the flags
/// of the drawing: TVCache beside VLA-Cache at the middle retention of the grid, at one step
/// after the arm has started to move, 2× (the per-step pictures of one episode and its GIFs are
/// about 2 MB; more episodes or steps would weigh on the repository for little more insight).
const VIZ: &[(&str, &str)] = &[("reach", "fixtures/episodes/reach/ep_100")];
const VIZ_FLAGS: [&str; 8] = [
    "--method",
    "tvcache,vla-cache",
    "--retention",
    "0.25",
    "--steps",
    "6",
    "--scale",
    "2",
];

/// The retentions of the cost axis beside the paper's 50 / 25 / 12.5 %: from 75 % down to 3.125 %,
/// so that every method's curve crosses the matched-cost levels it can reach (the caching
/// methods compute no less than about 55 % of Vanilla's FLOPs even at the smallest ratios).
const COST_RETENTIONS: &str = "0.75,0.375,0.1875,0.0625,0.03125";

/// Regenerates `docs/results/` from a sweep of the bundled fixtures with the bundled model, or
/// with `check` compares a fresh generation's deterministic files with it. The sweep's plots and
/// `tvcache viz`'s pictures of the [`VIZ`] episodes go to `docs/results/figures/`.
pub fn reproduce(root: &Path, check: bool) -> Result<()> {
    let scratch =
        Scratch(std::env::temp_dir().join(format!("tvcache-reproduce-{}", std::process::id())));
    let _ = std::fs::remove_dir_all(&scratch.0);
    let out = scratch.0.to_string_lossy().into_owned();
    let started = Instant::now();
    let mut sweep = vec![
        "sweep",
        "--episodes",
        "fixtures/episodes",
        "--model",
        "fixtures/model",
        "--cost-retentions",
        COST_RETENTIONS,
    ];
    let shards = if check {
        // The check compares no timing, so it skips the paired Vanilla forward beside each
        // query (half the forwards of the sweep) and runs the grid as shards side by side.
        sweep.push("--no-paired-timing");
        let shards = check_shards()?;
        sharded_sweep(root, &sweep, &scratch.0, shards)?;
        shards
    } else {
        sweep.extend(["--out", &out]);
        cargo(root, &tvcache(&sweep))?;
        1
    };
    let wall = started.elapsed().as_secs_f64();

    let results_path = scratch.0.join("results.jsonl");
    let text = std::fs::read_to_string(&results_path)
        .with_context(|| format!("reading {}", results_path.display()))?;
    let results: Vec<Value> = text
        .lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{} line {}", results_path.display(), i + 1))
        })
        .collect::<Result<_>>()?;
    let mut flops = |extra: &[String]| -> Result<Value> {
        let mut args = vec!["flops", "--preset", "openvla-oft", "--json"];
        args.extend(extra.iter().map(String::as_str));
        let text = cargo_stdout(root, &tvcache(&args))?;
        serde_json::from_str(&text).context("tvcache flops --json: output")
    };
    let tables = scratch.0.join("tables");
    let policy = tables.join("policy.md").to_string_lossy().into_owned();
    cargo(
        root,
        &tvcache(&[
            "eval",
            "--episodes",
            "fixtures/episodes",
            "--model",
            "fixtures/model",
            "--paraphrases",
            "fixtures/instructions/paraphrases.json",
            "--out",
            &policy,
        ]),
    )?;
    // The OpenVLA-OFT table is of the nominal retentions; the cost axis has its own table.
    let nominal: Vec<Value> = results
        .into_iter()
        .filter(|r| !r["cost_axis"].as_bool().unwrap_or(false))
        .collect();
    for (name, text) in flops_tables(&nominal, &mut flops)? {
        let path = tables.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    let figures = scratch.0.join("figures");
    copy_files(&scratch.0.join("plots"), &figures)?;
    for (name, episode) in VIZ {
        let out = figures.join(name).to_string_lossy().into_owned();
        let mut args = vec!["viz", "--episodes", episode, "--model", "fixtures/model"];
        args.extend_from_slice(&VIZ_FLAGS);
        args.extend_from_slice(&["--out", &out]);
        cargo(root, &tvcache(&args))?;
    }
    let index = figures.join("README.md");
    std::fs::write(&index, figures_index(&figures)?)
        .with_context(|| format!("writing {}", index.display()))?;

    let docs = root.join("docs").join("results");
    let docs_figures = docs.join(FIGURES);
    if check {
        let n = check_generated(&docs, &tables)? + check_tree(&docs_figures, &figures)?;
        println!(
            "docs/results: {n} deterministic files match a fresh run (sweep {wall:.0} s in {shards} shards; timing files not checked)"
        );
        return Ok(());
    }
    std::fs::create_dir_all(&docs).with_context(|| format!("creating {}", docs.display()))?;
    // Replace what was generated before; anything else in the directory is left alone.
    for entry in std::fs::read_dir(&docs).with_context(|| format!("reading {}", docs.display()))? {
        let path = entry?.path();
        let first = std::fs::read_to_string(&path).unwrap_or_default();
        let first = first.lines().next().unwrap_or_default();
        if first.contains("generated by `cargo xtask reproduce`") {
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }
    let mut names = Vec::new();
    for entry in
        std::fs::read_dir(&tables).with_context(|| format!("reading {}", tables.display()))?
    {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        // Whole or not at all: a run killed here leaves each table old or new, never torn.
        std::fs::read(entry.path())
            .and_then(|bytes| tvcache_fs::atomic_write(&docs.join(&name), &bytes))
            .with_context(|| format!("copying {name} to {}", docs.display()))?;
        names.push(name);
    }
    names.sort();
    // The figures directory is generated as a whole: replaced as a whole.
    if docs_figures.exists() {
        std::fs::remove_dir_all(&docs_figures)
            .with_context(|| format!("removing {}", docs_figures.display()))?;
    }
    let pictures = copy_tree(&figures, &docs_figures)?;
    println!(
        "docs/results: {} files regenerated ({}) and {pictures} in {FIGURES}/; sweep wall time {wall:.0} s",
        names.len(),
        names.join(", ")
    );
    Ok(())
}

/// Environment variable: how many shards the drift check's sweep runs side by side.
const SHARDS_VAR: &str = "TVCACHE_CHECK_SHARDS";

/// The drift check's shard count: [`SHARDS_VAR`] if set, else one per core the process may use.
///
/// Each shard runs on one thread (`RAYON_NUM_THREADS=1`). The forward gives the same bits on any
/// thread count (`host.rs`, `row_regions_give_the_same_bits_on_any_thread_count`) and `tvcache
/// merge` joins shards into the unsharded grid's tables (`cli/tests/sweep.rs`), so the check
/// compares what one process would write. One process keeps a second core only partly busy (a
/// replay took 8.4 s on two threads against 9.5 s on one); two one-thread shards use both.
/// The timing sweep of `reproduce` stays one process: shards would time each other's load.
fn check_shards() -> Result<usize> {
    match std::env::var(SHARDS_VAR) {
        Ok(text) => match text.trim().parse::<usize>() {
            Ok(n) if n >= 1 => Ok(n),
            _ => bail!("{SHARDS_VAR}: {text:?} is not a whole number of at least 1"),
        },
        Err(_) => Ok(std::thread::available_parallelism().map_or(1, |n| n.get())),
    }
}

/// Shards still running, killed when dropped (one failed, or xtask is leaving on an error).
struct Running(Vec<(usize, Child)>);

impl Drop for Running {
    fn drop(&mut self) {
        for (_, child) in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// `tvcache sweep ARGS` as `shards` processes side by side (`--shard I/N`, one thread each, into
/// `out/shard-I`), then `tvcache merge` of them into `out`. The first shard to fail stops the
/// others.
fn sharded_sweep(root: &Path, args: &[&str], out: &Path, shards: usize) -> Result<()> {
    // Built once before the shards start, so they do not queue on cargo's build lock.
    cargo(
        root,
        &["build", "--release", "--quiet", "-p", "tvcache-cli"],
    )?;
    let dirs: Vec<String> = (1..=shards)
        .map(|i| {
            out.join(format!("shard-{i}"))
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    let mut running = Running(Vec::new());
    for (i, dir) in dirs.iter().enumerate() {
        let shard = format!("{}/{shards}", i + 1);
        let mut shard_args = args.to_vec();
        shard_args.extend(["--shard", &shard, "--out", dir]);
        let child =
            spawn_cargo_with_env(root, &tvcache(&shard_args), &[("RAYON_NUM_THREADS", "1")])?;
        running.0.push((i + 1, child));
    }
    while !running.0.is_empty() {
        let mut i = 0;
        while i < running.0.len() {
            match running.0[i].1.try_wait()? {
                Some(status) => {
                    let (k, _) = running.0.swap_remove(i);
                    if !status.success() {
                        bail!("sweep shard {k}/{shards} failed ({status})");
                    }
                }
                None => i += 1,
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let out = out.to_string_lossy().into_owned();
    let mut merge = vec!["merge"];
    merge.extend(dirs.iter().map(String::as_str));
    merge.extend(["--out", &out]);
    cargo(root, &tvcache(&merge))
}

/// The pictures' directory inside `docs/results/`.
const FIGURES: &str = "figures";

/// Copies the regular, non-hidden files of `from` (if it exists) into `to`, created.
pub(crate) fn copy_files(from: &Path, to: &Path) -> Result<usize> {
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    if !from.is_dir() {
        return Ok(0);
    }
    let mut n = 0;
    for entry in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let entry = entry.with_context(|| format!("reading {}", from.display()))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if entry.file_type().is_ok_and(|t| t.is_file()) && !name.starts_with('.') {
            std::fs::copy(entry.path(), to.join(&name))
                .with_context(|| format!("copying {name} to {}", to.display()))?;
            n += 1;
        }
    }
    Ok(n)
}

/// The subdirectories of `dir`, sorted (none when it does not exist).
fn subdirs(dir: &Path) -> Result<Vec<String>> {
    let mut names = Vec::new();
    if !dir.is_dir() {
        return Ok(names);
    }
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let entry = entry.with_context(|| format!("reading {}", dir.display()))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if entry.file_type().is_ok_and(|t| t.is_dir()) && !name.starts_with('.') {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

/// [`copy_files`] of `from` and of each of its subdirectories (one level, as `figures/` is laid
/// out); returns the number of files copied.
fn copy_tree(from: &Path, to: &Path) -> Result<usize> {
    let mut n = copy_files(from, to)?;
    for sub in subdirs(from)? {
        n += copy_files(&from.join(&sub), &to.join(&sub))?;
    }
    Ok(n)
}

/// [`check_generated`] on `figures/` and on each of its subdirectories, which must be the same
/// on both sides.
fn check_tree(committed: &Path, fresh: &Path) -> Result<usize> {
    let hint = "run `cargo xtask reproduce` and commit the result";
    if !committed.is_dir() {
        bail!(
            "{}: missing, but generated now ({hint})",
            committed.display()
        );
    }
    let mut n = check_generated(committed, fresh)?;
    let (ours, theirs) = (subdirs(fresh)?, subdirs(committed)?);
    if let Some(stale) = theirs.iter().find(|d| !ours.contains(d)) {
        bail!(
            "{}: no longer generated ({hint})",
            committed.join(stale).display()
        );
    }
    for sub in &ours {
        let there = committed.join(sub);
        if !there.is_dir() {
            bail!("{}: missing, but generated now ({hint})", there.display());
        }
        n += check_generated(&there, &fresh.join(sub))?;
    }
    Ok(n)
}

/// `figures/README.md`: links to the sweep's plots and to each drawn episode's `index.md`.
fn figures_index(figures: &Path) -> Result<String> {
    let mut text = format!(
        "<!-- {} -->\n\n# Figures\n\nThe sweep's plots (`tvcache sweep` writes them to `OUT/plots/`) and `tvcache viz`'s pictures of fixture episodes (docs/method.md, \"Pictures\"). Plots named `*_timing` hold timings and are not checked by `cargo xtask reproduce --check`.\n\n## Sweep\n\n",
        "generated by `cargo xtask reproduce`, do not edit"
    );
    let mut plots: Vec<String> = std::fs::read_dir(figures)
        .with_context(|| format!("reading {}", figures.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".png"))
        .collect();
    plots.sort();
    for name in &plots {
        let stem = name.trim_end_matches(".png");
        text += &format!("- `{stem}` ([SVG]({stem}.svg))\n\n  ![{stem}]({name})\n");
    }
    text += "\n## Episodes\n\n";
    for (name, episode) in VIZ {
        text += &format!(
            "- [`{name}/`]({name}/index.md): `{episode}`, `tvcache viz {}`\n",
            VIZ_FLAGS.join(" ")
        );
    }
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("xtask-tree-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    /// `figures/` with a plot, a timing plot and one episode's pictures.
    fn figures(dir: &Path) {
        for (path, text) in [
            ("fidelity_vs_retention.svg", "<svg>1</svg>\n"),
            ("routing_overhead_timing.svg", "<svg>0.25 ms</svg>\n"),
            ("reach/index.md", "# reach\n"),
            ("reach/step_006_tvcache.json", "{\"t\": 6}\n"),
        ] {
            let path = dir.join(path);
            std::fs::create_dir_all(path.parent().expect("has a parent")).expect("mkdir");
            std::fs::write(path, text).expect("write");
        }
    }

    /// Copies a fresh tree, lets `edit` change the copy, and checks the outcome.
    fn check(name: &str, edit: impl FnOnce(&Path), expected: Result<usize, &str>) {
        let (fresh, committed) = (scratch(&format!("{name}-f")), scratch(&format!("{name}-c")));
        figures(&fresh);
        assert_eq!(copy_tree(&fresh, &committed).expect("copies"), 4);
        edit(&committed);
        match (check_tree(&committed, &fresh), expected) {
            (Ok(n), Ok(m)) => assert_eq!(n, m, "{name}"),
            (Err(e), Err(needle)) => {
                let msg = format!("{e:#}");
                assert!(msg.contains(needle), "{name}: {needle:?} not in {msg}");
            }
            (got, _) => panic!("{name}: unexpected {got:?}"),
        }
        let _ = std::fs::remove_dir_all(&fresh);
        let _ = std::fs::remove_dir_all(&committed);
    }

    #[test]
    fn figures_are_checked_one_level_deep_and_timing_plots_never() {
        check("same", |_| {}, Ok(3));
        let timing =
            |c: &Path| std::fs::write(c.join("routing_overhead_timing.svg"), "x\n").expect("write");
        check("timing", timing, Ok(3));
        let edited = |c: &Path| {
            std::fs::write(c.join("reach/step_006_tvcache.json"), "{\"t\": 7}\n").expect("write")
        };
        check("edited", edited, Err("step_006_tvcache.json line 1"));
        let gone = |c: &Path| std::fs::remove_dir_all(c.join("reach")).expect("remove");
        check("missing", gone, Err("reach: missing"));
        let stale = |c: &Path| std::fs::create_dir_all(c.join("push")).expect("mkdir");
        check("stale", stale, Err("push: no longer generated"));
        let nothing = |c: &Path| std::fs::remove_dir_all(c).expect("remove");
        check("absent", nothing, Err("missing, but generated now"));
    }
}
