//! The result tables of a sweep, laid out like the paper's (Table I, the ablation table, the
//! runtime-overhead table), from the finished cells.
//!
//! Deterministic figures (success proxies, fidelity, L1 errors, effective retention, FLOPs) and
//! timing figures (latency, control frequency, routing cost) go to separate tables, so the
//! deterministic files can be checked byte for byte: every timing table's name ends in
//! `_timing`. Ratios are against the Vanilla cell (when the results hold one), deltas in the
//! ablation against VLA-Cache at the same retention.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use tvcache_methods::Method;

use crate::export::{self, Table};
use crate::report::results::Entry;
use crate::report::summary::{TaskSummary, WARMUP_QUERIES, interval};

/// Writes every table in every format into `dir`; `entries` may come in any order.
pub fn write(dir: &Path, entries: &[Entry]) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut written = Vec::new();
    for table in build(entries) {
        written.extend(export::write_formats(dir, &table)?);
    }
    Ok(written)
}

/// The tables: `main`, `main_timing`, `ablation`, `routing_timing` over the nominal-retention
/// cells, and `matched_cost` over every cell (the cost axis included).
pub fn build(entries: &[Entry]) -> Vec<Table> {
    let mut every: Vec<&Entry> = entries.iter().collect();
    every.sort_by(|a, b| a.cell.grid_order(&b.cell));
    let nominal: Vec<&Entry> = every
        .iter()
        .copied()
        .filter(|e| !e.result.cost_axis)
        .collect();
    vec![
        main(&nominal),
        main_timing(&nominal),
        ablation(&nominal),
        routing_timing(&nominal),
        matched_cost(&every),
    ]
}

/// Cost levels of the matched-cost table, as shares of Vanilla's exact GFLOPs (our choice: the
/// range the caching methods reach on the fixtures begins near 0.55, the pruning methods go far
/// below; three levels across it).
pub const COST_LEVELS: [f64; 3] = [0.8, 0.6, 0.4];

/// One method's figure at one cost, interpolated between its two cells that bracket it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AtCost {
    /// The interpolated value.
    pub value: f64,
    /// The interpolated interval bounds.
    pub ci: [f64; 2],
    /// The nominal retentions of the two cells (equal when a cell sits at the cost).
    pub between: (f64, f64),
}

/// `f` of `cells` at `gflops`, linear in exact GFLOPs between the two cells of consecutive cost
/// that bracket it (their intervals the same way, an approximation); `None` when no two cells
/// bracket it (no extrapolation).
pub fn at_cost(
    cells: &[&Entry],
    gflops: f64,
    f: fn(&TaskSummary) -> (f64, [f64; 2]),
) -> Option<AtCost> {
    let mut points: Vec<(f64, f64, [f64; 2], f64)> = cells
        .iter()
        .map(|e| {
            let o = &e.result.summary.overall;
            let (v, ci) = f(o);
            (o.gflops, v, ci, e.cell.retention.get())
        })
        .filter(|p| p.0.is_finite())
        .collect();
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    points.windows(2).find_map(|w| {
        let (a, b) = (w[0], w[1]);
        if !(a.0 <= gflops && gflops <= b.0) {
            return None;
        }
        let t = if b.0 > a.0 {
            (gflops - a.0) / (b.0 - a.0)
        } else {
            0.0
        };
        let lerp = |x: f64, y: f64| x + t * (y - x);
        Some(AtCost {
            value: lerp(a.1, b.1),
            ci: [lerp(a.2[0], b.2[0]), lerp(a.2[1], b.2[1])],
            between: (a.3, b.3),
        })
    })
}

/// A method with its fidelity and success proxy at one cost.
type MethodAtCost = (Method, Option<AtCost>, Option<AtCost>);

