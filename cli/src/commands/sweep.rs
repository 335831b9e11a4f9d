//! `tvcache sweep`: every method at every retention over one dataset, resumable and shardable.
//!
//! The grid is Vanilla once at 100 % plus every other requested method at every requested
//! retention, in the fixed order of [`Cell::grid_order`]. The model and the dataset are loaded
//! once, and so is the full-token reference every non-vanilla cell measures fidelity against
//! (it does not depend on the method). Each finished cell is appended to `OUT/results.jsonl`
//! ([`crate::report::results`]) and its per-step records written to `OUT/cells/`; a sweep that starts
//! on an existing directory skips the cells already there with the same configuration. At the
//! end the file is put in grid order, the tables are written to `OUT/tables/` and the plots to
//! `OUT/plots/`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use tvcache_methods::Method;
use tvcache_types::Retention;

use crate::replay::{ReplayArgs, Session};
use crate::report::plots;
use crate::report::results::{self, Cell, CellResult, DirLock, RESULTS_FILE, first_difference};
use crate::report::run_report::{Report, RunConfig};
use crate::report::summary::per_layer_share;
use crate::report::tables;
use crate::util::files::write_json;
use crate::util::progress;

/// Arguments of `sweep`.
#[derive(Debug, Args, Clone)]
pub struct SweepArgs {
    /// What is replayed and how it is judged.
    #[command(flatten)]
    pub replay: ReplayArgs,
    /// Methods to sweep, comma-separated (default: every method but vanilla, which always runs
    /// once at 100 %).
    #[arg(long, value_delimiter = ',')]
    pub methods: Vec<String>,
    /// Retention ratios in (0, 1], comma-separated (the paper's Table I grid by default).
    #[arg(long, value_delimiter = ',', default_values_t = [0.5, 0.25, 0.125])]
    pub retentions: Vec<f64>,
    /// Further retention ratios for the cost axis only, comma-separated: their cells are drawn in
    /// the Pareto plots and the matched-cost table, not in the nominal-retention tables.
    #[arg(long, value_delimiter = ',')]
    pub cost_retentions: Vec<f64>,
    /// Output directory: results.jsonl, cells/, tables/.
    #[arg(long, default_value = "sweep")]
    pub out: PathBuf,
    /// Run only shard I of N (1-based): the cells whose grid index is I − 1 modulo N.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// Do not run the full-token model beside each query to time the method against it, nor
    /// the method's plan a second time without captures to time what they cost: about a third
    /// of the forwards, and timing tables without the paired "× vs vanilla" and capture
    /// columns. Every deterministic table is the same (what `cargo xtask reproduce --check`
    /// compares).
    #[arg(long)]
    pub no_paired_timing: bool,
}

/// `I/N` with `1 ≤ I ≤ N`, as `(I − 1, N)`.
fn parse_shard(text: &str) -> Result<(usize, usize)> {
    let parsed = text.split_once('/').and_then(|(i, n)| {
        Some((
            i.trim().parse::<usize>().ok()?,
            n.trim().parse::<usize>().ok()?,
        ))
    });
    match parsed {
        Some((i, n)) if i >= 1 && i <= n => Ok((i - 1, n)),
        _ => bail!("--shard: {text:?} is not I/N with 1 <= I <= N"),
    }
}

/// The grid in its fixed order: Vanilla at 100 %, then `methods` × `retentions`.
pub fn grid(methods: &[String], retentions: &[f64]) -> Result<Vec<Cell>> {
    let methods: Vec<Method> = if methods.is_empty() {
        Method::ALL.to_vec()
    } else {
        methods
            .iter()
            .map(|m| {
                m.trim()
                    .parse()
                    .map_err(|e| anyhow::anyhow!("--methods: {e}"))
            })
            .collect::<Result<_>>()?
    };
    if retentions.is_empty() {
        bail!("--retentions: no ratio given");
    }
    let retentions: Vec<Retention> = retentions
        .iter()
        .map(|&r| Retention::new(r).map_err(|e| anyhow::anyhow!("--retentions: {e}")))
        .collect::<Result<_>>()?;
    let mut cells = vec![Cell {
        method: Method::Vanilla,
        retention: Retention::FULL,
    }];
    for &method in methods.iter().filter(|&&m| m != Method::Vanilla) {
        for &retention in &retentions {
            let cell = Cell { method, retention };
            if !cells.contains(&cell) {
                cells.push(cell);
            }
        }
    }
    cells.sort_by(Cell::grid_order);
    Ok(cells)
}

