use std::io;
use std::path::PathBuf;

use thiserror::Error;

use crate::limits::MAX_IMAGE_SIDE;

/// Why an episode or a dataset could not be read, validated or written.
///
/// Every message is one line that starts with the file (or directory) it is about, then names the
/// field or frame and the offending value.
#[derive(Debug, Error)]
pub enum EpisodeError {
    /// A file or directory could not be read, listed or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What the operating system said.
        source: io::Error,
    },
    /// `episode.json` is not valid JSON, or a field holds the wrong JSON type. serde_json's
    /// message carries the line and column and, for a field, the field's name.
    #[error("{}: {source}", path.display())]
    Json {
        /// The `episode.json` file.
        path: PathBuf,
        /// The parser's error, with its line and column.
        source: serde_json::Error,
    },
    /// A required field of `episode.json` is absent.
    #[error("{}: missing field \"{field}\"", path.display())]
    MissingField {
        /// The `episode.json` file.
        path: PathBuf,
        /// The absent field.
        field: &'static str,
    },
    /// A field holds a value of the right type but outside what the format allows.
    #[error("{}: field \"{field}\": {value} {problem}", path.display())]
    Invalid {
        /// The `episode.json` file.
        path: PathBuf,
        /// The field.
        field: &'static str,
        /// The offending value, written as JSON would write it.
        value: String,
        /// What is wrong with it, e.g. `is not a positive number`.
        problem: String,
    },
    /// `actions` has no rows, so the episode has no frames.
    #[error("{}: field \"actions\": empty episode (0 rows)", path.display())]
    EmptyEpisode {
        /// The `episode.json` file.
        path: PathBuf,
    },
    /// The first row of a numeric table has no numbers, so its width would be 0.
    #[error("{}: field \"{field}\": row {row} has no numbers", path.display())]
    EmptyRow {
        /// The `episode.json` file.
        path: PathBuf,
        /// `actions` or `proprio`.
        field: &'static str,
        /// The empty row.
        row: usize,
    },
    /// A row of a numeric table is not as wide as the first row.
    #[error(
        "{}: field \"{field}\": row {row} has {len} numbers, expected {expected}",
        path.display()
    )]
    RowLength {
        /// The `episode.json` file.
        path: PathBuf,
        /// `actions` or `proprio`.
        field: &'static str,
        /// The offending row.
        row: usize,
        /// Its number of entries.
        len: usize,
        /// The width of row 0.
        expected: usize,
    },
    /// An entry of a numeric table is not a finite number: a string, `null`, a value beyond the
    /// `f32` range, or a NaN or infinity in an [`EpisodeFile`](crate::EpisodeFile) built in code.
    #[error(
        "{}: field \"{field}\": value {value} at row {row}, column {column} is not a finite number",
        path.display()
    )]
    NotFinite {
        /// The `episode.json` file.
        path: PathBuf,
        /// `actions` or `proprio`.
        field: &'static str,
        /// The row.
        row: usize,
        /// The column within the row.
        column: usize,
        /// The offending entry, written as JSON would write it.
        value: String,
    },
    /// `proprio` has a different number of rows than `actions`.
    #[error(
        "{}: field \"{field}\": {rows} rows but \"actions\" has {expected}",
        path.display()
    )]
    RowCount {
        /// The `episode.json` file.
        path: PathBuf,
        /// The field whose row count is off (`proprio`).
        field: &'static str,
        /// Its number of rows.
        rows: usize,
        /// The number of action rows.
        expected: usize,
    },
    /// The same camera name appears twice in `cameras`.
    #[error("{}: field \"cameras\": {name:?} appears more than once", path.display())]
    DuplicateCamera {
        /// The `episode.json` file.
        path: PathBuf,
        /// The repeated name.
        name: String,
    },
    /// Fewer frame files than action rows: the first missing file is named.
    #[error(
        "{}: field \"actions\": {rows} rows but {frames} frames{} ({file} is missing)",
        path.display(),
        of_camera(camera)
    )]
    MissingFrame {
        /// The `episode.json` file.
        path: PathBuf,
        /// The number of action rows `T`.
        rows: usize,
        /// How many of the frames `0..T` of this camera exist.
        frames: usize,
        /// The camera, or `None` for the single unnamed camera.
        camera: Option<String>,
        /// The first missing frame file, e.g. `frame_011.png`.
        file: String,
    },
    /// A frame file for `t = T` exists: more frames than action rows.
    #[error(
        "{}: field \"actions\": {rows} rows but more frames{} ({file} exists)",
        path.display(),
        of_camera(camera)
    )]
    ExtraFrame {
        /// The `episode.json` file.
        path: PathBuf,
        /// The number of action rows `T`.
        rows: usize,
        /// The camera, or `None` for the single unnamed camera.
        camera: Option<String>,
        /// The frame file that should not exist, e.g. `frame_012.png`.
        file: String,
    },
    /// A PNG header declares a side beyond [`MAX_IMAGE_SIDE`]; nothing was decoded.
    #[error(
        "{}: header dimensions {width}×{height} exceed the {MAX_IMAGE_SIDE}×{MAX_IMAGE_SIDE} limit",
        path.display()
    )]
    ImageTooLarge {
        /// The frame file.
        path: PathBuf,
        /// Width from the header.
        width: u32,
        /// Height from the header.
        height: u32,
    },
    /// A PNG header's dimensions differ from `image_size`.
    #[error(
        "{}: PNG header says {width}×{height} (width×height), image_size is [{}, {}] (height, width)",
        path.display(),
        expected.0,
        expected.1
    )]
    SizeMismatch {
        /// The frame file.
        path: PathBuf,
        /// Width from the header.
        width: u32,
        /// Height from the header.
        height: u32,
        /// `image_size` as `(H, W)`.
        expected: (usize, usize),
    },
    /// A PNG is neither 8-bit RGB nor 8-bit RGBA.
    #[error("{}: colour type {colour} is not RGB8 or RGBA8", path.display())]
    ColourType {
        /// The frame file.
        path: PathBuf,
        /// The colour type and, when it is not 8, the bit depth, e.g. `Grayscale`,
        /// `Rgb at 16 bits`.
        colour: String,
    },
    /// A PNG could not be decoded: cut short, a bad checksum, a malformed chunk.
    #[error("{}: PNG is truncated or corrupt ({source})", path.display())]
    Corrupt {
        /// The frame file.
        path: PathBuf,
        /// The decoder's error.
        source: png::DecodingError,
    },
    /// A directory tree holds no `episode.json` anywhere.
    #[error(
        "{}: no episodes found (no episode.json below this directory)",
        root.display()
    )]
    NoEpisodes {
        /// The dataset root.
        root: PathBuf,
    },
    /// A frame or camera index beyond the episode.
    #[error(
        "{}: frame {t} of camera {camera} is out of range ({frames} frames, {cameras} cameras)",
        dir.display()
    )]
    FrameIndex {
        /// The episode directory.
        dir: PathBuf,
        /// The requested frame.
        t: usize,
        /// The requested camera.
        camera: usize,
        /// The episode's number of frames `T`.
        frames: usize,
        /// The episode's number of cameras.
        cameras: usize,
    },
    /// The writer got a different number of frames than action rows.
    #[error("{}: {got} frames given for {expected} action rows", dir.display())]
    FrameCount {
        /// The episode directory.
        dir: PathBuf,
        /// Frames given.
        got: usize,
        /// Action rows.
        expected: usize,
    },
    /// The writer got a frame with a different number of images than cameras.
    #[error(
        "{}: frame {t} has {got} camera images, expected {expected}",
        dir.display()
    )]
    CameraCount {
        /// The episode directory.
        dir: PathBuf,
        /// The frame.
        t: usize,
        /// Images given for it.
        got: usize,
        /// Cameras declared (1 without `cameras`).
        expected: usize,
    },
    /// The writer got an image buffer that is not `H·W·3` bytes.
    #[error(
        "{}: frame buffer has {len} bytes, expected {expected} (H·W·3)",
        path.display()
    )]
    FrameBuffer {
        /// The frame file it was meant for.
        path: PathBuf,
        /// Bytes given.
        len: usize,
        /// `H·W·3`.
        expected: usize,
    },
    /// The PNG encoder failed.
    #[error("{}: PNG encoding failed ({source})", path.display())]
    Encode {
        /// The frame file.
        path: PathBuf,
        /// The encoder's error.
        source: png::EncodingError,
    },
}

/// ` of camera "wrist"` for a named camera, nothing for the single unnamed one.
fn of_camera(camera: &Option<String>) -> String {
    camera
        .as_ref()
        .map(|name| format!(" of camera {name:?}"))
        .unwrap_or_default()
}
