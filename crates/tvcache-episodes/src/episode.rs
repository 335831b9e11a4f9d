//! The validated runtime form of one recorded episode, and access to its frames.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use crate::episode_file::EPISODE_JSON;
use crate::frame::{check_header, decode_rgb_into};
use crate::{EpisodeError, EpisodeFile, Labels, frame_file_name};

/// One recorded episode whose `episode.json` is valid and whose frame files all exist with
/// headers that match `image_size` (episode format v1).
///
/// The fields are plain data; [`Episode::open`] and [`EpisodeFile::into_episode`] are the ways to
/// build one that is valid.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// The episode directory, as given or as found below the dataset root.
    pub dir: PathBuf,
    /// The language instruction, non-empty.
    pub instruction: String,
    /// The `task` field, or else the name of the parent directory (see [`crate::Dataset`]).
    pub task: String,
    /// Control rate of the frames in Hz.
    pub fps: f64,
    /// `(H, W)` of every frame.
    pub image_size: (usize, usize),
    /// Distinct camera names; empty for a single unnamed camera.
    pub cameras: Vec<String>,
    /// `T × A` actions, `T ≥ 1`, `A ≥ 1`, all finite.
    pub actions: Vec<Vec<f32>>,
    /// `T × P` proprioceptive readings, `P ≥ 1`, all finite.
    pub proprio: Option<Vec<Vec<f32>>>,
    /// `T × S` privileged simulator state (training-only targets), `S ≥ 1`, all finite.
    pub privileged: Option<Vec<Vec<f32>>>,
    /// Whether the recorded episode succeeded.
    pub success: Option<bool>,
    /// The environment seed.
    pub seed: Option<u64>,
    /// Free-text provenance.
    pub source: Option<String>,
    /// What the action rows are.
    pub labels: Labels,
}

impl Episode {
    /// Opens the episode in `dir`: parses and validates `episode.json`, checks that exactly `T`
    /// frame files exist per camera and that every PNG header has the right size and colour
    /// type, within [`crate::MAX_IMAGE_SIDE`]. Pixels are not decoded; see
    /// [`Episode::validate_frames`].
    ///
    /// Without a `task` field the task is the name of the directory that holds `dir`, as if `dir`
    /// sat directly in a dataset.
    pub fn open(dir: &Path) -> Result<Episode, EpisodeError> {
        Episode::open_with_default_task(dir, &containing_dir_name(dir))
    }

    /// [`Episode::open`] with the task used when the file names none.
    pub(crate) fn open_with_default_task(
        dir: &Path,
        default_task: &str,
    ) -> Result<Episode, EpisodeError> {
        let episode =
            EpisodeFile::read(&dir.join(EPISODE_JSON))?.into_episode(dir, default_task)?;
        episode.check_frame_files()?;
        for t in 0..episode.len() {
            for camera in episode.camera_names() {
                check_header(&episode.path_of(t, camera), episode.image_size)?;
            }
        }
        Ok(episode)
    }

    /// Decodes every frame in full, which catches what a header check cannot: truncated data,
    /// bad checksums, malformed chunks. One buffer is reused for all frames.
    pub fn validate_frames(&self) -> Result<(), EpisodeError> {
        let mut buf = Vec::new();
        for t in 0..self.len() {
            for camera in self.camera_names() {
                decode_rgb_into(&self.path_of(t, camera), self.image_size, &mut buf)?;
            }
        }
        Ok(())
    }

    /// The number of frames (and action rows) `T`.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether the episode has no frames; never true for an opened episode.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// The action width `A`.
    pub fn action_dim(&self) -> usize {
        self.actions.first().map_or(0, Vec::len)
    }

    /// The privileged-state width `S`, if the episode has that field.
    pub fn privileged_dim(&self) -> Option<usize> {
        self.privileged
            .as_ref()
            .and_then(|r| r.first())
            .map(Vec::len)
    }

    /// The number of cameras: the number of names, or 1 for the single unnamed camera.
    pub fn camera_count(&self) -> usize {
        self.cameras.len().max(1)
    }

    /// The path of frame `t` of camera `camera` (an index into [`Episode::cameras`], 0 for the
    /// unnamed camera).
    pub fn frame_path(&self, t: usize, camera: usize) -> Result<PathBuf, EpisodeError> {
        self.check_index(t, camera)?;
        Ok(self.path_of(t, self.camera_name(camera)))
    }

    /// Decodes frame `t` of camera `camera` as `H·W·3` bytes of row-major RGB (alpha, if any,
    /// dropped).
    pub fn load_frame(&self, t: usize, camera: usize) -> Result<Vec<u8>, EpisodeError> {
        let mut buf = Vec::new();
        self.load_frame_into(t, camera, &mut buf)?;
        Ok(buf)
    }

    /// [`Episode::load_frame`] into a caller's buffer, so that a control loop reading one frame
    /// per step allocates once.
    pub fn load_frame_into(
        &self,
        t: usize,
        camera: usize,
        buf: &mut Vec<u8>,
    ) -> Result<(), EpisodeError> {
        let path = self.frame_path(t, camera)?;
        decode_rgb_into(&path, self.image_size, buf)
    }

    /// The cameras as the names used in frame file names: `[None]` for the unnamed camera.
    pub(crate) fn camera_names(&self) -> Vec<Option<&str>> {
        if self.cameras.is_empty() {
            vec![None]
        } else {
            self.cameras.iter().map(|c| Some(c.as_str())).collect()
        }
    }

