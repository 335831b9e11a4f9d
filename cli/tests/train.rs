//! `tvcache train` and `tvcache eval` end to end on the bundled reach episodes, with a tiny model
//! so the test takes seconds.
#![allow(clippy::unwrap_used)]

mod common;

use common::{root, scratch, stderr, tvcache};

const TINY: [&str; 10] = [
    "--layers",
    "7",
    "--hidden",
    "16",
    "--heads",
    "2",
    "--kv-heads",
    "2",
    "--chunk",
    "2",
];

fn train(out: &str, steps: &str, extra: &[&str]) -> std::process::Output {
    train_on("fixtures/episodes/reach", out, steps, extra)
}

fn train_on(episodes: &str, out: &str, steps: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train",
        "--episodes",
        episodes,
        "--out",
        out,
        "--steps",
        steps,
        "--batch-size",
        "4",
        "--warmup",
        "2",
        "--checkpoint-every",
        "2",
        "--gripper-dim",
        "3",
    ];
    args.extend(TINY);
    args.extend(extra);
    tvcache(&args)
}

fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// `tvcache eval` of `model` on the bundled reach episodes into `report`; the report's text.
fn eval_reach(model: &std::path::Path, report: &std::path::Path) -> String {
    let o = eval_on_reach(model, &["--out", report.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    std::fs::read_to_string(report).unwrap()
}

/// `tvcache eval` of `model` on the bundled reach episodes, with `args` after.
fn eval_on_reach(model: &std::path::Path, args: &[&str]) -> std::process::Output {
    let mut all = vec![
        "eval",
        "--episodes",
        "fixtures/episodes/reach",
        "--model",
        model.to_str().unwrap(),
    ];
    all.extend_from_slice(args);
    tvcache(&all)
}

fn losses(path: &std::path::Path) -> Vec<f64> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
        .collect()
}

#[test]
fn train_writes_a_loadable_model_and_a_resumed_run_gives_the_same_curve() {
    let dir = scratch("train");
    let straight = dir.join("straight");
    let o = train(straight.to_str().unwrap(), "6", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    for file in [
        "model/config.json",
        "model/vla.json",
        "model/tokenizer.json",
        "model/model.safetensors",
        "model/train.json",
        "model/loss.csv",
        "checkpoints/latest.json",
        "checkpoints/step-000006/optimizer.bpk",
    ] {
        assert!(straight.join(file).is_file(), "{file} missing");
    }
    let full = losses(&straight.join("loss.csv"));
    assert_eq!(full.len(), 6);
    // The policy normalises its proprio with the episodes' 1st and 99th percentiles, one
    // pair per recorded value, inside the recorded range.
    let vla = json(&straight.join("model/vla.json"));
    let (low, high) = (
        vla["proprio_low"].as_array().unwrap(),
        vla["proprio_high"].as_array().unwrap(),
    );
    assert_eq!((low.len(), high.len()), (4, 4), "{vla}");
    // By default the proprio embedding also goes to every action query.
    assert_eq!(vla["proprio_to_queries"], serde_json::json!(true), "{vla}");
    let rows: Vec<Vec<f64>> = ["ep_100", "ep_101"]
        .iter()
        .flat_map(|e| {
            let ep = json(
                &root()
                    .join("fixtures/episodes/reach")
                    .join(e)
                    .join("episode.json"),
            );
            ep["proprio"]
                .as_array()
                .unwrap()
                .iter()
                .map(|r| {
                    r.as_array()
                        .unwrap()
                        .iter()
                        .map(|v| v.as_f64().unwrap())
                        .collect()
                })
                .collect::<Vec<Vec<f64>>>()
        })
        .collect();
    for d in 0..4 {
        let column = rows.iter().map(|r| r[d]);
        let (min, max) = column
            .clone()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(v), b.max(v))
            });
        let (l, h) = (low[d].as_f64().unwrap(), high[d].as_f64().unwrap());
        assert!(
            min - 1e-6 <= l && l <= h && h <= max + 1e-6,
            "dim {d}: {l}..{h} in {min}..{max}"
        );
    }

    // A second run into the same directory is refused, not silently merged.
    let again = train(straight.to_str().unwrap(), "6", &[]);
    assert_eq!(again.status.code(), Some(1));
    assert!(stderr(&again).contains("--resume"), "{}", stderr(&again));

    // The same command and seed give the same loss curve.
    let twin = dir.join("twin");
    let o = train(twin.to_str().unwrap(), "6", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(losses(&twin.join("loss.csv")), full);

    // A run stopped after 4 steps, whose log then got a torn line (as a kill mid-write leaves),
    // resumes from its checkpoint and ends on the straight run's curve.
    let split = dir.join("split");
    let o = train(split.to_str().unwrap(), "6", &["--stop-after", "4"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        !split.join("model").exists(),
        "no final model before the last step"
    );
    let mut log = std::fs::read_to_string(split.join("loss.csv")).unwrap();
    log.push_str("4,0.12");
    std::fs::write(split.join("loss.csv"), log).unwrap();
    let o = train(split.to_str().unwrap(), "6", &["--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("resuming from step 4"),
        "{}",
        stderr(&o)
    );
    let resumed = losses(&split.join("loss.csv"));
    assert_eq!(resumed.len(), 6);
    for (s, (a, b)) in resumed.iter().zip(&full).enumerate() {
        assert!((a - b).abs() < 1e-5, "step {s}: {a} vs {b}");
    }

    // A configuration change is refused on resume.
    let o = train(split.to_str().unwrap(), "8", &["--resume"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("train.json"), "{}", stderr(&o));

    // The trained model evaluates.
    let text = eval_reach(&straight.join("model"), &dir.join("policy.md"));
    assert!(text.starts_with("<!-- generated by `cargo xtask reproduce`"));
    assert!(text.contains("| reach-v3 | 2 |"), "{text}");
    assert!(text.contains("| overall | 2 |"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn train_rejects_bad_flags_without_writing() {
    let dir = scratch("train-bad");
    let out = dir.join("run");
    let o = train(out.to_str().unwrap(), "0", &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--steps"), "{}", stderr(&o));
    assert!(!out.exists());
    let o = train(out.to_str().unwrap(), "4", &["--control-hz", "7"]);
    assert_eq!(o.status.code(), Some(1));
    // One line naming the file, the field, its value and the flag it clashes with.
    let err = stderr(&o);
    assert!(
        err.contains("episode.json: field `fps`: 20 is not a multiple of the control rate 7 Hz (--control-hz)"),
        "{err}"
    );
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--tokenizer bpe` writes a `bpe` tokenizer.json that the model loads and evaluates with; a
/// vocabulary size below 2 is refused before anything is written.
#[test]
fn train_learns_a_bpe_tokenizer() {
    let dir = scratch("train-bpe");
    let out = dir.join("run");
    let o = train(
        out.to_str().unwrap(),
        "2",
        &["--tokenizer", "bpe", "--vocab-size", "64"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let tokenizer = json(&out.join("model/tokenizer.json"));
    assert_eq!(tokenizer["kind"], "bpe");
    let vocab = tokenizer["vocab"].as_array().unwrap().len();
    let merges = tokenizer["merges"].as_array().unwrap().len();
    assert!(vocab <= 64 && merges > 0, "{vocab} pieces, {merges} merges");
    assert_eq!(json(&out.join("train.json"))["shape"]["tokenizer"], "bpe");
    let text = eval_reach(&out.join("model"), &dir.join("policy.md"));
    assert!(text.contains("| reach-v3 | 2 |"), "{text}");

    let refused = dir.join("refused");
    let o = train(
        refused.to_str().unwrap(),
        "2",
        &["--tokenizer", "bpe", "--vocab-size", "1"],
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--vocab-size: 1"), "{}", stderr(&o));
    assert!(!refused.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--paraphrases` trains on every wording (each frame a sample once per wording) and records
/// them in train.json; `eval --paraphrases` measures the held-out wordings; a file holding a
/// held-out sentence among the training ones is refused in one line, before anything is written.
#[test]
fn paraphrases_train_every_wording_and_eval_measures_held_out_ones() {
    let dir = scratch("train-paraphrases");
    let file = "fixtures/instructions/paraphrases.json";
    let plain = train(dir.join("plain").to_str().unwrap(), "2", &[]);
    assert!(plain.status.success(), "{}", stderr(&plain));
    let out = dir.join("run");
    let o = train(
        out.to_str().unwrap(),
        "2",
        &["--paraphrases", file, "--tokenizer", "bpe"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let samples = |o: &std::process::Output| -> usize {
        let err = stderr(o);
        let line = err
            .lines()
            .find(|l| l.contains(" samples, "))
            .unwrap()
            .to_owned();
        line.split(" samples")
            .next()
            .unwrap()
            .rsplit(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    // reach-v3 has six training wordings, the recorded one among them.
    assert_eq!(samples(&o), 6 * samples(&plain));
    let config = json(&out.join("train.json"));
    assert_eq!(
        config["paraphrases"]["reach-v3"].as_array().unwrap().len(),
        6
    );

    let report = dir.join("policy.md");
    let e = eval_on_reach(
        &out.join("model"),
        &["--paraphrases", file, "--out", report.to_str().unwrap()],
    );
    assert!(e.status.success(), "{}", stderr(&e));
    let text = std::fs::read_to_string(&report).unwrap();
    assert!(text.contains("## Wording"), "{text}");
    assert!(text.contains("| reach-v3 | 3 |"), "{text}");
    assert!(
        text.contains("| reach-v3 | please move to the goal |"),
        "{text}"
    );

    // `--wordings validation` measures the file's other list; the per-wording errors average
    // to the task's error under the wordings.
    let e = eval_on_reach(
        &out.join("model"),
        &["--paraphrases", file, "--wordings", "validation", "--json"],
    );
    assert!(e.status.success(), "{}", stderr(&e));
    let v: serde_json::Value = serde_json::from_slice(&e.stdout).unwrap();
    assert_eq!(v["wording_list"], "validation");
    let w = &v["wording"][0];
    let by: Vec<&serde_json::Value> = w["by_wording"].as_array().unwrap().iter().collect();
    let listed = json(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join(file),
    )["validation"]["reach-v3"]
        .clone();
    assert_eq!(
        by.iter().map(|b| b["wording"].clone()).collect::<Vec<_>>(),
        listed.as_array().unwrap().clone()
    );
    let mean = by.iter().map(|b| b["error"].as_f64().unwrap()).sum::<f64>() / by.len() as f64;
    assert!((mean - w["held_out"].as_f64().unwrap()).abs() < 1e-9, "{w}");
    let worst = by
        .iter()
        .map(|b| b["error"].as_f64().unwrap())
        .fold(0.0, f64::max);
    assert!((worst - w["worst"].as_f64().unwrap()).abs() < 1e-12, "{w}");

    let bad = dir.join("bad.json");
    std::fs::write(
        &bad,
        r#"{"train": {"reach-v3": ["go"]}, "held_out": {"reach-v3": ["go"]}}"#,
    )
    .unwrap();
    let refused = dir.join("refused");
    let o = train(
        refused.to_str().unwrap(),
        "2",
        &["--paraphrases", bad.to_str().unwrap()],
    );
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains(
            "bad.json: field `held_out.reach-v3[0]`: \"go\" is also a training instruction"
        ),
        "{err}"
    );
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(!refused.exists());

    // A file without validation wordings cannot be measured on them: one line, no report.
    let held_only = dir.join("held_only.json");
    std::fs::write(
        &held_only,
        r#"{"train": {"reach-v3": ["go"]}, "held_out": {"reach-v3": ["head there"]}}"#,
    )
    .unwrap();
    let none = dir.join("none.md");
    let o = eval_on_reach(
        &out.join("model"),
        &[
            "--paraphrases",
            held_only.to_str().unwrap(),
            "--wordings",
            "validation",
            "--out",
            none.to_str().unwrap(),
        ],
    );
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("held_only.json: field `validation`: no wordings to measure"),
        "{err}"
    );
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(!none.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A copy of the bundled reach episodes with `success` set to `false` in the named ones.
fn reach_with_failures(dir: &std::path::Path, failed: &[&str]) -> std::path::PathBuf {
    let data = dir.join("data");
    for ep in ["ep_100", "ep_101"] {
        let src = common::root().join("fixtures/episodes/reach").join(ep);
        let dst = data.join(ep);
        std::fs::create_dir_all(&dst).unwrap();
        for f in std::fs::read_dir(&src).unwrap() {
            let f = f.unwrap().path();
            std::fs::copy(&f, dst.join(f.file_name().unwrap())).unwrap();
        }
        if failed.contains(&ep) {
            let path = dst.join("episode.json");
            let mut v = json(&path);
            v["success"] = serde_json::Value::Bool(false);
            std::fs::write(&path, v.to_string()).unwrap();
        }
    }
    data
}

#[test]
fn train_skips_failed_episodes_and_refuses_a_dataset_of_only_failures() {
    let dir = scratch("train-failed");
    let data = reach_with_failures(&dir, &["ep_101"]);
    let out = dir.join("run");
    let o = train_on(data.to_str().unwrap(), out.to_str().unwrap(), "2", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("skipping 1 episode(s)"),
        "{}",
        stderr(&o)
    );
    let config = json(&out.join("train.json"));
    let kept: Vec<&str> = config["episode_frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e[0].as_str().unwrap())
        .collect();
    assert_eq!(kept, ["ep_100"]);

    let all = reach_with_failures(&dir.join("all"), &["ep_100", "ep_101"]);
    let out = dir.join("none");
    let o = train_on(all.to_str().unwrap(), out.to_str().unwrap(), "2", &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("no episode to learn from"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists(), "nothing written for a refused run");

    // A failed rollout whose actions are an expert's labels (DAgger's) is a demonstration.
    let labelled = reach_with_failures(&dir.join("labelled"), &["ep_101"]);
    let path = labelled.join("ep_101/episode.json");
    let mut v = json(&path);
    v["labels"] = serde_json::Value::String("expert".to_owned());
    std::fs::write(&path, v.to_string()).unwrap();
    let out = dir.join("labelled-run");
    let o = train_on(labelled.to_str().unwrap(), out.to_str().unwrap(), "2", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stderr(&o).contains("skipping"), "{}", stderr(&o));
    let config = json(&out.join("train.json"));
    assert_eq!(config["episode_frames"].as_array().unwrap().len(), 2);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn train_init_starts_from_a_trained_policy_and_keeps_its_bounds() {
    let dir = scratch("train-init");
    let base = dir.join("base");
    let o = train(base.to_str().unwrap(), "6", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let base_model = base.join("model");
    let init = base_model.to_str().unwrap();

    // Fine-tuning on other episodes (push: other action ranges and words) with a learning rate
    // too small to move a weight gives back the base policy: its weights and its bounds.
    let tuned = dir.join("tuned");
    let o = train_on(
        "fixtures/episodes/push",
        tuned.to_str().unwrap(),
        "2",
        &["--init", init, "--lr", "1e-12", "--weight-decay", "0"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let (b, t) = (
        json(&base_model.join("vla.json")),
        json(&tuned.join("model/vla.json")),
    );
    assert_eq!(t["action_low"], b["action_low"]);
    assert_eq!(t["action_high"], b["action_high"]);
    let config = json(&tuned.join("train.json"));
    assert_eq!(config["init"].as_str(), Some(init));
    // The tuned model carries the base run's record.
    for file in ["train.json", "loss.csv"] {
        assert_eq!(
            std::fs::read(tuned.join("model/init").join(file)).unwrap(),
            std::fs::read(base_model.join(file)).unwrap(),
            "{file}"
        );
    }
    let report = |model: &std::path::Path, out: &str| {
        // Everything but the line naming the model.
        eval_reach(model, &dir.join(out))
            .lines()
            .filter(|l| !l.starts_with("Model `"))
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert_eq!(
        report(&tuned.join("model"), "tuned.md"),
        report(&base_model, "base.md")
    );

    // A shape that is not the policy's is refused before anything is written.
    let wrong = dir.join("wrong");
    let o = train(
        wrong.to_str().unwrap(),
        "2",
        &["--init", init, "--intermediate", "40"],
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--intermediate is 40 but the model has 43"),
        "{}",
        stderr(&o)
    );
    assert!(!wrong.exists());
    let o = train(
        wrong.to_str().unwrap(),
        "2",
        &["--init", init, "--proprio-input", "token"],
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--proprio-input is token but the model's is token-and-queries"),
        "{}",
        stderr(&o)
    );
    assert!(!wrong.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Copies `src` (an episode directory) to `dst`.
fn copy_episode(src: &std::path::Path, dst: &std::path::Path) {
    std::fs::create_dir_all(dst).unwrap();
    for entry in std::fs::read_dir(src).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dst.join(entry.file_name())).unwrap();
    }
}

/// `tvcache eval --json` of the bundled model on `episodes`: the report's reach-v3 row.
fn reach_row(episodes: &std::path::Path) -> serde_json::Value {
    let o = tvcache(&["eval", "--episodes", episodes.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    report["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["task"] == "reach-v3")
        .unwrap()
        .clone()
}

/// The image-dependence measurement shows the policy the task's other episode's picture: two
/// copies of one episode give no change at all, two different episodes a change; a task with
/// one episode has no such measurement.
#[test]
fn eval_image_swap_uses_the_other_episodes_picture() {
    let dir = scratch("eval-image-swap");
    let src = &root().join("fixtures/episodes/reach");
    copy_episode(&src.join("ep_100"), &dir.join("same/a"));
    copy_episode(&src.join("ep_100"), &dir.join("same/b"));
    let same = reach_row(&dir.join("same"));
    assert_eq!(same["image_swap_change"].as_f64(), Some(0.0), "{same}");
    assert_eq!(same["image_swap_error"], same["policy"], "{same}");

    let two = reach_row(src);
    let change = two["image_swap_change"].as_f64().unwrap();
    assert!(change > 0.0, "{two}");
    assert_ne!(two["image_swap_error"], two["policy"], "{two}");

    copy_episode(&src.join("ep_100"), &dir.join("one/a"));
    let one = reach_row(&dir.join("one"));
    assert!(one["image_swap_change"].is_null(), "{one}");
    let o = tvcache(&["eval", "--episodes", dir.join("one").to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(text.contains("| – | – | – |"), "{text}");

    // Reach with two episodes beside push with one: reach has the measurement, the overall row
    // does not (it would set an error over reach's frames against one over both tasks').
    copy_episode(&src.join("ep_100"), &dir.join("mixed/reach/a"));
    copy_episode(&src.join("ep_101"), &dir.join("mixed/reach/b"));
    copy_episode(
        &root().join("fixtures/episodes/push/ep_100"),
        &dir.join("mixed/push/a"),
    );
    let mixed = dir.join("mixed");
    assert!(reach_row(&mixed)["image_swap_change"].is_number());
    let o = tvcache(&["eval", "--episodes", mixed.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let overall = report["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["task"] == "overall")
        .unwrap()
        .clone();
    assert!(overall["image_swap_change"].is_null(), "{overall}");
    assert!(overall["image_swap_error"].is_null(), "{overall}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--aux-weight` trains an auxiliary head on every episode's `privileged` rows and keeps it
/// through `--init`; an episode without them, or a policy without the head under `--init`, is
/// refused with the file named and nothing written. `eval` reports the head's error.
#[test]
fn aux_weight_trains_a_head_on_the_privileged_state() {
    let dir = scratch("train-aux");
    let data = reach_with_failures(&dir, &[]);
    // Privileged rows in ep_100 only.
    let path = data.join("ep_100/episode.json");
    let mut v = json(&path);
    let rows = v["actions"].as_array().unwrap().len();
    let privileged: Vec<[f64; 3]> = (0..rows).map(|t| [0.01 * t as f64, 0.2, -0.1]).collect();
    v["privileged"] = serde_json::json!(privileged);
    std::fs::write(&path, v.to_string()).unwrap();
    let out = dir.join("missing");
    let o = train_on(
        data.to_str().unwrap(),
        out.to_str().unwrap(),
        "2",
        &["--aux-weight", "1"],
    );
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("ep_101") && err.contains("episode.json") && err.contains("privileged"),
        "{err}"
    );
    assert!(!out.exists(), "nothing written for a refused run");

    // Both episodes with privileged rows: the head is trained and saved.
    let path = data.join("ep_101/episode.json");
    let mut v = json(&path);
    let rows = v["actions"].as_array().unwrap().len();
    v["privileged"] = serde_json::json!(vec![[0.3, 0.1, 0.0]; rows]);
    std::fs::write(&path, v.to_string()).unwrap();
    let aux = dir.join("aux");
    let o = train_on(
        data.to_str().unwrap(),
        aux.to_str().unwrap(),
        "2",
        &["--aux-weight", "1"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let vla = json(&aux.join("model/vla.json"));
    assert_eq!(vla["aux_dim"], 3);
    assert_eq!(json(&aux.join("train.json"))["optim"]["aux_weight"], 1.0);

    // Fine-tuning keeps training it; a policy without the head cannot.
    let model = aux.join("model");
    let mut args = vec!["--init", model.to_str().unwrap(), "--aux-weight", "0.5"];
    let tuned = dir.join("tuned");
    let o = train_on(data.to_str().unwrap(), tuned.to_str().unwrap(), "2", &args);
    assert!(o.status.success(), "{}", stderr(&o));
    let plain = dir.join("plain");
    let o = train_on(data.to_str().unwrap(), plain.to_str().unwrap(), "2", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let plain_model = plain.join("model");
    args[1] = plain_model.to_str().unwrap();
    let refused = dir.join("refused");
    let o = train_on(
        data.to_str().unwrap(),
        refused.to_str().unwrap(),
        "2",
        &args,
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("aux_dim"), "{}", stderr(&o));
    assert!(!refused.exists());

    // `eval` reports the head's error per state dimension beside the per-task mean state's.
    let aux_report = |model: &std::path::Path| -> serde_json::Value {
        let o = tvcache(&[
            "eval",
            "--model",
            model.to_str().unwrap(),
            "--episodes",
            data.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        report["aux"].clone()
    };
    let states: Vec<[f64; 3]> = ["ep_100", "ep_101"]
        .iter()
        .flat_map(|ep| {
            let v = json(&data.join(ep).join("episode.json"));
            v["privileged"]
                .as_array()
                .unwrap()
                .iter()
                .map(|r| std::array::from_fn(|d| r[d].as_f64().unwrap() as f32 as f64))
                .collect::<Vec<_>>()
        })
        .collect();
    let n = states.len() as f64;
    let rows = aux_report(&model);
    let rows = rows.as_array().expect("an aux section");
    assert_eq!(rows.len(), 2, "{rows:?}");
    for row in rows {
        assert_eq!(row["frames"], states.len(), "{row}");
        for d in 0..3 {
            let mean = states.iter().map(|s| s[d]).sum::<f64>() / n;
            let constant = states.iter().map(|s| (s[d] - mean).abs()).sum::<f64>() / n;
            let got = row["constant"][d].as_f64().unwrap();
            assert!((got - constant).abs() < 1e-6, "s{d}: {got} vs {constant}");
            assert!(row["policy"][d].as_f64().unwrap() >= 0.0, "{row}");
        }
    }
    assert_eq!(rows[0]["task"], "reach-v3");
    assert_eq!(rows[1]["task"], "overall");
    // Without the head, or with an episode of the task lacking the state, there is none.
    assert!(aux_report(&plain_model).is_null());
    let path = data.join("ep_101/episode.json");
    let mut v = json(&path);
    v.as_object_mut().unwrap().remove("privileged");
    std::fs::write(&path, v.to_string()).unwrap();
    assert!(aux_report(&model).is_null());
    let _ = std::fs::remove_dir_all(&dir);
}
