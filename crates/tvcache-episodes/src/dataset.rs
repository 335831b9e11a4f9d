//! A dataset: every episode below a root directory, found recursively, in a stable order, and
//! grouped into tasks.

use std::fs;
use std::path::{Component, Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::thread;

use crate::episode::{containing_dir_name, is_file};
use crate::episode_file::EPISODE_JSON;
use crate::{Episode, EpisodeError};

/// Every episode below a root directory, opened and fully validated (episode format v1).
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// The directory the dataset was opened from.
    pub root: PathBuf,
    /// The episodes, ordered by their path relative to `root` (byte order of the path with `/`
    /// separators).
    pub episodes: Vec<Episode>,
}

impl Dataset {
    /// Finds every episode below `root` ([`Dataset::discover`]), opens each and decodes all of
    /// its frames ([`Episode::validate_frames`]) before returning, so a dataset that opens is a
    /// dataset that can be replayed. Episodes are checked on all cores; the error reported is
    /// that of the first bad episode in dataset order, whatever the timing.
    pub fn open(root: &Path) -> Result<Dataset, EpisodeError> {
        let dirs = Dataset::discover(root)?;
        let root_name = dir_name(root);
        let tasks: Vec<String> = dirs
            .iter()
            .map(|dir| match dir.strip_prefix(root) {
                Ok(rel) if rel.as_os_str().is_empty() => containing_dir_name(dir),
                Ok(rel) => folder_task(&root_name, rel),
                Err(_) => containing_dir_name(dir),
            })
            .collect();
        let episodes = in_parallel(dirs.len(), |i| {
            let episode = Episode::open_with_default_task(&dirs[i], &tasks[i])?;
            episode.validate_frames()?;
            Ok(episode)
        })?;
        Ok(Dataset {
            root: root.to_path_buf(),
            episodes,
        })
    }

    /// The episode directories below `root`, in dataset order, without opening them. A
    /// directory holding `episode.json` is an episode and is not searched further; symbolic
    /// links to directories are not followed, so a link cycle cannot trap the search.
    pub fn discover(root: &Path) -> Result<Vec<PathBuf>, EpisodeError> {
        let mut found: Vec<(Vec<u8>, PathBuf)> = Vec::new();
        let mut pending = vec![root.to_path_buf()];
        while let Some(dir) = pending.pop() {
            if is_file(&dir.join(EPISODE_JSON))? {
                let key = dir.strip_prefix(root).map(sort_key).unwrap_or_default();
                found.push((key, dir));
                continue;
            }
            let io = |path: &Path| {
                let path = path.to_path_buf();
                move |source| EpisodeError::Io { path, source }
            };
            for entry in fs::read_dir(&dir).map_err(io(&dir))? {
                let entry = entry.map_err(io(&dir))?;
                if entry.file_type().map_err(io(&entry.path()))?.is_dir() {
                    pending.push(entry.path());
                }
            }
        }
        if found.is_empty() {
            return Err(EpisodeError::NoEpisodes {
                root: root.to_path_buf(),
            });
        }
        found.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(found.into_iter().map(|(_, dir)| dir).collect())
    }

    /// The tasks in the order they are first seen, each with the indices of its episodes in
    /// dataset order.
    pub fn tasks(&self) -> Vec<(String, Vec<usize>)> {
        let mut tasks: Vec<(String, Vec<usize>)> = Vec::new();
        for (i, episode) in self.episodes.iter().enumerate() {
            match tasks.iter_mut().find(|(name, _)| *name == episode.task) {
                Some((_, members)) => members.push(i),
                None => tasks.push((episode.task.clone(), vec![i])),
            }
        }
        tasks
    }
}

/// The bytes of `rel` with `/` between components: the sort key of the format, identical on
/// every platform (comparing whole paths, not names level by level: `a-c` sorts before `a/b`
/// because `-` < `/`).
fn sort_key(rel: &Path) -> Vec<u8> {
    let mut key = Vec::new();
    for (i, component) in rel.components().enumerate() {
        if i > 0 {
            key.push(b'/');
        }
        key.extend_from_slice(component.as_os_str().as_encoded_bytes());
    }
    key
}