/// Every method at matched cost: fidelity and success proxy interpolated at each of
/// [`COST_LEVELS`] of Vanilla's exact GFLOPs, the best of each level marked.
fn matched_cost(entries: &[&Entry]) -> Table {
    let columns = [
        "Cost (% of vanilla GFLOPs)",
        "Method",
        "GFLOPs",
        "Fidelity (%)",
        "Success proxy (%)",
        "Between (r)",
    ]
    .map(String::from)
    .to_vec();
    let base = vanilla(entries).map(|v| v.result.summary.overall.gflops);
    let methods: Vec<Method> = Method::ALL
        .into_iter()
        .filter(|&m| m != Method::Vanilla && entries.iter().any(|e| e.cell.method == m))
        .collect();
    let mut rows = Vec::new();
    for level in COST_LEVELS {
        let Some(base) = base else { break };
        let target = level * base;
        let found: Vec<MethodAtCost> = methods
            .iter()
            .map(|&m| {
                let cells: Vec<&Entry> = entries
                    .iter()
                    .copied()
                    .filter(|e| e.cell.method == m)
                    .collect();
                (
                    m,
                    at_cost(&cells, target, |t| (t.fidelity, t.fidelity_ci)),
                    at_cost(&cells, target, |t| (t.success_proxy, t.success_proxy_ci)),
                )
            })
            .collect();
        let best = |pick: fn(&MethodAtCost) -> Option<AtCost>| {
            found
                .iter()
                .filter_map(|r| pick(r).map(|a| (r.0, a.value)))
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(m, _)| m)
        };
        let (best_fidelity, best_success) = (best(|r| r.1), best(|r| r.2));
        for (m, fidelity, success) in &found {
            let cell = |a: &Option<AtCost>, best: Option<Method>| {
                a.map_or_else(String::new, |a| {
                    let mark = if best == Some(*m) { " (best)" } else { "" };
                    format!("{}{mark}", with_ci(a.value, a.ci, 2))
                })
            };
            let between = fidelity.map_or_else(String::new, |a| {
                if a.between.0 == a.between.1 {
                    percent(a.between.0)
                } else {
                    format!("{}–{} %", percent(a.between.0), percent(a.between.1))
                }
            });
            rows.push(vec![
                percent(level),
                m.to_string(),
                num(target, 4),
                cell(fidelity, best_fidelity),
                cell(success, best_success),
                between,
            ]);
        }
    }
    let mut notes = vec![
        "Each method's fidelity and success proxy at the same executed cost: a share of Vanilla's exact GFLOPs per query, interpolated linearly in GFLOPs between the method's two cells that bracket it (their nominal retentions in Between; intervals interpolated the same way, an approximation). No value: the method's cells do not reach that cost on this dataset (nothing is extrapolated).".to_owned(),
        "(best): the highest interpolated value at that cost; whether it is distinguishable from the next needs their intervals (docs/method.md, \"Reading the tables\").".to_owned(),
    ];
    notes.extend(config_note(entries));
    Table {
        name: "matched_cost",
        title:
            "Fidelity and success proxy of every method at matched executed cost (deterministic)"
                .into(),
        columns,
        text_columns: 2,
        rows,
        notes,
    }
}

/// `x` with `decimals` decimals, or no value when it is not a number.
fn num(x: f64, decimals: usize) -> String {
    if x.is_finite() {
        format!("{x:.decimals$}")
    } else {
        String::new()
    }
}

/// `x` with `decimals` decimals and its interval `[lo, hi]` with one decimal fewer (none when the
/// results predate intervals).
fn with_ci(x: f64, ci: [f64; 2], decimals: usize) -> String {
    let d = decimals.saturating_sub(1);
    if ci.iter().all(|v| v.is_finite()) {
        format!("{} [{:.d$}, {:.d$}]", num(x, decimals), ci[0], ci[1])
    } else {
        num(x, decimals)
    }
}

/// A signed difference and its interval; ` *` when the interval excludes zero.
fn delta_with_ci(d: f64, ci: Option<[f64; 2]>, decimals: usize) -> String {
    let text = delta(d, decimals);
    match ci.filter(|c| c.iter().all(|v| v.is_finite())) {
        Some([lo, hi]) => {
            let p = decimals.saturating_sub(1);
            let mark = if lo > 0.0 || hi < 0.0 { " *" } else { "" };
            format!("{text} [{lo:+.p$}, {hi:+.p$}]{mark}")
        }
        None => text,
    }
}

