//! Behaviour cloning of the policy with burn's autodiff: a batch of host data in, one AdamW step
//! on the L1 loss of normalised action chunks out.
//!
//! The loss is OpenVLA-OFT's: the mean absolute error between the predicted and the expert's
//! action chunk, both normalised to `[-1, 1]` with the bounds stored in the model. The data pipeline
//! (episodes in memory, sample order, host batches) is [`crate::TrainingData`]; the trainer owns
//! no files beyond the optimizer state: the CLI logs and checkpoints.

use std::path::Path;

use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::vla::Vla;

/// Optimisation settings, saved with every checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimSettings {
    /// Peak learning rate after warm-up.
    pub lr: f64,
    /// Linear warm-up steps from 0 to `lr`.
    pub warmup: usize,
    /// Total optimizer steps; the cosine decay ends here.
    pub steps: usize,
    /// The learning rate at the last step, as a fraction of `lr`.
    pub final_lr_fraction: f64,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// Gradients are rescaled to at most this global L2 norm.
    pub grad_clip: f64,
    /// Weight of the auxiliary head's L1 loss beside the action loss (0: none; a model without
    /// the head ignores it).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub aux_weight: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// `lr(s) = lr·(s+1)/warmup` during warm-up, then cosine from `lr` down to
/// `final_lr_fraction·lr` at the last step (our schedule: the common warm-up + cosine of
/// transformer training).
pub fn learning_rate(step: usize, o: &OptimSettings) -> f64 {
    if step < o.warmup {
        return o.lr * (step + 1) as f64 / o.warmup as f64;
    }
    let span = o.steps.saturating_sub(o.warmup).max(1) as f64;
    let t = ((step - o.warmup) as f64 / span).min(1.0);
    let floor = o.final_lr_fraction * o.lr;
    floor + (o.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

/// One batch on the host. Every sample shares the prompt length (`prompts` holds `size` prompts
/// of `prompts.len() / size` ids back to back).
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Samples in the batch.
    pub size: usize,
    /// `[size, L_v, patch²·3]` patch values from [`crate::patchify`], flattened.
    pub patches: Vec<f32>,
    /// `[size, T]` prompt ids, flattened.
    pub prompts: Vec<usize>,
    /// `[size, P]` proprio values, flattened, when the model takes proprio.
    pub proprio: Option<Vec<f32>>,
    /// `[size, chunk, A]` expert actions, normalised with [`Vla::normalize`], flattened.
    pub targets: Vec<f32>,
    /// `[size, S]` privileged state, normalised with [`Vla::normalize_aux`], flattened, when
    /// the model has an auxiliary head.
    pub aux: Option<Vec<f32>>,
}

/// `L = mean |â − a|` over batch, chunk steps and action dimensions, on normalised actions
/// (OpenVLA-OFT's L1 regression loss).
///
/// # Shapes
/// - predicted, target: `[B, chunk, A]` → a one-element tensor
pub fn l1_loss(predicted: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
    (predicted - target).abs().mean()
}

/// The batch's loss on `device` (plain or autodiff): the L1 of the normalised action chunks,
/// plus `aux_weight` times the L1 of the auxiliary head's normalised privileged state where the
/// model has that head.
fn forward(
    model: &Vla,
    batch: &Batch,
    aux_weight: f64,
    device: &Device,
) -> Result<Tensor<1>, ModelError> {
    let grid = model.config().grid;
    let (n, pv) = (grid.num_tokens(), grid.patch_values());
    let (b, chunk, a) = (batch.size, model.config().chunk, model.config().action_dim);
    let sizes_ok = batch.patches.len() == b * n * pv && batch.targets.len() == b * chunk * a;
    if !sizes_ok {
        return Err(ModelError::Shape {
            what: "batch",
            got: format!(
                "{} patch values, {} targets",
                batch.patches.len(),
                batch.targets.len()
            ),
            expected: format!("{} patch values, {} targets", b * n * pv, b * chunk * a),
        });
    }
    let patches =
        Tensor::<3>::from_data(TensorData::new(batch.patches.clone(), [b, n, pv]), device);
    let prompt = model.prompt_tensor(&batch.prompts, b, device)?;
    let proprio = match &batch.proprio {
        Some(p) => {
            let width = p.len() / b.max(1);
            Some(Tensor::<3>::from_data(
                TensorData::new(p.clone(), [b, 1, width]),
                device,
            ))
        }
        None => None,
    };
    let embeds = model.embed_batch(patches, prompt, proprio)?;
    let (predicted, aux) = model.predict_batch_aux(embeds);
    let target = Tensor::<3>::from_data(
        TensorData::new(batch.targets.clone(), [b, chunk, a]),
        device,
    );
    let loss = l1_loss(predicted, target);
    match (aux, &batch.aux) {
        (Some(aux), Some(values)) if aux_weight > 0.0 => {
            let s = model.config().aux_dim;
            if values.len() != b * s {
                return Err(ModelError::Shape {
                    what: "batch",
                    got: format!("{} privileged values", values.len()),
                    expected: format!("{} privileged values", b * s),
                });
            }
            let target = Tensor::<3>::from_data(TensorData::new(values.clone(), [b, 1, s]), device);
            Ok(loss + l1_loss(aux, target).mul_scalar(aux_weight))
        }
        _ => Ok(loss),
    }
}

/// Gives every parameter the id of its position in the module's visiting order, so an
/// optimizer state saved at a checkpoint finds its parameters again in a model loaded from the
/// checkpoint's weights (loading otherwise draws fresh ids).
struct OrderedIds(u64);

impl ModuleMapper for OrderedIds {
    fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.id = ParamId::from(self.0);
        self.0 += 1;
        param
    }
}

