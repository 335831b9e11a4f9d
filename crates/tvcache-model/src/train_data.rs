//! The training data pipeline of [`crate::Trainer`]: recorded episodes decoded once into memory,
//! the normalisation bounds, the per-epoch sample order and the host batches.
//!
//! A sample is a frame with one of its episode's instructions: the recorded one, or a paraphrase
//! of its task given to [`TrainingData::load`] (every frame is a sample once per instruction).
//! Samples are grouped by prompt length, since a batch's prompts must be equally long; the
//! order of an epoch is a pure function of the seed and the epoch, so a resumed run sees the
//! same batches as a straight one.

use std::collections::BTreeMap;

use tvcache_episodes::Dataset;
use tvcache_types::Frame;

use crate::ModelError;
use crate::init::Init;
use crate::train::Batch;
use crate::vla::{Vla, patchify};

/// One sample: an episode (its index in the dataset), a frame and an instruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    /// Episode index.
    pub episode: usize,
    /// Frame index.
    pub frame: usize,
    /// Which of the episode's instructions: 0 the recorded one, `k` its task's `k`-th
    /// paraphrase that differs from it.
    pub instruction: usize,
}

/// The training data in memory: decoded frames, prompts, proprio and normalised target chunks,
/// and the samples grouped by prompt length.
#[derive(Debug)]
pub struct TrainingData {
    /// Per episode and frame, every camera's RGB8 frame back to back.
    frames: Vec<Vec<Vec<u8>>>,
    /// Per episode, the prompt of each of its instructions.
    prompts: Vec<Vec<Vec<usize>>>,
    proprio: Vec<Option<Vec<Vec<f32>>>>,
    /// Per episode, its privileged state rows, if recorded.
    privileged: Vec<Option<Vec<Vec<f32>>>>,
    /// Per episode and frame, the normalised chunk `[chunk · A]`.
    targets: Vec<Vec<Vec<f32>>>,
    groups: Vec<Vec<Sample>>,
}

impl TrainingData {
    /// Decodes every frame of `ds` and builds every sample's target chunk for `model` at
    /// `control_hz`: step `k` of the chunk at frame `t` is the expert's action at frame
    /// `t + k·fps/control_hz` (the last frame's past the end), normalised with the model's
    /// bounds. Each episode's instructions are its recorded one and the `paraphrases` of its
    /// task that differ from it. `on_frame` runs after every decoded frame.
    pub fn load(
        ds: &Dataset,
        model: &Vla,
        control_hz: f64,
        paraphrases: &BTreeMap<String, Vec<String>>,
        mut on_frame: impl FnMut(),
    ) -> Result<Self, ModelError> {
        let chunk = model.config().chunk;
        let cameras = model.config().grid.cameras();
        let mut data = TrainingData {
            frames: Vec::new(),
            prompts: Vec::new(),
            proprio: Vec::new(),
            privileged: Vec::new(),
            targets: Vec::new(),
            groups: Vec::new(),
        };
        let mut by_len: BTreeMap<usize, Vec<Sample>> = BTreeMap::new();
        for (e, ep) in ds.episodes.iter().enumerate() {
            let ratio = ep.fps / control_hz;
            let stride = ratio.round() as usize;
            if stride == 0 || (ratio - stride as f64).abs() > 1e-6 {
                return Err(ModelError::FrameRate {
                    file: ep.dir.join("episode.json"),
                    fps: ep.fps,
                    control_hz,
                });
            }
            let mut frames = Vec::with_capacity(ep.len());
            for t in 0..ep.len() {
                let mut cams = Vec::with_capacity(cameras);
                for c in 0..cameras {
                    cams.push(ep.load_frame(t, c)?);
                }
                frames.push(cams.concat());
                on_frame();
            }
            let last = ep.len() - 1;
            let targets = (0..ep.len())
                .map(|t| {
                    (0..chunk)
                        .flat_map(|k| model.normalize(&ep.actions[(t + k * stride).min(last)]))
                        .collect()
                })
                .collect();
            let mut instructions = vec![ep.instruction.as_str()];
            for p in paraphrases.get(&ep.task).into_iter().flatten() {
                if !instructions.contains(&p.as_str()) {
                    instructions.push(p);
                }
            }
            let prompts: Vec<Vec<usize>> = instructions.iter().map(|i| model.encode(i)).collect();
            for (instruction, prompt) in prompts.iter().enumerate() {
                by_len
                    .entry(prompt.len())
                    .or_default()
                    .extend((0..ep.len()).map(|frame| Sample {
                        episode: e,
                        frame,
                        instruction,
                    }));
            }
            data.frames.push(frames);
            data.prompts.push(prompts);
            data.proprio.push(ep.proprio.clone());
            data.privileged.push(ep.privileged.clone());
            data.targets.push(targets);
        }
        data.groups = by_len.into_values().collect();
        Ok(data)
    }

