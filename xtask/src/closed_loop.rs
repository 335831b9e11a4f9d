//! `cargo xtask closed-loop`: every cell of the sweep's grid in closed loop on Meta-World, beside
//! its open-loop proxy, into `docs/results/closed_loop.{md,csv,tex}`.
//!
//! Per cell (method, retention) it starts `tvcache serve` on a free port, runs
//! `tools/eval_metaworld.py` against it (one JSON line per episode, resumable), and stops the
//! server. The grid and the open-loop figures come from `tvcache sweep` on the bundled fixtures
//! at the same query period, so both sides describe the same cells. Everything finished is kept
//! under the work directory: a killed run continues where it stopped, and `--shard I/N` splits
//! the cells as `tvcache sweep --shard` does (then `--report-only` joins the shards' results).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result, bail};
use serde_json::Value;

use crate::cargo;

/// The tasks of the bundled fixtures and policy, which the driver runs.
const TASKS: [&str; 6] = [
    "button-press-topdown-v3",
    "door-open-v3",
    "drawer-open-v3",
    "pick-place-v3",
    "push-v3",
    "reach-v3",
];

/// Options of `cargo xtask closed-loop`.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedLoopArgs {
    /// Episodes per task and cell (the issue's minimum: 10).
    pub episodes_per_task: usize,
    /// Episodes per task of the Vanilla cell, the reference every other cell is read against
    /// (at least `episodes_per_task`; default: the same).
    pub vanilla_episodes_per_task: Option<usize>,
    /// First seed; the driver refuses seeds this project records with (below 1000).
    pub seed_start: usize,
    /// Actions executed per query (the driver's default: 4, half the chunk).
    pub query_every: usize,
    /// Horizon in env steps (Meta-World's `max_path_length`, 500).
    pub max_env_steps: usize,
    /// Shard `(i, n)`, 1-based.
    pub shard: Option<(usize, usize)>,
    /// The Python of the driver's virtual environment.
    pub python: String,
    /// Where results accumulate.
    pub work: PathBuf,
    /// Only write the tables from what the work directory holds.
    pub report_only: bool,
    /// The policy, relative to the repository root (default `fixtures/model`).
    pub model: String,
    /// Where the tables go (default `docs/results`).
    pub out: PathBuf,
    /// `tvcache sweep --methods` (default: the sweep's, every method).
    pub methods: Option<String>,
    /// `tvcache sweep --retentions` (default: the sweep's, 0.5, 0.25, 0.125).
    pub retentions: Option<String>,
}

impl ClosedLoopArgs {
    /// Parses the flags after `closed-loop`.
    pub fn parse(root: &Path, args: &[&str]) -> Result<ClosedLoopArgs> {
        let mut a = ClosedLoopArgs {
            episodes_per_task: 10,
            vanilla_episodes_per_task: None,
            seed_start: 1000,
            query_every: 4,
            max_env_steps: 500,
            shard: None,
            python: std::env::var("TVCACHE_EVAL_PYTHON")
                .unwrap_or_else(|_| "/root/eval-venv/bin/python".to_owned()),
            work: root.join("target").join("closed-loop"),
            report_only: false,
            model: "fixtures/model".to_owned(),
            out: root.join("docs").join("results"),
            methods: None,
            retentions: None,
        };
        let mut it = args.iter();
        while let Some(&flag) = it.next() {
            if flag == "--report-only" {
                a.report_only = true;
                continue;
            }
            let Some(&value) = it.next() else {
                bail!("{flag}: expected a value");
            };
            let number = || -> Result<usize> {
                value
                    .parse()
                    .ok()
                    .filter(|&n: &usize| n > 0)
                    .with_context(|| format!("{flag}: {value:?} is not a positive whole number"))
            };
            match flag {
                "--episodes-per-task" => a.episodes_per_task = number()?,
                "--vanilla-episodes-per-task" => a.vanilla_episodes_per_task = Some(number()?),
                "--seed-start" => a.seed_start = number()?,
                "--query-every" => a.query_every = number()?,
                "--max-env-steps" => a.max_env_steps = number()?,
                "--python" => a.python = value.to_owned(),
                "--work" => a.work = PathBuf::from(value),
                "--model" => a.model = value.to_owned(),
                "--out" => a.out = PathBuf::from(value),
                "--methods" => a.methods = Some(value.to_owned()),
                "--retentions" => a.retentions = Some(value.to_owned()),
                "--shard" => {
                    let parsed = value
                        .split_once('/')
                        .and_then(|(i, n)| Some((i.parse().ok()?, n.parse().ok()?)))
                        .filter(|&(i, n): &(usize, usize)| i >= 1 && i <= n);
                    a.shard = Some(parsed.with_context(|| {
                        format!("--shard: {value:?} is not I/N with 1 <= I <= N")
                    })?);
                }
                _ => bail!("unknown flag {flag:?}"),
            }
        }
        if let Some(v) = a.vanilla_episodes_per_task
            && v < a.episodes_per_task
        {
            bail!(
                "--vanilla-episodes-per-task: {v} is fewer than --episodes-per-task {}",
                a.episodes_per_task
            );
        }
        Ok(a)
    }

