//! Training: the batched forward equals the inference step, a fixed seed gives the same loss
//! curve, a resumed run continues the same curve, a small batch is fitted, and an auxiliary
//! head learns its target without changing inference.
#![allow(clippy::unwrap_used)]

mod common;

use tvcache_model::{Batch, Device, NoProbe, Observation, OptimSettings, Trainer, Vla, patchify};
use tvcache_types::Frame;
use tvcache_types::Plan;

const PROMPTS: [&str; 2] = ["push the block", "open the door"];

fn vla(device: &Device) -> Vla {
    common::vla(&PROMPTS, device)
}

fn frames(seed: u8) -> Vec<Vec<u8>> {
    (0..2)
        .map(|c| {
            (0..8 * 12 * 3)
                .map(|i| (i as u8).wrapping_mul(7 + seed).wrapping_add(seed * 13 + c))
                .collect()
        })
        .collect()
}

/// Four samples: two scenes × two prompts of equal length, each with its own target chunk.
fn batch(model: &Vla, samples: &[u8]) -> Batch {
    let grid = model.config().grid;
    let mut b = Batch {
        size: samples.len(),
        patches: Vec::new(),
        prompts: Vec::new(),
        proprio: Some(Vec::new()),
        targets: Vec::new(),
        aux: None,
    };
    for &s in samples {
        let f = frames(s);
        let refs: Vec<Frame<'_>> = f.iter().map(|p| Frame::new(8, 12, p).unwrap()).collect();
        b.patches.extend(patchify(&refs, &grid).unwrap());
        b.prompts.extend(model.encode(PROMPTS[usize::from(s % 2)]));
        if let Some(p) = b.proprio.as_mut() {
            p.extend([f32::from(s) * 0.1, -0.2]);
        }
        let t = f32::from(s) / 4.0 - 0.5;
        b.targets.extend([t, -t, 0.5, t * 0.5, 0.0, -0.5]);
    }
    b
}

fn settings(steps: usize) -> OptimSettings {
    OptimSettings {
        lr: 3e-3,
        warmup: 2,
        steps,
        final_lr_fraction: 0.1,
        weight_decay: 0.01,
        grad_clip: 1.0,
        aux_weight: 0.0,
    }
}

fn curve(trainer: &mut Trainer, from: usize, to: usize) -> Vec<f32> {
    (from..to)
        .map(|s| {
            let model = trainer.model();
            let b = batch(model, &[(s % 4) as u8, ((s + 1) % 4) as u8]);
            trainer.step(&b, s).unwrap()
        })
        .collect()
}