/// The 95 % bootstrap interval of the mean paired difference `a − b` over episodes, resampled
/// within each task: the same episodes under two methods. `None` when the two were not run on
/// the same episodes.
fn paired_ci(a: &Entry, b: &Entry, f: fn(&TaskSummary) -> &Vec<f64>) -> Option<[f64; 2]> {
    let (ta, tb) = (&a.result.summary.tasks, &b.result.summary.tasks);
    if ta.len() != tb.len() {
        return None;
    }
    let mut groups = Vec::with_capacity(ta.len());
    for (x, y) in ta.iter().zip(tb) {
        let (vx, vy) = (f(x), f(y));
        if x.task != y.task || vx.len() != vy.len() || vx.is_empty() {
            return None;
        }
        groups.push(vx.iter().zip(vy).map(|(p, q)| p - q).collect::<Vec<f64>>());
    }
    let refs: Vec<&[f64]> = groups.iter().map(Vec::as_slice).collect();
    Some(interval(&refs))
}

/// `a / b` with two decimals, or no value when it is undefined.
fn ratio(a: f64, b: f64) -> String {
    if b != 0.0 {
        num(a / b, 2)
    } else {
        String::new()
    }
}

/// A signed difference with `decimals` decimals, `+` for a gain, never `-0.00`.
fn delta(d: f64, decimals: usize) -> String {
    let scale = 10f64.powi(decimals as i32);
    let rounded = (d * scale).round() / scale;
    if !rounded.is_finite() {
        String::new()
    } else if rounded == 0.0 {
        num(0.0, decimals)
    } else {
        format!("{rounded:+.decimals$}")
    }
}

/// A retention as a percentage without trailing zeros: 1 → `100`, 0.125 → `12.5`.
fn percent(r: f64) -> String {
    let s = format!("{:.2}", r * 100.0);
    s.trim_end_matches('0').trim_end_matches('.').to_owned()
}

fn vanilla<'a>(entries: &[&'a Entry]) -> Option<&'a Entry> {
    entries
        .iter()
        .copied()
        .find(|e| e.cell.method == Method::Vanilla)
}

/// Task names, in the dataset order of the first entry.
fn tasks(entries: &[&Entry]) -> Vec<String> {
    entries.first().map_or_else(Vec::new, |e| {
        e.result
            .summary
            .tasks
            .iter()
            .map(|t| t.task.clone())
            .collect()
    })
}

fn task<'a>(e: &'a Entry, name: &str) -> Option<&'a TaskSummary> {
    e.result.summary.tasks.iter().find(|t| t.task == name)
}

/// The sweep's configuration, said once under every table.
fn config_note(entries: &[&Entry]) -> Vec<String> {
    let Some(e) = entries.first() else {
        return vec!["No finished cells.".into()];
    };
    let c = &e.result.config;
    let o = &e.result.summary.overall;
    let gripper = c
        .gripper_dim
        .map_or_else(|| "none".to_owned(), |g| g.to_string());
    vec![format!(
        "Episodes `{}` ({} episodes, {} queries per cell), model `{}`, query every {}, tolerance {}, gripper dimension {gripper}.",
        c.episodes, o.episodes, o.queries, c.model, c.query_every, c.tolerance
    )]
}

/// The first two columns of every table.
fn key(e: &Entry) -> Vec<String> {
    vec![percent(e.cell.retention.get()), e.cell.method.to_string()]
}