    /// Episodes per task that make `method`'s cell complete.
    pub fn per_task(&self, method: &str) -> usize {
        match self.vanilla_episodes_per_task {
            Some(v) if method == "vanilla" => v,
            _ => self.episodes_per_task,
        }
    }

    fn shard_name(&self) -> String {
        match self.shard {
            Some((i, n)) => format!("shard-{i}-of-{n}"),
            None => "all".to_owned(),
        }
    }
}

/// One cell of the grid with its open-loop figures.
#[derive(Debug, Clone, PartialEq)]
struct Cell {
    method: String,
    retention: f64,
    /// Open-loop success proxy (%), the sweep's average.
    proxy: f64,
    /// Open-loop fidelity (%).
    fidelity: f64,
    /// Their 95 % bootstrap intervals (NaN when the sweep's results predate them).
    proxy_ci: [f64; 2],
    fidelity_ci: [f64; 2],
}

impl Cell {
    fn file_name(&self) -> String {
        format!(
            "{}_r{}.jsonl",
            self.method.replace('+', "-"),
            self.retention
        )
    }
}

/// The files of a model directory that decide what it computes.
const MODEL_FILES: [&str; 4] = [
    "config.json",
    "vla.json",
    "tokenizer.json",
    "model.safetensors",
];

/// FNV-1a (64 bit) over the name and bytes of each of [`MODEL_FILES`] in `model`, in hex: an
/// identity of the policy, not a security measure.
fn model_digest(model: &Path) -> Result<String> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for name in MODEL_FILES {
        let path = model.join(name);
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        for &b in name.as_bytes().iter().chain(&[0u8]).chain(&bytes) {
            h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    Ok(format!("{h:016x}"))
}

/// Records the policy's digest in `work/model.txt`, or refuses a work directory whose episodes
/// were run with another policy (its cells would mix two policies' results).
fn check_model(root: &Path, model: &str, work: &Path, report_only: bool) -> Result<()> {
    let digest = model_digest(&root.join(model))?;
    let path = work.join("model.txt");
    match std::fs::read_to_string(&path) {
        Ok(saved) if saved.trim() == digest => Ok(()),
        Ok(saved) => bail!(
            "{}: its episodes were run with another policy (digest {}, now {digest} for {model}); \
             pass another --work",
            path.display(),
            saved.trim()
        ),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && !report_only => {
            std::fs::create_dir_all(work)?;
            tvcache_fs::atomic_write(&path, format!("{digest}\n").as_bytes())
                .with_context(|| format!("writing {}", path.display()))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// Runs the closed-loop sweep (unless `report_only`) and writes the tables.
pub fn closed_loop(root: &Path, args: &ClosedLoopArgs) -> Result<()> {
    let bin = args.work.join("bin").join("tvcache");
    check_model(root, &args.model, &args.work, args.report_only)?;
    if !args.report_only {
        check_python(&args.python)?;
        // One build, copied: the cells all run the same binary even if the tree is rebuilt
        // while the sweep runs.
        cargo(
            root,
            &["build", "--release", "--quiet", "-p", "tvcache-cli"],
        )?;
        let target = target_dir(root)?;
        std::fs::create_dir_all(bin.parent().unwrap_or(&args.work))?;
        // Copied beside and renamed into place: a shard running at the same time keeps
        // executing its copy (writing over a running binary fails with "text file busy").
        let copy = bin.with_extension(format!("{}.tmp", std::process::id()));
        std::fs::copy(target.join("release").join("tvcache"), &copy)
            .and_then(|_| std::fs::rename(&copy, &bin))
            .with_context(|| format!("copying the tvcache binary to {}", bin.display()))?;
        let open_loop = args.work.join(args.shard_name()).join("open_loop");
        let mut sweep = vec![
            "sweep".to_owned(),
            "--episodes".to_owned(),
            "fixtures/episodes".to_owned(),
            "--model".to_owned(),
            args.model.clone(),
            "--query-every".to_owned(),
            args.query_every.to_string(),
            "--out".to_owned(),
            open_loop.to_string_lossy().into_owned(),
        ];
        if let Some((i, n)) = args.shard {
            sweep.extend(["--shard".to_owned(), format!("{i}/{n}")]);
        }
        if let Some(m) = &args.methods {
            sweep.extend(["--methods".to_owned(), m.clone()]);
        }
        if let Some(r) = &args.retentions {
            sweep.extend(["--retentions".to_owned(), r.clone()]);
        }
        run(Command::new(&bin).args(&sweep).current_dir(root))?;
        let cells = read_cells(&open_loop.join("results.jsonl"))?;
        let cells_dir = args.work.join("cells");
        std::fs::create_dir_all(&cells_dir)?;
        for (i, cell) in cells.iter().enumerate() {
            let path = cells_dir.join(cell.file_name());
            let done = episodes(&path)?.len();
            let wanted = TASKS.len() * args.per_task(&cell.method);
            if done >= wanted {
                eprintln!(
                    "[{}/{}] {} r={}: done",
                    i + 1,
                    cells.len(),
                    cell.method,
                    cell.retention
                );
                continue;
            }
            eprintln!(
                "[{}/{}] {} r={}: {done} of {wanted} episodes done, running",
                i + 1,
                cells.len(),
                cell.method,
                cell.retention
            );
            run_cell(root, &bin, args, cell, &path)?;
        }
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    report(&args.work, &args.out, args)
}

/// Writes the tables into `out` from every shard's open-loop results and the cell files under
/// `work`.
fn report(work: &Path, out: &Path, args: &ClosedLoopArgs) -> Result<()> {
    let mut cells = Vec::new();
    for entry in std::fs::read_dir(work).with_context(|| format!("reading {}", work.display()))? {
        let results = entry?.path().join("open_loop").join("results.jsonl");
        if results.exists() {
            for cell in read_cells(&results)? {
                let known = |c: &Cell| c.method == cell.method && c.retention == cell.retention;
                if !cells.iter().any(known) {
                    cells.push(cell);
                }
            }
        }
    }
    if cells.is_empty() {
        bail!(
            "{}: no open-loop results; run without --report-only first",
            work.display()
        );
    }
    let mut rows = Vec::new();
    for cell in cells {
        let path = work.join("cells").join(cell.file_name());
        let eps = episodes(&path)?;
        rows.push(Row::new(cell, &eps));
    }
    sort_grid(&mut rows);
    for (name, text) in [
        ("closed_loop.md", markdown(&rows, args)),
        ("closed_loop.csv", csv(&rows)),
        ("closed_loop.tex", latex(&rows)),
    ] {
        let path = out.join(name);
        tvcache_fs::atomic_write(&path, text.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

fn check_python(python: &str) -> Result<()> {
    let ok = Command::new(python)
        .args(["-c", "import metaworld, mujoco, openpi_client"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        bail!(
            "{python} cannot import metaworld, mujoco and openpi_client; make the driver's \
             environment with `python3 -m venv /root/eval-venv && /root/eval-venv/bin/pip install \
             -r tools/requirements-eval.txt` (Mesa: see tools/eval_metaworld.py) or pass --python"
        );
    }
    Ok(())
}

fn target_dir(root: &Path) -> Result<PathBuf> {
    let text = crate::cargo_stdout(root, &["metadata", "--format-version", "1", "--no-deps"])?;
    let meta: Value = serde_json::from_str(&text).context("cargo metadata: output")?;
    meta["target_directory"]
        .as_str()
        .map(PathBuf::from)
        .context("cargo metadata: no target_directory")
}

fn run(cmd: &mut Command) -> Result<()> {
    let status = cmd.status().with_context(|| format!("running {cmd:?}"))?;
    if !status.success() {
        bail!("{cmd:?} failed ({status})");
    }
    Ok(())
}

/// The server of one cell, stopped (SIGTERM, then waited for) when dropped.
struct ServerProcess(Child);

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.0.id().to_string()])
            .status();
        let _ = self.0.wait();
    }
}

fn run_cell(root: &Path, bin: &Path, args: &ClosedLoopArgs, cell: &Cell, out: &Path) -> Result<()> {
    let retention = cell.retention.to_string();
    let child = Command::new(bin)
        .args(["serve", "--model", &args.model, "--port", "0", "--quiet"])
        .args(["--method", &cell.method, "--retention", &retention])
        .args(["--executed-rows", &args.query_every.to_string()])
        .current_dir(root)
        .stdout(Stdio::piped())
        .spawn()
        .context("starting tvcache serve")?;
    let mut server = ServerProcess(child);
    let stdout = server.0.stdout.take().context("tvcache serve: no stdout")?;
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line)?;
    let port = line
        .split("ws://")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|addr| addr.rsplit(':').next())
        .and_then(|p| p.parse::<u16>().ok())
        .with_context(|| format!("tvcache serve: no address in its first line {line:?}"))?;
    let mut tasks = vec!["--tasks"];
    tasks.extend(TASKS);
    run(Command::new(&args.python)
        .arg("tools/eval_metaworld.py")
        .args(["--port", &port.to_string()])
        .args(tasks)
        .args([
            "--episodes-per-task",
            &args.per_task(&cell.method).to_string(),
        ])
        .args(["--seed-start", &args.seed_start.to_string()])
        .args(["--query-every", &args.query_every.to_string()])
        .args(["--max-env-steps", &args.max_env_steps.to_string()])
        .arg("--out")
        .arg(out)
        .current_dir(root))?;
    drop(server);
    Ok(())
}

fn read_cells(path: &Path) -> Result<Vec<Cell>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            let at = || format!("{} line {}", path.display(), i + 1);
            let v: Value = serde_json::from_str(l).with_context(at)?;
            let overall = &v["summary"]["overall"];
            let ci = |field: &str| -> [f64; 2] {
                let bound = |i: usize| overall[field][i].as_f64().unwrap_or(f64::NAN);
                [bound(0), bound(1)]
            };
            Ok(Cell {
                method: v["method"]
                    .as_str()
                    .with_context(|| format!("{}: no method", at()))?
                    .to_owned(),
                retention: v["retention"]
                    .as_f64()
                    .with_context(|| format!("{}: no retention", at()))?,
                proxy: overall["success_proxy"]
                    .as_f64()
                    .with_context(|| format!("{}: no success_proxy", at()))?,
                fidelity: overall["fidelity"]
                    .as_f64()
                    .with_context(|| format!("{}: no fidelity", at()))?,
                proxy_ci: ci("success_proxy_ci"),
                fidelity_ci: ci("fidelity_ci"),
            })
        })
        .collect()
}

