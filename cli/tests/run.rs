//! `tvcache run` on the bundled episodes and on crafted bad ones.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use serde_json::Value;

mod common;

use common::{reach_report as report, root, scratch, stderr, tvcache};

/// The deterministic part of a report: per-task proxies, retention and FLOPs, and per-step
/// effective retention, FLOPs and set sizes.
fn deterministic(r: &Value) -> String {
    let mut out = String::new();
    let s = &r["summary"];
    for t in s["tasks"].as_array().unwrap().iter().chain([&s["overall"]]) {
        out += &format!(
            "{} eps={} queries={} success={:.2} fidelity={:.2} l1_expert={:.4} l1_full={:.4} eff_ret={:.4} gflops={:.4} conv={:.4} reuse={:.2} forced={}\n",
            t["task"].as_str().unwrap(),
            t["episodes"],
            t["queries"],
            t["success_proxy"].as_f64().unwrap(),
            t["fidelity"].as_f64().unwrap(),
            t["l1_expert"].as_f64().unwrap(),
            t["l1_full"].as_f64().unwrap(),
            t["effective_retention"].as_f64().unwrap(),
            t["gflops"].as_f64().unwrap(),
            t["gflops_convention"].as_f64().unwrap(),
            t["mean_reuse"].as_f64().unwrap(),
            t["forced"],
        );
    }
    for ep in r["episodes"].as_array().unwrap() {
        out += &format!(
            "{}\n",
            Path::new(ep["dir"].as_str().unwrap())
                .file_name()
                .unwrap()
                .to_string_lossy()
        );
        for st in ep["steps"].as_array().unwrap() {
            let sets = &st["sets"];
            out += &format!(
                "  t={} flops={} eff_ret={:.4} sets=[{},{},{}] layers={} match={}/{}/{}\n",
                st["t"],
                st["flops"],
                st["effective_retention"].as_f64().unwrap(),
                sets["p_static"],
                sets["p_task"],
                sets["p_reuse"],
                st["reuse_layers"],
                st["match_expert"],
                st["match_full"],
                st["executed"]
            );
        }
    }
    out
}

#[test]
fn tvcache_at_one_eighth_is_cheaper_than_vanilla_and_deterministic() {
    let vanilla = report("vanilla", "1", "vanilla");
    let tv = report("tvcache", "0.125", "tv");
    let again = report("tvcache", "0.125", "tv-again");
    let (v, t) = (&vanilla["summary"]["overall"], &tv["summary"]["overall"]);
    assert!(
        t["gflops"].as_f64().unwrap() < v["gflops"].as_f64().unwrap(),
        "FLOPs must drop"
    );
    assert!(t["gflops_convention"].as_f64().unwrap() < v["gflops_convention"].as_f64().unwrap());
    assert_eq!(v["effective_retention"].as_f64().unwrap(), 1.0);
    let eff = t["effective_retention"].as_f64().unwrap();
    assert!(eff > 0.0 && eff < 1.0, "effective retention {eff}");
    assert_eq!(
        v["fidelity"].as_f64().unwrap(),
        100.0,
        "vanilla is its own reference"
    );
    assert_eq!(deterministic(&tv), deterministic(&again), "two runs differ");
    assert_eq!(tv["config"]["method"], "tvcache");
    insta::assert_snapshot!("vanilla_reach", deterministic(&vanilla));
    insta::assert_snapshot!("tvcache_0125_reach", deterministic(&tv));
}

#[test]
fn vla_cache_runs_and_reports_routing() {
    let r = report("vla-cache", "0.25", "vla");
    let timing = &r["summary"]["timing"];
    assert_eq!(timing["routing_ms"].as_array().unwrap().len(), 6);
    // Every query's routing cost by name; the components add up to the total.
    for st in r["episodes"][0]["steps"].as_array().unwrap() {
        let ms = |k: &str| st["routing_ms"][k].as_f64().unwrap();
        let parts = ms("patch_similarity")
            + ms("head_filtering")
            + ms("token_selection")
            + ms("layer_selection")
            + ms("bookkeeping");
        assert!((parts - ms("total")).abs() < 1e-6, "{}", st["routing_ms"]);
    }
    assert!(timing["control_hz"].as_f64().unwrap() > 0.0);
    insta::assert_snapshot!("vla_cache_025_reach", deterministic(&r));
}