/// Table I's deterministic half: success proxy per task and on average, fidelity, L1 error to
/// the full-token model, effective retention, FLOPs exact and by the two published formulas
/// with reductions.
fn main(entries: &[&Entry]) -> Table {
    let names = tasks(entries);
    let base = vanilla(entries).map(|v| &v.result.summary.overall);
    let mut columns: Vec<String> = vec!["Retention (%)".into(), "Method".into()];
    columns.extend(names.iter().cloned());
    columns.extend(
        [
            "Avg success (%)",
            "of vanilla (%)",
            "Fidelity (%)",
            "L1 to full",
            "Eff. retention",
            "GFLOPs",
            "× vs vanilla",
            "GFLOPs (VLA-Cache code)",
            "× vs vanilla (VLA-Cache code)",
            "GFLOPs (paper App.)",
            "× vs vanilla (paper App.)",
        ]
        .map(String::from),
    );
    let rows = entries
        .iter()
        .map(|e| {
            let o = &e.result.summary.overall;
            let mut r = key(e);
            r.extend(names.iter().map(|n| {
                task(e, n).map_or_else(String::new, |t| {
                    with_ci(t.success_proxy, t.success_proxy_ci, 2)
                })
            }));
            r.push(with_ci(o.success_proxy, o.success_proxy_ci, 2));
            r.push(base.map_or_else(String::new, |b| {
                if b.success_proxy > 0.0 {
                    num(100.0 * o.success_proxy / b.success_proxy, 1)
                } else {
                    String::new()
                }
            }));
            r.push(with_ci(o.fidelity, o.fidelity_ci, 2));
            r.push(num(o.l1_full, 4));
            r.push(num(o.effective_retention, 4));
            r.push(num(o.gflops, 4));
            r.push(base.map_or_else(String::new, |b| ratio(b.gflops, o.gflops)));
            r.push(num(o.gflops_convention, 4));
            r.push(base.map_or_else(String::new, |b| {
                ratio(b.gflops_convention, o.gflops_convention)
            }));
            r.push(num(o.gflops_paper, 4));
            r.push(base.map_or_else(String::new, |b| ratio(b.gflops_paper, o.gflops_paper)));
            r
        })
        .collect();
    let mut notes = vec![
        "Success proxy (%): per task and on average over episodes, the share of executed actions within tolerance of the recorded expert's (open loop; docs/method.md); of vanilla = average / Vanilla's average.".to_owned(),
        "Retention (%) is nominal and means different things per family: for the pruning methods the share of visual tokens kept after their pruning layer (the stateful ones execute another share: FastVLA calibrates its rate within r ± 0.1, ADP keeps every token in fine phases, VLA-Pruner waits for its history, SpecPrune-VLA's budgets follow its motion mode, FlashVLA's reused steps compute nothing, EfficientVLA also skips whole layers); for the caching methods a bound on the static set (⌊(1 − r)·L_v⌋ tokens) and the task set (⌈r·L_v⌉), so they compute far more than r. Eff. retention is what was executed. Rows at one retention do not cost the same: matched_cost.md compares at equal executed GFLOPs.".to_owned(),
        "[lo, hi]: 95 % percentile bootstrap interval over episodes (2 000 replicates, fixed seed; the average's resampled within each task). With two episodes a task, a task's interval spans its two episodes' rates.".to_owned(),
        "Fidelity (%): the same against the full-token model's actions; L1 to full: mean range-normalised L1 error to them.".to_owned(),
        "Eff. retention: mean fraction of visual tokens computed per layer, as executed. GFLOPs: mean per query; exact: every executed matmul (backbone, patch embedding, action head); VLA-Cache code: 4nd² + 2n²d + 3ndm per layer over the computed tokens (VLA-Cache's FLOPs code, the formula of the papers' 4.0139 T); paper App.: (4LD² + 2L²D) − (4L_rD² + 2L·L_rD) per layer (TVCache's complexity analysis: projections and attention, no MLP). × = Vanilla's / the method's.".to_owned(),
    ];
    notes.extend(config_note(entries));
    Table {
        name: "main",
        title:
            "Success proxy, fidelity, retention and FLOPs per method and retention (deterministic)"
                .into(),
        columns,
        text_columns: 2,
        rows,
        notes,
    }
}

