//! Running the real `tvcache` binary from the repository root.

#![allow(dead_code, clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::{Command, Output};

use serde_json::Value;

/// The repository root (where the fixtures are), from the run-time CARGO_MANIFEST_DIR that
/// cargo test sets: a test binary reused from another checkout sharing the target directory
/// still reads this checkout.
pub fn root() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), PathBuf::from)
        .join("..")
}

/// The 8-layer policy the command-line tests replay with: half the bundled 32-layer
/// policy's FLOPs per query, and the one their per-layer arithmetic is worked out on (8 layers,
/// 256 visual tokens). `cli/tests/deep.rs` runs the bundled `fixtures/model/`.
pub const SMALL: &str = "fixtures/model-small";

/// The commands that replay a policy (`--model`, default the bundled `fixtures/model/`).
const REPLAYING: [&str; 5] = ["run", "sweep", "eval", "viz", "serve"];

/// `args` with `--model` [`SMALL`] after the command when it replays a policy and names none.
pub fn with_small<'a>(args: &[&'a str]) -> Vec<&'a str> {
    let mut all = args.to_vec();
    if args.first().is_some_and(|c| REPLAYING.contains(c)) && !args.contains(&"--model") {
        all.splice(1..1, ["--model", SMALL]);
    }
    all
}

/// Runs `tvcache args…` in the repository root, replaying with [`SMALL`] unless `args` name a
/// `--model` ([`with_small`]).
pub fn tvcache(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tvcache"))
        .args(with_small(args))
        .current_dir(root())
        .output()
        .expect("binary runs")
}

/// A fresh, empty scratch directory unique to this test process and `name`.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tvcache-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The process's standard error as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs `tvcache run --method M --retention R` on the bundled reach episodes with [`SMALL`]
/// and returns the JSON report; `name` keeps concurrent tests' scratch directories apart.
pub fn reach_report(method: &str, retention: &str, name: &str) -> Value {
    reach_report_with(method, retention, name, &[])
}

/// [`reach_report`] with more flags of `run` (a `--model` among them replaces [`SMALL`]).
pub fn reach_report_with(method: &str, retention: &str, name: &str, extra: &[&str]) -> Value {
    let json = scratch(name).join("report.json");
    let mut args = vec![
        "run",
        "--episodes",
        "fixtures/episodes/reach",
        "--method",
        method,
        "--retention",
        retention,
        "--json",
        json.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = tvcache(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap()
}

/// Every query's `field` (a list of whole numbers, e.g. `dropped_per_layer`) across a report's
/// episodes, in query order.
pub fn per_query(r: &Value, field: &str) -> Vec<Vec<u64>> {
    r["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|ep| ep["steps"].as_array().unwrap().iter())
        .map(|st| {
            st[field]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap())
                .collect()
        })
        .collect()
}
