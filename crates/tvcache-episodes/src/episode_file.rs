//! `episode.json` as it lies on disk and its field rules; [`EpisodeFile::into_episode`], beside
//! [`Episode`](crate::Episode) in `episode.rs`, is the one function that validates it into one.

use std::collections::HashSet;
use std::fs;
use std::path::Path;

use serde::Serialize;

use crate::raw_file::{RawFile, numbers};
use crate::{EpisodeError, MAX_IMAGE_SIDE};

/// The file every episode directory holds.
pub const EPISODE_JSON: &str = "episode.json";

/// A serde mirror of `episode.json` (episode format v1): the fields as written, checked for JSON
/// types only. [`EpisodeFile::into_episode`] checks everything else.
///
/// Reading goes through [`EpisodeFile::parse`] rather than `Deserialize`, so that a missing field
/// or a non-number inside `actions` becomes its own [`EpisodeError`] variant with the row and
/// column, and a JSON type error names its field. `Serialize` writes the same fields, leaving
/// absent optional ones out; [`crate::write_episode`] lays them out one table row per line, as
/// the recorder does.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeFile {
    /// The language instruction; required and non-empty.
    pub instruction: String,
    /// `T` rows of `A ≥ 1` numbers: `actions[t]` is what the expert did after seeing frame `t`.
    pub actions: Vec<Vec<f32>>,
    /// Control rate of the frames in Hz; positive and finite.
    pub fps: f64,
    /// `[H, W]` of every frame.
    pub image_size: [usize; 2],
    /// The task ("suite") the episode belongs to; without it, the parent directory names it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    /// Whether the recorded episode succeeded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub success: Option<bool>,
    /// The environment seed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// `T` rows of `P ≥ 1` proprioceptive numbers.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub proprio: Option<Vec<Vec<f32>>>,
    /// `T` rows of `S ≥ 1` numbers of simulator state the policy never sees (e.g. object and
    /// goal positions), for training-only auxiliary targets.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub privileged: Option<Vec<Vec<f32>>>,
    /// Distinct camera names of `[A-Za-z0-9_-]+`; absent for a single unnamed camera.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cameras: Option<Vec<String>>,
    /// Free-text provenance.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// What the action rows are; absent means [`Labels::Executed`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub labels: Option<Labels>,
}

/// What an episode's action rows are (the optional `labels` field of `episode.json`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Labels {
    /// `actions[t]` is what the recorded policy did after seeing frame `t` (the default).
    #[default]
    Executed,
    /// `actions[t]` is an expert's label of the state at frame `t`, which another policy may
    /// have visited and acted on differently (DAgger's aggregated episodes): a demonstration
    /// even where the episode failed.
    Expert,
}

