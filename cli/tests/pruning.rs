//! `tvcache run` with the pruning baselines (FastV, SparseVLM, DivPrune) on the bundled reach
//! episodes: they run end to end, drop what their decisions say where they say it, and cost
//! fewer FLOPs than Vanilla.

#![allow(clippy::unwrap_used)]

use serde_json::Value;

mod common;

use common::{per_query, reach_report as report};

/// The deterministic part of a report: the overall proxies, retention and FLOPs, and every
/// step's FLOPs and drops per layer.
fn deterministic(r: &Value) -> String {
    let o = &r["summary"]["overall"];
    let mut out = format!(
        "fidelity={:.4} l1_full={:.6} eff_ret={:.6} gflops={:.6}\n",
        o["fidelity"].as_f64().unwrap(),
        o["l1_full"].as_f64().unwrap(),
        o["effective_retention"].as_f64().unwrap(),
        o["gflops"].as_f64().unwrap(),
    );
    for ep in r["episodes"].as_array().unwrap() {
        for st in ep["steps"].as_array().unwrap() {
            out += &format!(
                "t={} flops={} dropped={} match={}\n",
                st["t"], st["flops"], st["dropped_per_layer"], st["match_full"]
            );
        }
    }
    out
}

/// Every step's visual tokens dropped at each layer, as executed.
fn drops(r: &Value) -> Vec<Vec<u64>> {
    per_query(r, "dropped_per_layer")
}

#[test]
fn pruning_baselines_drop_tokens_cut_flops_and_are_deterministic() {
    let vanilla = report("vanilla", "1", "prune-vanilla");
    let v = &vanilla["summary"]["overall"];
    // The fixture model: 8 layers, 256 visual tokens; r = 0.25 keeps ⌈0.25·256⌉ = 64, drops 192.
    // FastV (K = 2): layers 0 and 1 full, then 64 of 256: (2 + 6·0.25) / 8 = 0.4375.
    // SparseVLM at 8 layers prunes after {1, 2, 4} down to ⌈0.25^(s/3)·256⌉ = [162, 102, 64],
    // so drops [0, 0, 94, 154, 154, 192, 192, 192] from the layer after each.
    // DivPrune: 192 dropped from layer 0, effective retention 0.25.
    let expected: [(&str, Vec<u64>, f64); 3] = [
        ("fastv", vec![0, 0, 192, 192, 192, 192, 192, 192], 0.4375),
        ("sparsevlm", vec![0, 0, 94, 154, 154, 192, 192, 192], 0.5225),
        ("divprune", vec![192; 8], 0.25),
    ];
    for (method, per_layer, eff) in expected {
        let r = report(method, "0.25", method);
        let again = report(method, "0.25", &format!("{method}-again"));
        let o = &r["summary"]["overall"];
        assert_eq!(r["config"]["method"], method);
        assert!(
            o["gflops"].as_f64().unwrap() < v["gflops"].as_f64().unwrap(),
            "{method}: FLOPs must drop"
        );
        assert!(
            o["gflops_convention"].as_f64().unwrap() < v["gflops_convention"].as_f64().unwrap(),
            "{method}: convention FLOPs must drop"
        );
        let got = o["effective_retention"].as_f64().unwrap();
        assert!(
            (got - eff).abs() < 5e-4,
            "{method}: effective retention {got}"
        );
        for (step, d) in drops(&r).iter().enumerate() {
            assert_eq!(d, &per_layer, "{method}: step {step}");
        }
        assert!(
            o["l1_full"].as_f64().unwrap() > 0.0,
            "{method}: measured against the full-token model, not itself"
        );
        assert_eq!(
            deterministic(&r),
            deterministic(&again),
            "{method}: two runs differ"
        );
    }
}