/// The training state: the model on an autodiff device and AdamW's moments.
pub struct Trainer {
    model: Option<Vla>,
    optim: ModuleOptimizer,
    settings: OptimSettings,
    device: Device,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("settings", &self.settings)
            .finish_non_exhaustive()
    }
}

impl Trainer {
    /// The device training runs on: `base` with autodiff. Build or load the model on it.
    pub fn device(base: Device) -> Device {
        base.autodiff()
    }

    /// A trainer for `model`, which must live on [`Trainer::device`].
    pub fn new(model: Vla, settings: OptimSettings) -> Self {
        let device = model.bos.val().device();
        let model = model.map(&mut OrderedIds(0));
        let optim = AdamWConfig::new()
            .with_weight_decay(settings.weight_decay as f32)
            .with_grad_clipping(Some(burn::grad_clipping::GradientClippingConfig::Norm(
                settings.grad_clip as f32,
            )))
            .init();
        Trainer {
            model: Some(model),
            optim,
            settings,
            device,
        }
    }

    /// The model being trained.
    pub fn model(&self) -> &Vla {
        self.model
            .as_ref()
            .expect("the model is only taken out inside step")
    }

    /// The settings.
    pub fn settings(&self) -> &OptimSettings {
        &self.settings
    }

    /// One optimizer step at global step `step` (which sets the learning rate); returns the
    /// batch's loss before the update.
    pub fn step(&mut self, batch: &Batch, step: usize) -> Result<f32, ModelError> {
        let model = self
            .model
            .take()
            .expect("the model is only taken out inside step");
        let loss = match forward(&model, batch, self.settings.aux_weight, &self.device) {
            Ok(loss) => loss,
            Err(e) => {
                self.model = Some(model);
                return Err(e);
            }
        };
        let value = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let lr = learning_rate(step, &self.settings);
        self.model = Some(self.optim.step(lr, model, grads));
        Ok(value)
    }

    /// The loss of `batch` without a gradient step.
    pub fn loss(&self, batch: &Batch) -> Result<f32, ModelError> {
        let model = self.model().valid();
        let device = model.bos.val().device();
        Ok(forward(&model, batch, self.settings.aux_weight, &device)?.into_scalar::<f32>())
    }

    /// Saves AdamW's state (burnpack) to `path`.
    pub fn save_optimizer(&self, path: &Path) -> Result<(), ModelError> {
        self.optim.save(path).map_err(|e| ModelError::Checkpoint {
            path: path.to_owned(),
            reason: format!("{e:?}"),
        })
    }

    /// Restores AdamW's state saved by [`Trainer::save_optimizer`] for the same model.
    pub fn load_optimizer(&mut self, path: &Path) -> Result<(), ModelError> {
        let optim = std::mem::replace(&mut self.optim, AdamWConfig::new().init());
        self.optim = optim.load(path).map_err(|e| ModelError::Checkpoint {
            path: path.to_owned(),
            reason: format!("{e:?}"),
        })?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> OptimSettings {
        OptimSettings {
            lr: 1e-3,
            warmup: 10,
            steps: 110,
            final_lr_fraction: 0.1,
            weight_decay: 0.0,
            grad_clip: 1.0,
            aux_weight: 0.0,
        }
    }

    fn check(step: usize, expected: f64) {
        let lr = learning_rate(step, &settings());
        assert!(
            (lr - expected).abs() < 1e-12,
            "step {step}: {lr} vs {expected}"
        );
    }

    #[test]
    fn schedule_by_hand() {
        // Warm-up: (s+1)/10 of the peak.
        check(0, 1e-4);
        check(9, 1e-3);
        // Cosine over 100 steps from 1e-3 to 1e-4: the half-way point is the mean.
        check(10, 1e-3);
        check(60, 5.5e-4);
        check(110, 1e-4);
        check(500, 1e-4);
    }
}
