//! The sweep's plots, written next to its tables into `OUT/plots/`, SVG and PNG each: success
//! proxy and fidelity against retention per method, latency against FLOPs per method, fidelity
//! and success proxy against executed cost (exact GFLOPs, and fidelity against latency) with
//! the Pareto front over all cells, and the routing overhead by component per method. Vanilla, one cell at 100 %, is a horizontal line
//! at its value, so that the legend in the corner never hides it.
//!
//! Like the tables they are drawn from `results.jsonl` alone, so a sweep, a resumed sweep and a
//! merge of shards draw the same files; the two that hold timings are named `*_timing`, which
//! the drift check of `cargo xtask reproduce --check` skips.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use tvcache_methods::Method;
use tvcache_viz::{Chart, Series};

use crate::export::MARKER;
use crate::report::results::Entry;
use crate::report::summary::WARMUP_QUERIES;
use crate::util::files::write_file;

/// The plots' directory inside a sweep's output directory.
pub const DIR: &str = "plots";

/// The routing components of [`crate::report::summary::Timing::routing_ms`], without the total.
const COMPONENTS: [&str; 5] = [
    "patch similarity",
    "head filtering",
    "token selection",
    "reuse-layer selection",
    "bookkeeping",
];

/// Writes every plot as `<name>.svg` and `<name>.png` into `dir`; nothing for no entries.
pub fn write(dir: &Path, entries: &[Entry]) -> Result<Vec<PathBuf>> {
    let charts = build(entries)?;
    if charts.is_empty() {
        return Ok(Vec::new());
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut written = Vec::new();
    for (name, chart) in charts {
        // The marker as an XML comment before the root element, as in the Markdown tables.
        let svg = format!("<!-- {MARKER} -->\n{}", chart.svg()?);
        let png = chart.png()?.to_png()?;
        for (ext, bytes) in [("svg", svg.as_bytes()), ("png", png.as_slice())] {
            let path = dir.join(format!("{name}.{ext}"));
            write_file(&path, bytes)?;
            written.push(path);
        }
    }
    Ok(written)
}

/// Prints the plot files written.
pub fn print(written: &[PathBuf]) {
    if !written.is_empty() {
        let names: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
        println!("plots: {}", names.join(", "));
    }
}

/// The plots of `entries` (any order), by file stem.
fn build(entries: &[Entry]) -> Result<Vec<(&'static str, Chart)>> {
    let methods: Vec<Method> = Method::ALL
        .into_iter()
        .filter(|m| entries.iter().any(|e| e.cell.method == *m))
        .collect();
    if methods.is_empty() {
        return Ok(Vec::new());
    }
    let cells = |m: Method| -> Vec<&Entry> {
        let mut cells: Vec<&Entry> = entries.iter().filter(|e| e.cell.method == m).collect();
        cells.sort_by(|a, b| a.cell.retention.get().total_cmp(&b.cell.retention.get()));
        cells
    };
    // Vanilla runs once, at 100 % and the most FLOPs, where the legend sits: it is drawn as a
    // horizontal reference line at its value, from the smallest x of the other methods.
    let per_method = |point: &dyn Fn(&Entry) -> (f64, f64)| -> Vec<Series> {
        let x_min = entries
            .iter()
            .filter(|e| e.cell.method != Method::Vanilla)
            .map(|e| point(e).0)
            .filter(|x| x.is_finite())
            .reduce(f64::min);
        methods
            .iter()
            .map(|&m| {
                let mut points: Vec<(f64, f64)> = cells(m).into_iter().map(point).collect();
                points.sort_by(|a, b| a.0.total_cmp(&b.0));
                match (m, x_min, points.as_slice()) {
                    (Method::Vanilla, Some(x0), &[(x, y)]) if x0 < x => Series {
                        name: "vanilla (full-token reference)".into(),
                        points: vec![(x0, y), (x, y)],
                        reference: false,
                    },
                    _ => Series {
                        name: m.to_string(),
                        points,
                        reference: false,
                    },
                }
            })
            .collect()
    };
    let retention = |e: &Entry| 100.0 * e.cell.retention.get();
    let mut charts = vec![
        (
            "success_vs_retention",
            Chart::lines(
                "Success proxy against token retention",
                "token retention (%)",
                "success proxy (%)",
                &per_method(&|e| (retention(e), e.result.summary.overall.success_proxy)),
                &[],
            )?,
        ),
        (
            "fidelity_vs_retention",
            Chart::lines(
                "Fidelity to the full-token model against token retention",
                "token retention (%)",
                "fidelity (%)",
                &per_method(&|e| (retention(e), e.result.summary.overall.fidelity)),
                &[],
            )?,
        ),
        (
            "latency_vs_gflops_timing",
            Chart::lines(
                &format!(
                    "End-to-end latency against FLOPs (after {WARMUP_QUERIES} warm-up queries)"
                ),
                "GFLOPs per query (exact)",
                "mean latency (ms)",
                &per_method(&|e| {
                    let s = &e.result.summary;
                    (s.overall.gflops, s.timing.latency_ms[0])
                }),
                &[],
            )?,
        ),
    ];
    // The cost axis: every cell at its executed cost, each method a curve in order of cost, and
    // the Pareto front over all cells (no other cell is better at no more cost).
    let base = entries
        .iter()
        .find(|e| e.cell.method == Method::Vanilla)
        .map(|e| e.result.summary.overall.gflops)
        .filter(|g| *g > 0.0);
    if let Some(base) = base {
        let cost = |e: &Entry| 100.0 * e.result.summary.overall.gflops / base;
        let latency = |e: &Entry| e.result.summary.timing.latency_ms[0];
        let fidelity = |e: &Entry| e.result.summary.overall.fidelity;
        let success = |e: &Entry| e.result.summary.overall.success_proxy;
        let pareto = |x: &dyn Fn(&Entry) -> f64, y: &dyn Fn(&Entry) -> f64| -> Vec<Series> {
            let mut series: Vec<Series> = methods
                .iter()
                .map(|&m| {
                    let mut points: Vec<(f64, f64)> =
                        cells(m).into_iter().map(|e| (x(e), y(e))).collect();
                    points.sort_by(|a, b| a.0.total_cmp(&b.0));
                    Series {
                        name: m.to_string(),
                        points,
                        reference: false,
                    }
                })
                .collect();
            let all: Vec<(f64, f64)> = entries.iter().map(|e| (x(e), y(e))).collect();
            // No front without a finite point: a latency axis of a sweep whose episodes are all
            // shorter than the warm-up has none.
            let front = pareto_front(&all);
            if !front.is_empty() {
                series.push(Series {
                    name: "Pareto front (all cells)".into(),
                    points: front,
                    reference: true,
                });
            }
            series
        };
        charts.push((
            "pareto_fidelity",
            Chart::lines(
                "Fidelity against executed cost, per method, with the Pareto front",
                "exact GFLOPs per query (% of vanilla)",
                "fidelity (%)",
                &pareto(&cost, &fidelity),
                &[],
            )?,
        ));
        charts.push((
            "pareto_success",
            Chart::lines(
                "Success proxy against executed cost, per method, with the Pareto front",
                "exact GFLOPs per query (% of vanilla)",
                "success proxy (%)",
                &pareto(&cost, &success),
                &[],
            )?,
        ));
        charts.push((
            "pareto_fidelity_latency_timing",
            Chart::lines(
                &format!(
                    "Fidelity against measured latency (after {WARMUP_QUERIES} warm-up queries), with the Pareto front"
                ),
                "mean end-to-end latency (ms)",
                "fidelity (%)",
                &pareto(&latency, &fidelity),
                &[],
            )?,
        ));
    }
    let routed: Vec<Method> = methods
        .iter()
        .copied()
        .filter(|&m| m != Method::Vanilla)
        .collect();
    if !routed.is_empty() {
        let components: Vec<(String, Vec<f64>)> = COMPONENTS
            .iter()
            .enumerate()
            .map(|(c, name)| {
                let values = routed
                    .iter()
                    .map(|&m| {
                        finite_mean(
                            cells(m)
                                .iter()
                                .map(|e| e.result.summary.timing.routing_ms[c]),
                        )
                    })
                    .collect();
                (name.to_string(), values)
            })
            .collect();
        let categories: Vec<String> = routed.iter().map(Method::to_string).collect();
        charts.push((
            "routing_overhead_timing",
            Chart::stacked_bars(
                "Routing overhead per query by component (mean over retentions)",
                "ms per query",
                &categories,
                &components,
            )?,
        ));
    }
    Ok(charts)
}

/// The points no other point dominates (at most its cost and strictly better, or cheaper and at
/// least as good), in order of cost: the upper-left envelope of a value-against-cost plot.
fn pareto_front(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut sorted: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    // By cost, and at equal cost the better first, so that only it can enter the front.
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.total_cmp(&a.1)));
    let mut front: Vec<(f64, f64)> = Vec::new();
    for p in sorted {
        if front.last().is_none_or(|last| p.1 > last.1) {
            front.push(p);
        }
    }
    front
}

