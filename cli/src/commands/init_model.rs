//! `tvcache init-model`: a randomly initialised policy shaped for a dataset.
//!
//! The shape (grid, cameras, action and proprio widths, action bounds, vocabulary) is read from
//! the episodes; the backbone size from the flags. Its weights are a deterministic function of
//! the seed. An untrained model's attention carries no task structure: it exercises every code
//! path and gives exact FLOPs, but its success proxies measure nothing (`tvcache train` does).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use tvcache_episodes::Dataset;
use tvcache_model::Backend;

use crate::util::model_shape::{ModelShape, random_model};

/// Arguments of `init-model`.
#[derive(Debug, Args)]
pub struct InitModelArgs {
    /// Dataset whose episodes fix the model's inputs and outputs.
    #[arg(long)]
    episodes: PathBuf,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    shape: ModelShape,
    /// Seed of the weights.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// Runs the subcommand.
pub fn run(args: &InitModelArgs) -> Result<()> {
    let ds = Dataset::open(&args.episodes)?;
    let model = random_model(
        &ds,
        &args.shape,
        None,
        std::iter::empty(),
        args.seed,
        false,
        &Backend::default().device(),
    )?;
    model
        .save(&args.out)
        .with_context(|| format!("saving to {}", args.out.display()))?;
    let shape = &args.shape;
    let grid = model.config().grid;
    println!(
        "wrote {}: {} layers, d = {}, {} heads, {} visual tokens, {} actions × {} steps, {} proprio, vocabulary {}",
        args.out.display(),
        shape.layers,
        shape.hidden,
        shape.heads,
        grid.num_tokens(),
        model.config().action_dim,
        shape.chunk,
        model.config().proprio_dim,
        model.tokenizer().len()
    );
    Ok(())
}
