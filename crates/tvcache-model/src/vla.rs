//! The VLA around the backbone, shaped like OpenVLA-OFT but small.
//!
//! Sequence: `[BOS] [visual: one 14×14×3 patch per token, every camera] [prompt words]
//! [proprio] [action queries]`. Visual tokens are a linear patch embedding of raw pixels plus a
//! learned position per grid cell (one grid per camera); prompt words are embedded from the
//! word vocabulary; the action queries are learned vectors decoded in parallel — they attend to
//! everything and to each other — and a linear head turns each into one step of the action
//! chunk (OFT instead spends one query per action dimension; one per step keeps the sequence
//! short, see `docs/method.md`).

use burn::module::{Module, Param};
use burn::nn::{Embedding, Linear};
use burn::tensor::{Device, Tensor, TensorData};
use tvcache_types::{Frame, Plan, TokenLayout, VisualGrid};

use crate::ModelError;
use crate::config::LlamaConfig;
use crate::flops::FlopCount;
use crate::init::Init;
use crate::llama::Llama;
use crate::planned::{KvCache, PlannedOutput, Probe, host};
use crate::tokenizer::Tokenizer;
use crate::vla_config::VlaConfig;

/// The VLA policy.
#[derive(Module, Debug)]
pub struct Vla {
    /// LLaMA backbone.
    pub backbone: Llama,
    /// `[patch²·3, d]` raw-patch embedding.
    pub patch_embed: Linear,
    /// `[L_v, d]` learned position of every grid cell of every camera.
    pub visual_pos: Param<Tensor<2>>,
    /// Prompt-word embedding.
    pub word_embed: Embedding,
    /// `[1, d]` BOS vector.
    pub bos: Param<Tensor<2>>,
    /// Proprio projection, if the policy takes proprio.
    pub proprio_proj: Option<Linear>,
    /// `[chunk, d]` learned action queries.
    pub action_queries: Param<Tensor<2>>,
    /// `[d, A]` action head.
    pub action_head: Linear,
    /// `[d, S]` training-only auxiliary head: the privileged state `S` from the mean of the
    /// visual tokens' final hidden states (`VlaConfig::aux_dim`; never run by [`Vla::step`]).
    pub aux_head: Option<Linear>,
    #[module(skip)]
    pub(crate) config: VlaConfig,
    #[module(skip)]
    pub(crate) tokenizer: Tokenizer,
}

/// One control step's observation.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// One frame per camera, each the grid's `image_size()`.
    pub frames: &'a [Frame<'a>],
    /// Prompt ids (from [`Vla::encode`]).
    pub prompt: &'a [usize],
    /// Proprio values (`proprio_dim` of them), if the policy takes proprio.
    pub proprio: Option<&'a [f32]>,
}

/// What one step returns.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// Predicted chunk `[chunk][A]` in robot units (normalised when the model has no bounds).
    pub actions: Vec<Vec<f32>>,
    /// FLOPs executed, including the patch embedding and head.
    pub flops: FlopCount,
    /// The planned pass's report.
    pub planned: PlannedOutput,
}

impl Vla {
    /// A randomly initialised policy (deterministic in `seed`).
    pub fn random(
        backbone: LlamaConfig,
        config: VlaConfig,
        tokenizer: Tokenizer,
        seed: u64,
        device: &Device,
    ) -> Self {
        let mut init = Init::new(seed);
        let d = backbone.hidden;
        let llama = Llama::random(backbone, &mut init, device);
        let emb_std = 1.0;
        Vla {
            backbone: llama,
            patch_embed: init.linear(config.grid.patch_values(), d, true, device),
            visual_pos: Param::from_tensor(init.matrix(config.grid.num_tokens(), d, 0.5, device)),
            word_embed: Embedding {
                weight: Param::from_tensor(init.matrix(tokenizer.len(), d, emb_std, device)),
            },
            bos: Param::from_tensor(init.matrix(1, d, emb_std, device)),
            proprio_proj: (config.proprio_dim > 0)
                .then(|| init.linear(config.proprio_dim, d, true, device)),
            action_queries: Param::from_tensor(init.matrix(config.chunk, d, emb_std, device)),
            action_head: init.linear(d, config.action_dim, true, device),
            // Drawn last, so a policy without it gets the same weights as before it existed.
            aux_head: (config.aux_dim > 0).then(|| init.linear(d, config.aux_dim, true, device)),
            config,
            tokenizer,
        }
    }

