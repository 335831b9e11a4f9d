//! `tvcache backbone hidden`: the backbone alone on given input embeddings.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use ndarray::Array2;
use ndarray_npy::{WriteNpyExt, read_npy};
use tvcache_model::{Backend, Tensor, TensorData, load_hf_llama};

use crate::util::files::write_file;

/// Backbone subcommands.
#[derive(Debug, Subcommand)]
pub enum BackboneCommand {
    /// Final-norm hidden states of a Hugging Face LLaMA checkpoint on `[seq, hidden]` embeddings
    /// under the causal mask (positions 0..seq).
    Hidden(HiddenArgs),
}

/// Arguments of `backbone hidden`.
#[derive(Debug, Args)]
pub struct HiddenArgs {
    /// Directory written by transformers' `save_pretrained` (config.json, model.safetensors).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Input embeddings, float32 `.npy` of shape [seq, hidden].
    #[arg(long)]
    embeds: PathBuf,
    /// Where to write the float32 `.npy` hidden states [seq, hidden].
    #[arg(long)]
    out: PathBuf,
}

/// Runs a backbone subcommand.
pub fn run(cmd: BackboneCommand) -> Result<()> {
    match cmd {
        BackboneCommand::Hidden(args) => hidden(&args),
    }
}

fn hidden(args: &HiddenArgs) -> Result<()> {
    let device = Backend::default().device();
    let model = load_hf_llama(&args.checkpoint, &device)
        .with_context(|| format!("loading checkpoint {}", args.checkpoint.display()))?;
    let embeds: Array2<f32> = read_npy(&args.embeds).with_context(|| {
        format!(
            "{}: expected a float32 [seq, hidden] .npy",
            args.embeds.display()
        )
    })?;
    let (seq, width) = embeds.dim();
    let cfg = model.config();
    if width != cfg.hidden {
        bail!(
            "{}: shape [{seq}, {width}]: hidden size {width} ≠ the checkpoint's hidden_size {}",
            args.embeds.display(),
            cfg.hidden
        );
    }
    if seq == 0 || seq > cfg.max_positions {
        bail!(
            "{}: sequence length {seq} outside 1..={} (max_position_embeddings)",
            args.embeds.display(),
            cfg.max_positions
        );
    }
    if let Some(v) = embeds.iter().find(|v| !v.is_finite()) {
        bail!("{}: value {v} is not finite", args.embeds.display());
    }
    let values: Vec<f32> = embeds.iter().copied().collect();
    let input =
        Tensor::<2>::from_data(TensorData::new(values, [seq, width]), &device).unsqueeze::<3>();
    let out = model.forward_plain(input, usize::MAX);
    let out: Vec<f32> = out
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("reading the output: {e:?}"))?;
    let out = Array2::from_shape_vec((seq, width), out)?;
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let mut npy = Vec::new();
    out.write_npy(&mut npy)
        .with_context(|| format!("encoding {}", args.out.display()))?;
    write_file(&args.out, &npy)?;
    println!(
        "wrote {}: final-norm hidden states [{seq}, {width}] of {} ({} layers, {} heads, {} kv heads)",
        args.out.display(),
        args.checkpoint.display(),
        cfg.layers,
        cfg.heads,
        cfg.kv_heads
    );
    Ok(())
}