/// Runs the subcommand.
pub fn run(args: &SweepArgs) -> Result<()> {
    let all_retentions: Vec<f64> = args
        .retentions
        .iter()
        .chain(&args.cost_retentions)
        .copied()
        .collect();
    let cells = grid(&args.methods, &all_retentions)?;
    // A cell is on the cost axis only when its retention is not one of the table retentions.
    let cost_axis =
        |c: &Cell| c.method != Method::Vanilla && !args.retentions.contains(&c.retention.get());
    let shard = args.shard.as_deref().map(parse_shard).transpose()?;
    let mine: Vec<Cell> = cells
        .iter()
        .enumerate()
        .filter(|(i, _)| shard.is_none_or(|(k, n)| i % n == k))
        .map(|(_, &c)| c)
        .collect();
    let mut session = Session::open(&args.replay)?;
    session.paired_timing = !args.no_paired_timing;
    // Every cell's router and the query period are validated before anything is written.
    for cell in &mine {
        session.replayer(cell.method, cell.retention)?;
    }
    let out = &args.out;
    std::fs::create_dir_all(out.join("cells"))
        .with_context(|| format!("creating {}", out.join("cells").display()))?;
    let _lock = DirLock::take(out)?;
    let path = out.join(RESULTS_FILE);

    let existing = results::read(&path)?;
    if let Some(bytes) = existing.partial {
        eprintln!(
            "warning: {}: dropping a partial last line ({bytes} bytes) an interrupted sweep left",
            path.display()
        );
        results::truncate(&path, existing.complete_len)?;
    }
    let ours = serde_json::to_value(&session.config)?;
    for e in &existing.entries {
        let theirs = serde_json::to_value(&e.result.config)?;
        if let Some((field, there, here)) = first_difference(&theirs, &ours) {
            bail!(
                "{}: field \"config.{field}\" is {there} there but {here} in this sweep (same flags, or another --out)",
                e.origin()
            );
        }
    }
    let pending: Vec<Cell> = mine
        .iter()
        .filter(|c| !existing.entries.iter().any(|e| e.cell == **c))
        .copied()
        .collect();
    let needs_reference = pending.iter().any(|c| c.method != Method::Vanilla);
    let queries = session.queries();
    let steps = (pending.len() + usize::from(needs_reference)) * queries;
    let bar = progress::bar(steps as u64, "sweep");
    let started = Instant::now();
    let mut reference = None;
    for (done, cell) in pending.iter().enumerate() {
        if cell.method != Method::Vanilla && reference.is_none() {
            bar.set_message("full-token reference");
            reference = Some(session.reference(|| bar.inc(1))?);
        }
        bar.set_message(cell.to_string());
        let t = Instant::now();
        let chunks = reference
            .as_deref()
            .filter(|_| cell.method != Method::Vanilla);
        let records = session.replay(cell.method, cell.retention, chunks, || bar.inc(1))?;
        let report = Report {
            config: RunConfig {
                method: cell.method.to_string(),
                retention: cell.retention.get(),
                replay: session.config.clone(),
            },
            summary: session.summarize(&records),
            episodes: records,
        };
        write_json(
            &out.join("cells").join(format!("{}.json", cell.file_stem())),
            &report,
        )?;
        let visual = session.model.config().grid.num_tokens();
        let result = CellResult {
            method: report.config.method.clone(),
            retention: report.config.retention,
            config: session.config.clone(),
            reuse_per_layer: per_layer_share(&report.episodes, visual, |s| &s.reused_per_layer),
            drop_per_layer: per_layer_share(&report.episodes, visual, |s| &s.dropped_per_layer),
            cost_axis: cost_axis(cell),
            summary: report.summary,
        };
        results::append(&path, &result)?;
        let o = &result.summary.overall;
        bar.suspend(|| {
            eprintln!(
                "[{}/{}] {cell}: fidelity {:.2} %, effective retention {:.4}, {:.4} GFLOPs ({:.1} s)",
                done + 1,
                pending.len(),
                o.fidelity,
                o.effective_retention,
                o.gflops,
                t.elapsed().as_secs_f64()
            )
        });
    }
    bar.finish_and_clear();

    let mut all = results::read(&path)?.entries;
    // This sweep's flags say which cells are the tables' (a cell resumed from an earlier run
    // with other --cost-retentions follows them too).
    for e in &mut all {
        e.result.cost_axis = cost_axis(&e.cell);
    }
    let in_order = all
        .windows(2)
        .all(|w| w[0].cell.grid_order(&w[1].cell).is_lt());
    if !in_order {
        results::write_sorted(&path, &mut all)?;
    }
    let written = tables::write(&out.join("tables"), &all)?;
    let plotted = plots::write(&out.join(plots::DIR), &all)?;
    println!(
        "tvcache sweep: {} of {} cells run ({} already in {}), {:.1} s",
        pending.len(),
        mine.len(),
        mine.len() - pending.len(),
        path.display(),
        started.elapsed().as_secs_f64()
    );
    tables::print_written(&written)?;
    plots::print(&plotted);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(shard: &str, expected: Option<(usize, usize)>) {
        assert_eq!(parse_shard(shard).ok(), expected, "{shard:?}");
    }

    #[test]
    fn shards_by_hand() {
        check("1/1", Some((0, 1)));
        check("2/3", Some((1, 3)));
        check("3/3", Some((2, 3)));
        check("3/2", None);
        check("0/2", None);
        check("1/0", None);
        check("1", None);
        check("a/b", None);
    }

    #[test]
    fn grid_is_vanilla_then_retention_major() {
        let names = |m: &[&str], r: &[f64]| -> Vec<String> {
            let m: Vec<String> = m.iter().map(|s| s.to_string()).collect();
            grid(&m, r)
                .map(|g| g.iter().map(Cell::file_stem).collect())
                .unwrap_or_default()
        };
        assert_eq!(
            names(&["tvcache"], &[0.125, 0.5]),
            ["vanilla_1", "tvcache_0.5", "tvcache_0.125"]
        );
        // Vanilla listed or not, it runs once; duplicates collapse; method order is fixed.
        assert_eq!(
            names(
                &["tvcache", "vanilla", "vla-cache", "tvcache"],
                &[0.25, 0.25]
            ),
            ["vanilla_1", "vla-cache_0.25", "tvcache_0.25"]
        );
        assert_eq!(names(&[], &[0.5]).len(), Method::ALL.len());
        assert!(grid(&["fast".into()], &[0.5]).is_err());
        assert!(grid(&[], &[0.0]).is_err());
        assert!(grid(&[], &[]).is_err());
    }
}