/// The task of an episode at `rel` below the root when the file names none: the path of its
/// parent directory relative to the root, with `/` separators, or the root's own name when the
/// episode sits directly in the root.
fn folder_task(root_name: &str, rel: &Path) -> String {
    let parents: Vec<String> = rel
        .parent()
        .into_iter()
        .flat_map(Path::components)
        .filter_map(|c| match c {
            Component::Normal(name) => Some(name.to_string_lossy().into_owned()),
            _ => None,
        })
        .collect();
    if parents.is_empty() {
        root_name.to_owned()
    } else {
        parents.join("/")
    }
}

/// The name of `dir` itself, resolving `.` and `..` when the path exists.
fn dir_name(dir: &Path) -> String {
    fs::canonicalize(dir)
        .ok()
        .as_deref()
        .and_then(Path::file_name)
        .map(|name| name.to_string_lossy().into_owned())
        .unwrap_or_else(|| dir.display().to_string())
}

/// Runs `job(0..n)` on all cores and returns the results in index order, or the error of the
/// smallest failing index. After a failure no new index is started; every smaller index has
/// already been started (indices are handed out in increasing order), so the error reported does
/// not depend on timing.
fn in_parallel<T: Send>(
    n: usize,
    job: impl Fn(usize) -> Result<T, EpisodeError> + Sync,
) -> Result<Vec<T>, EpisodeError> {
    let workers = thread::available_parallelism()
        .map_or(1, |p| p.get())
        .min(n)
        .max(1);
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let results: Mutex<Vec<(usize, Result<T, EpisodeError>)>> = Mutex::new(Vec::with_capacity(n));
    thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                while !failed.load(Ordering::Relaxed) {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    let result = job(i);
                    if result.is_err() {
                        failed.store(true, Ordering::Relaxed);
                    }
                    // A poisoned lock means another worker panicked; the scope re-raises that
                    // panic, so the data here no longer matters.
                    if let Ok(mut results) = results.lock() {
                        results.push((i, result));
                    }
                }
            });
        }
    });
    let mut results = results
        .into_inner()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    results.sort_by_key(|(i, _)| *i);
    results.into_iter().map(|(_, result)| result).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_order(mut paths: Vec<&str>, expected: &[&str]) {
        paths.sort_by_key(|p| sort_key(Path::new(p)));
        assert_eq!(paths, expected);
    }

    #[test]
    fn whole_paths_are_compared_bytewise() {
        // '-' (0x2D) < '/' (0x2F) < '0' (0x30) < 'B' (0x42) < 'a' (0x61).
        check_order(
            vec!["a/b", "a-c", "a0", "B", "a/a/z"],
            &["B", "a-c", "a/a/z", "a/b", "a0"],
        );
        check_order(vec!["ep_10", "ep_2", "ep_1"], &["ep_1", "ep_10", "ep_2"]);
    }

    fn check_task(rel: &str, expected: &str) {
        assert_eq!(folder_task("root", Path::new(rel)), expected, "for {rel}");
    }

    #[test]
    fn the_folder_task_is_the_parent_path() {
        check_task("ep_1", "root");
        check_task("reach/ep_1", "reach");
        check_task("metaworld/reach/ep_1", "metaworld/reach");
    }

    #[test]
    fn parallel_results_keep_index_order_and_the_first_error() {
        let squares = in_parallel(50, |i| Ok(i * i)).expect("no error");
        assert_eq!(squares, (0..50).map(|i| i * i).collect::<Vec<_>>());
        // Indices 7 and 30 fail; 7 is reported whichever worker finishes first.
        let error = in_parallel(50, |i| {
            if i == 7 || i == 30 {
                Err(EpisodeError::NoEpisodes {
                    root: PathBuf::from(format!("r{i}")),
                })
            } else {
                Ok(i)
            }
        })
        .expect_err("fails");
        assert_eq!(
            error.to_string(),
            "r7: no episodes found (no episode.json below this directory)"
        );
    }
}