    /// The samples, grouped by prompt length (shortest first).
    pub fn groups(&self) -> &[Vec<Sample>] {
        &self.groups
    }

    /// Every sample.
    pub fn samples(&self) -> usize {
        self.groups.iter().map(Vec::len).sum()
    }

    /// Full batches of `batch_size` per epoch (a group's remainder is left out).
    pub fn batches_per_epoch(&self, batch_size: usize) -> usize {
        self.groups
            .iter()
            .map(|g| g.len() / batch_size.max(1))
            .sum()
    }

    /// The batches of `epoch`: every group shuffled and cut into full batches, the batches of
    /// all groups shuffled together (Fisher–Yates from a generator seeded by `seed` and the
    /// epoch).
    pub fn epoch_batches(&self, batch_size: usize, seed: u64, epoch: usize) -> Vec<Vec<Sample>> {
        let mut rng = Init::new(seed.wrapping_mul(1_000_003).wrapping_add(epoch as u64));
        let mut batches = Vec::new();
        for group in &self.groups {
            let mut g = group.clone();
            shuffle(&mut g, &mut rng);
            batches.extend(g.chunks_exact(batch_size.max(1)).map(<[Sample]>::to_vec));
        }
        shuffle(&mut batches, &mut rng);
        batches
    }

    /// The host batch of `samples` for `model`.
    pub fn batch(&self, samples: &[Sample], model: &Vla) -> Result<Batch, ModelError> {
        let grid = model.config().grid;
        let (h, w) = grid.image_size();
        let mut batch = Batch {
            size: samples.len(),
            patches: Vec::with_capacity(samples.len() * grid.num_tokens() * grid.patch_values()),
            prompts: Vec::new(),
            proprio: (model.config().proprio_dim > 0).then(Vec::new),
            targets: Vec::new(),
            aux: (model.config().aux_dim > 0).then(Vec::new),
        };
        for s in samples {
            let frame = &self.frames[s.episode][s.frame];
            let cams = frame
                .chunks(h * w * 3)
                .map(|c| Frame::new(h, w, c))
                .collect::<Result<Vec<_>, _>>()?;
            batch.patches.extend(patchify(&cams, &grid)?);
            batch
                .prompts
                .extend(&self.prompts[s.episode][s.instruction]);
            type Normalize = fn(&Vla, &[f32]) -> Vec<f32>;
            let optional: [(_, _, _, Normalize); 2] = [
                (
                    batch.proprio.as_mut(),
                    &self.proprio,
                    "proprio",
                    Vla::normalize_proprio,
                ),
                (
                    batch.aux.as_mut(),
                    &self.privileged,
                    "privileged",
                    Vla::normalize_aux,
                ),
            ];
            for (out, episodes, what, normalize) in optional {
                let Some(out) = out else { continue };
                let Some(rows) = &episodes[s.episode] else {
                    return Err(ModelError::Shape {
                        what,
                        got: format!("none in episode {}", s.episode),
                        expected: "a row per frame".to_owned(),
                    });
                };
                out.extend(normalize(model, &rows[s.frame]));
            }
            batch.targets.extend(&self.targets[s.episode][s.frame]);
        }
        Ok(batch)
    }
}

/// Each action dimension's 1st and 99th percentile over every action of `ds` (OpenVLA's
/// "BOUNDS_Q99" normalisation).
pub fn q99_bounds(ds: &Dataset) -> (Vec<f32>, Vec<f32>) {
    let a = ds.episodes.first().map_or(0, |e| e.action_dim());
    let mut low = Vec::with_capacity(a);
    let mut high = Vec::with_capacity(a);
    for d in 0..a {
        let v: Vec<f64> = ds
            .episodes
            .iter()
            .flat_map(|e| e.actions.iter().map(move |r| f64::from(r[d])))
            .collect();
        low.push(tvcache_types::stats::quantile(&v, 0.01).unwrap_or(-1.0) as f32);
        high.push(tvcache_types::stats::quantile(&v, 0.99).unwrap_or(1.0) as f32);
    }
    (low, high)
}

