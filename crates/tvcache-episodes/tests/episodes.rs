//! Episodes on disk: written with `write_episode`, broken on purpose, read back.

use std::fmt::Debug;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use tvcache_episodes::{
    Dataset, EPISODE_JSON, Episode, EpisodeError, EpisodeFile, MAX_IMAGE_SIDE, frame_file_name,
    write_episode,
};

/// A fresh directory under the system temp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> TempDir {
        static COUNTER: AtomicUsize = AtomicUsize::new(0);
        let unique = COUNTER.fetch_add(1, Ordering::Relaxed);
        let path = std::env::temp_dir().join(format!(
            "tvcache-episodes-{}-{unique}-{name}",
            std::process::id()
        ));
        let _ = fs::remove_dir_all(&path);
        fs::create_dir_all(&path).expect("create temp dir");
        TempDir(path)
    }

    fn join(&self, rel: &str) -> PathBuf {
        self.0.join(rel)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

const H: usize = 4;
const W: usize = 6;

/// A valid 4×6 episode of `t` steps with 3-wide actions.
fn file(t: usize, cameras: &[&str]) -> EpisodeFile {
    EpisodeFile {
        instruction: "pick up the puck".to_owned(),
        actions: (0..t).map(|i| vec![i as f32, -0.5, 0.25]).collect(),
        fps: 20.0,
        image_size: [H, W],
        task: None,
        success: Some(true),
        seed: Some(100),
        proprio: Some((0..t).map(|i| vec![i as f32 * 0.1]).collect()),
        privileged: Some((0..t).map(|i| vec![0.5, i as f32 * -0.2]).collect()),
        cameras: (!cameras.is_empty()).then(|| cameras.iter().map(|c| c.to_string()).collect()),
        source: Some("test".to_owned()),
        labels: None,
    }
}

/// Distinct bytes for every (t, camera, pixel), so that a swapped frame or camera is noticed.
fn image(t: usize, camera: usize, h: usize, w: usize) -> Vec<u8> {
    (0..h * w * 3)
        .map(|i| (i * 7 + t * 31 + camera * 101) as u8)
        .collect()
}

fn frames(file: &EpisodeFile) -> Vec<Vec<Vec<u8>>> {
    let [h, w] = file.image_size;
    let cameras = file.cameras.as_ref().map_or(1, Vec::len);
    (0..file.actions.len())
        .map(|t| (0..cameras).map(|c| image(t, c, h, w)).collect())
        .collect()
}

fn write(dir: &Path, file: &EpisodeFile) {
    write_episode(dir, file, &frames(file)).expect("write a valid episode");
}

/// Rewrites `dir/episode.json` through `edit`.
fn edit_json(dir: &Path, edit: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>)) {
    let path = dir.join(EPISODE_JSON);
    let mut object: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(&fs::read_to_string(&path).expect("read")).expect("parse");
    edit(&mut object);
    fs::write(
        &path,
        serde_json::to_string_pretty(&object).expect("serialise"),
    )
    .expect("write");
}

fn write_png(path: &Path, (w, h): (u32, u32), colour: png::ColorType, depth: png::BitDepth) {
    let samples = match colour {
        png::ColorType::Grayscale => 1,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        other => panic!("unsupported test colour {other:?}"),
    };
    let bytes_per_sample = if depth == png::BitDepth::Sixteen {
        2
    } else {
        1
    };
    let data = vec![77u8; w as usize * h as usize * samples * bytes_per_sample];
    let mut encoder = png::Encoder::new(fs::File::create(path).expect("create"), w, h);
    encoder.set_color(colour);
    encoder.set_depth(depth);
    let mut writer = encoder.write_header().expect("header");
    writer.write_image_data(&data).expect("data");
    writer.finish().expect("finish");
}

/// Asserts that `result` failed with the variant `is_variant` accepts and exactly `expected`.
fn check<T: Debug>(
    result: Result<T, EpisodeError>,
    is_variant: impl Fn(&EpisodeError) -> bool,
    expected: &str,
) {
    let error = result.expect_err("an error");
    assert!(is_variant(&error), "wrong variant: {error:?}");
    assert_eq!(error.to_string(), expected);
}

fn shown(path: PathBuf) -> String {
    path.display().to_string()
}

