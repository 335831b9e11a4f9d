//! Attention capture, in-forward drop hooks, and the VLA wrapper end to end.

#![allow(clippy::unwrap_used)]

use tvcache_model::{
    Device, Init, Llama, ModelError, NoProbe, Observation, Probe, Tensor, TensorData, Vla,
};
use tvcache_types::{BackboneInput, BackboneRequest, CaptureRequest, Frame, LayerAttention, Plan};

mod common;

use common::{LAYOUT, config};

fn embeds() -> Tensor<2> {
    let v = Init::new(3).normals(LAYOUT.len() * 32, 1.0);
    Tensor::from_data(TensorData::new(v, [LAYOUT.len(), 32]), &Device::flex())
}

fn host(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// Records what it is given at every layer; drops `drop` from `at + 1` on after layer `at`.
struct Recorder {
    request: CaptureRequest,
    seen: Vec<LayerAttention>,
    drop: Vec<usize>,
    at: usize,
}

impl Probe for Recorder {
    fn request(&self, _layer: usize) -> CaptureRequest {
        self.request
    }
    fn after_layer(
        &mut self,
        layer: usize,
        attention: LayerAttention,
        plan: &mut Plan,
    ) -> Result<(), ModelError> {
        if layer == self.at {
            for &j in &self.drop {
                plan.set_drop_from(j, layer + 1)?;
            }
        }
        self.seen.push(attention);
        Ok(())
    }
}

fn all_requests() -> CaptureRequest {
    CaptureRequest {
        per_head: true,
        head_mean: true,
        action_mean: true,
        full_entropy: true,
        attention_output: true,
        hidden_states: true,
    }
}

#[test]
fn captured_slices_agree_with_each_other() {
    let m = Llama::random(config(), &mut Init::new(1), &Device::flex());
    let mut cache = m.new_cache(12, None).unwrap();
    let mut plan = Plan::compute_all(4, 12);
    plan.set_drop_from(4, 0).unwrap();
    let mut probe = Recorder {
        request: all_requests(),
        seen: vec![],
        drop: vec![],
        at: usize::MAX,
    };
    m.forward_planned(embeds(), &LAYOUT, &mut plan, &mut cache, &mut probe)
        .unwrap();
    assert_eq!(probe.seen.len(), 4);
    for a in &probe.seen {
        let per_head = a.per_head.as_ref().unwrap();
        let mean = a.head_mean.as_ref().unwrap();
        assert_eq!(per_head.dim(), (4, 5, 12));
        let diff = (&per_head.mean_axis(ndarray::Axis(0)).unwrap() - mean)
            .iter()
            .fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(diff < 1e-6, "head mean differs by {diff}");
        // The dropped token's column is empty; rows carry at most the whole softmax mass.
        assert!(mean.column(4).iter().all(|&v| v == 0.0));
        assert!(
            mean.rows()
                .into_iter()
                .all(|r| r.sum() > 0.0 && r.sum() <= 1.0 + 1e-5)
        );
        assert_eq!(a.action_mean.as_ref().unwrap().dim(), (3, 12));
        let h = a.full_entropy.unwrap();
        assert!(h > 0.0 && h < (LAYOUT.len() as f32).ln(), "entropy {h}");
        // Every row but the dropped token's: BOS, 11 visual, 5 text, proprio, 3 actions.
        let (before, after) = (
            a.hidden_in.as_ref().unwrap(),
            a.hidden_out.as_ref().unwrap(),
        );
        assert_eq!((before.dim(), after.dim()), ((21, 32), (21, 32)));
        assert_ne!(before, after, "the layer changes its rows");
        let visual = a.visual_hidden.as_ref().unwrap();
        let output = a.attention_output.as_ref().unwrap();
        assert_eq!((visual.dim(), output.dim()), ((12, 32), (12, 32)));
        for (j, row) in [0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11].into_iter().enumerate() {
            assert_eq!(visual.row(row), after.row(1 + j), "visual row {row}");
            assert!(
                output.row(row).iter().any(|&v| v != 0.0),
                "output row {row}"
            );
        }
        assert!(visual.row(4).iter().chain(output.row(4)).all(|&v| v == 0.0));
    }
    // What leaves a layer enters the next (no row changes between them).
    for pair in probe.seen.windows(2) {
        assert_eq!(pair[0].hidden_out, pair[1].hidden_in);
    }
}

#[test]
fn captured_attention_is_the_same_under_reuse_of_the_same_input() {
    let m = Llama::random(config(), &mut Init::new(1), &Device::flex());
    let mut cache = m.new_cache(12, None).unwrap();
    let request = CaptureRequest {
        head_mean: true,
        ..CaptureRequest::NONE
    };
    let mut full = Recorder {
        request,
        seen: vec![],
        drop: vec![],
        at: usize::MAX,
    };
    m.forward_planned(
        embeds(),
        &LAYOUT,
        &mut Plan::compute_all(4, 12),
        &mut cache,
        &mut full,
    )
    .unwrap();
    let mut plan = Plan::compute_all(4, 12);
    for j in 0..8 {
        plan.set_reuse_from(j, 1).unwrap();
    }
    let mut reused = Recorder {
        request,
        seen: vec![],
        drop: vec![],
        at: usize::MAX,
    };
    m.forward_planned(embeds(), &LAYOUT, &mut plan, &mut cache, &mut reused)
        .unwrap();
    for (a, b) in full.seen.iter().zip(&reused.seen) {
        let diff = (a.head_mean.as_ref().unwrap() - b.head_mean.as_ref().unwrap())
            .iter()
            .fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(diff < 1e-5, "{diff}");
    }
}

#[test]
fn a_hook_that_drops_equals_the_same_drops_planned_ahead() {
    let m = Llama::random(config(), &mut Init::new(1), &Device::flex());
    let request = CaptureRequest {
        action_mean: true,
        ..CaptureRequest::NONE
    };
    let mut hook = Recorder {
        request,
        seen: vec![],
        drop: vec![2, 5, 9],
        at: 1,
    };
    let mut cache = m.new_cache(12, None).unwrap();
    let mut plan = Plan::compute_all(4, 12);
    let a = m
        .forward_planned(embeds(), &LAYOUT, &mut plan, &mut cache, &mut hook)
        .unwrap();
    let mut ahead = Plan::compute_all(4, 12);
    for j in [2, 5, 9] {
        ahead.set_drop_from(j, 2).unwrap();
    }
    assert_eq!(plan, ahead, "the executed plan records the hook's drops");
    let mut cache = m.new_cache(12, None).unwrap();
    let b = m
        .forward_planned(
            embeds(),
            &LAYOUT,
            &mut ahead.clone(),
            &mut cache,
            &mut NoProbe,
        )
        .unwrap();
    assert_eq!(a.positions, b.positions);
    let diff = host(a.hidden)
        .iter()
        .zip(host(b.hidden))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(diff < 1e-6, "{diff}");
    assert_eq!(a.flops, b.flops);
}

fn vla() -> Vla {
    common::vla(&["push the block"], &Device::flex())
}

fn frames(seed: u8) -> Vec<Vec<u8>> {
    (0..2)
        .map(|c| {
            (0..8 * 12 * 3)
                .map(|i| (i as u8).wrapping_mul(7).wrapping_add(seed + c))
                .collect()
        })
        .collect()
}

#[test]
fn vla_step_save_and_load_round_trip() {
    let v = vla();
    let f = frames(1);
    let refs: Vec<Frame<'_>> = f.iter().map(|p| Frame::new(8, 12, p).unwrap()).collect();
    let prompt = v.encode("push the block");
    let obs = Observation {
        frames: &refs,
        prompt: &prompt,
        proprio: Some(&[0.1, -0.2]),
    };
    let layout = v.layout(prompt.len());
    assert_eq!((layout.visual, layout.proprio, layout.action), (12, 1, 2));
    let mut cache = v.backbone.new_cache(12, None).unwrap();
    let out = v
        .step(
            &obs,
            &mut Plan::compute_all(4, 12),
            &mut cache,
            &mut NoProbe,
        )
        .unwrap();
    assert_eq!(out.actions.len(), 2);
    assert!(out.actions.iter().all(|a| a.len() == 3));
    assert!(out.flops.outside > 0 && out.flops.total() > out.flops.outside);

    let dir = std::env::temp_dir().join(format!("tvcache-vla-{}", std::process::id()));
    v.save(&dir).unwrap();
    let back = Vla::load(&dir, &Device::flex()).unwrap();
    let mut cache = back.backbone.new_cache(12, None).unwrap();
    let again = back
        .step(
            &obs,
            &mut Plan::compute_all(4, 12),
            &mut cache,
            &mut NoProbe,
        )
        .unwrap();
    assert_eq!(out.actions, again.actions);
    // The saved backbone is a valid HF checkpoint of its own.
    let hf = tvcache_model::load_hf_llama(&dir, &Device::flex()).unwrap();
    assert_eq!(hf.config(), v.backbone.config());
}

/// A policy with proprio bounds feeds `2·(x − low)/(high − low) − 1`, clamped, to its proprio
/// projection: its step on a raw row equals the same weights' step without bounds on the
/// normalised row; the bounds survive a save and load.
#[test]
fn proprio_bounds_normalise_what_the_policy_sees() {
    let plain = vla();
    let mut cfg = plain.config().clone();
    cfg.proprio_bounds = Some((vec![-1.0, 10.0], vec![3.0, 10.0]));
    let dir = std::env::temp_dir().join(format!("tvcache-vla-proprio-{}", std::process::id()));
    plain.save(&dir).unwrap();
    let mut file: tvcache_model::VlaFile =
        serde_json::from_str(&std::fs::read_to_string(dir.join("vla.json")).unwrap()).unwrap();
    file.proprio_low = Some(vec![-1.0, 10.0]);
    file.proprio_high = Some(vec![3.0, 10.0]);
    std::fs::write(dir.join("vla.json"), serde_json::to_string(&file).unwrap()).unwrap();
    let bounded = Vla::load(&dir, &Device::flex()).unwrap();
    assert_eq!(bounded.config(), &cfg);
    // (0 + 1)/4·2 − 1 = −0.5; a dimension with equal bounds maps to 0; 9 clamps to 1.
    assert_eq!(bounded.normalize_proprio(&[0.0, 7.0]), vec![-0.5, 0.0]);
    assert_eq!(bounded.normalize_proprio(&[9.0, 10.0]), vec![1.0, 0.0]);
    assert_eq!(plain.normalize_proprio(&[0.0, 7.0]), vec![0.0, 7.0]);

    let f = frames(3);
    let refs: Vec<Frame<'_>> = f.iter().map(|p| Frame::new(8, 12, p).unwrap()).collect();
    let prompt = plain.encode("push the block");
    let act = |model: &Vla, proprio: &[f32]| {
        let obs = Observation {
            frames: &refs,
            prompt: &prompt,
            proprio: Some(proprio),
        };
        let mut cache = model.backbone.new_cache(12, None).unwrap();
        model
            .step(
                &obs,
                &mut Plan::compute_all(4, 12),
                &mut cache,
                &mut NoProbe,
            )
            .unwrap()
            .actions
    };
    assert_eq!(act(&bounded, &[0.0, 7.0]), act(&plain, &[-0.5, 0.0]));
    assert_ne!(act(&bounded, &[0.0, 7.0]), act(&plain, &[0.0, 7.0]));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A policy with `proprio_to_queries` adds its proprio embedding to every action query: its
/// input embeddings are those of the same weights without it but for the action rows, which
/// are the plain ones plus the proprio row; the flag survives a save and load.
#[test]
fn proprio_to_queries_adds_the_proprio_embedding_to_every_query() {
    let plain = vla();
    let dir = std::env::temp_dir().join(format!("tvcache-vla-queries-{}", std::process::id()));
    plain.save(&dir).unwrap();
    let mut file: tvcache_model::VlaFile =
        serde_json::from_str(&std::fs::read_to_string(dir.join("vla.json")).unwrap()).unwrap();
    assert!(!file.proprio_to_queries);
    file.proprio_to_queries = true;
    std::fs::write(dir.join("vla.json"), serde_json::to_string(&file).unwrap()).unwrap();
    let joined = Vla::load(&dir, &Device::flex()).unwrap();
    assert!(joined.config().proprio_to_queries);
    joined.save(&dir).unwrap();
    assert!(
        Vla::load(&dir, &Device::flex())
            .unwrap()
            .config()
            .proprio_to_queries
    );

    let f = frames(2);
    let refs: Vec<Frame<'_>> = f.iter().map(|p| Frame::new(8, 12, p).unwrap()).collect();
    let prompt = plain.encode("push the block");
    let obs = Observation {
        frames: &refs,
        prompt: &prompt,
        proprio: Some(&[0.3, -0.7]),
    };
    let rows = |model: &Vla| -> Vec<Vec<f32>> {
        let (embeds, _) = model.embed(&obs).unwrap();
        let d = embeds.dims()[1];
        let values: Vec<f32> = embeds.into_data().try_to_vec().unwrap();
        values.chunks(d).map(<[f32]>::to_vec).collect()
    };
    let (a, b) = (rows(&plain), rows(&joined));
    let layout = plain.layout(prompt.len());
    let proprio_row = &a[layout.proprio_range().start];
    assert!(proprio_row.iter().any(|&x| x != 0.0));
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        if layout.action_range().contains(&i) {
            let want: Vec<f32> = x.iter().zip(proprio_row).map(|(q, p)| q + p).collect();
            assert_eq!(y, &want, "action row {i}");
        } else {
            assert_eq!(x, y, "row {i}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn vla_rejects_bad_observations() {
    let v = vla();
    let f = frames(1);
    let refs: Vec<Frame<'_>> = f.iter().map(|p| Frame::new(8, 12, p).unwrap()).collect();
    let prompt = v.encode("push the block");
    let mut cache = v.backbone.new_cache(12, None).unwrap();
    let mut plan = Plan::compute_all(4, 12);
    let no_proprio = Observation {
        frames: &refs,
        prompt: &prompt,
        proprio: None,
    };
    assert!(
        v.step(&no_proprio, &mut plan, &mut cache, &mut NoProbe)
            .unwrap_err()
            .to_string()
            .contains("proprio")
    );
    let one = [refs[0]];
    let one_camera = Observation {
        frames: &one,
        prompt: &prompt,
        proprio: Some(&[0.0, 0.0]),
    };
    assert!(
        v.step(&one_camera, &mut plan, &mut cache, &mut NoProbe)
            .unwrap_err()
            .to_string()
            .contains("2 cameras")
    );
}

#[test]
fn unnormalize_by_hand() {
    // x = 0 maps to the middle of [low, high]; x = 1 to high.
    assert_eq!(vla().unnormalize(&[0.0, 1.0, -1.0]), vec![0.0, 2.0, 10.0]);
}

/// Sees the visual input embeddings before the first layer and drops `drop` from layer 0.
struct BeforeBackbone {
    wanted: BackboneRequest,
    seen: Option<BackboneInput>,
    drop: Vec<usize>,
}

impl Probe for BeforeBackbone {
    fn backbone_request(&self) -> BackboneRequest {
        self.wanted
    }
    fn before_backbone(&mut self, input: BackboneInput, plan: &mut Plan) -> Result<(), ModelError> {
        self.seen = Some(input);
        for &j in &self.drop {
            plan.set_drop_from(j, 0)?;
        }
        Ok(())
    }
    fn request(&self, _layer: usize) -> CaptureRequest {
        CaptureRequest::NONE
    }
    fn after_layer(&mut self, _: usize, _: LayerAttention, _: &mut Plan) -> Result<(), ModelError> {
        Ok(())
    }
}

#[test]
fn a_probe_before_the_backbone_sees_the_visual_rows_and_its_drops_equal_planned_ones() {
    let v = vla();
    let f = frames(3);
    let refs: Vec<Frame<'_>> = f.iter().map(|p| Frame::new(8, 12, p).unwrap()).collect();
    let prompt = v.encode("push the block");
    let obs = Observation {
        frames: &refs,
        prompt: &prompt,
        proprio: Some(&[0.1, -0.2]),
    };
    let (embeds, _) = v.embed(&obs).unwrap();
    let expected = host(embeds.clone().narrow(0, 1, 12));
    let text = host(embeds.narrow(0, 13, prompt.len()));
    let mut probe = BeforeBackbone {
        wanted: BackboneRequest {
            embeddings: true,
            ..BackboneRequest::NONE
        },
        seen: None,
        drop: vec![0, 5, 11],
    };
    let mut cache = v.backbone.new_cache(12, None).unwrap();
    let mut plan = Plan::compute_all(4, 12);
    let hooked = v.step(&obs, &mut plan, &mut cache, &mut probe).unwrap();
    let rows = |a: &Option<ndarray::Array2<f32>>| a.as_ref().unwrap().iter().copied().collect();
    let input = probe.seen.take().expect("called before the backbone");
    assert_eq!(input.layout, v.layout(prompt.len()));
    let seen: Vec<f32> = rows(&input.visual);
    assert_eq!(seen, expected, "rows 1..1+L_v of embed");
    let seen_text: Vec<f32> = rows(&input.text);
    assert_eq!(seen_text, text, "the prompt's rows of embed");
    assert!(input.text_vision_qk.is_none() && input.visual_normed.is_none());
    let mut ahead = Plan::compute_all(4, 12);
    for j in [0, 5, 11] {
        ahead.set_drop_from(j, 0).unwrap();
    }
    assert_eq!(plan, ahead);
    let mut cache = v.backbone.new_cache(12, None).unwrap();
    let planned = v.step(&obs, &mut ahead, &mut cache, &mut NoProbe).unwrap();
    assert_eq!(hooked.actions, planned.actions);
    assert_eq!(hooked.flops.total(), planned.flops.total());
    let mut cache = v.backbone.new_cache(12, None).unwrap();
    let full = v
        .step(
            &obs,
            &mut Plan::compute_all(4, 12),
            &mut cache,
            &mut NoProbe,
        )
        .unwrap();
    assert!(
        hooked.flops.total() < full.flops.total(),
        "drops save FLOPs"
    );
}