/// Each proprio dimension's 1st and 99th percentile over every frame of `ds` (the same
/// "BOUNDS_Q99" rule, which OpenVLA-OFT also applies to proprio); `None` when no episode has
/// proprio. Episodes whose rows are not `width` values long are an error naming the episode.
pub fn q99_proprio_bounds(
    ds: &Dataset,
    width: usize,
) -> Result<Option<crate::vla_config::Bounds>, ModelError> {
    q99_row_bounds(ds, width, "proprio", |e| e.proprio.as_deref())
}

/// [`q99_proprio_bounds`] of the episodes' privileged state (the auxiliary head's target);
/// `None` for `width` 0 (no auxiliary head), whatever the episodes hold.
pub fn q99_privileged_bounds(
    ds: &Dataset,
    width: usize,
) -> Result<Option<crate::vla_config::Bounds>, ModelError> {
    if width == 0 {
        return Ok(None);
    }
    q99_row_bounds(ds, width, "privileged", |e| e.privileged.as_deref())
}

/// Each column's 1st and 99th percentile over the `rows` of every episode of `ds`.
fn q99_row_bounds(
    ds: &Dataset,
    width: usize,
    what: &'static str,
    rows: impl Fn(&tvcache_episodes::Episode) -> Option<&[Vec<f32>]>,
) -> Result<Option<crate::vla_config::Bounds>, ModelError> {
    let mut columns: Vec<Vec<f64>> = vec![Vec::new(); width];
    for ep in &ds.episodes {
        for row in rows(ep).into_iter().flatten() {
            if row.len() != width {
                return Err(ModelError::Shape {
                    what,
                    got: format!("{} values in {}", row.len(), ep.dir.display()),
                    expected: format!("{width} values, as in the first episode"),
                });
            }
            for (c, &v) in columns.iter_mut().zip(row) {
                c.push(f64::from(v));
            }
        }
    }
    if width == 0 || columns[0].is_empty() {
        return Ok(None);
    }
    let q = |c: &[f64], p: f64| tvcache_types::stats::quantile(c, p).unwrap_or(0.0) as f32;
    Ok(Some((
        columns.iter().map(|c| q(c, 0.01)).collect(),
        columns.iter().map(|c| q(c, 0.99)).collect(),
    )))
}

/// Fisher–Yates with `rng`.
fn shuffle<T>(v: &mut [T], rng: &mut Init) {
    for i in (1..v.len()).rev() {
        let j = ((rng.uniform() * (i + 1) as f64) as usize).min(i);
        v.swap(i, j);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(groups: &[usize]) -> TrainingData {
        let mut episode = 0;
        TrainingData {
            frames: Vec::new(),
            prompts: Vec::new(),
            proprio: Vec::new(),
            privileged: Vec::new(),
            targets: Vec::new(),
            groups: groups
                .iter()
                .map(|&n| {
                    episode += 1;
                    (0..n)
                        .map(|frame| Sample {
                            episode,
                            frame,
                            instruction: 0,
                        })
                        .collect()
                })
                .collect(),
        }
    }

    #[test]
    fn epochs_are_full_batches_of_one_group_in_a_seeded_order() {
        let d = data(&[5, 7]);
        assert_eq!(d.samples(), 12);
        // ⌊5/2⌋ + ⌊7/2⌋ = 5 batches of 2.
        assert_eq!(d.batches_per_epoch(2), 5);
        let e0 = d.epoch_batches(2, 3, 0);
        assert_eq!(e0.len(), 5);
        assert!(
            e0.iter()
                .all(|b| b.len() == 2 && b[0].episode == b[1].episode)
        );
        assert_eq!(
            e0,
            d.epoch_batches(2, 3, 0),
            "a pure function of seed and epoch"
        );
        assert_ne!(e0, d.epoch_batches(2, 3, 1), "another epoch, another order");
        let mut seen: Vec<Sample> = e0.concat();
        seen.sort_by_key(|s| (s.episode, s.frame));
        seen.dedup();
        assert_eq!(seen.len(), 10, "no sample twice in an epoch");
    }
}