// ---------------------------------------------------------------------------------------------
// Round trips

#[test]
fn a_written_episode_reads_back_field_for_field_and_byte_for_byte() {
    let tmp = TempDir::new("round-trip");
    let dir = tmp.join("reach/ep_000");
    let written = file(3, &[]);
    write(&dir, &written);

    let episode = Episode::open(&dir).expect("open");
    assert_eq!(episode.dir, dir);
    assert_eq!(episode.instruction, written.instruction);
    assert_eq!(
        episode.task, "reach",
        "the containing directory names the task"
    );
    assert_eq!((episode.len(), episode.action_dim()), (3, 3));
    assert_eq!(episode.actions, written.actions);
    assert_eq!(episode.proprio, written.proprio);
    assert_eq!(episode.privileged, written.privileged);
    assert_eq!(
        (
            episode.fps,
            episode.image_size,
            episode.success,
            episode.seed
        ),
        (20.0, (H, W), Some(true), Some(100))
    );
    assert_eq!(episode.camera_count(), 1);
    episode.validate_frames().expect("all frames decode");
    for t in 0..3 {
        assert_eq!(episode.load_frame(t, 0).expect("load"), image(t, 0, H, W));
    }
    assert_eq!(
        EpisodeFile::read(&dir.join(EPISODE_JSON)).expect("reparse"),
        written
    );
}

#[test]
fn two_cameras_keep_their_own_frames() {
    let tmp = TempDir::new("two-cameras");
    let dir = tmp.join("ep");
    write(&dir, &file(2, &["corner", "wrist"]));
    assert!(dir.join("frame_001_wrist.png").is_file());
    let episode = Episode::open(&dir).expect("open");
    assert_eq!(episode.cameras, ["corner", "wrist"]);
    let mut buf = Vec::new();
    for t in 0..2 {
        for camera in 0..2 {
            episode.load_frame_into(t, camera, &mut buf).expect("load");
            assert_eq!(buf, image(t, camera, H, W), "t = {t}, camera = {camera}");
        }
    }
}

#[test]
fn rgba_frames_are_accepted_with_alpha_dropped() {
    let tmp = TempDir::new("rgba");
    let dir = tmp.join("ep");
    write(&dir, &file(1, &[]));
    // Pixel p = (p, 2p, 3p, alpha 200 + p): after dropping alpha, (p, 2p, 3p).
    let rgba: Vec<u8> = (0..H * W)
        .flat_map(|p| [p as u8, 2 * p as u8, 3 * p as u8, 200 + p as u8])
        .collect();
    let rgb: Vec<u8> = (0..H * W)
        .flat_map(|p| [p as u8, 2 * p as u8, 3 * p as u8])
        .collect();
    let mut encoder = png::Encoder::new(
        fs::File::create(dir.join("frame_000.png")).expect("create"),
        W as u32,
        H as u32,
    );
    encoder.set_color(png::ColorType::Rgba);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().expect("header");
    writer.write_image_data(&rgba).expect("data");
    writer.finish().expect("finish");

    let episode = Episode::open(&dir).expect("RGBA is accepted");
    episode.validate_frames().expect("decodes");
    assert_eq!(episode.load_frame(0, 0).expect("load"), rgb);
}

#[test]
fn frame_numbers_grow_past_three_digits_without_extra_padding() {
    let tmp = TempDir::new("long");
    let dir = tmp.join("ep");
    let mut long = file(1001, &[]);
    long.image_size = [1, 1];
    write(&dir, &long);
    assert!(dir.join("frame_999.png").is_file());
    assert!(dir.join("frame_1000.png").is_file());
    assert!(!dir.join("frame_0999.png").exists());
    let episode = Episode::open(&dir).expect("open");
    assert_eq!(
        episode.frame_path(1000, 0).expect("in range"),
        dir.join("frame_1000.png")
    );
    assert_eq!(
        episode.load_frame(1000, 0).expect("load"),
        image(1000, 0, 1, 1)
    );
    assert_eq!(frame_file_name(1000, Some("wrist")), "frame_1000_wrist.png");
}