impl EpisodeFile {
    /// Reads and parses `path` (an `episode.json`). An unreadable file is an
    /// [`EpisodeError::Io`] naming it.
    pub fn read(path: &Path) -> Result<EpisodeFile, EpisodeError> {
        let text = fs::read_to_string(path).map_err(|source| EpisodeError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        EpisodeFile::parse(&text, path)
    }

    /// Parses the text of an `episode.json`; `path` names the file in errors. Unknown fields are
    /// ignored; a field given twice is an error.
    pub fn parse(text: &str, path: &Path) -> Result<EpisodeFile, EpisodeError> {
        let raw: RawFile = serde_json::from_str(text).map_err(|source| EpisodeError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        let missing = |field| EpisodeError::MissingField {
            path: path.to_path_buf(),
            field,
        };
        let instruction = raw.instruction.ok_or_else(|| missing("instruction"))?;
        let actions = raw.actions.ok_or_else(|| missing("actions"))?;
        Ok(EpisodeFile {
            instruction,
            actions: numbers(path, "actions", actions)?,
            fps: raw.fps.ok_or_else(|| missing("fps"))?,
            image_size: raw.image_size.ok_or_else(|| missing("image_size"))?,
            task: raw.task.flatten(),
            success: raw.success.flatten(),
            seed: raw.seed.flatten(),
            proprio: match raw.proprio.flatten() {
                Some(rows) => Some(numbers(path, "proprio", rows)?),
                None => None,
            },
            privileged: match raw.privileged.flatten() {
                Some(rows) => Some(numbers(path, "privileged", rows)?),
                None => None,
            },
            cameras: raw.cameras.flatten(),
            source: raw.source.flatten(),
            labels: raw.labels.flatten(),
        })
    }

    /// Checks every rule of the format that needs no frame file; `path` names the file in
    /// errors. The checks run in field order: instruction, fps, image_size, actions, proprio,
    /// privileged, cameras, task.
    pub(crate) fn check(&self, path: &Path) -> Result<(), EpisodeError> {
        let invalid = |field, value: String, problem: &str| EpisodeError::Invalid {
            path: path.to_path_buf(),
            field,
            value,
            problem: problem.to_owned(),
        };
        if self.instruction.trim().is_empty() {
            return Err(invalid(
                "instruction",
                format!("{:?}", self.instruction),
                "is empty",
            ));
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(invalid(
                "fps",
                self.fps.to_string(),
                "is not a positive number",
            ));
        }
        let [height, width] = self.image_size;
        if height == 0 || width == 0 {
            return Err(invalid(
                "image_size",
                format!("[{height}, {width}]"),
                "is not two positive integers",
            ));
        }
        if height > MAX_IMAGE_SIDE || width > MAX_IMAGE_SIDE {
            return Err(invalid(
                "image_size",
                format!("[{height}, {width}]"),
                &format!("exceeds the {MAX_IMAGE_SIDE}×{MAX_IMAGE_SIDE} limit"),
            ));
        }
        if self.actions.is_empty() {
            return Err(EpisodeError::EmptyEpisode {
                path: path.to_path_buf(),
            });
        }
        check_table(path, "actions", &self.actions)?;
        // The optional tables, one row per action row.
        let tables = [("proprio", &self.proprio), ("privileged", &self.privileged)];
        for (field, table) in tables {
            let Some(rows) = table else { continue };
            if rows.len() != self.actions.len() {
                return Err(EpisodeError::RowCount {
                    path: path.to_path_buf(),
                    field,
                    rows: rows.len(),
                    expected: self.actions.len(),
                });
            }
            check_table(path, field, rows)?;
        }
        if let Some(cameras) = &self.cameras {
            if cameras.is_empty() {
                return Err(invalid(
                    "cameras",
                    "[]".to_owned(),
                    "is empty (leave the field out for a single unnamed camera)",
                ));
            }
            let mut seen = HashSet::with_capacity(cameras.len());
            for name in cameras {
                if !is_camera_name(name) {
                    return Err(invalid(
                        "cameras",
                        format!("{name:?}"),
                        "is not a name of [A-Za-z0-9_-]+",
                    ));
                }
                if !seen.insert(name.as_str()) {
                    return Err(EpisodeError::DuplicateCamera {
                        path: path.to_path_buf(),
                        name: name.clone(),
                    });
                }
            }
        }
        if let Some(task) = &self.task
            && task.trim().is_empty()
        {
            return Err(invalid("task", format!("{task:?}"), "is empty"));
        }
        Ok(())
    }
}

/// Checks a `T × width` table: row 0 sets a width of at least 1, every row has it, every entry is
/// finite.
fn check_table(path: &Path, field: &'static str, rows: &[Vec<f32>]) -> Result<(), EpisodeError> {
    let width = rows.first().map_or(0, Vec::len);
    if width == 0 {
        return Err(EpisodeError::EmptyRow {
            path: path.to_path_buf(),
            field,
            row: 0,
        });
    }
    for (row, values) in rows.iter().enumerate() {
        if values.len() != width {
            return Err(EpisodeError::RowLength {
                path: path.to_path_buf(),
                field,
                row,
                len: values.len(),
                expected: width,
            });
        }
        if let Some(column) = values.iter().position(|v| !v.is_finite()) {
            return Err(EpisodeError::NotFinite {
                path: path.to_path_buf(),
                field,
                row,
                column,
                value: values[column].to_string(),
            });
        }
    }
    Ok(())
}

fn is_camera_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const VALID: &str = r#"{
        "instruction": "reach the puck",
        "actions": [[0.5, -1], [0.25, 2]],
        "fps": 20,
        "image_size": [4, 6]
    }"#;

