//! The step runtime driven directly, without the CLI: a session replays episodes of synthetic
//! frames through every method.

use std::sync::Arc;

use tvcache_methods::{
    ADP_COLD_START, FASTV_LAYER, Method, Outcome, RouterConfig, SparseVlm, VLA_PRUNER_LAYER,
    VLA_PRUNER_WINDOW,
};
use tvcache_model::{Backend, LlamaConfig, Tokenizer, Vla, VlaConfig};
use tvcache_runtime::{Observation, PolicySession, RuntimeError, StepOutput};
use tvcache_types::{Frame, Plan, Retention, VisualGrid};

const INSTRUCTIONS: [&str; 2] = ["push the red block left", "open the top drawer"];

/// 8 layers (TVCache's schedule needs 7), d = 32, grouped-query attention; one camera of 4×4
/// patches of 4 px; chunks of 2 actions of 3 dimensions; 2 proprio values.
fn model() -> Arc<Vla> {
    let backbone = LlamaConfig {
        hidden: 32,
        intermediate: 48,
        layers: 8,
        heads: 4,
        kv_heads: 2,
        head_dim: 8,
        rms_eps: 1e-5,
        rope_theta: 10_000.0,
        max_positions: 64,
        attention_bias: false,
        mlp_bias: false,
    };
    let config = VlaConfig {
        grid: VisualGrid::new(4, 4, 4, 1).expect("positive grid"),
        action_dim: 3,
        chunk: 2,
        proprio_dim: 2,
        action_bounds: None,
        gripper_dim: None,
        proprio_bounds: None,
        proprio_to_queries: false,
        aux_dim: 0,
        aux_bounds: None,
    };
    let tokenizer = Tokenizer::from_instructions(INSTRUCTIONS);
    let device = Backend::default().device();
    Arc::new(Vla::random(backbone, config, tokenizer, 11, &device))
}

/// A recorded stream: per step one 16×16 frame, the instruction and the proprio.
struct Episode {
    frames: Vec<Vec<u8>>,
    instruction: &'static str,
    proprio: Vec<[f32; 2]>,
}

/// A fixed random background with a 4×4 block that moves one patch right every other step:
/// most patches are static, a few change.
fn episode(seed: u64, steps: usize, instruction: &'static str) -> Episode {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut next = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 33) as u8
    };
    let background: Vec<u8> = (0..16 * 16 * 3).map(|_| next()).collect();
    let frames = (0..steps)
        .map(|t| {
            let mut f = background.clone();
            let (x0, y0) = ((t / 2) % 4 * 4, 4 + (seed as usize % 2) * 4);
            for y in y0..y0 + 4 {
                for x in x0..x0 + 4 {
                    f[(y * 16 + x) * 3..][..3].copy_from_slice(&[250, 20, 20]);
                }
            }
            f
        })
        .collect();
    let proprio = (0..steps).map(|t| [t as f32 * 0.1, -0.5]).collect();
    Episode {
        frames,
        instruction,
        proprio,
    }
}

/// What a step decided and produced, without its timings.
#[derive(Debug, PartialEq)]
struct Record {
    actions: Vec<Vec<f32>>,
    plan: Plan,
    outcome: Outcome,
    p_static: Vec<usize>,
    p_reuse: Vec<usize>,
    reuse_layers: Vec<usize>,
    flops: u64,
    forced: usize,
}

impl From<StepOutput> for Record {
    fn from(out: StepOutput) -> Self {
        Record {
            flops: out.flops.total(),
            forced: out.forced,
            outcome: out.stats.outcome,
            p_static: out.stats.p_static,
            p_reuse: out.stats.p_reuse,
            reuse_layers: out.stats.reuse_layers,
            actions: out.actions,
            plan: out.plan,
        }
    }
}

/// Every step of `ep` through `session`, as it returned them.
fn steps(session: &mut PolicySession, ep: &Episode) -> Vec<StepOutput> {
    ep.frames
        .iter()
        .zip(&ep.proprio)
        .map(|(pixels, proprio)| {
            let frames = [Frame::new(16, 16, pixels).expect("16·16·3 bytes")];
            let obs = Observation {
                frames: &frames,
                instruction: ep.instruction,
                proprio: Some(proprio),
            };
            session.step(&obs).expect("valid step")
        })
        .collect()
}

fn play(session: &mut PolicySession, ep: &Episode) -> Vec<Record> {
    steps(session, ep).into_iter().map(Record::from).collect()
}