#[test]
fn frame_indices_out_of_range_are_errors() {
    let tmp = TempDir::new("index");
    let dir = tmp.join("ep");
    write(&dir, &file(2, &[]));
    let episode = Episode::open(&dir).expect("open");
    let message = format!(
        "{}: frame 2 of camera 0 is out of range (2 frames, 1 cameras)",
        dir.display()
    );
    check(
        episode.load_frame(2, 0),
        |e| matches!(e, EpisodeError::FrameIndex { t: 2, .. }),
        &message,
    );
    check(
        episode.frame_path(0, 1),
        |e| matches!(e, EpisodeError::FrameIndex { camera: 1, .. }),
        &format!(
            "{}: frame 0 of camera 1 is out of range (2 frames, 1 cameras)",
            dir.display()
        ),
    );
}

// ---------------------------------------------------------------------------------------------
// episode.json errors, through Episode::open so that the message carries the real path

#[test]
fn json_field_errors_name_the_file() {
    let tmp = TempDir::new("json-fields");
    type Edit = fn(&mut serde_json::Map<String, serde_json::Value>);
    type IsVariant = fn(&EpisodeError) -> bool;
    let cases: [(&str, Edit, IsVariant, &str); 7] = [
        (
            "missing",
            |o| {
                o.remove("instruction");
            },
            |e| {
                matches!(
                    e,
                    EpisodeError::MissingField {
                        field: "instruction",
                        ..
                    }
                )
            },
            "missing field \"instruction\"",
        ),
        (
            "nan-string",
            |o| o["actions"][2][1] = "NaN".into(),
            |e| {
                matches!(
                    e,
                    EpisodeError::NotFinite {
                        row: 2,
                        column: 1,
                        ..
                    }
                )
            },
            "field \"actions\": value \"NaN\" at row 2, column 1 is not a finite number",
        ),
        (
            "null",
            |o| o["actions"][0][2] = serde_json::Value::Null,
            |e| {
                matches!(
                    e,
                    EpisodeError::NotFinite {
                        row: 0,
                        column: 2,
                        ..
                    }
                )
            },
            "field \"actions\": value null at row 0, column 2 is not a finite number",
        ),
        (
            "short-row",
            |o| {
                o["actions"][3].as_array_mut().expect("row").pop();
            },
            |e| {
                matches!(
                    e,
                    EpisodeError::RowLength {
                        row: 3,
                        len: 2,
                        expected: 3,
                        ..
                    }
                )
            },
            "field \"actions\": row 3 has 2 numbers, expected 3",
        ),
        (
            "empty",
            |o| o["actions"] = serde_json::json!([]),
            |e| matches!(e, EpisodeError::EmptyEpisode { .. }),
            "field \"actions\": empty episode (0 rows)",
        ),
        (
            "fps",
            |o| o["fps"] = (-1).into(),
            |e| matches!(e, EpisodeError::Invalid { field: "fps", .. }),
            "field \"fps\": -1 is not a positive number",
        ),
        (
            "cameras",
            |o| {
                o.insert("cameras".into(), serde_json::json!(["wrist", "wrist"]));
            },
            |e| matches!(e, EpisodeError::DuplicateCamera { .. }),
            "field \"cameras\": \"wrist\" appears more than once",
        ),
    ];
    for (name, edit, is_variant, message) in cases {
        let dir = tmp.join(name);
        write(&dir, &file(4, &[]));
        edit_json(&dir, edit);
        let expected = format!("{}: {message}", shown(dir.join(EPISODE_JSON)));
        check(Episode::open(&dir), is_variant, &expected);
    }
}

#[test]
fn malformed_json_reports_line_and_column() {
    let tmp = TempDir::new("syntax");
    let dir = tmp.join("ep");
    write(&dir, &file(1, &[]));
    fs::write(
        dir.join(EPISODE_JSON),
        "{\n  \"instruction\": \"x\",\n  oops\n}",
    )
    .expect("write");
    check(
        Episode::open(&dir),
        |e| matches!(e, EpisodeError::Json { .. }),
        &format!(
            "{}: key must be a string at line 3 column 3",
            shown(dir.join(EPISODE_JSON))
        ),
    );
}

