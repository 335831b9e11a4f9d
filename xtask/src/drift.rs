//! The drift check: committed generated files against a fresh generation, byte for byte.

use std::path::Path;

use anyhow::{Context, Result, bail};

/// Whether the generated file `name` holds timing figures, which differ from run to run and are
/// never checked: its stem ends in `_timing` (`main_timing.md`, `routing_timing.csv`).
pub fn is_timing(name: &str) -> bool {
    let stem = name.split_once('.').map_or(name, |(stem, _)| stem);
    stem.ends_with("_timing")
}

/// The deterministic files of `dir` (regular files, not hidden, not timing), sorted.
fn deterministic_files(dir: &Path) -> Result<Vec<String>> {
    let mut names = Vec::new();
    let entries = std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?;
    for entry in entries {
        let entry = entry.with_context(|| format!("reading {}", dir.display()))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if entry.file_type().is_ok_and(|t| t.is_file())
            && !name.starts_with('.')
            && !is_timing(&name)
        {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

/// Compares every deterministic file of `fresh` with the same file in `committed` byte for byte,
/// and fails on the first difference, naming the committed file and the first differing line;
/// also when a deterministic file exists on one side only. Returns how many files matched.
pub fn check_generated(committed: &Path, fresh: &Path) -> Result<usize> {
    let ours = deterministic_files(fresh)?;
    let theirs = deterministic_files(committed)?;
    let hint = "run `cargo xtask reproduce` and commit the result";
    for name in &ours {
        let path = committed.join(name);
        if !theirs.contains(name) {
            bail!("{}: missing, but generated now ({hint})", path.display());
        }
        let old = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let new = std::fs::read(fresh.join(name))
            .with_context(|| format!("reading {}", fresh.join(name).display()))?;
        if old == new {
            continue;
        }
        let old_lines: Vec<&[u8]> = old.split(|&b| b == b'\n').collect();
        let new_lines: Vec<&[u8]> = new.split(|&b| b == b'\n').collect();
        let i = old_lines
            .iter()
            .zip(&new_lines)
            .position(|(a, b)| a != b)
            .unwrap_or(old_lines.len().min(new_lines.len()));
        let show = |lines: &[&[u8]]| {
            lines.get(i).map_or_else(
                || "end of file".to_owned(),
                |l| format!("{:?}", String::from_utf8_lossy(l)),
            )
        };
        bail!(
            "{} line {}: drifted from a fresh run (committed {}, fresh {}); {hint}",
            path.display(),
            i + 1,
            show(&old_lines),
            show(&new_lines)
        );
    }
    if let Some(stale) = theirs.iter().find(|n| !ours.contains(n)) {
        bail!(
            "{}: no longer generated ({hint})",
            committed.join(stale).display()
        );
    }
    Ok(ours.len())
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("xtask-drift-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch dir");
        dir
    }

    fn write(dir: &Path, files: &[(&str, &str)]) {
        for (name, text) in files {
            std::fs::write(dir.join(name), text).expect("write file");
        }
    }

    const TABLES: &[(&str, &str)] = &[
        ("main.md", "<!-- generated -->\n| a | b |\n| 1 | 2 |\n"),
        ("main.csv", "# generated\na,b\n1,2\n"),
        ("main_timing.md", "<!-- generated -->\n| ms |\n| 61.2 |\n"),
    ];

    /// Writes the tables twice, lets `edit` change the committed copy, and checks the outcome.
    fn check(name: &str, edit: impl FnOnce(&Path), expected: Result<usize, &[&str]>) {
        let (committed, fresh) = (scratch(&format!("{name}-c")), scratch(&format!("{name}-f")));
        write(&committed, TABLES);
        write(&fresh, TABLES);
        edit(&committed);
        match (check_generated(&committed, &fresh), expected) {
            (Ok(n), Ok(m)) => assert_eq!(n, m, "{name}: files compared"),
            (Err(e), Err(needles)) => {
                let msg = format!("{e:#}");
                for n in needles {
                    assert!(msg.contains(n), "{name}: {n:?} not in {msg}");
                }
            }
            (got, _) => panic!("{name}: unexpected {got:?}"),
        }
    }

    #[test]
    fn identical_tables_pass_and_timing_is_never_checked() {
        check("same", |_| {}, Ok(2));
        check(
            "timing",
            |c| {
                write(
                    c,
                    &[("main_timing.md", "<!-- generated -->\n| ms |\n| 70.0 |\n")],
                )
            },
            Ok(2),
        );
    }

    #[test]
    fn a_hand_edited_table_fails_naming_file_and_line() {
        check(
            "edited",
            |c| {
                write(
                    c,
                    &[("main.md", "<!-- generated -->\n| a | b |\n| 1 | 3 |\n")],
                )
            },
            Err(&["main.md line 3", "| 1 | 3 |", "| 1 | 2 |"]),
        );
        check(
            "truncated",
            |c| write(c, &[("main.csv", "# generated\na,b\n")]),
            Err(&["main.csv line 3", "fresh \"1,2\""]),
        );
        check(
            "missing",
            |c| std::fs::remove_file(c.join("main.csv")).expect("remove"),
            Err(&["main.csv: missing"]),
        );
        check(
            "stale",
            |c| write(c, &[("old.md", "x\n")]),
            Err(&["old.md: no longer generated"]),
        );
    }

    #[test]
    fn timing_names_by_hand() {
        assert!(is_timing("main_timing.md"));
        assert!(is_timing("routing_timing.tex"));
        assert!(!is_timing("main.md"));
        assert!(!is_timing("timing.md"));
        assert!(!is_timing("ablation.csv"));
    }
}