/// The episodes of a cell file (missing file: none); a line cut short by a kill is skipped, as
/// the driver drops it on resume.
fn episodes(path: &Path) -> Result<Vec<Value>> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .collect())
}

/// A cell's closed-loop figures.
#[derive(Debug, Clone)]
struct Row {
    cell: Cell,
    /// Per task of [`TASKS`]: successes and episodes.
    tasks: Vec<(usize, usize)>,
    infer_ms: f64,
    wire_ms: f64,
    wall_ms: f64,
    gflops: f64,
    effective_retention: f64,
}

impl Row {
    fn new(cell: Cell, eps: &[Value]) -> Row {
        let tasks = TASKS
            .iter()
            .map(|t| {
                let of_task: Vec<&Value> = eps.iter().filter(|e| e["task"] == *t).collect();
                let ok = of_task.iter().filter(|e| e["success"] == true).count();
                (ok, of_task.len())
            })
            .collect();
        // Means over queries: each episode's mean weighted by its queries.
        let weighted = |field: &str| {
            let (mut sum, mut n) = (0.0, 0.0);
            for e in eps {
                if let (Some(x), Some(q)) = (e[field].as_f64(), e["queries"].as_f64()) {
                    sum += x * q;
                    n += q;
                }
            }
            if n > 0.0 { sum / n } else { f64::NAN }
        };
        Row {
            cell,
            tasks,
            infer_ms: weighted("infer_ms_mean"),
            wire_ms: weighted("wire_ms_mean"),
            wall_ms: weighted("wall_ms_mean"),
            gflops: weighted("flops_mean") / 1e9,
            effective_retention: weighted("effective_retention_mean"),
        }
    }