#[test]
fn an_unreadable_episode_json_is_an_io_error_naming_it() {
    let tmp = TempDir::new("unreadable");
    // A directory where the file should be cannot be read, even by root.
    let dir = tmp.join("ep");
    fs::create_dir_all(dir.join(EPISODE_JSON)).expect("mkdir");
    let error = Episode::open(&dir).expect_err("unreadable");
    assert!(matches!(error, EpisodeError::Io { .. }), "{error:?}");
    let message = error.to_string();
    assert!(
        message.starts_with(&format!("{}: ", shown(dir.join(EPISODE_JSON)))),
        "{message}"
    );
    let absent = tmp.join("absent");
    check(
        Episode::open(&absent),
        |e| matches!(e, EpisodeError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound),
        &format!(
            "{}: No such file or directory (os error 2)",
            shown(absent.join(EPISODE_JSON))
        ),
    );
}

// ---------------------------------------------------------------------------------------------
// Frame files

#[test]
fn a_missing_frame_is_counted_and_named() {
    let tmp = TempDir::new("missing");
    let dir = tmp.join("ep");
    write(&dir, &file(12, &[]));
    fs::remove_file(dir.join("frame_011.png")).expect("remove");
    check(
        Episode::open(&dir),
        |e| {
            matches!(
                e,
                EpisodeError::MissingFrame {
                    rows: 12,
                    frames: 11,
                    ..
                }
            )
        },
        &format!(
            "{}: field \"actions\": 12 rows but 11 frames (frame_011.png is missing)",
            shown(dir.join(EPISODE_JSON))
        ),
    );
}

#[test]
fn a_missing_frame_of_one_camera_names_the_camera() {
    let tmp = TempDir::new("missing-camera");
    let dir = tmp.join("ep");
    write(&dir, &file(3, &["corner", "wrist"]));
    fs::remove_file(dir.join("frame_001_wrist.png")).expect("remove");
    check(
        Episode::open(&dir),
        |e| matches!(e, EpisodeError::MissingFrame { camera: Some(c), frames: 2, .. } if c == "wrist"),
        &format!(
            "{}: field \"actions\": 3 rows but 2 frames of camera \"wrist\" (frame_001_wrist.png is missing)",
            shown(dir.join(EPISODE_JSON))
        ),
    );
}

#[test]
fn a_frame_beyond_the_last_action_is_an_error() {
    let tmp = TempDir::new("extra");
    let dir = tmp.join("ep");
    write(&dir, &file(12, &[]));
    fs::copy(dir.join("frame_000.png"), dir.join("frame_012.png")).expect("copy");
    // Files that do not follow the naming scheme are ignored.
    fs::write(dir.join("notes.txt"), "free text").expect("write");
    fs::write(dir.join("frame_0012.png"), "not a frame name").expect("write");
    check(
        Episode::open(&dir),
        |e| matches!(e, EpisodeError::ExtraFrame { rows: 12, .. }),
        &format!(
            "{}: field \"actions\": 12 rows but more frames (frame_012.png exists)",
            shown(dir.join(EPISODE_JSON))
        ),
    );
    fs::remove_file(dir.join("frame_012.png")).expect("remove");
    Episode::open(&dir).expect("the stray files are ignored");
}

#[test]
fn a_truncated_png_passes_the_header_check_but_not_the_decode() {
    let tmp = TempDir::new("truncated");
    type Cut = fn(usize) -> usize;
    let cuts: [(&str, Cut); 2] = [("tail", |len| len - 1), ("half", |len| len / 2)];
    for (name, keep) in cuts {
        let dir = tmp.join(name);
        write(&dir, &file(3, &[]));
        let frame = dir.join("frame_001.png");
        let bytes = fs::read(&frame).expect("read");
        fs::write(&frame, &bytes[..keep(bytes.len())]).expect("truncate");

        let episode = Episode::open(&dir).expect("the header is intact");
        let prefix = format!("{}: PNG is truncated or corrupt (", shown(frame.clone()));
        for error in [
            episode.validate_frames().expect_err("truncated"),
            episode.load_frame(1, 0).expect_err("truncated"),
        ] {
            assert!(matches!(error, EpisodeError::Corrupt { .. }), "{error:?}");
            let message = error.to_string();
            assert!(message.starts_with(&prefix), "{message}");
            assert!(
                message.ends_with(')') && !message.contains('\n'),
                "{message}"
            );
        }
        episode.load_frame(2, 0).expect("the other frames are fine");
    }
}