/// Copies the first reach episode into a fresh dataset and lets `damage` break it.
fn broken(name: &str, damage: impl FnOnce(&Path)) -> PathBuf {
    let data = scratch(name);
    let ep = data.join("ep");
    std::fs::create_dir_all(&ep).unwrap();
    for entry in std::fs::read_dir(root().join("fixtures/episodes/reach/ep_100")).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), ep.join(entry.file_name())).unwrap();
    }
    damage(&ep);
    data
}

fn edit_json(ep: &Path, f: impl FnOnce(&mut Value)) {
    let path = ep.join("episode.json");
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
}

fn check_rejected(data: &Path, needles: &[&str]) {
    let out = data.join("out.json");
    let o = tvcache(&[
        "run",
        "--episodes",
        data.to_str().unwrap(),
        "--method",
        "tvcache",
        "--json",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let err = stderr(&o);
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    for n in needles {
        assert!(err.contains(n), "{n:?} not in {err}");
    }
    assert!(!out.exists(), "no output file on error");
    assert!(o.stdout.is_empty(), "no report on error");
}

#[test]
fn every_validation_error_is_one_line_and_writes_nothing() {
    check_rejected(
        &broken("missing", |ep| {
            edit_json(ep, |v| {
                drop(v.as_object_mut().unwrap().remove("instruction"))
            })
        }),
        &["episode.json", "instruction"],
    );
    check_rejected(
        &broken("nan", |ep| {
            edit_json(ep, |v| v["actions"][2][1] = Value::from("NaN"))
        }),
        &["episode.json", "actions", "NaN"],
    );
    check_rejected(
        &broken("empty", |ep| {
            edit_json(ep, |v| v["actions"] = Value::Array(vec![]))
        }),
        &["actions", "empty"],
    );
    check_rejected(
        &broken("length", |ep| {
            edit_json(ep, |v| {
                v["actions"]
                    .as_array_mut()
                    .unwrap()
                    .push(Value::from(vec![0.0; 4]));
                v["proprio"]
                    .as_array_mut()
                    .unwrap()
                    .push(Value::from(vec![0.0; 4]));
            })
        }),
        &["actions", "frame_014.png"],
    );
    check_rejected(
        &broken("missing-frame", |ep| {
            std::fs::remove_file(ep.join("frame_005.png")).unwrap()
        }),
        &["frame_005.png"],
    );
    check_rejected(
        &broken("truncated", |ep| {
            let p = ep.join("frame_003.png");
            let bytes = std::fs::read(&p).unwrap();
            std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        }),
        &["frame_003.png", "truncated or corrupt"],
    );
    check_rejected(
        &broken("size", |ep| {
            // A frame of another episode size: the first frame of a 224×224 episode, declared 112×112.
            edit_json(ep, |v| v["image_size"] = Value::from(vec![112, 112]));
        }),
        &["frame_000.png", "224"],
    );
    check_rejected(
        &broken("fps", |ep| edit_json(ep, |v| v["fps"] = Value::from(-1))),
        &["fps", "-1"],
    );
}

#[test]
fn frames_that_do_not_fit_the_model_are_rejected() {
    // A valid episode whose action width differs from the model's.
    let data = broken("width", |ep| {
        edit_json(ep, |v| {
            for row in v["actions"].as_array_mut().unwrap() {
                row.as_array_mut().unwrap().push(Value::from(0.0));
            }
        })
    });
    check_rejected(&data, &["episode.json", "actions", "5 dimensions", "4"]);
}

/// `tvcache run` of one reach episode with `TVCACHE_MAX_ISA` set to `isa`.
fn run_capped(isa: &str, method: &str, name: &str) -> (std::process::Output, PathBuf) {
    let json = scratch(name).join("report.json");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_tvcache"))
        .args([
            "run",
            "--episodes",
            "fixtures/episodes/reach/ep_100",
            "--method",
            method,
        ])
        .args(["--retention", "0.25", "--json", json.to_str().unwrap()])
        .args(["--model", common::SMALL])
        .env("TVCACHE_MAX_ISA", isa)
        .current_dir(root())
        .output()
        .unwrap();
    (o, json)
}

/// Every step's actions, to the bit, and the report's deterministic part.
fn actions_and_decisions(json: &Path) -> String {
    let r: Value = serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    let mut out = deterministic(&r);
    for ep in r["episodes"].as_array().unwrap() {
        for st in ep["steps"].as_array().unwrap() {
            for key in [
                "actions",
                "reused_per_layer",
                "dropped_per_layer",
                "chosen_layers",
            ] {
                out += &format!("{key}={}\n", st[key]);
            }
        }
    }
    out
}

/// The kernels capped to each narrower vector unit of this CPU give the same run to the bit:
/// the property `reproduce --check` relies on across machines, checked on this one. A cap that
/// names no unit is a one-line error that writes nothing.
#[test]
fn every_vector_width_gives_the_same_run() {
    for method in ["vla-cache", "tvcache"] {
        let (o, json) = run_capped("avx512", method, &format!("isa-wide-{method}"));
        assert!(o.status.success(), "{}", stderr(&o));
        let widest = actions_and_decisions(&json);
        // The baseline computes each fused multiply-add in libm, about 50 times slower: one
        // method.
        let narrower: &[&str] = if method == "tvcache" {
            &["avx2", "baseline"]
        } else {
            &["avx2"]
        };
        for &isa in narrower {
            let (o, json) = run_capped(isa, method, &format!("isa-{isa}-{method}"));
            assert!(o.status.success(), "{isa}: {}", stderr(&o));
            assert!(
                actions_and_decisions(&json) == widest,
                "{method} capped to {isa} differs from the widest unit"
            );
        }
    }
    let (o, json) = run_capped("avx3", "tvcache", "isa-bad");
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(
        stderr(&o).trim(),
        "error: TVCACHE_MAX_ISA: `avx3` is not one of baseline, avx2, avx512"
    );
    assert!(!json.exists());
}

#[test]
fn bad_flags_name_their_value() {
    let o = tvcache(&[
        "run",
        "--episodes",
        "fixtures/episodes/reach",
        "--method",
        "fastest",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("fastest") && stderr(&o).contains("tvcache"),
        "{}",
        stderr(&o)
    );
    let o = tvcache(&[
        "run",
        "--episodes",
        "fixtures/episodes/reach",
        "--retention",
        "1.5",
    ]);
    assert!(
        stderr(&o).contains("--retention") && stderr(&o).contains("1.5"),
        "{}",
        stderr(&o)
    );
    let o = tvcache(&[
        "run",
        "--episodes",
        "fixtures/episodes/reach",
        "--model",
        "no/model",
    ]);
    assert!(stderr(&o).contains("no/model"), "{}", stderr(&o));
    let o = tvcache(&["run", "--episodes", "no/such/data"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no/such/data"), "{}", stderr(&o));
}

#[test]
fn a_killed_run_keeps_every_finished_episode() {
    let dir = scratch("killed");
    let json = dir.join("report.json");
    let partial = dir.join("report.json.partial.jsonl");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_tvcache"))
        .args([
            "run",
            "--model",
            common::SMALL,
            "--episodes",
            "fixtures/episodes",
            "--method",
            "tvcache",
            "--json",
            json.to_str().unwrap(),
        ])
        .current_dir(root())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
    let lines = loop {
        let n = std::fs::read_to_string(&partial)
            .map(|t| t.lines().count())
            .unwrap_or(0);
        if n >= 1 || std::time::Instant::now() > deadline {
            break n;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(lines >= 1, "no finished episode was kept");
    assert!(!json.exists(), "the report is written only at the end");
    let text = std::fs::read_to_string(&partial).unwrap();
    for line in text.lines().filter(|l| l.ends_with('}')) {
        let ep: Value = serde_json::from_str(line).unwrap();
        assert!(!ep["steps"].as_array().unwrap().is_empty());
    }
    // A run that finishes leaves the report and no sidecar.
    let done = dir.join("done.json");
    let o = tvcache(&[
        "run",
        "--episodes",
        "fixtures/episodes/reach",
        "--json",
        done.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(done.exists() && !dir.join("done.json.partial.jsonl").exists());
}