/// The mean of the finite values, NaN when there are none (a cell with no measured query).
fn finite_mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values
        .filter(|v| v.is_finite())
        .fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(values: &[f64], expected: f64) {
        let got = finite_mean(values.iter().copied());
        assert!(
            got == expected || (got.is_nan() && expected.is_nan()),
            "{values:?}: {got}, expected {expected}"
        );
    }

    #[test]
    fn the_pareto_front_keeps_what_nothing_cheaper_beats() {
        // (cost, value): (1, 5) and (3, 7) and (4, 9) are on the front; (2, 4) is beaten by the
        // cheaper (1, 5), (3, 6) by (3, 7) at the same cost, (5, 9) by the cheaper (4, 9).
        let points = [
            (3.0, 6.0),
            (1.0, 5.0),
            (5.0, 9.0),
            (2.0, 4.0),
            (3.0, 7.0),
            (4.0, 9.0),
        ];
        assert_eq!(
            pareto_front(&points),
            vec![(1.0, 5.0), (3.0, 7.0), (4.0, 9.0)]
        );
        assert_eq!(pareto_front(&[(f64::NAN, 1.0)]), vec![]);
    }

    #[test]
    fn means_skip_unmeasured_cells() {
        check(&[1.0, 2.0, f64::NAN], 1.5);
        check(&[f64::NAN], f64::NAN);
        check(&[], f64::NAN);
    }
}