    fn total(&self) -> (usize, usize) {
        self.tasks
            .iter()
            .fold((0, 0), |(k, n), &(dk, dn)| (k + dk, n + dn))
    }

    /// Closed-loop success over all episodes, %.
    fn success(&self) -> f64 {
        let (k, n) = self.total();
        if n == 0 {
            f64::NAN
        } else {
            100.0 * k as f64 / n as f64
        }
    }
}

/// The sweep's order of methods within one retention (`tvcache sweep`'s grid).
const METHOD_ORDER: [&str; 13] = [
    "vanilla",
    "vla-cache",
    "tvcache",
    "vla-cache+head",
    "vla-cache+layer",
    "fastv",
    "sparsevlm",
    "divprune",
    "vla-pruner",
    "fastvla",
    "adp",
    "flashvla",
    "specprune-vla",
];

/// The sweep's grid order: falling retention (Vanilla's 100 % first), then [`METHOD_ORDER`],
/// whatever order the shards' results were read in.
fn sort_grid(rows: &mut [Row]) {
    let rank = |m: &str| {
        METHOD_ORDER
            .iter()
            .position(|&o| o == m)
            .unwrap_or(METHOD_ORDER.len())
    };
    rows.sort_by(|a, b| {
        b.cell
            .retention
            .total_cmp(&a.cell.retention)
            .then_with(|| rank(&a.cell.method).cmp(&rank(&b.cell.method)))
            .then_with(|| a.cell.method.cmp(&b.cell.method))
    });
}

