//! `tvcache viz` on a bundled reach episode: the overlay's pixels against the classes of its step
//! file and the episode's own frame, the step file's sets against `tvcache run --json`, and bad
//! flags. The expected colours are worked out here with `tvcache_viz::blend` from the original
//! frame; the expected classes come from the step file, whose sets are checked against `run`.

#![allow(clippy::unwrap_used)]

use std::io::BufReader;
use std::path::Path;

use serde_json::Value;
use tvcache_episodes::Episode;
use tvcache_viz::{FrameLayout, GRID_COLOR, Grid, OVERLAY_ALPHA_PERCENT, PatchClass, blend};

mod common;

use common::{root, scratch, stderr, tvcache};

const EPISODE: &str = "fixtures/episodes/reach/ep_100";
const METHODS: [&str; 2] = ["tvcache", "vla-cache"];
const STEPS: [usize; 2] = [1, 2];

/// A PNG file as (width, height, RGB8 bytes).
fn read_png(path: &Path) -> (u32, u32, Vec<u8>) {
    let file = std::fs::File::open(path).unwrap();
    let mut reader = png::Decoder::new(BufReader::new(file)).read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb, "{}", path.display());
    assert_eq!(info.bit_depth, png::BitDepth::Eight, "{}", path.display());
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn pixel(img: &(u32, u32, Vec<u8>), x: u32, y: u32) -> [u8; 3] {
    let i = ((y * img.0 + x) * 3) as usize;
    [img.2[i], img.2[i + 1], img.2[i + 2]]
}

fn class_named(label: &str) -> PatchClass {
    PatchClass::ALL
        .into_iter()
        .find(|c| c.label() == label)
        .unwrap_or_else(|| panic!("unknown class {label:?}"))
}

fn usizes(v: &Value) -> Vec<usize> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect()
}

/// The pictures of both methods at steps 1 and 2, drawn once.
fn pictures() -> &'static Path {
    static DIR: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let out = scratch("viz").join("pictures");
        let o = tvcache(&[
            "viz",
            "--episodes",
            EPISODE,
            "--method",
            &METHODS.join(","),
            "--retention",
            "0.5",
            "--steps",
            "2,1",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        out
    })
}