fn session(model: &Arc<Vla>, method: Method) -> PolicySession {
    PolicySession::new(
        Arc::clone(model),
        method,
        &RouterConfig::default(),
        Retention::new(0.5).expect("ratio"),
    )
    .expect("valid session")
}

#[test]
fn a_reset_session_replays_like_fresh_sessions() {
    let model = model();
    let (a, b) = (
        episode(1, 7, INSTRUCTIONS[0]),
        episode(2, 6, INSTRUCTIONS[1]),
    );
    for method in Method::ALL {
        let mut one = session(&model, method);
        let first = play(&mut one, &a);
        one.reset();
        let second = play(&mut one, &b);
        assert_eq!(first, play(&mut session(&model, method), &a), "{method}: a");
        assert_eq!(
            second,
            play(&mut session(&model, method), &b),
            "{method}: b"
        );
        // Without the reset the second episode's first step would read the first's last
        // capture: a caching method routes it instead of computing everything.
        if method.mechanisms().is_some() {
            assert_eq!(second[0].outcome, Outcome::FirstStep, "{method}");
            let mut stale = session(&model, method);
            play(&mut stale, &a);
            let carried = play(&mut stale, &b);
            assert_eq!(carried[0].outcome, Outcome::Routed, "{method}");
            assert_ne!(carried[0], second[0], "{method}: the reset changes nothing");
        }
    }
}

#[test]
fn every_method_executes_what_it_decides() {
    let model = model();
    let ep = episode(3, 6, INSTRUCTIONS[0]);
    let reused = |r: &Record| (0..8).map(|l| r.plan.counts(l)[1]).sum::<usize>();
    let dropped = |r: &Record, l: usize| r.plan.counts(l)[2];
    for method in Method::ALL {
        let records = play(&mut session(&model, method), &ep);
        let full = records[0].flops;
        match (method.mechanisms(), method.pruning()) {
            (Some(_), _) => {
                assert!(records[1..].iter().all(|r| r.outcome == Outcome::Routed));
                assert!(
                    records[1..].iter().any(|r| reused(r) > 0 && r.flops < full),
                    "{method} reuses nothing"
                );
            }
            (None, Some(_)) if method == Method::Adp => {
                // ADP computes every token for its cold start, then prunes from layer 0 in the
                // coarse phases its motion gate picks.
                let vanilla = records_vanilla_flops(&model);
                let cold = &records[..ADP_COLD_START];
                assert!(cold.iter().all(|r| r.flops == vanilla), "{method}");
                assert!(
                    records[ADP_COLD_START..]
                        .iter()
                        .any(|r| r.flops < vanilla && dropped(r, 0) > 0),
                    "{method} never prunes"
                );
            }
            (None, Some(_)) => {
                // Pruning decides within the step. `first`: the first step that prunes (the
                // earlier ones compute everything: VLA-Pruner fills its history of w = 3 steps,
                // EfficientVLA calibrates on its first query, SpecPrune-VLA's static stage
                // needs an earlier frame); `from`: the layer its first drops start.
                let sparse = SparseVlm::new(8, Retention::new(0.5).expect("ratio"), 16);
                let (first, from) = match method {
                    Method::DivPrune | Method::FastVla => (0, 0),
                    Method::SparseVlm => (0, sparse.expect("fits 8 layers").prune_layers()[0] + 1),
                    Method::VlaPruner => (VLA_PRUNER_WINDOW, VLA_PRUNER_LAYER),
                    Method::FlashVla | Method::EfficientVla => {
                        (usize::from(method == Method::EfficientVla), 1)
                    }
                    Method::SpecPrune => (1, 1),
                    _ => (0, FASTV_LAYER),
                };
                let vanilla = records_vanilla_flops(&model);
                if method != Method::SpecPrune {
                    assert!(
                        records[..first].iter().all(|r| r.flops == vanilla),
                        "{method}"
                    );
                }
                assert!(
                    records[first..]
                        .iter()
                        .all(|r| r.flops < vanilla && dropped(r, from) > 0),
                    "{method}: {:?}",
                    records[first].plan
                );
                if method == Method::EfficientVla {
                    // From the second query on, the calibrated layers are skipped whole.
                    assert!(
                        records[1..]
                            .iter()
                            .all(|r| !r.plan.skipped_layers().is_empty())
                    );
                }
            }
            (None, None) => assert!(records.iter().all(|r| reused(r) == 0 && r.flops == full)),
        }
    }
}

