//! The bundled 32-layer policy (`fixtures/model/`) on the bundled reach episodes: it is as deep as
//! the layer rules of the paper and of VLA-Cache need, and what they choose on it is what they
//! say. The other command-line tests replay with the 8-layer `fixtures/model-small/`.

#![allow(clippy::unwrap_used)]

use serde_json::Value;

mod common;

use common::{per_query, reach_report_with, root};

/// The deep policy's directory, the bundled one.
const DEEP: &str = "fixtures/model";

/// `tvcache run` with the deep policy on the reach fixtures.
fn deep_report(method: &str, retention: &str) -> Value {
    reach_report_with(
        method,
        retention,
        &format!("deep-{method}"),
        &["--model", DEEP],
    )
}

fn layers() -> u64 {
    let text = std::fs::read_to_string(root().join(DEEP).join("config.json")).unwrap();
    let config: Value = serde_json::from_str(&text).unwrap();
    config["num_hidden_layers"].as_u64().unwrap()
}

#[test]
fn the_deep_policy_has_room_for_the_layer_rules() {
    let n = layers();
    // OpenVLA's backbone has 32 layers; VLA-Cache's reuse layers {2, 6, 9, 11} are of 32.
    assert!(n >= 24, "{n} layers");
    let r = deep_report("tvcache", "0.25");
    let chosen = per_query(&r, "chosen_layers");
    let begun = per_query(&r, "reuse_layers");
    assert!(
        chosen.iter().any(|s| !s.is_empty()),
        "no query chose reuse layers"
    );
    for (set, begun) in chosen.iter().zip(&begun) {
        if set.is_empty() {
            assert!(
                begun.is_empty(),
                "reuse began at {begun:?} without a choice"
            );
            continue;
        }
        // K = 4 layers pairwise at least d_min = 2 apart (paper §III-D, eq. 4).
        assert_eq!(set.len(), 4, "{set:?}");
        assert!(set.windows(2).all(|w| w[1] >= w[0] + 2), "{set:?}");
        assert!(set.iter().all(|&l| l < n), "{set:?} of {n}");
        // Reuse begins only at chosen layers.
        assert!(begun.iter().all(|l| set.contains(l)), "{begun:?} ⊄ {set:?}");
    }
    if n == 32 {
        // VLA-Cache's layers as published, not scaled; it chooses none.
        let r = deep_report("vla-cache", "0.25");
        let begun = per_query(&r, "reuse_layers");
        assert!(
            begun.iter().any(|s| !s.is_empty()),
            "VLA-Cache reused nothing"
        );
        for (set, chosen) in begun.iter().zip(per_query(&r, "chosen_layers")) {
            assert!(set.iter().all(|l| [2, 6, 9, 11].contains(l)), "{set:?}");
            assert!(chosen.is_empty(), "{chosen:?}");
        }
    }
}