/// Table I's timing half: end-to-end latency and control frequency with speedups.
fn main_timing(entries: &[&Entry]) -> Table {
    let base = vanilla(entries).map(|v| &v.result.summary.timing);
    let columns = [
        "Retention (%)",
        "Method",
        "Latency (ms)",
        "× vs vanilla",
        "p50 (ms)",
        "p95 (ms)",
        "Model (ms)",
        "Control (Hz)",
        "× vs vanilla (Hz)",
        "Routing (ms)",
        "Capture (ms) [95 % CI]",
        "Capture (% of vanilla)",
    ]
    .map(String::from)
    .to_vec();
    let rows = entries
        .iter()
        .map(|e| {
            let t = &e.result.summary.timing;
            // Vanilla's latency on the same queries, timed beside the method's (paired); from
            // the Vanilla row for results that hold no paired timing.
            let vanilla = if t.vanilla_ms.is_finite() {
                Some(t.vanilla_ms)
            } else {
                base.map(|b| b.latency_ms[0])
            };
            let mut r = key(e);
            r.push(num(t.latency_ms[0], 2));
            r.push(vanilla.map_or_else(String::new, |v| ratio(v, t.latency_ms[0])));
            r.push(num(t.latency_ms[1], 2));
            r.push(num(t.latency_ms[2], 2));
            r.push(num(t.model_ms[0], 2));
            r.push(num(t.control_hz, 2));
            r.push(vanilla.map_or_else(String::new, |v| ratio(v, t.latency_ms[0])));
            r.push(num(t.routing_ms[5], 3));
            r.push(with_ci(t.capture_ms, t.capture_ci_ms, 3));
            r.push(vanilla.map_or_else(String::new, |v| num(100.0 * t.capture_ms / v, 1)));
            r
        })
        .collect();
    let mut notes = vec![
        format!(
            "Latency: end-to-end (routing + model) per query, mean over the queries after the first {WARMUP_QUERIES}, with p50 and p95. × vs vanilla is paired: the full-token model runs on every query beside the method, in the same run, the two taking turns at going first, and × = its mean latency on those queries / the method's (so a slow stretch of a shared machine falls on both; Vanilla's own row shows how close two identical forwards come). Control (Hz) = 1000 / mean latency; × = the same ratio. Capture: of the model time, what obtaining the attention the method reads costs (the per-head block, head means or VLA-Cache's full entropy; kept by the attention kernels, assembled on the host), kernels included: at every query the same plan runs a second time on a copy of the cache with nothing captured and nothing decided, and the capture is the method's model latency less that one's, mean per query with its 95 % bootstrap interval over the queries, and as a share of the paired Vanilla latency. The two take turns at going first for Vanilla and the caching methods; a pruning baseline's plan is known only after its forward, so its capture-free run always goes second. A difference of two timings: a few hundredths of a ms either side of 0 is the noise (Vanilla, which captures nothing, shows it)."
        ),
        "Measured on one machine, one run: not checked by `cargo xtask reproduce --check`."
            .to_owned(),
    ];
    let unpaired = entries
        .iter()
        .any(|e| !e.result.summary.timing.vanilla_ms.is_finite());
    if unpaired {
        notes.push("Some rows hold no paired timing (a sweep run with --no-paired-timing): their × columns divide the Vanilla row's latency, measured at another moment, not beside them.".to_owned());
    }
    notes.extend(config_note(entries));
    Table {
        name: "main_timing",
        title: "Latency and control frequency per method and retention (timing)".into(),
        columns,
        text_columns: 2,
        rows,
        notes,
    }
}

/// The ablation order of the paper: VLA-Cache, + head filtering, + layer selection, TVCache.
const ABLATION: [Method; 4] = [
    Method::VlaCache,
    Method::VlaCacheHead,
    Method::VlaCacheLayer,
    Method::TvCache,
];

/// The ablation table: each of TVCache's two mechanisms swapped into VLA-Cache alone, then
/// both, per retention, with deltas against VLA-Cache.
fn ablation(entries: &[&Entry]) -> Table {
    let names = tasks(entries);
    let mut columns: Vec<String> = vec!["Retention (%)".into(), "Method".into()];
    columns.extend(names.iter().cloned());
    columns.extend(
        [
            "Avg success (%)",
            "Δ avg [95 % CI]",
            "Fidelity (%)",
            "Δ fidelity [95 % CI]",
            "L1 to full",
            "Δ L1",
        ]
        .map(String::from),
    );
    let row = |e: &Entry, vs: Option<&Entry>| -> Vec<String> {
        let o = &e.result.summary.overall;
        let d = |f: fn(&TaskSummary) -> f64, decimals| {
            vs.map_or_else(String::new, |b| {
                delta(f(o) - f(&b.result.summary.overall), decimals)
            })
        };
        let paired = |f: fn(&TaskSummary) -> f64, eps: fn(&TaskSummary) -> &Vec<f64>| {
            vs.map_or_else(String::new, |b| {
                delta_with_ci(f(o) - f(&b.result.summary.overall), paired_ci(e, b, eps), 2)
            })
        };
        let mut r = key(e);
        r.extend(names.iter().map(|n| {
            task(e, n).map_or_else(String::new, |t| {
                with_ci(t.success_proxy, t.success_proxy_ci, 2)
            })
        }));
        r.push(with_ci(o.success_proxy, o.success_proxy_ci, 2));
        r.push(paired(|t| t.success_proxy, |t| &t.episode_success_proxy));
        r.push(with_ci(o.fidelity, o.fidelity_ci, 2));
        r.push(paired(|t| t.fidelity, |t| &t.episode_fidelity));
        r.push(num(o.l1_full, 4));
        r.push(d(|t| t.l1_full, 4));
        r
    };
    let mut rows: Vec<Vec<String>> = vanilla(entries).map(|v| row(v, None)).into_iter().collect();
    let mut retentions: Vec<f64> = entries
        .iter()
        .filter(|e| ABLATION.contains(&e.cell.method))
        .map(|e| e.cell.retention.get())
        .collect();
    retentions.dedup();
    for r in retentions {
        let at = |m: Method| {
            entries
                .iter()
                .copied()
                .find(|e| e.cell.method == m && e.cell.retention.get() == r)
        };
        let base = at(Method::VlaCache);
        for m in ABLATION {
            if let Some(e) = at(m) {
                rows.push(row(e, base.filter(|_| m != Method::VlaCache)));
            }
        }
    }
    let mut notes = vec![
        "vla-cache+head swaps in TVCache's attention-head filtering (token side), vla-cache+layer its reuse-layer selection (layer side); tvcache has both. Δ: against vla-cache at the same retention (for L1, lower is better).".to_owned(),
        "Success proxy and fidelity as in the main table, with their 95 % bootstrap intervals. Δ avg and Δ fidelity: the paired difference against vla-cache over the same episodes, with its 95 % bootstrap interval (resampled within each task); * marks a difference whose interval excludes zero.".to_owned(),
    ];
    notes.extend(config_note(entries));
    Table {
        name: "ablation",
        title: "Ablation of TVCache's two mechanisms against VLA-Cache (deterministic)".into(),
        columns,
        text_columns: 2,
        rows,
        notes,
    }
}

