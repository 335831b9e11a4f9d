//! Files written whole or not at all.
//!
//! Every file tvcache writes — checkpoints, reports, tables, recorded frames — goes through a
//! temporary file in the same directory (so the rename stays on one file system) and is renamed
//! into place once it is complete: a reader never sees half a file, and a run killed mid-write
//! leaves the previous file (or none) under the final name, never a torn one. The temporary
//! name `.NAME.PID.tmp` is hidden and distinct between concurrent writing processes.
#![deny(missing_docs)]

use std::fs::{self, File};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` atomically.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_with(path, |out| out.write_all(bytes), |_, e| e)
}

/// Writes `path` through `write` into a temporary file next to it, then renames it into place;
/// on failure the temporary file is removed and `path` is untouched. `io` turns an I/O error on
/// a path (the temporary file's or `path`) into the caller's error type.
pub fn write_with<E>(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> Result<(), E>,
    io: impl Fn(&Path, io::Error) -> E,
) -> Result<(), E> {
    let tmp = temporary_name(path);
    let result = File::create(&tmp)
        .map_err(|e| io(&tmp, e))
        .and_then(|file| {
            let mut out = BufWriter::new(file);
            write(&mut out)?;
            out.into_inner()
                .map_err(|e| io(&tmp, e.into_error()))
                .map(drop)
        })
        .and_then(|()| fs::rename(&tmp, path).map_err(|e| io(path, e)));
    if result.is_err() {
        // Best effort: the original error is the one worth reporting.
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// `.frame_000.png.<pid>.tmp` beside `frame_000.png`.
fn temporary_name(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("tvcache-fs-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).expect("temporary directory");
        dir
    }

    fn entries(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = fs::read_dir(dir)
            .expect("readable")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn a_file_is_replaced_whole_and_leaves_nothing_beside_it() {
        let dir = scratch("replace");
        let path = dir.join("report.json");
        atomic_write(&path, b"first").expect("writable");
        atomic_write(&path, b"second").expect("writable");
        assert_eq!(fs::read(&path).expect("written"), b"second");
        assert_eq!(entries(&dir), ["report.json"]);
    }

    #[test]
    fn a_failed_write_keeps_the_old_file_and_removes_the_temporary_one() {
        let dir = scratch("fail");
        let path = dir.join("table.md");
        atomic_write(&path, b"old").expect("writable");
        let err = write_with(
            &path,
            |out| {
                out.write_all(b"half").map_err(|e| e.to_string())?;
                Err("interrupted".to_owned())
            },
            |p, e| format!("{}: {e}", p.display()),
        )
        .expect_err("the writer fails");
        assert_eq!(err, "interrupted");
        assert_eq!(fs::read(&path).expect("kept"), b"old");
        assert_eq!(entries(&dir), ["table.md"]);
        // A directory that does not exist: the error names the temporary file's path.
        let missing = dir.join("no").join("file");
        let err = write_with(&missing, |_| Ok(()), |p, _| p.to_path_buf()).expect_err("no dir");
        assert!(err.starts_with(dir.join("no")), "{}", err.display());
    }
}
