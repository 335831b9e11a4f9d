//! The real `tvcache` binary on the bundled fixtures.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use ndarray::Array2;
use ndarray_npy::{read_npy, write_npy};

mod common;

use common::{root, scratch, stderr, tvcache};

#[test]
fn backbone_hidden_matches_transformers() {
    let out = scratch("hidden").join("hidden.npy");
    let o = tvcache(&[
        "backbone",
        "hidden",
        "--checkpoint",
        "fixtures/hf-tiny-llama/causal",
        "--embeds",
        "fixtures/hf-tiny-llama/embeds.npy",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got: Array2<f32> = read_npy(&out).unwrap();
    let want: Array2<f32> =
        read_npy(root().join("fixtures/hf-tiny-llama/causal/expected.npy")).unwrap();
    let diff = (&got - &want).iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(diff <= 1e-5, "max |diff| = {diff}");
}

#[test]
fn backbone_hidden_rejects_a_wrong_width_and_writes_nothing() {
    let dir = scratch("width");
    let bad = dir.join("bad.npy");
    write_npy(&bad, &Array2::<f32>::zeros((4, 7))).unwrap();
    let out = dir.join("out.npy");
    let o = tvcache(&[
        "backbone",
        "hidden",
        "--checkpoint",
        "fixtures/hf-tiny-llama/base",
        "--embeds",
        bad.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("bad.npy") && err.contains("[4, 7]") && err.contains("64"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(!Path::new(&out).exists());
}

#[test]
fn backbone_hidden_names_a_missing_checkpoint() {
    let o = tvcache(&[
        "backbone",
        "hidden",
        "--checkpoint",
        "no/such/dir",
        "--embeds",
        "x.npy",
        "--out",
        "y.npy",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("no/such/dir/config.json"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn flops_preset_reproduces_the_paper_full_token_figure() {
    let o = tvcache(&["flops", "--preset", "openvla-oft", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let conv = v["full"]["convention"].as_f64().unwrap() / 1e12;
    assert!((conv - 4.0139).abs() / 4.0139 < 0.01, "{conv}");
    assert_eq!(v["tokens"], 605);
}

#[test]
fn flops_schedule_reduces_and_validates() {
    let o = tvcache(&["flops", "--json", "--reuse", "2:224,6:448"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["plan"]["exact"].as_f64().unwrap() < v["full"]["exact"].as_f64().unwrap());
    assert_eq!(v["plan"]["queries"][1], 605);
    assert_eq!(v["plan"]["queries"][2], 605 - 224);
    assert_eq!(v["plan"]["keys"][2], 605);
    let o = tvcache(&["flops", "--reuse", "6:448,2:224"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--reuse") && stderr(&o).contains("2:224"),
        "{}",
        stderr(&o)
    );
    let o = tvcache(&["flops", "--reuse", "40:1"]);
    assert!(stderr(&o).contains("layer 40"), "{}", stderr(&o));
}

#[test]
fn usage_errors_exit_2() {
    assert_eq!(tvcache(&["flops", "--no-such-flag"]).status.code(), Some(2));
    assert_eq!(tvcache(&["--version"]).status.code(), Some(0));
}