    pub(crate) fn path_of(&self, t: usize, camera: Option<&str>) -> PathBuf {
        self.dir.join(frame_file_name(t, camera))
    }

    fn camera_name(&self, camera: usize) -> Option<&str> {
        self.cameras.get(camera).map(String::as_str)
    }

    fn check_index(&self, t: usize, camera: usize) -> Result<(), EpisodeError> {
        if t < self.len() && camera < self.camera_count() {
            Ok(())
        } else {
            Err(EpisodeError::FrameIndex {
                dir: self.dir.clone(),
                t,
                camera,
                frames: self.len(),
                cameras: self.camera_count(),
            })
        }
    }

    /// Exactly `T` frames per camera: all of `0..T` exist and `T` does not.
    fn check_frame_files(&self) -> Result<(), EpisodeError> {
        let json = self.dir.join(EPISODE_JSON);
        let rows = self.len();
        for camera in self.camera_names() {
            let mut present = 0;
            let mut first_missing = None;
            for t in 0..rows {
                if is_file(&self.path_of(t, camera))? {
                    present += 1;
                } else if first_missing.is_none() {
                    first_missing = Some(t);
                }
            }
            if let Some(t) = first_missing {
                return Err(EpisodeError::MissingFrame {
                    path: json,
                    rows,
                    frames: present,
                    camera: camera.map(str::to_owned),
                    file: frame_file_name(t, camera),
                });
            }
            if is_file(&self.path_of(rows, camera))? {
                return Err(EpisodeError::ExtraFrame {
                    path: json,
                    rows,
                    camera: camera.map(str::to_owned),
                    file: frame_file_name(rows, camera),
                });
            }
        }
        Ok(())
    }
}

/// Whether `path` is a file; absence is `false`, any other failure an error naming the path.
pub(crate) fn is_file(path: &Path) -> Result<bool, EpisodeError> {
    match fs::metadata(path) {
        Ok(metadata) => Ok(metadata.is_file()),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(false),
        Err(source) => Err(EpisodeError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

/// The name of the directory that holds `dir` (resolving `.` and `..` when the path exists),
/// falling back to `dir` as written.
pub(crate) fn containing_dir_name(dir: &Path) -> String {
    let resolved = fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
    resolved
        .parent()
        .and_then(Path::file_name)
        .map(|name| name.to_string_lossy().into_owned())
        .unwrap_or_else(|| dir.display().to_string())
}

/// The runtime form's constructor lives with the runtime type, so the file mirror
/// (`episode_file.rs`) does not know [`Episode`].
impl EpisodeFile {
    /// Validates the file and turns it into the runtime [`Episode`] of directory `dir`, without
    /// touching the file system. `default_task` is the task when the file has no `task` field
    /// (the parent directory's name, which only the caller knows).
    pub fn into_episode(self, dir: &Path, default_task: &str) -> Result<Episode, EpisodeError> {
        self.check(&dir.join(EPISODE_JSON))?;
        let [height, width] = self.image_size;
        Ok(Episode {
            dir: dir.to_path_buf(),
            instruction: self.instruction,
            task: self.task.unwrap_or_else(|| default_task.to_owned()),
            fps: self.fps,
            image_size: (height, width),
            cameras: self.cameras.unwrap_or_default(),
            actions: self.actions,
            proprio: self.proprio,
            privileged: self.privileged,
            success: self.success,
            seed: self.seed,
            source: self.source,
            labels: self.labels.unwrap_or_default(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(cameras: &[&str]) -> Episode {
        EpisodeFile {
            instruction: "reach".to_owned(),
            actions: vec![vec![0.0, 1.0]; 3],
            fps: 10.0,
            image_size: [2, 2],
            task: None,
            success: None,
            seed: None,
            proprio: None,
            privileged: None,
            cameras: (!cameras.is_empty()).then(|| cameras.iter().map(|c| c.to_string()).collect()),
            source: None,
            labels: None,
        }
        .into_episode(Path::new("ep"), "t")
        .expect("valid")
    }

    /// `expected` is the frame path below `ep/`, or `None` for an out-of-range error.
    fn check(cameras: &[&str], t: usize, camera: usize, expected: Option<&str>) {
        let got = episode(cameras).frame_path(t, camera);
        match expected {
            Some(name) => assert_eq!(got.expect("in range"), Path::new("ep").join(name)),
            None => assert!(
                matches!(got, Err(EpisodeError::FrameIndex { .. })),
                "({t}, {camera}) should be out of range: {got:?}"
            ),
        }
    }

    #[test]
    fn frame_paths_follow_the_cameras() {
        check(&[], 0, 0, Some("frame_000.png"));
        check(&[], 2, 0, Some("frame_002.png"));
        check(&[], 3, 0, None);
        check(&[], 0, 1, None);
        check(&["corner", "wrist"], 2, 1, Some("frame_002_wrist.png"));
        check(&["corner", "wrist"], 0, 0, Some("frame_000_corner.png"));
        check(&["corner", "wrist"], 0, 2, None);
    }

    #[test]
    fn counts_and_shapes() {
        let one = episode(&[]);
        assert_eq!((one.len(), one.action_dim(), one.camera_count()), (3, 2, 1));
        assert_eq!(one.camera_names(), [None]);
        let two = episode(&["corner", "wrist"]);
        assert_eq!(two.camera_count(), 2);
        assert_eq!(two.camera_names(), [Some("corner"), Some("wrist")]);
        assert!(!two.is_empty());
    }
}