/// The runtime-overhead table: the routing cost of each method by component.
fn routing_timing(entries: &[&Entry]) -> Table {
    let columns = [
        "Retention (%)",
        "Method",
        "Patch sim.",
        "Head filtering",
        "Token selection",
        "Reuse-layer selection",
        "Bookkeeping",
        "Total (ms)",
    ]
    .map(String::from)
    .to_vec();
    let rows = entries
        .iter()
        .filter(|e| e.cell.method != Method::Vanilla)
        .map(|e| {
            let mut r = key(e);
            r.extend(
                e.result
                    .summary
                    .timing
                    .routing_ms
                    .iter()
                    .map(|&ms| num(ms, 3)),
            );
            r
        })
        .collect();
    let mut notes = vec![
        format!(
            "Mean routing cost per query in ms, over the queries after the first {WARMUP_QUERIES}; the components sum to the total. Vanilla routes nothing."
        ),
        "Measured on one machine, one run: not checked by `cargo xtask reproduce --check`."
            .to_owned(),
    ];
    notes.extend(config_note(entries));
    Table {
        name: "routing_timing",
        title: "Routing overhead by component per method and retention (timing)".into(),
        columns,
        text_columns: 2,
        rows,
        notes,
    }
}

/// Prints the main table and lists every table file written.
pub fn print_written(written: &[PathBuf]) -> Result<()> {
    if let Some(main) = written.iter().find(|p| is_named(p, "main.md")) {
        let text =
            std::fs::read_to_string(main).with_context(|| format!("reading {}", main.display()))?;
        // Skip the generated-file marker; the rest is the table.
        println!("{}", text.lines().skip(1).collect::<Vec<_>>().join("\n"));
    }
    let names: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
    println!("tables: {}", names.join(", "));
    Ok(())
}

fn is_named(path: &Path, name: &str) -> bool {
    path.file_name().is_some_and(|n| n == name)
}

#[cfg(test)]
mod tests {
    use tvcache_types::Retention;

    use super::*;
    use crate::replay::ReplayConfig;
    use crate::report::results::{Cell, CellResult};
    use crate::report::summary::{Summary, Timing};

    fn check(got: String, expected: &str) {
        assert_eq!(got, expected);
    }