    /// The device the weights live on.
    pub fn device(&self) -> Device {
        self.bos.val().device()
    }

    /// The wrapper configuration.
    pub fn config(&self) -> &VlaConfig {
        &self.config
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tokenizer
    }

    /// Prompt ids for an instruction.
    pub fn encode(&self, instruction: &str) -> Vec<usize> {
        self.tokenizer.encode_instruction(instruction)
    }

    /// The token layout of a step whose prompt has `text` ids.
    pub fn layout(&self, text: usize) -> TokenLayout {
        TokenLayout {
            bos: 1,
            visual: self.config.grid.num_tokens(),
            text,
            proprio: usize::from(self.proprio_proj.is_some()),
            action: self.config.chunk,
        }
    }

    /// The `[L, d]` input embeddings of a step, and the FLOPs they took: [`Vla::embed_batch`]
    /// on a batch of one, so inference and training embed identically.
    pub fn embed(&self, obs: &Observation<'_>) -> Result<(Tensor<2>, u64), ModelError> {
        let device = self.bos.val().device();
        let grid = self.config.grid;
        let patches = patchify(obs.frames, &grid)?;
        let n = grid.num_tokens();
        let pv = grid.patch_values();
        let d = self.backbone.config().hidden;
        let patches = Tensor::<3>::from_data(TensorData::new(patches, [1, n, pv]), &device);
        let mut flops = crate::flops::matmul_flops(1, n, pv, d);
        let ids = self.prompt_tensor(obs.prompt, 1, &device)?;
        let proprio = match (&self.proprio_proj, obs.proprio) {
            (Some(_), Some(p)) if p.len() == self.config.proprio_dim => {
                flops += crate::flops::matmul_flops(1, 1, self.config.proprio_dim, d);
                Some(Tensor::<3>::from_data(
                    TensorData::new(self.normalize_proprio(p), [1, 1, p.len()]),
                    &device,
                ))
            }
            (None, None) => None,
            (Some(_), given) => {
                return Err(ModelError::Shape {
                    what: "proprio",
                    got: format!("{:?} values", given.map(<[f32]>::len)),
                    expected: format!("{} values", self.config.proprio_dim),
                });
            }
            (None, Some(p)) => {
                return Err(ModelError::Shape {
                    what: "proprio",
                    got: format!("{} values", p.len()),
                    expected: "none (the model takes no proprio)".into(),
                });
            }
        };
        let embeds = self.embed_batch(patches, ids, proprio)?;
        Ok((embeds.squeeze_dim(0), flops))
    }

    /// Prompt ids as a `[batch, n]` tensor, every id checked against the vocabulary; `ids` holds
    /// `batch` prompts of equal length back to back.
    pub fn prompt_tensor(
        &self,
        ids: &[usize],
        batch: usize,
        device: &Device,
    ) -> Result<Tensor<2, burn::tensor::Int>, ModelError> {
        let vocab = self.tokenizer.len();
        if let Some(&bad) = ids.iter().find(|&&id| id >= vocab) {
            return Err(ModelError::Shape {
                what: "prompt",
                got: format!("id {bad}"),
                expected: format!("ids below {vocab}"),
            });
        }
        if batch == 0 || !ids.len().is_multiple_of(batch) {
            return Err(ModelError::Shape {
                what: "prompt",
                got: format!("{} ids", ids.len()),
                expected: format!("a multiple of the batch size {batch}"),
            });
        }
        let data: Vec<i64> = ids.iter().map(|&i| i as i64).collect();
        Ok(Tensor::from_data(
            TensorData::new(data, [batch, ids.len() / batch]),
            device,
        ))
    }

