//! The first pass over `episode.json`: JSON types only, every field optional, so that the
//! second pass ([`crate::EpisodeFile::parse`]) can say which field is missing and where in a
//! table a value is not a number.

use std::fmt;
use std::path::Path;

use serde::Deserialize;
use serde::de::{self, Deserializer, IgnoredAny, MapAccess, Visitor};

use crate::EpisodeError;

/// Turns a table of JSON values into `f32`s; the first entry that is not a number, or is a number
/// beyond the `f32` range, is reported with its row and column.
pub(crate) fn numbers(
    path: &Path,
    field: &'static str,
    rows: Vec<Vec<Cell>>,
) -> Result<Vec<Vec<f32>>, EpisodeError> {
    let not_finite = |row, column, value| EpisodeError::NotFinite {
        path: path.to_path_buf(),
        field,
        row,
        column,
        value,
    };
    rows.into_iter()
        .enumerate()
        .map(|(row, cells)| {
            cells
                .into_iter()
                .enumerate()
                .map(|(column, cell)| match cell {
                    Cell::Number(x) => {
                        // JSON numbers are parsed as f64 and rounded to the nearest f32.
                        let y = x as f32;
                        if y.is_finite() {
                            Ok(y)
                        } else {
                            Err(not_finite(row, column, format!("{x:e}")))
                        }
                    }
                    Cell::Other(json) => Err(not_finite(row, column, json)),
                })
                .collect()
        })
        .collect()
}

/// One entry of a numeric table as found in the file: a number, or anything else (kept as its
/// JSON text) so that the error can say where it is.
#[derive(Debug)]
pub(crate) enum Cell {
    Number(f64),
    Other(String),
}

impl<'de> Deserialize<'de> for Cell {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Cell, D::Error> {
        let value = serde_json::Value::deserialize(deserializer)?;
        Ok(match value.as_f64() {
            Some(x) => Cell::Number(x),
            None => Cell::Other(value.to_string()),
        })
    }
}

/// Every field optional, so that a missing one is found after parsing and reported as such; the
/// inner `Option` of an optional field is JSON `null`.
#[derive(Debug, Default)]
pub(crate) struct RawFile {
    pub(crate) instruction: Option<String>,
    pub(crate) actions: Option<Vec<Vec<Cell>>>,
    pub(crate) fps: Option<f64>,
    pub(crate) image_size: Option<[usize; 2]>,
    pub(crate) task: Option<Option<String>>,
    pub(crate) success: Option<Option<bool>>,
    pub(crate) seed: Option<Option<u64>>,
    pub(crate) proprio: Option<Option<Vec<Vec<Cell>>>>,
    pub(crate) privileged: Option<Option<Vec<Vec<Cell>>>>,
    pub(crate) cameras: Option<Option<Vec<String>>>,
    pub(crate) source: Option<Option<String>>,
    pub(crate) labels: Option<Option<crate::Labels>>,
}

impl<'de> Deserialize<'de> for RawFile {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<RawFile, D::Error> {
        deserializer.deserialize_map(RawFileVisitor)
    }
}

struct RawFileVisitor;

impl<'de> Visitor<'de> for RawFileVisitor {
    type Value = RawFile;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an episode.json object")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<RawFile, A::Error> {
        let mut raw = RawFile::default();
        while let Some(key) = map.next_key::<String>()? {
            match key.as_str() {
                "instruction" => field(&mut map, "instruction", &mut raw.instruction)?,
                "actions" => field(&mut map, "actions", &mut raw.actions)?,
                "fps" => field(&mut map, "fps", &mut raw.fps)?,
                "image_size" => field(&mut map, "image_size", &mut raw.image_size)?,
                "task" => field(&mut map, "task", &mut raw.task)?,
                "success" => field(&mut map, "success", &mut raw.success)?,
                "seed" => field(&mut map, "seed", &mut raw.seed)?,
                "proprio" => field(&mut map, "proprio", &mut raw.proprio)?,
                "privileged" => field(&mut map, "privileged", &mut raw.privileged)?,
                "cameras" => field(&mut map, "cameras", &mut raw.cameras)?,
                "source" => field(&mut map, "source", &mut raw.source)?,
                "labels" => field(&mut map, "labels", &mut raw.labels)?,
                _ => {
                    map.next_value::<IgnoredAny>()?;
                }
            }
        }
        Ok(raw)
    }
}

/// Reads one field's value into `slot`, prefixing any error with the field's name. serde_json
/// keeps the line and column of the inner error: its message ends in "at line L column C", which
/// `de::Error::custom` recognises.
fn field<'de, A: MapAccess<'de>, T: Deserialize<'de>>(
    map: &mut A,
    name: &str,
    slot: &mut Option<T>,
) -> Result<(), A::Error> {
    if slot.is_some() {
        return Err(de::Error::custom(format_args!(
            "field \"{name}\" appears twice"
        )));
    }
    let value = map
        .next_value()
        .map_err(|e| de::Error::custom(format_args!("field \"{name}\": {e}")))?;
    *slot = Some(value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `rows` is a JSON table; `expected` the numbers, or the (row, column, value) reported.
    fn check(rows: &str, expected: Result<Vec<Vec<f32>>, (usize, usize, &str)>) {
        let cells: Vec<Vec<Cell>> = serde_json::from_str(rows).expect("a JSON table");
        let got = numbers(Path::new("e"), "actions", cells).map_err(|e| match e {
            EpisodeError::NotFinite {
                row, column, value, ..
            } => (row, column, value),
            other => panic!("unexpected {other}"),
        });
        let expected = expected.map_err(|(r, c, v)| (r, c, v.to_owned()));
        assert_eq!(got, expected, "for {rows}");
    }

    #[test]
    fn numbers_round_to_f32_and_anything_else_is_located() {
        // Integers and floats alike; 0.1 becomes the nearest f32; 1e-50 underflows to 0.
        check(
            "[[1, -2.5], [0.1, 1e-50]]",
            Ok(vec![vec![1.0, -2.5], vec![0.1, 0.0]]),
        );
        check("[]", Ok(vec![]));
        check("[[1], [2, \"3\"]]", Err((1, 1, "\"3\"")));
        check("[[null]]", Err((0, 0, "null")));
        check("[[[1]]]", Err((0, 0, "[1]")));
        // f32::MAX is about 3.4e38.
        check("[[3e38, -4e38]]", Err((0, 1, "-4e38")));
    }
}
