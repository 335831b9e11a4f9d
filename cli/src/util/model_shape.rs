//! The size of a policy (the flags `init-model` and `train` share) and a random policy of that
//! size for a dataset.

use anyhow::{Result, bail};
use clap::Args;
use tvcache_episodes::Dataset;
use tvcache_model::{
    HfLlamaConfig, LlamaConfig, Tokenizer, Vla, VlaConfig, q99_privileged_bounds,
    q99_proprio_bounds,
};
use tvcache_types::VisualGrid;

/// The size of a policy; its inputs and outputs come from the episodes.
#[derive(Debug, Clone, Args, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct ModelShape {
    /// Decoder layers (K = 4 reuse layers with d_min = 2 need at least 7).
    #[arg(long, default_value_t = 8)]
    pub layers: usize,
    /// Model width d.
    #[arg(long, default_value_t = 128)]
    pub hidden: usize,
    /// Attention heads.
    #[arg(long, default_value_t = 8)]
    pub heads: usize,
    /// Key/value heads (grouped-query attention when below --heads).
    #[arg(long, default_value_t = 8)]
    pub kv_heads: usize,
    /// MLP width m (LLaMA-2-7B's ratio m/d = 11008/4096 ≈ 2.69 by default).
    #[arg(long)]
    pub intermediate: Option<usize>,
    /// Patch side in pixels (14, OpenVLA's).
    #[arg(long, default_value_t = 14)]
    pub patch: usize,
    /// Action chunk length (OpenVLA-OFT predicts 8 steps).
    #[arg(long, default_value_t = 8)]
    pub chunk: usize,
    /// The gripper's action dimension, compared by sign in the proxies.
    #[arg(long)]
    pub gripper_dim: Option<usize>,
    /// The tokenizer learned from the episodes' instructions: `words` (one id per word seen,
    /// `<unk>` for others, the 8-layer `fixtures/model-small`'s) or `bpe` (subword pieces, so unseen words still
    /// map to pieces of them).
    #[arg(long, value_enum, default_value_t = TokenizerKind::Words)]
    #[serde(default)]
    pub tokenizer: TokenizerKind,
    /// The largest `bpe` vocabulary, `<unk>` and the characters included (our choice: a few
    /// tasks' instructions fill a few hundred pieces before every word is one piece).
    #[arg(long, default_value_t = DEFAULT_VOCAB)]
    #[serde(default = "default_vocab")]
    pub vocab_size: usize,
    /// Where the proprio embedding goes: `token-and-queries` (its own token, and added to every
    /// action query, so each query reads the robot's state directly) or `token` (its own token
    /// only, read through attention: the 8-layer `fixtures/model-small`'s). `docs/method.md`, "Proprio to the
    /// action queries", has the measurement behind the default.
    #[arg(long, value_enum, default_value_t = ProprioInput::TokenAndQueries)]
    #[serde(default)]
    pub proprio_input: ProprioInput,
}

/// Where a policy's proprio embedding goes.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum ProprioInput {
    /// Its own token only (what a run recorded before this option trained).
    #[default]
    Token,
    /// Its own token, and added to every action query.
    TokenAndQueries,
}

impl ProprioInput {
    /// The choice a policy's `vla.json` `proprio_to_queries` records.
    pub fn of(to_queries: bool) -> Self {
        if to_queries {
            ProprioInput::TokenAndQueries
        } else {
            ProprioInput::Token
        }
    }

    /// The flag value, as `--proprio-input` takes it.
    pub fn name(self) -> String {
        use clap::ValueEnum;
        self.to_possible_value()
            .map_or_else(String::new, |v| v.get_name().to_owned())
    }
}

/// The tokenizer kinds `tokenizer.json` holds.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum TokenizerKind {
    /// One id per word seen.
    #[default]
    Words,
    /// Byte-pair-encoding pieces.
    Bpe,
}

/// `--vocab-size`'s default.
const DEFAULT_VOCAB: usize = 512;

fn default_vocab() -> usize {
    DEFAULT_VOCAB
}

impl ModelShape {
    /// The MLP width m: `--intermediate`, else d · 11008/4096 rounded (LLaMA-2-7B's ratio).
    pub fn intermediate_size(&self) -> usize {
        self.intermediate
            .unwrap_or((self.hidden as f64 * 11008.0 / 4096.0).round() as usize)
    }
}