/// The Wilson score interval of a binomial proportion `k/n` at `z` standard errors (Wilson 1927,
/// "Probable inference, the law of succession, and statistical inference"):
/// `(p̂ + z²/2n ± z·√(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n)`. With `n = 0` it is `[0, 1]`.
pub fn wilson_interval(k: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let n_f = n as f64;
    let p = k as f64 / n_f;
    let z2 = z * z;
    let centre = p + z2 / (2.0 * n_f);
    let half = z * (p * (1.0 - p) / n_f + z2 / (4.0 * n_f * n_f)).sqrt();
    let denom = 1.0 + z2 / n_f;
    (
        ((centre - half) / denom).max(0.0),
        ((centre + half) / denom).min(1.0),
    )
}

/// The normal quantile of a two-sided 95 % interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Kendall's rank correlation τ_b of paired samples, with ties (Kendall 1945, "The treatment of
/// ties in ranking problems"): `(n_c − n_d) / √((n_0 − n_1)(n_0 − n_2))`, `n_0 = n(n−1)/2`,
/// `n_1`, `n_2` the pairs tied in `x`, in `y`. `None` when either side is constant or fewer
/// than two pairs are given.
pub fn kendall_tau_b(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len().min(y.len());
    let (mut concordant, mut discordant, mut tie_x, mut tie_y) = (0i64, 0i64, 0i64, 0i64);
    for i in 0..n {
        for j in i + 1..n {
            let dx = x[i] - x[j];
            let dy = y[i] - y[j];
            match (dx == 0.0, dy == 0.0) {
                (true, true) => {
                    tie_x += 1;
                    tie_y += 1;
                }
                (true, false) => tie_x += 1,
                (false, true) => tie_y += 1,
                (false, false) if (dx > 0.0) == (dy > 0.0) => concordant += 1,
                (false, false) => discordant += 1,
            }
        }
    }
    let n0 = (n * n.saturating_sub(1) / 2) as i64;
    let denom = (((n0 - tie_x) * (n0 - tie_y)) as f64).sqrt();
    (denom > 0.0).then(|| (concordant - discordant) as f64 / denom)
}

/// `x` with its bootstrap interval, or alone when the results predate intervals.
fn with_ci(x: f64, ci: [f64; 2]) -> String {
    if ci.iter().all(|v| v.is_finite()) {
        format!("{x:.2} [{:.1}, {:.1}]", ci[0], ci[1])
    } else {
        format!("{x:.2}")
    }
}

fn interval_text(k: usize, n: usize) -> String {
    if n == 0 {
        return "—".to_owned();
    }
    let (lo, hi) = wilson_interval(k, n, Z95);
    format!(
        "{:.1} [{:.1}, {:.1}]",
        100.0 * k as f64 / n as f64,
        100.0 * lo,
        100.0 * hi
    )
}

/// Whether every task of the row has the episodes its cell needs.
fn is_complete(r: &Row, args: &ClosedLoopArgs) -> bool {
    let need = args.per_task(&r.cell.method);
    r.tasks.iter().all(|&(_, n)| n >= need)
}