/// The step file's classes are its sets: reused ⊂ P_reuse, task-relevant = static ∩ task,
/// changed outside P_static with a similarity below τ.
fn check_classes_follow_the_sets(step: &Value) {
    let classes: Vec<PatchClass> = step["classes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| class_named(c.as_str().unwrap()))
        .collect();
    let (p_static, p_task, p_reuse) = (
        usizes(&step["p_static"]),
        usizes(&step["p_task"]),
        usizes(&step["p_reuse"]),
    );
    let sets = usizes(&step["sets"]);
    assert_eq!(sets, [p_static.len(), p_task.len(), p_reuse.len()]);
    let tau = step["tau"].as_f64().unwrap();
    let similarity: Vec<f64> = step["similarity"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_f64().unwrap())
        .collect();
    assert_eq!(similarity.len(), classes.len());
    for (j, class) in classes.iter().enumerate() {
        let ok = match class {
            PatchClass::Reused => p_reuse.contains(&j),
            PatchClass::TaskRelevant => p_static.contains(&j) && p_task.contains(&j),
            PatchClass::Changed => !p_static.contains(&j) && similarity[j] < tau,
            PatchClass::Computed => !p_static.contains(&j) || p_reuse.contains(&j),
            PatchClass::Dropped => false,
        };
        assert!(ok, "patch {j}: {class:?} does not follow from the sets");
    }
}

#[test]
fn overlay_pixels_have_their_class_blend_and_the_grid_lies_on_patch_edges() {
    let dir = pictures();
    let ep = Episode::open(&root().join(EPISODE)).unwrap();
    for method in METHODS {
        for t in STEPS {
            let name = format!("step_{t:03}_{method}");
            let step: Value = serde_json::from_str(
                &std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap(),
            )
            .unwrap();
            assert_eq!(step["outcome"], "routed", "{name}");
            check_classes_follow_the_sets(&step);
            let g = usizes(&step["grid"]);
            let grid = Grid {
                rows: g[0],
                cols: g[1],
                patch: g[2],
            };
            let scale = step["scale"].as_u64().unwrap() as u32;
            let layout = FrameLayout::new(grid, scale).unwrap();
            let classes: Vec<PatchClass> = step["classes"]
                .as_array()
                .unwrap()
                .iter()
                .map(|c| class_named(c.as_str().unwrap()))
                .collect();
            let present: Vec<PatchClass> = PatchClass::ALL
                .into_iter()
                .filter(|c| classes.contains(c))
                .collect();
            // Patches that stayed but are not needed for the task, and patches that moved, exist
            // in any reach episode whatever the model.
            for needed in [PatchClass::Reused, PatchClass::Changed] {
                assert!(present.contains(&needed), "{name}: no {needed:?} patch");
            }

            let img = read_png(&dir.join(format!("{name}.png")));
            assert_eq!(
                (img.0, img.1),
                (layout.width(), layout.overlay_height(present.len())),
                "{name}: canvas size"
            );
            let frame = ep.load_frame(t, 0).unwrap();
            let width = grid.cols * grid.patch;
            let (x0, y0) = layout.frame_origin();
            for class in &present {
                let members: Vec<usize> = (0..classes.len())
                    .filter(|&j| classes[j] == *class)
                    .collect();
                let picks = [0, members.len() / 2, members.len() - 1];
                for j in picks.map(|i| members[i]) {
                    let (cx, cy) = layout.patch_center(j).unwrap();
                    let (sx, sy) = (((cx - x0) / scale) as usize, ((cy - y0) / scale) as usize);
                    let i = (sy * width + sx) * 3;
                    let original = [frame[i], frame[i + 1], frame[i + 2]];
                    let expected = match class.tint() {
                        Some(tint) => blend(original, tint, OVERLAY_ALPHA_PERCENT),
                        None => original,
                    };
                    assert_eq!(
                        pixel(&img, cx, cy),
                        expected,
                        "{name}: patch {j} ({class:?}) at ({cx}, {cy}), frame pixel {original:?}"
                    );
                }
            }
            // Grid lines: the first row and column of every patch, and the closing ones.
            for j in [0, grid.cols + 1, grid.len() - 1] {
                let (x, y, side, _) = layout.patch_rect(j).unwrap();
                assert_eq!(
                    pixel(&img, x, y + side / 2),
                    GRID_COLOR,
                    "{name}: patch {j} left edge"
                );
                assert_eq!(
                    pixel(&img, x + side / 2, y),
                    GRID_COLOR,
                    "{name}: patch {j} top edge"
                );
                assert_ne!(
                    pixel(&img, x + 1, y + 1),
                    GRID_COLOR,
                    "{name}: patch {j} inside"
                );
            }
            let (w, h) = layout.frame_size();
            assert_eq!(
                pixel(&img, x0 + w, y0 + h / 2),
                GRID_COLOR,
                "{name}: closing column"
            );
        }
    }
    // Side by side: both overlays and the gap between.
    let single = read_png(&dir.join("step_001_tvcache.png"));
    let both = read_png(&dir.join("step_001_compare.png"));
    assert!(both.0 > 2 * single.0, "compare is {}×{}", both.0, both.1);
    for file in [
        "step_001_relevance.png",
        "step_001_heads.png",
        "step_001_heads.svg",
        "step_001_layers.png",
        "step_001_layers.svg",
        "episode_tvcache_strip.png",
        "index.md",
    ] {
        assert!(dir.join(file).is_file(), "{file} missing");
    }
    let gif = std::fs::read(dir.join("episode_vla-cache.gif")).unwrap();
    assert_eq!(&gif[..6], b"GIF89a");
}

#[test]
fn step_files_agree_with_tvcache_run() {
    let dir = pictures();
    for method in METHODS {
        let json = scratch(&format!("viz-run-{method}")).join("report.json");
        let o = tvcache(&[
            "run",
            "--episodes",
            EPISODE,
            "--method",
            method,
            "--retention",
            "0.5",
            "--json",
            json.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let report: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let steps = report["episodes"][0]["steps"].as_array().unwrap();
        for t in STEPS {
            let name = format!("step_{t:03}_{method}.json");
            let step: Value =
                serde_json::from_str(&std::fs::read_to_string(dir.join(&name)).unwrap()).unwrap();
            let ran = steps.iter().find(|s| s["t"] == t).unwrap();
            let sets = &ran["sets"];
            let sizes = [&sets["p_static"], &sets["p_task"], &sets["p_reuse"]];
            assert_eq!(step["sets"], serde_json::json!(sizes), "{name}: sets");
            for field in ["reuse_layers", "reused_per_layer", "dropped_per_layer"] {
                assert_eq!(step[field], ran[field], "{name}: {field}");
            }
            // Every reused patch is counted at the deepest layer, where reuse is widest.
            let reused = step["classes"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|c| *c == "reused")
                .count();
            let deepest = usizes(&ran["reused_per_layer"]).into_iter().max().unwrap();
            assert_eq!(reused, deepest, "{name}: reused patches");
        }
    }
}

#[test]
fn bad_flags_exit_1_naming_the_flag_and_write_nothing() {
    let parent = scratch("viz-bad");
    let out = parent.join("out");
    // `shown`: the part of the value the message names.
    let check = |flag: &str, value: &str, shown: &str| {
        let out = out.to_str().unwrap();
        let mut args = vec!["viz"];
        for (f, v) in [
            ("--episodes", EPISODE),
            ("--retention", "0.5"),
            ("--out", out),
        ] {
            if f != flag {
                args.extend_from_slice(&[f, v]);
            }
        }
        args.extend_from_slice(&[flag, value]);
        let o = tvcache(&args);
        assert_eq!(o.status.code(), Some(1), "{flag} {value}: {}", stderr(&o));
        let err = stderr(&o);
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
        for needle in [flag, shown] {
            assert!(err.contains(needle), "{needle:?} not in {err}");
        }
        let left: Vec<String> = std::fs::read_dir(&parent)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(left.is_empty(), "{flag} {value}: left {left:?}");
    };
    check("--steps", "1,99", "99");
    check("--method", "fast", "fast");
    check("--method", "tvcache,tvcache", "tvcache");
    check("--retention", "1.5", "1.5");
    check(
        "--episodes",
        "fixtures/episodes/nowhere",
        "fixtures/episodes/nowhere",
    );
    check("--scale", "0", "0");
}