/// A randomly initialised policy of `shape` for the episodes of `ds`, on `device`, its
/// tokenizer learned from their instructions and the `extra` ones. The action bounds are
/// `bounds` when given, else each dimension's minimum and maximum over `ds`.
pub fn random_model<'a>(
    ds: &'a Dataset,
    shape: &ModelShape,
    bounds: Option<(Vec<f32>, Vec<f32>)>,
    extra: impl Iterator<Item = &'a str>,
    seed: u64,
    aux: bool,
    device: &tvcache_model::Device,
) -> Result<Vla> {
    let Some(first) = ds.episodes.first() else {
        bail!("{}: no episodes", ds.root.display());
    };
    let (h, w) = first.image_size;
    let cameras = first.cameras.len().max(1);
    let Some(grid) = VisualGrid::for_image(h, w, shape.patch, cameras) else {
        bail!(
            "--patch: {} does not divide the episodes' image_size [{h}, {w}]",
            shape.patch
        );
    };
    let a = first.action_dim();
    let p = first
        .proprio
        .as_ref()
        .and_then(|r| r.first())
        .map_or(0, Vec::len);
    let mut lo = vec![f32::INFINITY; a];
    let mut hi = vec![f32::NEG_INFINITY; a];
    for ep in &ds.episodes {
        if ep.image_size != (h, w) || ep.cameras.len().max(1) != cameras || ep.action_dim() != a {
            bail!(
                "{}: episodes differ in image_size, cameras or action width from {}",
                ep.dir.display(),
                first.dir.display()
            );
        }
        for row in &ep.actions {
            for d in 0..a {
                lo[d] = lo[d].min(row[d]);
                hi[d] = hi[d].max(row[d]);
            }
        }
    }
    // The auxiliary head's target: every episode's privileged state, of one width.
    let aux_dim = if aux {
        let Some(s) = first.privileged_dim() else {
            bail!(
                "{}: no `privileged` field; --aux-weight needs every episode's privileged state",
                first.dir.join("episode.json").display()
            );
        };
        if let Some(ep) = ds.episodes.iter().find(|e| e.privileged_dim() != Some(s)) {
            bail!(
                "{}: `privileged` {}, against rows of {s} in {}; --aux-weight needs one width in every episode",
                ep.dir.join("episode.json").display(),
                ep.privileged_dim()
                    .map_or("is absent".to_owned(), |w| format!("has rows of {w}")),
                first.dir.display()
            );
        }
        s
    } else {
        0
    };
    let hf = HfLlamaConfig {
        hidden_size: shape.hidden,
        intermediate_size: shape.intermediate_size(),
        num_hidden_layers: shape.layers,
        num_attention_heads: shape.heads,
        num_key_value_heads: Some(shape.kv_heads),
        head_dim: None,
        rms_norm_eps: 1e-5,
        rope_theta: Some(10_000.0),
        rope_parameters: None,
        rope_scaling: None,
        max_position_embeddings: 1024,
        hidden_act: "silu".into(),
        attention_bias: false,
        mlp_bias: false,
        vocab_size: None,
    };
    let backbone = LlamaConfig::from_hf(&hf, "command line")?;
    let config = VlaConfig {
        grid,
        action_dim: a,
        chunk: shape.chunk,
        proprio_dim: p,
        action_bounds: Some(bounds.unwrap_or((lo, hi))),
        gripper_dim: shape.gripper_dim,
        proprio_bounds: q99_proprio_bounds(ds, p)?,
        proprio_to_queries: p > 0 && shape.proprio_input == ProprioInput::TokenAndQueries,
        aux_dim,
        aux_bounds: q99_privileged_bounds(ds, aux_dim)?,
    };
    if shape.chunk == 0 {
        bail!("--chunk: 0 must be positive");
    }
    let instructions = ds
        .episodes
        .iter()
        .map(|e| e.instruction.as_str())
        .chain(extra);
    let tokenizer = match shape.tokenizer {
        TokenizerKind::Words => Tokenizer::from_instructions(instructions),
        TokenizerKind::Bpe => {
            if shape.vocab_size < 2 {
                bail!("--vocab-size: {} must be at least 2", shape.vocab_size);
            }
            Tokenizer::bpe_from_instructions(instructions, shape.vocab_size)
        }
    };
    Ok(Vla::random(backbone, config, tokenizer, seed, device))
}