    /// The input embeddings of a batch of steps that share one prompt length:
    /// `[BOS] [patch_embed(patches) + visual_pos] [word_embed(prompt)] [proprio_proj(proprio)]
    /// [action queries]`, each action query plus `proprio_proj(proprio)` when the policy has
    /// `proprio_to_queries` (`docs/method.md`, "Proprio to the action queries").
    ///
    /// # Shapes
    /// - patches: `[B, L_v, patch²·3]` (from [`patchify`]); prompt: `[B, T]`;
    ///   proprio: `[B, 1, P]` when the model takes proprio
    /// - returns `[B, L, d]`
    pub fn embed_batch(
        &self,
        patches: Tensor<3>,
        prompt: Tensor<2, burn::tensor::Int>,
        proprio: Option<Tensor<3>>,
    ) -> Result<Tensor<3>, ModelError> {
        let [b, n, pv] = patches.dims();
        let d = self.backbone.config().hidden;
        let expect = [
            b,
            self.config.grid.num_tokens(),
            self.config.grid.patch_values(),
        ];
        if [b, n, pv] != expect || prompt.dims()[0] != b {
            return Err(ModelError::Shape {
                what: "batch",
                got: format!("patches {:?}, prompt {:?}", [b, n, pv], prompt.dims()),
                expected: format!("patches {expect:?} and a prompt of {b} rows"),
            });
        }
        // [B, L_v, pv] · [pv, d] + [1, L_v, d]
        let visual = self.patch_embed.forward(patches) + self.visual_pos.val().reshape([1, n, d]);
        // [B, T] → [B, T, d]
        let words = self.word_embed.forward(prompt);
        let mut parts = vec![
            self.bos.val().reshape([1, 1, d]).repeat_dim(0, b),
            visual,
            words,
        ];
        let mut to_queries = None;
        match (&self.proprio_proj, proprio) {
            (Some(proj), Some(p)) if p.dims() == [b, 1, self.config.proprio_dim] => {
                let embedded = proj.forward(p);
                if self.config.proprio_to_queries {
                    to_queries = Some(embedded.clone());
                }
                parts.push(embedded);
            }
            (None, None) => {}
            (_, given) => {
                return Err(ModelError::Shape {
                    what: "proprio",
                    got: format!("{:?}", given.map(|p| p.dims())),
                    expected: format!("[{b}, 1, {}]", self.config.proprio_dim),
                });
            }
        }
        let chunk = self.config.chunk;
        let queries = self
            .action_queries
            .val()
            .reshape([1, chunk, d])
            .repeat_dim(0, b);
        // [B, chunk, d] + [B, 1, d], broadcast over the chunk.
        parts.push(match to_queries {
            Some(embedded) => queries + embedded,
            None => queries,
        });
        Ok(Tensor::cat(parts, 1))
    }

    /// Normalised action chunks of a batch with every token computed: the plain backbone
    /// forward, the action queries' rows through the head. Training uses this; it equals
    /// [`Vla::step`] with nothing reused (a test holds them together).
    ///
    /// # Shapes
    /// - embeds: `[B, L, d]` (from [`Vla::embed_batch`]) → `[B, chunk, A]`
    pub fn predict_batch(&self, embeds: Tensor<3>) -> Tensor<3> {
        self.predict_batch_aux(embeds).0
    }

    /// [`Vla::predict_batch`] and, with an auxiliary head, its prediction of the normalised
    /// privileged state from the mean of the visual tokens' final hidden states. Under the
    /// causal mask the visual rows see only BOS and the image, so that prediction can come
    /// from the pixels alone.
    ///
    /// # Shapes
    /// - embeds: `[B, L, d]` → `[B, chunk, A]` and `[B, 1, S]`
    pub fn predict_batch_aux(&self, embeds: Tensor<3>) -> (Tensor<3>, Option<Tensor<3>>) {
        let [_, len, _] = embeds.dims();
        let chunk = self.config.chunk;
        let hidden = self.backbone.forward_plain(embeds, len - chunk);
        let aux = self.aux_head.as_ref().map(|head| {
            let n = self.config.grid.num_tokens();
            // [B, L, d] → [B, L_v, d] → [B, 1, d] → [B, 1, S]
            head.forward(hidden.clone().narrow(1, 1, n).mean_dim(1))
        });
        // [B, L, d] → [B, chunk, d] → [B, chunk, A]
        let actions = self
            .action_head
            .forward(hidden.narrow(1, len - chunk, chunk));
        (actions, aux)
    }