    /// A cell with the given success proxy, fidelity, GFLOPs and mean latency.
    fn entry(method: Method, r: f64, success: f64, fidelity: f64, gflops: f64, ms: f64) -> Entry {
        let figures = |task: &str| TaskSummary {
            task: task.into(),
            episodes: 1,
            queries: 20,
            success_proxy: success,
            fidelity,
            success_proxy_ci: [f64::NAN; 2],
            fidelity_ci: [f64::NAN; 2],
            episode_success_proxy: Vec::new(),
            episode_fidelity: Vec::new(),
            l1_expert: 0.0,
            l1_full: 0.0,
            effective_retention: r,
            gflops,
            gflops_convention: gflops / 2.0,
            gflops_paper: gflops / 4.0,
            mean_reuse: 0.0,
            forced: 0,
        };
        let result = CellResult {
            method: method.to_string(),
            retention: r,
            config: ReplayConfig {
                episodes: "e".into(),
                model: "m".into(),
                query_every: 1,
                tolerance: 0.1,
                gripper_dim: None,
            },
            reuse_per_layer: vec![],
            cost_axis: false,
            drop_per_layer: vec![],
            summary: Summary {
                tasks: vec![figures("reach")],
                overall: figures("overall"),
                timing: Timing {
                    measured: 10,
                    latency_ms: [ms; 3],
                    model_ms: [ms; 3],
                    capture_ms: 0.0,
                    capture_ci_ms: [f64::NAN; 2],
                    capture_host_ms: 0.0,
                    control_hz: 1e3 / ms,
                    vanilla_ms: f64::NAN,
                    routing_ms: [0.0; 6],
                },
            },
        };
        Entry {
            cell: Cell {
                method,
                retention: Retention::new(r).expect("valid ratio"),
            },
            result,
            file: "results.jsonl".into(),
            line: 1,
        }
    }