fn records_vanilla_flops(model: &Arc<Vla>) -> u64 {
    let ep = episode(3, 1, INSTRUCTIONS[0]);
    play(&mut session(model, Method::Vanilla), &ep)[0].flops
}

#[test]
fn a_bad_observation_is_a_typed_error_and_the_session_goes_on() {
    let model = model();
    let ep = episode(4, 3, INSTRUCTIONS[0]);
    let mut s = session(&model, Method::TvCache);
    let good = play(&mut s, &ep);
    let small = vec![0u8; 8 * 8 * 3];
    let frames = [Frame::new(8, 8, &small).expect("8·8·3 bytes")];
    let obs = Observation {
        frames: &frames,
        instruction: ep.instruction,
        proprio: Some(&[0.0, 0.0]),
    };
    let err = s.step(&obs).expect_err("an 8×8 frame for a 16×16 grid");
    assert!(matches!(err, RuntimeError::Methods(_)), "{err}");
    assert!(err.to_string().contains("8×8"), "{err}");
    // No proprio for a model that takes it: the model names the input.
    s.reset();
    let frames = [Frame::new(16, 16, &ep.frames[0]).expect("16·16·3 bytes")];
    let err = s
        .step(&Observation {
            frames: &frames,
            instruction: ep.instruction,
            proprio: None,
        })
        .expect_err("missing proprio");
    assert!(err.to_string().contains("proprio"), "{err}");
    // After the errors the session replays as before, from a fresh episode.
    s.reset();
    assert_eq!(play(&mut s, &ep), good);
}

#[test]
fn a_session_can_move_to_another_thread() {
    fn send<T: Send + 'static>(_: &T) {}
    let s = session(&model(), Method::TvCache);
    send(&s);
}

#[test]
fn flashvla_acts_without_a_forward_once_two_computed_steps_agree() {
    // The same frame and state every step: the kept tokens and the actions repeat exactly, so
    // from the third query FlashVLA reuses the last chunk, at most once in a row.
    let model = model();
    let still = episode(5, 1, INSTRUCTIONS[0]);
    let ep = Episode {
        frames: vec![still.frames[0].clone(); 7],
        instruction: still.instruction,
        proprio: vec![still.proprio[0]; 7],
    };
    let records = play(&mut session(&model, Method::FlashVla), &ep);
    let reused: Vec<bool> = records
        .iter()
        .map(|r| r.outcome == Outcome::ActionReused)
        .collect();
    assert_eq!(reused, [false, false, true, false, true, false, true]);
    for (t, r) in records
        .iter()
        .enumerate()
        .filter(|(_, r)| r.outcome == Outcome::ActionReused)
    {
        assert_eq!(
            r.actions,
            records[t - 1].actions,
            "step {t} acts with the last chunk"
        );
        assert_eq!(r.flops, 0, "step {t} runs no forward");
        assert_eq!(r.plan.effective_retention(), 0.0);
    }
    // Without the reuse every step computes: another method on the same episode.
    let pruned = play(&mut session(&model, Method::FastV), &ep);
    assert!(pruned.iter().all(|r| r.flops > 0));
}

#[test]
fn measuring_the_capture_cost_changes_nothing_and_measures_every_forward() {
    let model = model();
    let (a, b) = (
        episode(5, 9, INSTRUCTIONS[0]),
        episode(6, 7, INSTRUCTIONS[1]),
    );
    for method in Method::ALL {
        let mut plain = session(&model, method);
        let mut twinned = session(&model, method).with_capture_cost(true);
        for ep in [&a, &b] {
            plain.reset();
            twinned.reset();
            for (want, got) in steps(&mut plain, ep)
                .into_iter()
                .zip(steps(&mut twinned, ep))
            {
                assert_eq!(want.timings.capture_free, None, "{method}: off by default");
                // Present at every step: the twin ran the method's plan and gave its actions
                // bit for bit, whichever went first (a twin out of step with the cache would
                // not).
                let free = got.timings.capture_free;
                assert!(free.is_some(), "{method}: the twin did other work");
                if want.flops.total() == 0 {
                    assert_eq!(
                        free,
                        Some(std::time::Duration::ZERO),
                        "{method}: no forward"
                    );
                }
                assert_eq!(Record::from(got), Record::from(want), "{method}");
            }
        }
        twinned.set_capture_cost(false);
        let off = steps(&mut twinned, &a);
        assert!(
            off.iter().all(|s| s.timings.capture_free.is_none()),
            "{method}: turned off"
        );
    }
}
