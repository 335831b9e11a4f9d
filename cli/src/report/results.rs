//! `results.jsonl`: one finished sweep cell per line, appended atomically, read back tolerantly.
//!
//! A line is written whole with one `write_all` on a file opened for appending and then synced,
//! so a sweep killed at any moment leaves every finished cell intact and at worst one partial
//! last line, which the next reader reports and ignores (and the next sweep truncates away).
//! The deterministic part of a line is everything but `summary.timing`.

use std::cmp::Ordering;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use tvcache_methods::Method;
use tvcache_types::Retention;

use crate::replay::ReplayConfig;
use crate::report::summary::Summary;
use crate::util::files::write_file;

/// The results file inside a sweep's output directory.
pub const RESULTS_FILE: &str = "results.jsonl";

/// One cell of the grid: a method at a retention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cell {
    /// The caching method.
    pub method: Method,
    /// Its token-retention ratio (1 for vanilla).
    pub retention: Retention,
}

impl Cell {
    /// The grid's fixed order: retention from largest to smallest (vanilla's 100 % first), then
    /// the methods in [`Method::ALL`] order, whatever order the flags or the files list them in.
    pub fn grid_order(&self, other: &Cell) -> Ordering {
        let index = |m: Method| Method::ALL.iter().position(|&x| x == m);
        other
            .retention
            .get()
            .total_cmp(&self.retention.get())
            .then(index(self.method).cmp(&index(other.method)))
    }

    /// `method_retention`, the cell's file name without extension (e.g. `tvcache_0.125`).
    pub fn file_stem(&self) -> String {
        format!("{}_{}", self.method, self.retention.get())
    }
}

impl std::fmt::Display for Cell {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} at retention {}", self.method, self.retention.get())
    }
}

/// One line of `results.jsonl`: the key, the configuration and the figures of a finished cell
/// (the per-step records live in `cells/<method>_<retention>.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    /// Method name.
    pub method: String,
    /// Nominal retention.
    pub retention: f64,
    /// Everything else the figures depend on.
    pub config: ReplayConfig,
    /// Mean fraction of the visual tokens reused at each layer, as executed.
    pub reuse_per_layer: Vec<f64>,
    /// Mean fraction of the visual tokens dropped at each layer, as executed.
    pub drop_per_layer: Vec<f64>,
    /// A cell of the cost axis only (`tvcache sweep --cost-retentions`): drawn in the Pareto
    /// plots and the matched-cost table, left out of the nominal-retention tables.
    #[serde(default)]
    pub cost_axis: bool,
    /// Per-task and overall figures, and timing.
    pub summary: Summary,
}

impl CellResult {
    /// The line without its timing figures, for comparisons across runs.
    pub fn deterministic(&self) -> Value {
        let mut v = serde_json::to_value(self).unwrap_or(Value::Null);
        if let Some(summary) = v.get_mut("summary").and_then(Value::as_object_mut) {
            summary.remove("timing");
        }
        v
    }
}

/// A finished cell read from a file, with where it came from.
#[derive(Debug, Clone)]
pub struct Entry {
    /// The parsed key.
    pub cell: Cell,
    /// The line's content.
    pub result: CellResult,
    /// The file it was read from.
    pub file: PathBuf,
    /// Its 1-based line number.
    pub line: usize,
}

impl Entry {
    /// `file line N`, for messages.
    pub fn origin(&self) -> String {
        format!("{} line {}", self.file.display(), self.line)
    }
}

/// What a results file holds.
#[derive(Debug, Default)]
pub struct ResultsFile {
    /// Complete lines, in file order.
    pub entries: Vec<Entry>,
    /// Byte length of the complete lines; anything after it is a partial last line.
    pub complete_len: u64,
    /// Length in bytes of a partial last line (no newline) an interrupted writer left, if any.
    pub partial: Option<usize>,
}

/// Reads `path` (a missing file holds nothing). Every complete line must parse and name a known
/// method and a valid retention, and no key may appear twice; a trailing partial line is
/// reported in [`ResultsFile::partial`], not parsed.
pub fn read(path: &Path) -> Result<ResultsFile> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(ResultsFile::default()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let complete_len = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    let partial = (complete_len < bytes.len()).then_some(bytes.len() - complete_len);
    let text = std::str::from_utf8(&bytes[..complete_len])
        .with_context(|| format!("{}: not UTF-8", path.display()))?;
    let mut entries: Vec<Entry> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let at = || format!("{} line {}", path.display(), i + 1);
        if line.trim().is_empty() {
            continue;
        }
        let result: CellResult = serde_json::from_str(line).with_context(at)?;
        let method: Method = result
            .method
            .parse()
            .map_err(|e| anyhow::anyhow!("{}: field \"method\": {e}", at()))?;
        let retention = Retention::new(result.retention)
            .map_err(|e| anyhow::anyhow!("{}: field \"retention\": {e}", at()))?;
        let cell = Cell { method, retention };
        if let Some(first) = entries.iter().find(|e| e.cell == cell) {
            bail!("{}: {cell} is already on line {}", at(), first.line);
        }
        entries.push(Entry {
            cell,
            result,
            file: path.to_owned(),
            line: i + 1,
        });
    }
    Ok(ResultsFile {
        entries,
        complete_len: complete_len as u64,
        partial,
    })
}