    fn column<'a>(t: &'a Table, row: usize, name: &str) -> &'a str {
        let i = t.columns.iter().position(|c| c == name).expect("column");
        &t.rows[row][i]
    }

    #[test]
    fn matched_cost_interpolates_between_bracketing_cells_and_never_extrapolates() {
        let entries = [
            entry(Method::Vanilla, 1.0, 50.0, 100.0, 2.0, 80.0),
            entry(Method::TvCache, 0.5, 40.0, 80.0, 1.8, 50.0),
            entry(Method::TvCache, 0.25, 30.0, 60.0, 1.4, 40.0),
            entry(Method::FastV, 0.5, 20.0, 50.0, 1.0, 30.0),
            entry(Method::FastV, 0.25, 10.0, 30.0, 0.6, 20.0),
        ];
        let refs: Vec<&Entry> = entries[1..3].iter().collect();
        // 1.6 GFLOPs (80 % of Vanilla's 2.0) lies halfway between TVCache's 1.4 and 1.8.
        let a = at_cost(&refs, 1.6, |t| (t.fidelity, t.fidelity_ci)).expect("bracketed");
        assert_eq!((a.value, a.between), (70.0, (0.25, 0.5)));
        assert_eq!(at_cost(&refs, 1.2, |t| (t.fidelity, t.fidelity_ci)), None);
        let t = &build(&entries)[4];
        assert_eq!(t.name, "matched_cost");
        // 80 %: only TVCache reaches 1.6 GFLOPs; 40 % (0.8): only FastV, halfway: 40 % fidelity.
        check(column(t, 0, "Fidelity (%)").into(), "70.00 (best)");
        check(column(t, 1, "Fidelity (%)").into(), "");
        check(column(t, 4, "Method").into(), "tvcache");
        check(column(t, 5, "Fidelity (%)").into(), "40.00 (best)");
        check(column(t, 5, "Between (r)").into(), "25–50 %");
    }

    #[test]
    fn intervals_by_hand() {
        let mut entries = [
            entry(Method::Vanilla, 1.0, 50.0, 100.0, 2.0, 80.0),
            entry(Method::VlaCache, 0.5, 40.0, 95.5, 1.0, 50.0),
            entry(Method::TvCache, 0.5, 45.0, 90.0, 0.5, 40.0),
        ];
        // Two episodes per task; TVCache gains 5 points on both over VLA-Cache's: the paired
        // difference is 5 in every replicate, an interval that excludes zero. Fidelity: −10 and
        // +0 points, an interval from −10 to 0 that does not exclude it.
        let episodes = |e: &mut Entry, proxy: [f64; 2], fidelity: [f64; 2]| {
            let s = &mut e.result.summary;
            for t in s.tasks.iter_mut().chain([&mut s.overall]) {
                t.episode_success_proxy = proxy.to_vec();
                t.episode_fidelity = fidelity.to_vec();
                t.success_proxy_ci = [proxy[0].min(proxy[1]), proxy[0].max(proxy[1])];
            }
        };
        episodes(&mut entries[1], [30.0, 50.0], [100.0, 91.0]);
        episodes(&mut entries[2], [35.0, 55.0], [90.0, 91.0]);
        let tables = build(&entries);
        let (main, ablation) = (&tables[0], &tables[2]);
        check(column(main, 1, "reach").into(), "40.00 [30.0, 50.0]");
        check(
            column(main, 2, "Avg success (%)").into(),
            "45.00 [35.0, 55.0]",
        );
        check(
            column(ablation, 2, "Δ avg [95 % CI]").into(),
            "+5.00 [+5.0, +5.0] *",
        );
        check(
            column(ablation, 2, "Δ fidelity [95 % CI]").into(),
            "-5.50 [-10.0, +0.0]",
        );
        // No intervals in the results (written before they were): the numbers alone.
        check(column(main, 0, "Fidelity (%)").into(), "100.00");
    }

    #[test]
    fn ratios_and_deltas_by_hand() {
        // Given out of order: the tables put them in grid order (vanilla, vla-cache, tvcache).
        let entries = [
            entry(Method::TvCache, 0.5, 45.0, 90.0, 0.5, 40.0),
            entry(Method::Vanilla, 1.0, 50.0, 100.0, 2.0, 80.0),
            entry(Method::VlaCache, 0.5, 40.0, 95.5, 1.0, 50.0),
        ];
        let tables = build(&entries);
        let (main, timing, ablation) = (&tables[0], &tables[1], &tables[2]);
        check(column(main, 0, "Method").into(), "vanilla");
        check(column(main, 2, "Method").into(), "tvcache");
        // 45 / 50 = 90 % of Vanilla's average; 2 / 0.5 = 4× fewer FLOPs, the same by both formulas.
        check(column(main, 2, "of vanilla (%)").into(), "90.0");
        check(column(main, 2, "× vs vanilla").into(), "4.00");
        check(
            column(main, 2, "× vs vanilla (VLA-Cache code)").into(),
            "4.00",
        );
        check(column(main, 2, "× vs vanilla (paper App.)").into(), "4.00");
        check(column(main, 1, "reach").into(), "40.00");
        // 80 ms / 40 ms = 2× faster; 25 Hz / 12.5 Hz = 2× the control rate.
        check(column(timing, 2, "× vs vanilla").into(), "2.00");
        check(column(timing, 2, "Control (Hz)").into(), "25.00");
        check(column(timing, 2, "× vs vanilla (Hz)").into(), "2.00");
        // Ablation rows: vanilla, vla-cache, tvcache; deltas against vla-cache: 45 − 40, 90 − 95.5.
        check(column(ablation, 2, "Method").into(), "tvcache");
        check(column(ablation, 2, "Δ avg [95 % CI]").into(), "+5.00");
        check(column(ablation, 2, "Δ fidelity [95 % CI]").into(), "-5.50");
        check(column(ablation, 1, "Δ avg [95 % CI]").into(), "");
        // Without a Vanilla cell there is nothing to divide by.
        let alone = build(&entries[..1]);
        check(column(&alone[0], 0, "× vs vanilla").into(), "");
        // A paired timing is divided by instead of the Vanilla row's: 60 ms / 40 ms, and the
        // capture as a share of the paired 60 ms.
        let mut paired = entries.clone();
        paired[0].result.summary.timing.vanilla_ms = 60.0;
        paired[0].result.summary.timing.capture_ms = 3.0;
        let timing = &build(&paired)[1];
        check(column(timing, 2, "× vs vanilla").into(), "1.50");
        check(column(timing, 2, "× vs vanilla (Hz)").into(), "1.50");
        check(column(timing, 2, "Capture (% of vanilla)").into(), "5.0");
    }

    #[test]
    fn number_formats_by_hand() {
        check(percent(1.0), "100");
        check(percent(0.125), "12.5");
        check(percent(0.3), "30");
        check(num(f64::NAN, 2), "");
        check(num(2.0 / 3.0, 4), "0.6667");
        check(ratio(4.0139, 2.6913), "1.49");
        check(ratio(1.0, 0.0), "");
        check(delta(98.6 - 98.2, 2), "+0.40");
        check(delta(97.2 - 97.4, 2), "-0.20");
        check(delta(-0.001, 2), "0.00");
        check(delta(f64::NAN, 2), "");
    }
}