    /// The auxiliary head's prediction of one step's privileged state, in the state's own units
    /// (the head's normalisation undone, [`Vla::unnormalize_aux`]), from the training forward
    /// with every token computed ([`Vla::predict_batch_aux`] on a batch of one); `None` for a
    /// policy without the head. Inference never runs it; `tvcache eval` reads it to see whether
    /// the visual tokens locate what the head was trained to find.
    pub fn predict_aux(&self, obs: &Observation<'_>) -> Result<Option<Vec<f32>>, ModelError> {
        if self.aux_head.is_none() {
            return Ok(None);
        }
        let (embeds, _) = self.embed(obs)?;
        let (_, aux) = self.predict_batch_aux(embeds.unsqueeze_dim(0));
        Ok(aux.map(|aux| self.unnormalize_aux(&crate::llama::host_f32(aux))))
    }

    /// One control step under `plan`: the embedding, the planned forward (the probe may drop
    /// tokens before the first layer and after any layer, [`Probe`]) and the action head.
    pub fn step(
        &self,
        obs: &Observation<'_>,
        plan: &mut Plan,
        cache: &mut KvCache,
        probe: &mut dyn Probe,
    ) -> Result<StepOutput, ModelError> {
        let layout = self.layout(obs.prompt.len());
        let (embeds, embed_flops) = self.embed(obs)?;
        let planned = self
            .backbone
            .forward_planned(embeds, &layout, plan, cache, probe)?;
        // The action queries are the last rows: they are always computed.
        let chunk = self.config.chunk;
        let rows = planned.hidden.dims()[0];
        let queries = planned.hidden.clone().narrow(0, rows - chunk, chunk);
        let d = self.backbone.config().hidden;
        let raw = self.action_head.forward(queries);
        let mut flops = planned.flops.clone();
        flops.outside +=
            embed_flops + crate::flops::matmul_flops(1, chunk, d, self.config.action_dim);
        let values = host(raw, "actions")?;
        let a = self.config.action_dim;
        let actions = values.chunks(a).map(|row| self.unnormalize(row)).collect();
        Ok(StepOutput {
            actions,
            flops,
            planned,
        })
    }

    /// Maps a normalised action in `[-1, 1]` to robot units with the stored bounds.
    pub fn unnormalize(&self, row: &[f32]) -> Vec<f32> {
        match &self.config.action_bounds {
            None => row.to_vec(),
            Some((lo, hi)) => unnormalize_row(row, lo, hi),
        }
    }

    /// Maps an action in robot units into `[-1, 1]` with the stored bounds, clamped (the
    /// inverse of [`Vla::unnormalize`] inside the bounds); a dimension whose bounds coincide
    /// maps to 0.
    pub fn normalize(&self, row: &[f32]) -> Vec<f32> {
        match &self.config.action_bounds {
            None => row.to_vec(),
            Some((lo, hi)) => normalize_row(row, lo, hi),
        }
    }

    /// Maps a proprio row into `[-1, 1]` with the stored proprio bounds, clamped, as
    /// [`Vla::normalize`] maps actions (OpenVLA-OFT normalises proprio with its dataset bounds
    /// too); a dimension whose bounds coincide maps to 0. Without bounds the row is returned as
    /// given.
    pub fn normalize_proprio(&self, row: &[f32]) -> Vec<f32> {
        match &self.config.proprio_bounds {
            None => row.to_vec(),
            Some((lo, hi)) => normalize_row(row, lo, hi),
        }
    }

    /// Maps a normalised privileged-state row back to the state's units with the auxiliary
    /// head's bounds, as [`Vla::unnormalize`] maps actions.
    pub fn unnormalize_aux(&self, row: &[f32]) -> Vec<f32> {
        match &self.config.aux_bounds {
            None => row.to_vec(),
            Some((lo, hi)) => unnormalize_row(row, lo, hi),
        }
    }

    /// Maps a privileged-state row into `[-1, 1]` with the auxiliary head's bounds, clamped,
    /// as [`Vla::normalize`] maps actions.
    pub fn normalize_aux(&self, row: &[f32]) -> Vec<f32> {
        match &self.config.aux_bounds {
            None => row.to_vec(),
            Some((lo, hi)) => normalize_row(row, lo, hi),
        }
    }
}