/// Appends `result` as one line: a single `write_all` of the whole line on a file opened for
/// appending, then `sync_data`, so the line is either entirely there or (after a crash during
/// the write) a partial last line [`read`] recognises.
pub fn append(path: &Path, result: &CellResult) -> Result<()> {
    let mut line = serde_json::to_string(result)?;
    line.push('\n');
    let mut file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    file.write_all(line.as_bytes())
        .and_then(|()| file.sync_data())
        .with_context(|| format!("appending to {}", path.display()))
}

/// Cuts a partial last line off `path`, keeping its first `complete_len` bytes.
pub fn truncate(path: &Path, complete_len: u64) -> Result<()> {
    let file = OpenOptions::new()
        .write(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    file.set_len(complete_len)
        .and_then(|()| file.sync_data())
        .with_context(|| format!("truncating {}", path.display()))
}

/// Writes `entries` to `path` in grid order, atomically (temporary file, then rename).
pub fn write_sorted(path: &Path, entries: &mut [Entry]) -> Result<()> {
    entries.sort_by(|a, b| a.cell.grid_order(&b.cell));
    let mut text = String::new();
    for e in entries.iter() {
        text += &serde_json::to_string(&e.result)?;
        text.push('\n');
    }
    write_file(path, text.as_bytes())
}

/// Holds an exclusive advisory lock on `dir/.lock` while alive, so two sweeps never write one
/// output directory at once; the operating system releases it when the process dies.
#[derive(Debug)]
pub struct DirLock(#[allow(dead_code)] File);

impl DirLock {
    /// Takes the lock or fails at once, naming the directory.
    pub fn take(dir: &Path) -> Result<DirLock> {
        let path = dir.join(".lock");
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => Ok(DirLock(file)),
            Err(std::fs::TryLockError::WouldBlock) => bail!(
                "{}: another sweep is writing to this directory",
                dir.display()
            ),
            Err(std::fs::TryLockError::Error(e)) => {
                Err(e).with_context(|| format!("locking {}", path.display()))
            }
        }
    }
}

/// The first place where `a` and `b` differ, as a dotted field path with both values, or
/// `None` when they are equal.
pub fn first_difference(a: &Value, b: &Value) -> Option<(String, String, String)> {
    fn walk(path: &str, a: &Value, b: &Value) -> Option<(String, String, String)> {
        match (a, b) {
            (Value::Object(x), Value::Object(y)) => {
                let keys = x.keys().chain(y.keys().filter(|k| !x.contains_key(*k)));
                for k in keys {
                    let null = Value::Null;
                    let p = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    let found = walk(&p, x.get(k).unwrap_or(&null), y.get(k).unwrap_or(&null));
                    if found.is_some() {
                        return found;
                    }
                }
                None
            }
            (Value::Array(x), Value::Array(y)) if x.len() == y.len() => x
                .iter()
                .zip(y)
                .enumerate()
                .find_map(|(i, (u, v))| walk(&format!("{path}[{i}]"), u, v)),
            _ if a == b => None,
            _ => Some((path.to_owned(), a.to_string(), b.to_string())),
        }
    }
    walk("", a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(a: &str, b: &str, expected: Option<(&str, &str, &str)>) {
        let parse = |s: &str| serde_json::from_str::<Value>(s).expect("test JSON");
        let got = first_difference(&parse(a), &parse(b));
        let expected = expected.map(|(p, x, y)| (p.to_owned(), x.to_owned(), y.to_owned()));
        assert_eq!(got, expected, "{a} vs {b}");
    }

    #[test]
    fn first_difference_names_the_field() {
        check(r#"{"a":1,"b":[1,2]}"#, r#"{"a":1,"b":[1,2]}"#, None);
        check(
            r#"{"a":1,"b":2}"#,
            r#"{"a":1,"b":3}"#,
            Some(("b", "2", "3")),
        );
        check(
            r#"{"c":{"q":1,"t":0.1}}"#,
            r#"{"c":{"q":1,"t":0.2}}"#,
            Some(("c.t", "0.1", "0.2")),
        );
        check(r#"{"a":[1,2]}"#, r#"{"a":[1,3]}"#, Some(("a[1]", "2", "3")));
        check(
            r#"{"a":[1]}"#,
            r#"{"a":[1,3]}"#,
            Some(("a", "[1]", "[1,3]")),
        );
        check(r#"{"a":1}"#, r#"{"a":1,"g":2}"#, Some(("g", "null", "2")));
    }

    fn cell(method: Method, r: f64) -> Cell {
        Cell {
            method,
            retention: Retention::new(r).expect("valid ratio"),
        }
    }

    #[test]
    fn grid_order_is_retention_descending_then_method_order() {
        let mut cells = [
            cell(Method::VlaCacheLayer, 0.125),
            cell(Method::TvCache, 0.5),
            cell(Method::VlaCache, 0.125),
            cell(Method::Vanilla, 1.0),
            cell(Method::VlaCache, 0.5),
        ];
        cells.sort_by(Cell::grid_order);
        let names: Vec<String> = cells.iter().map(Cell::file_stem).collect();
        assert_eq!(
            names,
            [
                "vanilla_1",
                "vla-cache_0.5",
                "tvcache_0.5",
                "vla-cache_0.125",
                "vla-cache+layer_0.125"
            ]
        );
    }
}
