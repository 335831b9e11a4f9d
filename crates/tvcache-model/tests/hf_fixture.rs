//! The port against transformers: the fixture under `fixtures/hf-tiny-llama/` was written by
//! `tools/make_hf_fixture.py` (transformers' `LlamaModel`, eager attention, float32).

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use ndarray::Array2;
use ndarray_npy::read_npy;
use tvcache_model::{Device, Tensor, TensorData, load_hf_llama, read_hf_config};

fn fixture(part: &str) -> PathBuf {
    // The run-time value (cargo test sets it): a test binary reused from another checkout that
    // shares the target directory still reads this checkout's fixtures.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), PathBuf::from)
        .join("../../fixtures/hf-tiny-llama")
        .join(part)
}

fn check(checkpoint: &str) {
    let device = Device::flex();
    let model = load_hf_llama(&fixture(checkpoint), &device).expect("checkpoint loads");
    let embeds: Array2<f32> = read_npy(fixture("embeds.npy")).expect("embeds.npy");
    let expected: Array2<f32> =
        read_npy(fixture(checkpoint).join("expected.npy")).expect("expected.npy");
    let (seq, d) = embeds.dim();
    let input = Tensor::<2>::from_data(
        TensorData::new(embeds.iter().copied().collect::<Vec<_>>(), [seq, d]),
        &device,
    );
    let out = model.forward_plain(input.unsqueeze(), usize::MAX);
    let out: Vec<f32> = out.into_data().try_to_vec::<f32>().expect("f32");
    let diff = out
        .iter()
        .zip(expected.iter())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    // 1e-5 rather than the 1e-4 a port must meet: a wrong rms_norm_eps already moves it by 3e-5.
    assert!(diff <= 1e-5, "{checkpoint}: max |diff| = {diff}");
}

#[test]
fn llama_model_names_match_transformers() {
    check("base");
}

#[test]
fn llama_for_causal_lm_names_match_transformers() {
    check("causal");
}

#[test]
fn both_config_forms_read_the_same_rope_theta() {
    let old = read_hf_config(&fixture("causal")).expect("top-level rope_theta");
    let new = read_hf_config(&fixture("base")).expect("rope_parameters");
    assert_eq!(old.rope_theta, 50_000.0);
    assert_eq!(old, new);
}