/// `l + (x + 1)·(h − l)/2` per value: `[-1, 1]` back to the bounds.
fn unnormalize_row(row: &[f32], lo: &[f32], hi: &[f32]) -> Vec<f32> {
    row.iter()
        .zip(lo.iter().zip(hi))
        .map(|(&x, (&l, &h))| l + (x + 1.0) * 0.5 * (h - l))
        .collect()
}

/// `2·(x − l)/(h − l) − 1` per value, clamped to `[-1, 1]`; 0 where `h = l`.
fn normalize_row(row: &[f32], lo: &[f32], hi: &[f32]) -> Vec<f32> {
    row.iter()
        .zip(lo.iter().zip(hi))
        .map(|(&x, (&l, &h))| {
            if h > l {
                (2.0 * (x - l) / (h - l) - 1.0).clamp(-1.0, 1.0)
            } else {
                0.0
            }
        })
        .collect()
}

/// Cuts every camera's frame into the grid's patches, flattened `(y, x, channel)` within a
/// patch and scaled to `[-1, 1]`; tokens in camera order, row-major.
///
/// # Shapes
/// - returns `L_v · patch²·3` values, token-major
pub fn patchify(frames: &[Frame<'_>], grid: &VisualGrid) -> Result<Vec<f32>, ModelError> {
    if frames.len() != grid.cameras() {
        return Err(ModelError::Shape {
            what: "frames",
            got: format!("{} cameras", frames.len()),
            expected: format!("{} cameras", grid.cameras()),
        });
    }
    let (h, w) = grid.image_size();
    let p = grid.patch();
    let mut out = Vec::with_capacity(grid.num_tokens() * grid.patch_values());
    for frame in frames {
        if (frame.height(), frame.width()) != (h, w) {
            return Err(ModelError::Shape {
                what: "frame",
                got: format!("{}×{} pixels", frame.height(), frame.width()),
                expected: format!("{h}×{w} pixels"),
            });
        }
        for gy in 0..grid.rows() {
            for gx in 0..grid.cols() {
                for y in 0..p {
                    let row = frame.row(gy * p + y);
                    out.extend(
                        row[gx * p * 3..(gx + 1) * p * 3]
                            .iter()
                            .map(|&v| v as f32 / 127.5 - 1.0),
                    );
                }
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_map_both_ways_by_hand() {
        let (lo, hi) = ([0.0f32, -2.0], [10.0f32, 2.0]);
        assert_eq!(unnormalize_row(&[-1.0, 0.5], &lo, &hi), vec![0.0, 1.0]);
        assert_eq!(unnormalize_row(&[1.0, -0.5], &lo, &hi), vec![10.0, -1.0]);
        assert_eq!(normalize_row(&[5.0, 1.0], &lo, &hi), vec![0.0, 0.5]);
        // Outside the bounds normalising clamps; unnormalising does not.
        assert_eq!(normalize_row(&[20.0, -9.0], &lo, &hi), vec![1.0, -1.0]);
        assert_eq!(unnormalize_row(&[3.0, 0.0], &lo, &hi), vec![20.0, 0.0]);
    }

    #[test]
    fn patchify_by_hand() {
        // One 2×4 frame, 2-pixel patches: a 1×2 grid; pixel value = 10·y + x on every channel.
        let grid = VisualGrid::new(1, 2, 2, 1).unwrap();
        let frame: Vec<u8> = (0..2)
            .flat_map(|y| (0..4).flat_map(move |x| [10 * y + x; 3]))
            .collect();
        let p = patchify(&[Frame::new(2, 4, &frame).unwrap()], &grid).unwrap();
        let raw: Vec<u8> = p
            .iter()
            .map(|v| ((v + 1.0) * 127.5).round() as u8)
            .collect();
        // Patch 0 holds x ∈ {0, 1}, patch 1 holds x ∈ {2, 3}, row by row.
        let expect = |xs: [u8; 2]| -> Vec<u8> {
            [0u8, 10]
                .iter()
                .flat_map(|&y| xs.iter().flat_map(move |&x| [y + x; 3]))
                .collect()
        };
        assert_eq!(raw[..12], expect([0, 1])[..]);
        assert_eq!(raw[12..], expect([2, 3])[..]);
        assert!(patchify(&[Frame::new(4, 2, &frame).unwrap()], &grid).is_err());
        assert!(patchify(&[], &grid).is_err());
    }
}
