//! `tvcache merge`: joins the `results.jsonl` of sweep shards into one, in grid order, and
//! writes the tables and the plots.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use crate::report::results::{self, DirLock, Entry, RESULTS_FILE, first_difference};
use crate::report::{plots, tables};

/// Arguments of `merge`.
#[derive(Debug, Args, Clone)]
pub struct MergeArgs {
    /// Sweep output directories (each holding a results.jsonl), e.g. one per shard.
    #[arg(required = true, value_name = "DIR")]
    pub inputs: Vec<PathBuf>,
    /// Output directory for the joined results.jsonl and its tables.
    #[arg(long)]
    pub out: PathBuf,
}

/// Joins the entries of every input. All must share one configuration; a cell present in more
/// than one input must carry the same deterministic figures everywhere (timing may differ: the
/// first input's line is kept).
pub fn join(inputs: &[PathBuf]) -> Result<Vec<Entry>> {
    let mut merged: Vec<Entry> = Vec::new();
    for dir in inputs {
        let path = dir.join(RESULTS_FILE);
        if !path.is_file() {
            bail!(
                "{}: no {RESULTS_FILE} here (not a sweep output directory)",
                dir.display()
            );
        }
        let file = results::read(&path)?;
        if let Some(bytes) = file.partial {
            eprintln!(
                "warning: {}: ignoring a partial last line ({bytes} bytes) an interrupted sweep left",
                path.display()
            );
        }
        for e in file.entries {
            if let Some(first) = merged.first() {
                let (a, b) = (
                    serde_json::to_value(&first.result.config)?,
                    serde_json::to_value(&e.result.config)?,
                );
                if let Some((field, x, y)) = first_difference(&a, &b) {
                    bail!(
                        "{} and {}: field \"config.{field}\" differs ({x} vs {y}): these are not shards of one sweep",
                        first.origin(),
                        e.origin()
                    );
                }
            }
            if let Some(dup) = merged.iter().find(|m| m.cell == e.cell) {
                let diff = first_difference(&dup.result.deterministic(), &e.result.deterministic());
                if let Some((field, x, y)) = diff {
                    bail!(
                        "{} and {}: {} has conflicting results, field \"{field}\" ({x} vs {y})",
                        dup.origin(),
                        e.origin(),
                        e.cell
                    );
                }
                continue;
            }
            merged.push(e);
        }
    }
    Ok(merged)
}

/// Runs the subcommand.
pub fn run(args: &MergeArgs) -> Result<()> {
    let mut merged = join(&args.inputs)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let _lock = DirLock::take(&args.out)?;
    let path = args.out.join(RESULTS_FILE);
    results::write_sorted(&path, &mut merged)?;
    let written = tables::write(&args.out.join("tables"), &merged)?;
    let plotted = plots::write(&args.out.join(plots::DIR), &merged)?;
    println!(
        "tvcache merge: {} cells from {} directories into {}",
        merged.len(),
        args.inputs.len(),
        path.display()
    );
    tables::print_written(&written)?;
    plots::print(&plotted);
    Ok(())
}
