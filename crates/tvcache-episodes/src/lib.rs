//! Recorded episodes: the frame streams that visual-token caching replays.
//!
//! Temporal patch similarity (paper §III-B) compares each camera frame with the one before it,
//! and the experiments (§IV-A) replay and evaluate recorded episodes, one task suite at a time,
//! from one or two cameras. This crate reads such recordings from disk in the episode format
//! version 1: a directory holding `episode.json` (instruction, actions, frame rate, image size,
//! optional task, cameras, proprioception) and one PNG per frame and camera.
//!
//! Configuration comes in two layers. [`EpisodeFile`] mirrors `episode.json` as written;
//! [`EpisodeFile::into_episode`] is the one function that validates it into the runtime
//! [`Episode`]. [`Episode::open`] adds the checks that need the file system but not the pixels
//! (exactly `T` frame files per camera, PNG headers of the declared size, 8-bit RGB or RGBA,
//! within [`MAX_IMAGE_SIDE`] — checked before any pixel is decoded), and
//! [`Episode::validate_frames`] decodes everything. [`Dataset::open`] finds every episode below a
//! directory in a stable order, validates all of them and groups them into tasks.
//! [`write_episode`] writes the same format, each file atomically.
//!
//! Every failure is an [`EpisodeError`] whose message is one line naming the file, the field or
//! frame, and the offending value.
#![deny(missing_docs)]

mod dataset;
mod episode;
mod episode_file;
mod error;
mod frame;
mod limits;
mod raw_file;
mod writer;

pub use dataset::Dataset;
pub use episode::Episode;
pub use episode_file::{EPISODE_JSON, EpisodeFile, Labels};
pub use error::EpisodeError;
pub use frame::frame_file_name;
pub use limits::MAX_IMAGE_SIDE;
pub use writer::write_episode;
