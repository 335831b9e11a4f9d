//! Writing an episode directory: the PNG frames, then `episode.json`, each file atomically.

use std::fs::{self, File};
use std::io::{self, BufWriter, Write};
use std::path::Path;

use serde::Serialize;
use serde_json::to_string;

use crate::episode::is_file;
use crate::episode_file::EPISODE_JSON;
use crate::frame::encode_rgb;
use crate::{EpisodeError, EpisodeFile, frame_file_name};

/// Writes the episode `file` with its `frames` (`frames[t][camera]`, each `H·W·3` bytes of
/// row-major RGB, cameras in the order of `file.cameras`) into `dir`, creating it if needed.
///
/// Everything is validated before the first byte is written. Each file is written under a
/// temporary name and renamed into place, so no reader ever sees half a file. An existing
/// `episode.json` is removed first and the new one written last, so an interrupted write leaves
/// a directory that discovery skips rather than an episode whose frames disagree with its
/// description; frames of an earlier, longer episode in `dir` are removed.
pub fn write_episode(
    dir: &Path,
    file: &EpisodeFile,
    frames: &[Vec<Vec<u8>>],
) -> Result<(), EpisodeError> {
    let json_path = dir.join(EPISODE_JSON);
    file.check(&json_path)?;
    let [height, width] = file.image_size;
    let cameras: Vec<Option<&str>> = match &file.cameras {
        Some(names) => names.iter().map(|n| Some(n.as_str())).collect(),
        None => vec![None],
    };
    if frames.len() != file.actions.len() {
        return Err(EpisodeError::FrameCount {
            dir: dir.to_path_buf(),
            got: frames.len(),
            expected: file.actions.len(),
        });
    }
    for (t, images) in frames.iter().enumerate() {
        if images.len() != cameras.len() {
            return Err(EpisodeError::CameraCount {
                dir: dir.to_path_buf(),
                t,
                got: images.len(),
                expected: cameras.len(),
            });
        }
        for (image, camera) in images.iter().zip(&cameras) {
            if image.len() != height * width * 3 {
                return Err(EpisodeError::FrameBuffer {
                    path: dir.join(frame_file_name(t, *camera)),
                    len: image.len(),
                    expected: height * width * 3,
                });
            }
        }
    }

    fs::create_dir_all(dir).map_err(io_error(dir))?;
    remove_if_present(&json_path)?;
    for (t, images) in frames.iter().enumerate() {
        for (image, camera) in images.iter().zip(&cameras) {
            let path = dir.join(frame_file_name(t, *camera));
            write_atomically(&path, |out| encode_rgb(out, &path, (height, width), image))?;
        }
    }
    for camera in &cameras {
        let mut t = frames.len();
        while is_file(&dir.join(frame_file_name(t, *camera)))? {
            remove_if_present(&dir.join(frame_file_name(t, *camera)))?;
            t += 1;
        }
    }
    let text = episode_json(file).map_err(|source| EpisodeError::Json {
        path: json_path.clone(),
        source,
    })?;
    write_atomically(&json_path, |out| {
        out.write_all(text.as_bytes()).map_err(io_error(&json_path))
    })
}

/// `episode.json` laid out as the recorder writes it: one field per line, one table row per
/// line, fields in the format's order, absent optional fields left out. Numbers are written by
/// serde_json (shortest form that reads back as the same `f32`/`f64`).
pub(crate) fn episode_json(file: &EpisodeFile) -> Result<String, serde_json::Error> {
    // Exhaustive, so that a new field cannot be forgotten here.
    let EpisodeFile {
        instruction,
        actions,
        fps,
        image_size,
        task,
        success,
        seed,
        proprio,
        privileged,
        cameras,
        source,
        labels,
    } = file;
    let mut fields: Vec<(&str, String)> = vec![
        ("instruction", to_string(instruction)?),
        ("actions", table(actions)?),
        ("fps", to_string(fps)?),
        ("image_size", list(image_size)?),
    ];
    if let Some(task) = task {
        fields.push(("task", to_string(task)?));
    }
    if let Some(success) = success {
        fields.push(("success", to_string(success)?));
    }
    if let Some(seed) = seed {
        fields.push(("seed", to_string(seed)?));
    }
    if let Some(proprio) = proprio {
        fields.push(("proprio", table(proprio)?));
    }
    if let Some(privileged) = privileged {
        fields.push(("privileged", table(privileged)?));
    }
    if let Some(cameras) = cameras {
        fields.push(("cameras", list(cameras)?));
    }
    if let Some(source) = source {
        fields.push(("source", to_string(source)?));
    }
    if let Some(labels) = labels {
        fields.push(("labels", to_string(labels)?));
    }
    let body: Vec<String> = fields
        .iter()
        .map(|(key, value)| format!("  \"{key}\": {value}"))
        .collect();
    Ok(format!("{{\n{}\n}}\n", body.join(",\n")))
}

