//! All of `tvcache viz`'s files or none: they are written into a temporary directory next to
//! `--out` (same file system, so the final moves are renames) that takes `--out`'s place at the
//! end, and that is removed again if anything fails before.

use std::cell::Cell;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

/// Where the pictures go, checked before anything is computed.
#[derive(Debug)]
pub struct Staging {
    out: PathBuf,
    tmp: PathBuf,
}

impl Staging {
    /// Checks that `out` names a directory that is absent or a directory.
    pub fn plan(out: &Path) -> Result<Staging> {
        let Some(name) = out.file_name() else {
            bail!("--out: {} does not name a directory", out.display());
        };
        if out.exists() && !out.is_dir() {
            bail!("--out: {} exists and is not a directory", out.display());
        }
        let parent = out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let tmp = parent.join(format!(
            ".{}.viz-{}",
            name.to_string_lossy(),
            std::process::id()
        ));
        Ok(Staging {
            out: out.to_path_buf(),
            tmp,
        })
    }

    /// Creates the temporary directory.
    pub fn create(&self) -> Result<Dir> {
        let _ = std::fs::remove_dir_all(&self.tmp);
        std::fs::create_dir_all(&self.tmp)
            .with_context(|| format!("creating {}", self.tmp.display()))?;
        Ok(Dir {
            path: self.tmp.clone(),
            files: Cell::new(0),
        })
    }

    /// Moves the pictures into `--out`: the whole directory when `--out` does not exist, else
    /// file by file, replacing files of the same names.
    pub fn commit(self, dir: Dir) -> Result<()> {
        if !self.out.exists() {
            return std::fs::rename(&dir.path, &self.out).with_context(|| {
                format!("moving {} to {}", dir.path.display(), self.out.display())
            });
        }
        let entries = std::fs::read_dir(&dir.path)
            .with_context(|| format!("reading {}", dir.path.display()))?;
        for entry in entries {
            let entry = entry.with_context(|| format!("reading {}", dir.path.display()))?;
            let to = self.out.join(entry.file_name());
            std::fs::rename(entry.path(), &to).with_context(|| {
                format!("moving {} to {}", entry.path().display(), to.display())
            })?;
        }
        Ok(())
    }
}

/// The temporary directory, removed when dropped (after [`Staging::commit`], what is left of it).
#[derive(Debug)]
pub struct Dir {
    path: PathBuf,
    files: Cell<usize>,
}

impl Dir {
    /// Writes one file.
    pub fn write(&self, name: &str, bytes: &[u8]) -> Result<()> {
        let path = self.path.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
        self.files.set(self.files.get() + 1);
        Ok(())
    }

    /// Files written so far.
    pub fn count(&self) -> usize {
        self.files.get()
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}