#[test]
fn a_png_of_the_wrong_size_is_caught_from_its_header() {
    let tmp = TempDir::new("size");
    let dir = tmp.join("ep");
    write(&dir, &file(5, &[]));
    let frame = dir.join("frame_004.png");
    write_png(&frame, (5, 4), png::ColorType::Rgb, png::BitDepth::Eight);
    check(
        Episode::open(&dir),
        |e| {
            matches!(
                e,
                EpisodeError::SizeMismatch {
                    width: 5,
                    height: 4,
                    ..
                }
            )
        },
        &format!(
            "{}: PNG header says 5×4 (width×height), image_size is [4, 6] (height, width)",
            shown(frame)
        ),
    );
}

#[test]
fn grayscale_and_16_bit_pngs_are_rejected() {
    let tmp = TempDir::new("colour");
    let cases = [
        (png::ColorType::Grayscale, png::BitDepth::Eight, "Grayscale"),
        (
            png::ColorType::Rgb,
            png::BitDepth::Sixteen,
            "Rgb at 16 bits",
        ),
    ];
    for (i, (colour, depth, shown_as)) in cases.into_iter().enumerate() {
        let dir = tmp.join(&format!("ep{i}"));
        write(&dir, &file(5, &[]));
        let frame = dir.join("frame_004.png");
        write_png(&frame, (W as u32, H as u32), colour, depth);
        check(
            Episode::open(&dir),
            |e| matches!(e, EpisodeError::ColourType { .. }),
            &format!(
                "{}: colour type {shown_as} is not RGB8 or RGBA8",
                shown(frame)
            ),
        );
    }
}