fn markdown(rows: &[Row], args: &ClosedLoopArgs) -> String {
    let mut s = String::from(
        "<!-- generated by `cargo xtask closed-loop`, do not edit (needs tools/requirements-eval.txt; not part of `cargo xtask reproduce`) -->\n\n",
    );
    s += "**Closed-loop success on Meta-World per method and retention, beside the open-loop proxy of the same cell**\n\n";
    s += &format!("Policy `{}`.\n\n", args.model);
    s += "| Retention (%) | Method |";
    for t in TASKS {
        s += &format!(" {} |", t.trim_end_matches("-v3"));
    }
    s += " Success (%) [95 % CI] | Open-loop proxy (%) | Fidelity (%) | Eff. retention | GFLOPs | Infer (ms) | Wire (ms) | Control (Hz) |\n";
    s += "|:--|:--|";
    s += &"--:|".repeat(TASKS.len() + 8);
    s += "\n";
    for r in rows {
        let (k, n) = r.total();
        s += &format!("| {} | {} |", r.cell.retention * 100.0, r.cell.method);
        for &(tk, tn) in &r.tasks {
            s += &format!(" {tk}/{tn} |");
        }
        let hz = args.query_every as f64 * 1e3 / r.wall_ms;
        let shown = |x: f64, decimals: usize| {
            if x.is_finite() {
                format!("{x:.decimals$}")
            } else {
                "–".to_owned()
            }
        };
        s += &format!(
            " {} | {} | {} | {} | {} | {} | {} | {} |\n",
            interval_text(k, n),
            with_ci(r.cell.proxy, r.cell.proxy_ci),
            with_ci(r.cell.fidelity, r.cell.fidelity_ci),
            shown(r.effective_retention, 4),
            shown(r.gflops, 4),
            shown(r.infer_ms, 1),
            shown(r.wire_ms, 2),
            shown(hz, 0)
        );
    }
    // The rank correlation over the cells that ran every episode: a cell still running (or
    // never run) has no success rate to rank.
    let done: Vec<&Row> = rows.iter().filter(|r| is_complete(r, args)).collect();
    let closed: Vec<f64> = done.iter().map(|r| r.success()).collect();
    let proxy: Vec<f64> = done.iter().map(|r| r.cell.proxy).collect();
    let fidelity: Vec<f64> = done.iter().map(|r| r.cell.fidelity).collect();
    let tau = |x: &[f64]| {
        kendall_tau_b(x, &closed).map_or_else(
            || "undefined (fewer than two cells, or a constant side)".to_owned(),
            |t| format!("{t:.3}"),
        )
    };
    let seeds = |n: usize| format!("seeds {}–{}", args.seed_start, args.seed_start + n - 1);
    let vanilla = args.per_task("vanilla");
    let counts = if vanilla == args.episodes_per_task {
        format!(
            "{} episodes per task each: {}",
            args.episodes_per_task,
            seeds(args.episodes_per_task)
        )
    } else {
        format!(
            "{} episodes per task each, {}; vanilla {}, {}",
            args.episodes_per_task,
            seeds(args.episodes_per_task),
            vanilla,
            seeds(vanilla)
        )
    };
    s += &format!(
        "\n- Cells complete: {} of {} ({counts}).\n",
        done.len(),
        rows.len(),
    );
    s += &format!(
        "- Kendall τ_b across the {} complete cells between the open-loop proxy and closed-loop success: {}; between fidelity and closed-loop success: {}.\n",
        done.len(),
        tau(&proxy),
        tau(&fidelity)
    );
    s += &format!(
        "- Per task: successes / episodes. Success: over all episodes of the cell, with the 95 % Wilson score interval. Each query executes {} actions of the chunk, each held for 4 env steps (20 Hz); an episode ends at the first env step reporting success or after {} env steps.\n",
        args.query_every, args.max_env_steps
    );
    s += "- Open-loop proxy and fidelity: `tvcache sweep` on the bundled fixture episodes at the same query period (docs/method.md, \"Success proxy\"), with their 95 % bootstrap intervals over episodes.\n";
    s += "- Eff. retention, GFLOPs: per query, as the server executed it. Infer: the server's step (routing and model); Wire: its msgpack decode + encode per request; Control: actions per second the policy side sustains, query period / client round trip (the simulator's time not included). Timings are of the run that wrote the table.\n";
    s
}

fn csv(rows: &[Row]) -> String {
    let mut s =
        String::from("# generated by `cargo xtask closed-loop`, do not edit\nretention,method");
    for t in TASKS {
        s += &format!(",{t}_successes,{t}_episodes");
    }
    s += ",successes,episodes,success,success_lo,success_hi,proxy,fidelity,effective_retention,gflops,infer_ms,wire_ms,wall_ms\n";
    for r in rows {
        s += &format!("{},{}", r.cell.retention, r.cell.method);
        for &(k, n) in &r.tasks {
            s += &format!(",{k},{n}");
        }
        let (k, n) = r.total();
        let (lo, hi) = wilson_interval(k, n, Z95);
        s += &format!(
            ",{k},{n},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.3},{:.3},{:.3}\n",
            r.success() / 100.0,
            lo,
            hi,
            r.cell.proxy / 100.0,
            r.cell.fidelity / 100.0,
            r.effective_retention,
            r.gflops,
            r.infer_ms,
            r.wire_ms,
            r.wall_ms
        );
    }
    s
}

