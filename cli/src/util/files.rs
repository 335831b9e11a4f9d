//! Files the commands write, whole or not at all (through `tvcache_fs`).

use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;

/// Writes `value` as pretty JSON to `path` atomically (temporary file, then rename).
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    write_file(path, text.as_bytes())
}

/// Writes `bytes` to `path` atomically; the error names the file.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    tvcache_fs::atomic_write(path, bytes).with_context(|| format!("writing {}", path.display()))
}