/// The standard CRC-32 of PNG chunks (ISO 3309, reflected polynomial 0xEDB88320).
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &byte in bytes {
        crc ^= u32::from(byte);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// A PNG signature and IHDR chunk for an 8-bit RGB `width × height` image, then IEND: a valid
/// header with no pixel data at all.
fn crafted_header(width: u32, height: u32) -> Vec<u8> {
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut chunk = b"IHDR".to_vec();
    chunk.extend_from_slice(&width.to_be_bytes());
    chunk.extend_from_slice(&height.to_be_bytes());
    chunk.extend_from_slice(&[8, 2, 0, 0, 0]); // depth 8, RGB, deflate, adaptive, no interlace
    png.extend_from_slice(&13u32.to_be_bytes());
    png.extend_from_slice(&chunk);
    png.extend_from_slice(&crc32(&chunk).to_be_bytes());
    png.extend_from_slice(&0u32.to_be_bytes());
    png.extend_from_slice(b"IEND");
    png.extend_from_slice(&crc32(b"IEND").to_be_bytes());
    png
}

#[test]
fn the_crafted_header_is_a_real_png_header() {
    // The CRC check guards the test below: a wrong CRC would make it pass for the wrong reason.
    assert_eq!(crc32(b"IEND"), 0xAE42_6082);
    let tmp = TempDir::new("crafted");
    let dir = tmp.join("ep");
    write(&dir, &file(1, &[]));
    fs::write(
        dir.join("frame_000.png"),
        crafted_header(W as u32, H as u32),
    )
    .expect("write");
    let episode = Episode::open(&dir).expect("a well-formed header of the right size");
    // The pixels are missing, which only decoding notices.
    assert!(matches!(
        episode.validate_frames(),
        Err(EpisodeError::Corrupt { .. })
    ));
}

#[test]
fn a_huge_header_is_refused_before_anything_is_decoded() {
    let tmp = TempDir::new("huge");
    let dir = tmp.join("ep");
    write(&dir, &file(5, &[]));
    let frame = dir.join("frame_004.png");
    // Decoding would need a 100000·100000·3 ≈ 30 GB buffer.
    fs::write(&frame, crafted_header(100_000, 100_000)).expect("write");
    let expected = format!(
        "{}: header dimensions 100000×100000 exceed the {MAX_IMAGE_SIDE}×{MAX_IMAGE_SIDE} limit",
        shown(frame)
    );
    let is_variant = |e: &EpisodeError| {
        matches!(
            e,
            EpisodeError::ImageTooLarge {
                width: 100_000,
                height: 100_000,
                ..
            }
        )
    };
    check(Episode::open(&dir), is_variant, &expected);
    // The decoding paths check the header first too, even on an episode that skipped `open`.
    let episode = EpisodeFile::read(&dir.join(EPISODE_JSON))
        .and_then(|f| f.into_episode(&dir, "t"))
        .expect("valid json");
    check(episode.load_frame(4, 0), is_variant, &expected);
    check(episode.validate_frames(), is_variant, &expected);
}

// ---------------------------------------------------------------------------------------------
// The writer

#[test]
fn the_writer_refuses_bad_input_before_writing_anything() {
    let tmp = TempDir::new("writer");
    let dir = tmp.join("ep");
    let good = file(2, &["corner", "wrist"]);
    let mut bad_fps = good.clone();
    bad_fps.fps = 0.0;
    check(
        write_episode(&dir, &bad_fps, &frames(&good)),
        |e| matches!(e, EpisodeError::Invalid { field: "fps", .. }),
        &format!(
            "{}: field \"fps\": 0 is not a positive number",
            shown(dir.join(EPISODE_JSON))
        ),
    );
    let mut one_short = frames(&good);
    one_short.pop();
    check(
        write_episode(&dir, &good, &one_short),
        |e| {
            matches!(
                e,
                EpisodeError::FrameCount {
                    got: 1,
                    expected: 2,
                    ..
                }
            )
        },
        &format!("{}: 1 frames given for 2 action rows", dir.display()),
    );
    let mut one_camera = frames(&good);
    one_camera[1].pop();
    check(
        write_episode(&dir, &good, &one_camera),
        |e| {
            matches!(
                e,
                EpisodeError::CameraCount {
                    t: 1,
                    got: 1,
                    expected: 2,
                    ..
                }
            )
        },
        &format!("{}: frame 1 has 1 camera images, expected 2", dir.display()),
    );
    let mut short_buffer = frames(&good);
    short_buffer[1][1].pop();
    check(
        write_episode(&dir, &good, &short_buffer),
        |e| {
            matches!(
                e,
                EpisodeError::FrameBuffer {
                    len: 71,
                    expected: 72,
                    ..
                }
            )
        },
        &format!(
            "{}: frame buffer has 71 bytes, expected 72 (H·W·3)",
            shown(dir.join("frame_001_wrist.png"))
        ),
    );
    assert!(!dir.exists(), "nothing was written");
}

#[test]
fn rewriting_a_shorter_episode_removes_the_stale_frames() {
    let tmp = TempDir::new("rewrite");
    let dir = tmp.join("ep");
    write(&dir, &file(5, &[]));
    write(&dir, &file(2, &[]));
    assert!(!dir.join("frame_002.png").exists());
    let episode = Episode::open(&dir).expect("consistent after the rewrite");
    assert_eq!(episode.len(), 2);
    let leftovers: Vec<_> = fs::read_dir(&dir)
        .expect("list")
        .map(|e| e.expect("entry").file_name())
        .filter(|name| name.to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

// ---------------------------------------------------------------------------------------------
// Datasets

#[test]
fn discovery_order_is_the_byte_order_of_relative_paths() {
    let tmp = TempDir::new("order");
    // Created out of order; `a-c` sorts before `a/b` because '-' < '/'.
    for rel in ["b/ep_2", "a/b", "a-c", "b/ep_10", "B"] {
        write(&tmp.join(rel), &file(1, &[]));
    }
    let expected: Vec<PathBuf> = ["B", "a-c", "a/b", "b/ep_10", "b/ep_2"]
        .iter()
        .map(|rel| tmp.join(rel))
        .collect();
    assert_eq!(Dataset::discover(&tmp.0).expect("discover"), expected);
    let dataset = Dataset::open(&tmp.0).expect("open");
    let dirs: Vec<PathBuf> = dataset.episodes.iter().map(|e| e.dir.clone()).collect();
    assert_eq!(dirs, expected);
    assert_eq!(dataset.root, tmp.0);
}

#[test]
fn nested_datasets_open_at_every_level_and_episodes_are_leaves() {
    let tmp = TempDir::new("nested");
    write(&tmp.join("libero/spatial/ep_0"), &file(1, &[]));
    write(&tmp.join("libero/spatial/ep_1"), &file(1, &[]));
    write(&tmp.join("libero/object/ep_0"), &file(2, &[]));
    write(&tmp.join("metaworld/ep_0"), &file(1, &[]));
    // An episode directory is a leaf: nothing below it is an episode of the dataset.
    write(&tmp.join("metaworld/ep_0/inner"), &file(1, &[]));

    let all = Dataset::open(&tmp.0).expect("open");
    let rels: Vec<String> = all
        .episodes
        .iter()
        .map(|e| {
            e.dir
                .strip_prefix(&tmp.0)
                .expect("below root")
                .display()
                .to_string()
        })
        .collect();
    assert_eq!(
        rels,
        [
            "libero/object/ep_0",
            "libero/spatial/ep_0",
            "libero/spatial/ep_1",
            "metaworld/ep_0"
        ]
    );
    let spatial = Dataset::open(&tmp.join("libero/spatial")).expect("a sub-dataset");
    assert_eq!(spatial.episodes.len(), 2);
    assert_eq!(spatial.tasks(), [("spatial".to_owned(), vec![0, 1])]);
    let single = Dataset::open(&tmp.join("libero/object/ep_0")).expect("one episode");
    assert_eq!(single.episodes[0].task, "object");
}

#[test]
fn tasks_come_from_the_field_or_else_the_folder_in_first_seen_order() {
    let tmp = TempDir::new("tasks");
    let named = |task: &str| {
        let mut f = file(1, &[]);
        f.task = Some(task.to_owned());
        f
    };
    write(&tmp.join("suite/reach/ep_0"), &file(1, &[]));
    write(&tmp.join("suite/reach/ep_1"), &named("push"));
    write(&tmp.join("suite/zpush/ep_0"), &named("push"));
    write(&tmp.join("suite/reach/ep_2"), &file(1, &[]));
    write(&tmp.join("top"), &file(1, &[]));
    let dataset = Dataset::open(&tmp.0).expect("open");
    // Order: suite/reach/ep_0, ep_1, ep_2, suite/zpush/ep_0, top.
    let root_name = tmp
        .0
        .file_name()
        .expect("name")
        .to_string_lossy()
        .into_owned();
    assert_eq!(
        dataset.tasks(),
        [
            ("suite/reach".to_owned(), vec![0, 2]),
            ("push".to_owned(), vec![1, 3]),
            (root_name, vec![4]),
        ]
    );
}

#[test]
fn an_empty_tree_has_no_episodes() {
    let tmp = TempDir::new("empty");
    fs::create_dir_all(tmp.join("a/b")).expect("mkdir");
    fs::write(tmp.join("a/episode.txt"), "not it").expect("write");
    check(
        Dataset::open(&tmp.0),
        |e| matches!(e, EpisodeError::NoEpisodes { .. }),
        &format!(
            "{}: no episodes found (no episode.json below this directory)",
            tmp.0.display()
        ),
    );
    let absent = tmp.join("absent");
    let error = Dataset::open(&absent).expect_err("absent");
    assert!(matches!(error, EpisodeError::Io { .. }), "{error:?}");
    assert!(error.to_string().starts_with(&shown(absent)));
}

#[test]
fn a_dataset_reports_its_first_bad_episode() {
    let tmp = TempDir::new("bad-dataset");
    for rel in ["ep_0", "ep_1", "ep_2", "ep_3"] {
        write(&tmp.join(rel), &file(3, &[]));
    }
    // ep_1 has a corrupt frame (found only by decoding), ep_3 a missing one.
    let frame = tmp.join("ep_1/frame_002.png");
    let bytes = fs::read(&frame).expect("read");
    fs::write(&frame, &bytes[..bytes.len() - 20]).expect("truncate");
    fs::remove_file(tmp.join("ep_3/frame_000.png")).expect("remove");
    for _ in 0..3 {
        let error = Dataset::open(&tmp.0).expect_err("bad");
        assert!(matches!(error, EpisodeError::Corrupt { .. }), "{error:?}");
        assert!(
            error.to_string().starts_with(&shown(frame.clone())),
            "{error}"
        );
    }
}