    /// Parses and validates `json`; `expected` is `Ok(())` or the exact error message, with the
    /// file written as `ep/episode.json`.
    fn check(json: &str, expected: Result<(), &str>) {
        let path = Path::new("ep").join(EPISODE_JSON);
        let got = EpisodeFile::parse(json, &path)
            .and_then(|file| file.into_episode(Path::new("ep"), "folder"))
            .map(|_| ())
            .map_err(|e| e.to_string());
        assert_eq!(got, expected.map_err(str::to_owned), "for {json}");
    }

    /// `VALID` with `"key": value` replaced or added (`value` None removes the key).
    fn with(key: &str, value: Option<&str>) -> String {
        let mut object: serde_json::Map<String, serde_json::Value> =
            serde_json::from_str(VALID).expect("VALID is JSON");
        match value {
            Some(v) => object.insert(key.to_owned(), serde_json::from_str(v).expect("value")),
            None => object.remove(key),
        };
        serde_json::to_string(&object).expect("serialise")
    }

    #[test]
    fn a_valid_file_gives_the_fields_as_written() {
        let file = EpisodeFile::parse(VALID, Path::new("e.json")).expect("valid");
        assert_eq!(file.actions, vec![vec![0.5, -1.0], vec![0.25, 2.0]]);
        let episode = file.into_episode(Path::new("ep"), "folder").expect("valid");
        assert_eq!(episode.image_size, (4, 6));
        assert_eq!(episode.task, "folder");
        assert_eq!(episode.cameras, Vec::<String>::new());
        assert_eq!((episode.len(), episode.action_dim()), (2, 2));
        check(&with("unknown_field", Some("{\"x\": [1]}")), Ok(()));
        check(&with("task", Some("null")), Ok(()));
        check(&with("cameras", Some(r#"["corner", "wrist-2"]"#)), Ok(()));
    }

    #[test]
    fn the_recorders_layout_and_extra_fields_are_read() {
        // The layout and field order of tools/record_metaworld.py, with its two fields the
        // format does not know ("success_step", "renderer").
        let text = concat!(
            "{\n",
            "  \"instruction\": \"reach the goal\",\n",
            "  \"task\": \"reach-v3\",\n",
            "  \"success\": true,\n",
            "  \"success_step\": null,\n",
            "  \"seed\": 100,\n",
            "  \"fps\": 80,\n",
            "  \"image_size\": [224, 224],\n",
            "  \"source\": \"metaworld==3.0.0 scripted expert, camera corner\",\n",
            "  \"renderer\": \"mujoco==3.3.0 MUJOCO_GL=egl\",\n",
            "  \"actions\": [\n    [0.1, -1.0, 0.0, 1.0],\n    [0.25, 0.5, -0.125, -1.0]\n  ],\n",
            "  \"proprio\": [\n    [0.0, 0.6, 0.2, 1.0],\n    [0.01, 0.61, 0.2, 0.9]\n  ]\n",
            "}\n"
        );
        let episode = EpisodeFile::parse(text, Path::new("e"))
            .and_then(|f| f.into_episode(Path::new("reach/ep_100"), "reach"))
            .expect("the recorder's output is valid");
        assert_eq!(episode.task, "reach-v3");
        assert_eq!(
            (episode.fps, episode.seed, episode.success),
            (80.0, Some(100), Some(true))
        );
        assert_eq!(episode.actions[1], [0.25, 0.5, -0.125, -1.0]);
        assert_eq!(episode.proprio.as_ref().map(|p| p[1][1]), Some(0.61));
    }

    #[test]
    fn the_task_field_wins_over_the_folder() {
        let file = EpisodeFile::parse(&with("task", Some("\"reach-v3\"")), Path::new("e"));
        let episode = file
            .and_then(|f| f.into_episode(Path::new("ep"), "folder"))
            .expect("valid");
        assert_eq!(episode.task, "reach-v3");
    }

    #[test]
    fn missing_required_fields_are_named() {
        for field in ["instruction", "actions", "fps", "image_size"] {
            let message = format!("ep/episode.json: missing field \"{field}\"");
            check(&with(field, None), Err(&message));
        }
    }

    #[test]
    fn non_numbers_in_tables_are_located() {
        // Row 1, column 0 is the string "nan"; then null; then a value beyond f32::MAX.
        let cases = [
            (
                r#"[[0, 1], ["nan", 1]]"#,
                "value \"nan\" at row 1, column 0",
            ),
            ("[[0, 1], [2, null]]", "value null at row 1, column 1"),
            ("[[0, 1e39]]", "value 1e39 at row 0, column 1"),
        ];
        for (actions, located) in cases {
            let message =
                format!("ep/episode.json: field \"actions\": {located} is not a finite number");
            check(&with("actions", Some(actions)), Err(&message));
        }
        let proprio = with("proprio", Some("[[1], [true]]"));
        check(
            &proprio,
            Err(
                "ep/episode.json: field \"proprio\": value true at row 1, column 0 is not a finite number",
            ),
        );
    }

    #[test]
    fn table_shapes_are_checked() {
        check(
            &with(
                "actions",
                Some("[[1, 2, 3, 4], [1, 2, 3, 4], [1, 2, 3, 4], [1, 2, 3]]"),
            ),
            Err("ep/episode.json: field \"actions\": row 3 has 3 numbers, expected 4"),
        );
        check(
            &with("actions", Some("[]")),
            Err("ep/episode.json: field \"actions\": empty episode (0 rows)"),
        );
        check(
            &with("actions", Some("[[], []]")),
            Err("ep/episode.json: field \"actions\": row 0 has no numbers"),
        );
        check(
            &with("proprio", Some("[[1, 2]]")),
            Err("ep/episode.json: field \"proprio\": 1 rows but \"actions\" has 2"),
        );
        check(
            &with("proprio", Some("[[1, 2], [3]]")),
            Err("ep/episode.json: field \"proprio\": row 1 has 1 numbers, expected 2"),
        );
        check(
            &with("privileged", Some("[[1, 2, 3]]")),
            Err("ep/episode.json: field \"privileged\": 1 rows but \"actions\" has 2"),
        );
        check(
            &with("privileged", Some("[[1, 2], [3, \"x\"]]")),
            Err(
                "ep/episode.json: field \"privileged\": value \"x\" at row 1, column 1 is not a finite number",
            ),
        );
        check(&with("privileged", Some("[[1, 2], [3, 4]]")), Ok(()));
    }

    #[test]
    fn scalar_fields_are_range_checked() {
        let cases = [
            ("fps", "-1", "-1 is not a positive number"),
            ("fps", "0", "0 is not a positive number"),
            ("instruction", "\" \"", "\" \" is empty"),
            ("task", "\"\"", "\"\" is empty"),
            (
                "image_size",
                "[0, 224]",
                "[0, 224] is not two positive integers",
            ),
            (
                "image_size",
                "[224, 5000]",
                "[224, 5000] exceeds the 4096×4096 limit",
            ),
            (
                "cameras",
                "[]",
                "[] is empty (leave the field out for a single unnamed camera)",
            ),
            (
                "cameras",
                "[\"wrist cam\"]",
                "\"wrist cam\" is not a name of [A-Za-z0-9_-]+",
            ),
            (
                "cameras",
                "[\"wrist\", \"corner\", \"wrist\"]",
                "\"wrist\" appears more than once",
            ),
        ];
        for (field, value, problem) in cases {
            let message = format!("ep/episode.json: field \"{field}\": {problem}");
            check(&with(field, Some(value)), Err(&message));
        }
    }

    #[test]
    fn labels_are_executed_unless_marked_expert() {
        let open = |json: &str| {
            EpisodeFile::parse(json, Path::new("e.json"))
                .and_then(|file| file.into_episode(Path::new("ep"), "folder"))
                .map(|episode| episode.labels)
        };
        assert_eq!(open(VALID).expect("valid"), Labels::Executed);
        let expert = open(&with("labels", Some("\"expert\""))).expect("valid");
        assert_eq!(expert, Labels::Expert);
        let executed = open(&with("labels", Some("\"executed\""))).expect("valid");
        assert_eq!(executed, Labels::Executed);
        let text = with("labels", Some("\"oracle\""));
        let column = text.find("\"oracle\"").expect("value") + 8;
        check(
            &text,
            Err(&format!(
                "ep/episode.json: field \"labels\": unknown variant `oracle`, expected `executed` or `expert` at line 1 column {column}"
            )),
        );
    }

    #[test]
    fn json_errors_name_the_field_and_the_position() {
        // `"fps": "20"` sits on line 1 of the one-line text built by `with`.
        let text = with("fps", Some("\"20\""));
        let column = text.find("\"20\"").expect("value") + 4;
        check(
            &text,
            Err(&format!(
                "ep/episode.json: field \"fps\": invalid type: string \"20\", expected f64 at line 1 column {column}"
            )),
        );
        check(
            "{\n  \"instruction\": \"x\",\n  \"actions\": [[1]\n}",
            Err("ep/episode.json: field \"actions\": expected `,` or `]` at line 4 column 1"),
        );
        check(
            "{\"fps\": 1, \"fps\": 2}",
            Err("ep/episode.json: field \"fps\" appears twice at line 1 column 16"),
        );
        check(
            "[1, 2]",
            Err(
                "ep/episode.json: invalid type: sequence, expected an episode.json object at line 1 column 0",
            ),
        );
        check(
            &with("seed", Some("-3")),
            Err(&format!(
                "ep/episode.json: field \"seed\": invalid value: integer `-3`, expected u64 at line 1 column {}",
                with("seed", Some("-3")).find("-3").expect("seed") + 2
            )),
        );
    }

    #[test]
    fn files_built_in_code_are_checked_too() {
        let mut file = EpisodeFile::parse(VALID, Path::new("e")).expect("valid");
        file.actions[1][0] = f32::NAN;
        let error = file.into_episode(Path::new("ep"), "t").expect_err("NaN");
        assert_eq!(
            error.to_string(),
            "ep/episode.json: field \"actions\": value NaN at row 1, column 0 is not a finite number"
        );
    }

    fn valid_file() -> impl Strategy<Value = EpisodeFile> {
        (1usize..6, 1usize..5, 0usize..4).prop_flat_map(|(rows, width, proprio)| {
            (
                prop::collection::vec(prop::collection::vec(-1e30f32..1e30, width), rows),
                prop::collection::vec(prop::collection::vec(-1e3f32..1e3, proprio.max(1)), rows),
                any::<bool>(),
                any::<Option<u64>>(),
                // Eighths are exact in binary and in decimal, so they round-trip through any
                // correct JSON number parser (serde_json's default one is not correctly rounded
                // for arbitrary f64).
                (1u32..8000).prop_map(|k| f64::from(k) / 8.0),
            )
                .prop_map(move |(actions, p, flag, seed, fps)| EpisodeFile {
                    instruction: "pick up the puck".to_owned(),
                    actions,
                    fps,
                    image_size: [rows, width],
                    task: flag.then(|| "pick-place".to_owned()),
                    success: Some(flag),
                    seed,
                    privileged: (proprio > 1).then(|| p.clone()),
                    proprio: (proprio > 0).then_some(p),
                    cameras: flag.then(|| vec!["corner".to_owned(), "wrist".to_owned()]),
                    source: None,
                    labels: flag.then_some(Labels::Expert),
                })
        })
    }

    proptest! {
        #[test]
        fn serialised_files_parse_back_unchanged(file in valid_file()) {
            // Both the writer's row-per-line layout and serde's own must read back exactly.
            let written = crate::writer::episode_json(&file).expect("serialise");
            let pretty = serde_json::to_string_pretty(&file).expect("serialise");
            for text in [written, pretty] {
                let back = EpisodeFile::parse(&text, Path::new("e")).expect("parse");
                prop_assert_eq!(&back, &file);
                prop_assert!(back.into_episode(Path::new("ep"), "t").is_ok());
            }
        }

        #[test]
        fn a_short_row_is_found_where_it_is(file in valid_file(), pick in any::<prop::sample::Index>()) {
            // With one row a longer row 0 is simply a wider, valid table.
            prop_assume!(file.actions.len() >= 2);
            let mut file = file;
            let row = pick.index(file.actions.len());
            let width = file.actions[row].len();
            file.actions[row].push(1.0);
            let error = file.into_episode(Path::new("ep"), "t").expect_err("long row");
            let row_is_first = row == 0;
            match error {
                // A longer row 0 changes the expected width, so row 1 is reported (if any).
                EpisodeError::RowLength { row: r, len, expected, .. } => {
                    if row_is_first {
                        prop_assert_eq!((r, len, expected), (1, width, width + 1));
                    } else {
                        prop_assert_eq!((r, len, expected), (row, width + 1, width));
                    }
                }
                other => prop_assert!(false, "unexpected error {other}"),
            }
        }
    }
}