fn latex(rows: &[Row]) -> String {
    let mut s = String::from(
        "% generated by `cargo xtask closed-loop`, do not edit\n\\begin{tabular}{llrrrr}\n\\toprule\nRetention (\\%) & Method & Success (\\%) & 95\\% CI & Proxy (\\%) & GFLOPs \\\\\n\\midrule\n",
    );
    for r in rows {
        let (k, n) = r.total();
        let (lo, hi) = wilson_interval(k, n, Z95);
        s += &format!(
            "{} & {} & {:.1} & [{:.1}, {:.1}] & {:.1} & {:.3} \\\\\n",
            r.cell.retention * 100.0,
            r.cell.method,
            r.success(),
            100.0 * lo,
            100.0 * hi,
            r.cell.proxy,
            r.gflops
        );
    }
    s += "\\bottomrule\n\\end{tabular}\n";
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_hand_computed_values() {
        // 0/10: upper bound z²/(n + z²) = 3.8415/13.8415.
        let (lo, hi) = wilson_interval(0, 10, Z95);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.277_533).abs() < 1e-5, "{hi}");
        // 5/10: centred on 0.5, half-width z·√(0.025 + z²/400)/(1 + z²/10).
        let (lo, hi) = wilson_interval(5, 10, Z95);
        assert!((lo - 0.236_593).abs() < 1e-5, "{lo}");
        assert!((hi - 0.763_407).abs() < 1e-5, "{hi}");
        assert_eq!(wilson_interval(0, 0, Z95), (0.0, 1.0));
    }

    #[test]
    fn kendall_tau_b_counts_pairs_and_ties() {
        assert_eq!(kendall_tau_b(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]), Some(1.0));
        assert_eq!(
            kendall_tau_b(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]),
            Some(-1.0)
        );
        // Pairs (12) concordant, (13) concordant, (23) tied in y: n_c = 2, n_d = 0, n_0 = 3,
        // n_1 = 0, n_2 = 1: τ_b = 2/√(3·2).
        let t = kendall_tau_b(&[1.0, 2.0, 3.0], &[1.0, 2.0, 2.0]).expect("defined");
        assert!((t - 2.0 / 6f64.sqrt()).abs() < 1e-12);
        assert_eq!(kendall_tau_b(&[1.0, 2.0], &[5.0, 5.0]), None);
        assert_eq!(kendall_tau_b(&[1.0], &[1.0]), None);
    }

    #[test]
    fn report_joins_shards_and_counts_episodes() {
        let dir = std::env::temp_dir().join(format!("xtask-closed-loop-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (work, out) = (dir.join("work"), dir.join("out"));
        let cell = |m: &str, r: f64, proxy: f64| {
            format!(
                "{{\"method\":\"{m}\",\"retention\":{r},\"summary\":{{\"overall\":{{\"success_proxy\":{proxy},\"fidelity\":{proxy}}}}}}}\n"
            )
        };
        for (shard, text) in [
            (
                "shard-1-of-2",
                cell("fastv", 0.5, 10.0) + &cell("vanilla", 1.0, 30.0),
            ),
            (
                "shard-2-of-2",
                cell("tvcache", 0.5, 20.0) + &cell("sparsevlm", 0.5, 5.0),
            ),
        ] {
            std::fs::create_dir_all(work.join(shard).join("open_loop")).expect("dir");
            std::fs::write(work.join(shard).join("open_loop/results.jsonl"), text).expect("write");
        }
        std::fs::create_dir_all(work.join("cells")).expect("dir");
        std::fs::create_dir_all(&out).expect("dir");
        // Successes per cell, the same in every task: vanilla 2 of 2 episodes, tvcache 1, fastv
        // 0; each file ends in a line cut short by a kill, which does not count. A fourth cell
        // has reach only: incomplete, so it is left out of the rank correlation.
        let episode = |task: &str, ok: bool| {
            format!(
                "{{\"task\":\"{task}\",\"success\":{ok},\"queries\":2,\"infer_ms_mean\":10.0,\"wire_ms_mean\":0.5,\"wall_ms_mean\":12.0,\"flops_mean\":1e9,\"effective_retention_mean\":1.0}}\n"
            )
        };
        for (file, oks) in [
            ("vanilla_r1.jsonl", [true, true]),
            ("tvcache_r0.5.jsonl", [true, false]),
            ("fastv_r0.5.jsonl", [false, false]),
        ] {
            let text: String = TASKS
                .iter()
                .flat_map(|t| oks.iter().map(|&ok| episode(t, ok)))
                .collect();
            std::fs::write(work.join("cells").join(file), text + "{\"task\":").expect("write");
        }
        let reach_only = episode("reach-v3", true) + &episode("reach-v3", true);
        std::fs::write(work.join("cells").join("sparsevlm_r0.5.jsonl"), reach_only).expect("write");
        let args =
            ClosedLoopArgs::parse(Path::new("/r"), &["--episodes-per-task", "2"]).expect("args");
        report(&work, &out, &args).expect("report");
        let md = std::fs::read_to_string(out.join("closed_loop.md")).expect("md");
        let rows: Vec<&str> = md
            .lines()
            .filter(|l| l.starts_with("| 100 ") || l.starts_with("| 50 "))
            .collect();
        assert_eq!(rows.len(), 4, "{md}");
        let expected = [
            "| 100 | vanilla | 2/2 | 2/2 | 2/2 | 2/2 | 2/2 | 2/2 | 100.0 [75.8, 100.0] | 30.00 |",
            "| 50 | tvcache | 1/2 | 1/2 | 1/2 | 1/2 | 1/2 | 1/2 | 50.0 [25.4, 74.6] | 20.00 |",
            "| 50 | fastv | 0/2 | 0/2 | 0/2 | 0/2 | 0/2 | 0/2 | 0.0 [0.0, 24.2] | 10.00 |",
            "| 50 | sparsevlm | 0/0 | 0/0 | 0/0 | 0/0 | 0/0 | 2/2 | 100.0 [34.2, 100.0] | 5.00 |",
        ];
        for (row, want) in rows.iter().zip(expected) {
            assert!(row.starts_with(want), "{row}");
        }
        // Over the three complete cells, proxy 30 > 20 > 10 and success 100 > 50 > 0: the same
        // order (the incomplete sparsevlm cell, proxy 5 and success 100, would break it).
        assert!(md.contains("across the 3 complete cells"), "{md}");
        assert!(md.contains("and closed-loop success: 1.000;"), "{md}");
        assert!(md.contains("Cells complete: 3 of 4"), "{md}");
        let csv = std::fs::read_to_string(out.join("closed_loop.csv")).expect("csv");
        assert!(csv.starts_with("# generated by `cargo xtask closed-loop`"));
        // Vanilla asked for three episodes per task: its two leave it incomplete.
        let args = ClosedLoopArgs::parse(
            Path::new("/r"),
            &[
                "--episodes-per-task",
                "2",
                "--vanilla-episodes-per-task",
                "3",
            ],
        )
        .expect("args");
        report(&work, &out, &args).expect("report");
        let md = std::fs::read_to_string(out.join("closed_loop.md")).expect("md");
        assert!(
            md.contains("Cells complete: 2 of 4 (2 episodes per task each, seeds 1000–1001; vanilla 3, seeds 1000–1002)"),
            "{md}"
        );
        assert!(md.contains("across the 2 complete cells"), "{md}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_work_directory_keeps_to_one_policy() {
        let dir = std::env::temp_dir().join(format!("xtask-model-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let model = dir.join("root/fixtures/model");
        std::fs::create_dir_all(&model).expect("dir");
        for name in MODEL_FILES {
            std::fs::write(model.join(name), name).expect("write");
        }
        let (root, work) = (dir.join("root"), dir.join("work"));
        // Report-only on a work directory that predates the record: nothing to compare.
        let m = "fixtures/model";
        check_model(&root, m, &work, true).expect("no record yet");
        assert!(!work.join("model.txt").exists());
        check_model(&root, m, &work, false).expect("recorded");
        check_model(&root, m, &work, true).expect("same policy");
        let first = model_digest(&model).expect("digest");
        // One byte of the weights changed: another policy.
        std::fs::write(model.join("model.safetensors"), "model.safetensorz").expect("write");
        let second = model_digest(&model).expect("digest");
        assert_ne!(first, second);
        for report_only in [false, true] {
            let e = check_model(&root, m, &work, report_only).expect_err("another policy");
            assert!(
                e.to_string().contains(&format!(
                    "model.txt: its episodes were run with another policy (digest {first}, now {second} for fixtures/model)"
                )),
                "{e}"
            );
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn vanilla_can_run_more_episodes_than_the_other_cells() {
        let root = Path::new("/r");
        let a = ClosedLoopArgs::parse(
            root,
            &[
                "--episodes-per-task",
                "10",
                "--vanilla-episodes-per-task",
                "20",
            ],
        )
        .expect("valid");
        assert_eq!((a.per_task("vanilla"), a.per_task("tvcache")), (20, 10));
        let same = ClosedLoopArgs::parse(root, &["--episodes-per-task", "4"]).expect("valid");
        assert_eq!(same.per_task("vanilla"), 4);
        let e = ClosedLoopArgs::parse(
            root,
            &[
                "--episodes-per-task",
                "10",
                "--vanilla-episodes-per-task",
                "5",
            ],
        )
        .expect_err("fewer");
        assert_eq!(
            e.to_string(),
            "--vanilla-episodes-per-task: 5 is fewer than --episodes-per-task 10"
        );
    }

    #[test]
    fn flags_parse_and_refuse_clearly() {
        let root = Path::new("/r");
        let a = ClosedLoopArgs::parse(root, &["--episodes-per-task", "3", "--shard", "2/4"])
            .expect("valid");
        assert_eq!((a.episodes_per_task, a.shard), (3, Some((2, 4))));
        let e = ClosedLoopArgs::parse(root, &["--shard", "5/4"]).expect_err("invalid");
        assert_eq!(
            e.to_string(),
            "--shard: \"5/4\" is not I/N with 1 <= I <= N"
        );
        let a = ClosedLoopArgs::parse(
            root,
            &[
                "--model",
                "fixtures/model-small",
                "--out",
                "docs/reports/model-small",
                "--methods",
                "tvcache",
                "--retentions",
                "0.5",
            ],
        )
        .expect("valid");
        assert_eq!(
            (a.model.as_str(), a.out.as_path(), a.methods, a.retentions),
            (
                "fixtures/model-small",
                Path::new("docs/reports/model-small"),
                Some("tvcache".to_owned()),
                Some("0.5".to_owned())
            )
        );
        let d = ClosedLoopArgs::parse(root, &[]).expect("defaults");
        assert_eq!(
            (d.model.as_str(), d.out, d.methods),
            ("fixtures/model", root.join("docs/results"), None)
        );
        let e = ClosedLoopArgs::parse(root, &["--query-every", "0"]).expect_err("invalid");
        assert_eq!(
            e.to_string(),
            "--query-every: \"0\" is not a positive whole number"
        );
    }
}