/// A table as `[`, one row per line, `]`.
fn table(rows: &[Vec<f32>]) -> Result<String, serde_json::Error> {
    let rows = rows
        .iter()
        .map(|row| list(row))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(format!("[\n    {}\n  ]", rows.join(",\n    ")))
}

/// A list on one line with `, ` between items, as the recorder writes it.
fn list<T: Serialize>(items: &[T]) -> Result<String, serde_json::Error> {
    let items = items.iter().map(to_string).collect::<Result<Vec<_>, _>>()?;
    Ok(format!("[{}]", items.join(", ")))
}

/// Writes `path` through `write`, whole or not at all ([`tvcache_fs::write_with`]).
fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> Result<(), EpisodeError>,
) -> Result<(), EpisodeError> {
    tvcache_fs::write_with(path, write, |p, source| EpisodeError::Io {
        path: p.to_path_buf(),
        source,
    })
}

fn remove_if_present(path: &Path) -> Result<(), EpisodeError> {
    match fs::remove_file(path) {
        Err(e) if e.kind() != io::ErrorKind::NotFound => Err(EpisodeError::Io {
            path: path.to_path_buf(),
            source: e,
        }),
        _ => Ok(()),
    }
}

fn io_error(path: &Path) -> impl FnOnce(io::Error) -> EpisodeError + '_ {
    move |source| EpisodeError::Io {
        path: path.to_path_buf(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(file: &EpisodeFile, expected: &str) {
        assert_eq!(episode_json(file).expect("serialise"), expected);
    }

    #[test]
    fn the_json_has_one_field_and_one_row_per_line() {
        let mut file = EpisodeFile {
            instruction: "reach \"it\"".to_owned(),
            actions: vec![vec![0.1, -2.0], vec![1e30, 0.0]],
            fps: 20.0,
            image_size: [224, 160],
            task: None,
            success: None,
            seed: None,
            proprio: None,
            privileged: None,
            cameras: None,
            source: None,
            labels: None,
        };
        // f32 0.1 is written as 0.1, not as its f64 widening 0.10000000149011612; serde_json
        // writes 1e30 as 1e+30.
        check(
            &file,
            concat!(
                "{\n",
                "  \"instruction\": \"reach \\\"it\\\"\",\n",
                "  \"actions\": [\n    [0.1, -2.0],\n    [1e+30, 0.0]\n  ],\n",
                "  \"fps\": 20.0,\n",
                "  \"image_size\": [224, 160]\n",
                "}\n"
            ),
        );
        file.actions.truncate(1);
        file.task = Some("reach-v3".to_owned());
        file.success = Some(false);
        file.seed = Some(7);
        file.proprio = Some(vec![vec![0.5]]);
        file.cameras = Some(vec!["corner".to_owned(), "wrist".to_owned()]);
        file.source = Some("expert".to_owned());
        check(
            &file,
            concat!(
                "{\n",
                "  \"instruction\": \"reach \\\"it\\\"\",\n",
                "  \"actions\": [\n    [0.1, -2.0]\n  ],\n",
                "  \"fps\": 20.0,\n",
                "  \"image_size\": [224, 160],\n",
                "  \"task\": \"reach-v3\",\n",
                "  \"success\": false,\n",
                "  \"seed\": 7,\n",
                "  \"proprio\": [\n    [0.5]\n  ],\n",
                "  \"cameras\": [\"corner\", \"wrist\"],\n",
                "  \"source\": \"expert\"\n",
                "}\n"
            ),
        );
    }
}