#[test]
fn batched_forward_equals_the_inference_step() {
    let device = Device::flex();
    let model = vla(&device);
    let samples = [0u8, 1];
    let b = batch(&model, &samples);
    let grid = model.config().grid;
    let patches = tvcache_model::Tensor::<3>::from_data(
        tvcache_model::TensorData::new(
            b.patches.clone(),
            [2, grid.num_tokens(), grid.patch_values()],
        ),
        &device,
    );
    let prompt = model.prompt_tensor(&b.prompts, 2, &device).unwrap();
    let proprio = tvcache_model::Tensor::<3>::from_data(
        tvcache_model::TensorData::new(b.proprio.clone().unwrap(), [2, 1, 2]),
        &device,
    );
    let embeds = model.embed_batch(patches, prompt, Some(proprio)).unwrap();
    let predicted: Vec<f32> = model
        .predict_batch(embeds)
        .into_data()
        .try_to_vec()
        .unwrap();
    for (i, &s) in samples.iter().enumerate() {
        let f = frames(s);
        let refs: Vec<Frame<'_>> = f.iter().map(|p| Frame::new(8, 12, p).unwrap()).collect();
        let prompt = model.encode(PROMPTS[usize::from(s % 2)]);
        let proprio = [f32::from(s) * 0.1, -0.2];
        let obs = Observation {
            frames: &refs,
            prompt: &prompt,
            proprio: Some(&proprio),
        };
        let mut cache = model.backbone.new_cache(12, None).unwrap();
        let out = model
            .step(
                &obs,
                &mut Plan::compute_all(4, 12),
                &mut cache,
                &mut NoProbe,
            )
            .unwrap();
        let step: Vec<f32> = out
            .actions
            .iter()
            .flat_map(|row| model.normalize(row))
            .collect();
        let mine = &predicted[i * 6..(i + 1) * 6];
        let diff = mine
            .iter()
            .zip(&step)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        // The step's actions go through unnormalize ∘ normalize (and a clamp to [-1, 1] that a
        // random model's outputs may hit): compare inside the bounds only.
        let inside: Vec<bool> = mine.iter().map(|v| v.abs() < 0.999).collect();
        assert!(
            inside.iter().any(|&x| x),
            "every output saturates: {mine:?}"
        );
        let diff_inside = mine
            .iter()
            .zip(&step)
            .zip(&inside)
            .filter(|(_, ok)| **ok)
            .map(|((a, b), _)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(
            diff_inside < 1e-4,
            "sample {i}: {diff_inside} (all: {diff})"
        );
    }
}

#[test]
fn a_seed_gives_one_loss_curve_and_resume_continues_it() {
    let device = Trainer::device(Device::flex());
    let mut a = Trainer::new(vla(&device), settings(12));
    let straight = curve(&mut a, 0, 12);
    let mut b = Trainer::new(vla(&device), settings(12));
    assert_eq!(curve(&mut b, 0, 12), straight, "same seed, same curve");

    // Interrupt after 6 steps: save weights and optimizer, load both, go on.
    let dir = std::env::temp_dir().join(format!("tvcache-train-{}", std::process::id()));
    let mut c = Trainer::new(vla(&device), settings(12));
    let first = curve(&mut c, 0, 6);
    c.model().save(&dir).unwrap();
    c.save_optimizer(&dir.join("optimizer.bpk")).unwrap();
    drop(c);
    let loaded = Vla::load(&dir, &device).unwrap();
    let mut d = Trainer::new(loaded, settings(12));
    d.load_optimizer(&dir.join("optimizer.bpk")).unwrap();
    let second = curve(&mut d, 6, 12);
    let resumed: Vec<f32> = first.into_iter().chain(second).collect();
    for (s, (x, y)) in straight.iter().zip(&resumed).enumerate() {
        assert!((x - y).abs() < 1e-5, "step {s}: {x} vs {y}");
    }
    // Without the optimizer state the curve would differ: the check above can fail.
    let mut e = Trainer::new(Vla::load(&dir, &device).unwrap(), settings(12));
    let fresh = curve(&mut e, 6, 12);
    assert!(
        fresh
            .iter()
            .zip(&straight[6..])
            .any(|(x, y)| (x - y).abs() > 1e-4),
        "fresh moments should change the curve: {fresh:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn training_fits_a_small_batch() {
    let device = Trainer::device(Device::flex());
    let mut t = Trainer::new(vla(&device), settings(150));
    let fixed = batch(t.model(), &[0, 1, 2, 3]);
    let before = t.loss(&fixed).unwrap();
    for s in 0..150 {
        t.step(&fixed, s).unwrap();
    }
    let after = t.loss(&fixed).unwrap();
    assert!(after < 0.25 * before, "loss {before} → {after}");
}

/// The auxiliary head is drawn after every other weight and never runs in `step`: a policy with
/// one acts exactly as the same policy without. Trained on a per-scene target it fits it, and
/// it survives a save and load.
#[test]
fn an_auxiliary_head_learns_its_target_and_never_changes_inference() {
    let plain_device = Device::flex();
    let plain = vla(&plain_device);
    let with = common::vla_with_aux(&PROMPTS, 2, &plain_device);
    let f = frames(1);
    let refs: Vec<Frame<'_>> = f.iter().map(|p| Frame::new(8, 12, p).unwrap()).collect();
    let prompt = plain.encode(PROMPTS[0]);
    let obs = Observation {
        frames: &refs,
        prompt: &prompt,
        proprio: Some(&[0.1, -0.2]),
    };
    let act = |m: &Vla| {
        let mut cache = m.backbone.new_cache(12, None).unwrap();
        let mut plan = Plan::compute_all(4, 12);
        let out = m.step(&obs, &mut plan, &mut cache, &mut NoProbe).unwrap();
        out.actions
            .concat()
            .iter()
            .map(|x| x.to_bits())
            .collect::<Vec<_>>()
    };
    assert_eq!(
        act(&plain),
        act(&with),
        "the head changes nothing at inference"
    );
    // `predict_aux` is the training forward's head output for this one step.
    assert_eq!(plain.predict_aux(&obs).unwrap(), None);
    let (embeds, _) = with.embed(&obs).unwrap();
    let (_, batch_aux) = with.predict_batch_aux(embeds.unsqueeze_dim(0));
    let expected: Vec<f32> = batch_aux.unwrap().into_data().try_into_vec().unwrap();
    let got = with.predict_aux(&obs).unwrap().expect("a head");
    assert_eq!(got.len(), 2);
    for (g, e) in got.iter().zip(&expected) {
        // Bounds [-1, 1]: undoing the normalisation is the identity, up to rounding.
        assert!((g - e).abs() < 1e-6, "{got:?} vs {expected:?}");
    }

    let device = Trainer::device(Device::flex());
    let aux_settings = OptimSettings {
        aux_weight: 1.0,
        ..settings(150)
    };
    let mut t = Trainer::new(
        common::vla_with_aux(&PROMPTS, 2, &device),
        aux_settings.clone(),
    );
    let mut fixed = batch(t.model(), &[0, 1, 2, 3]);
    // A target only the image can tell: the scene's number.
    fixed.aux = Some(
        [0u8, 1, 2, 3]
            .iter()
            .flat_map(|&s| [f32::from(s) / 2.0 - 0.75, 0.5])
            .collect(),
    );
    let without = Batch {
        aux: None,
        ..fixed.clone()
    };
    let before = t.loss(&fixed).unwrap();
    assert!(
        before > t.loss(&without).unwrap(),
        "the head's L1 adds to the loss"
    );
    for s in 0..150 {
        t.step(&fixed, s).unwrap();
    }
    let after = t.loss(&fixed).unwrap();
    assert!(after < 0.25 * before, "loss {before} → {after}");

    let dir = std::env::temp_dir().join(format!("tvcache-aux-{}", std::process::id()));
    t.model().save(&dir).unwrap();
    let loaded = Vla::load(&dir, &device).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(loaded.config().aux_dim, 2);
    let again = Trainer::new(loaded, aux_settings);
    assert_eq!(again.loss(&fixed).unwrap(), after);
}
