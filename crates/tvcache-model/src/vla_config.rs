//! The policy wrapper's configuration: `vla.json` as stored ([`VlaFile`]) and validated
//! ([`VlaConfig`]).

use serde::{Deserialize, Serialize};
use tvcache_types::VisualGrid;

use crate::ModelError;

/// `vla.json`: the wrapper's configuration as stored next to the weights.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct VlaFile {
    /// Patch rows per camera.
    pub grid_rows: usize,
    /// Patch columns per camera.
    pub grid_cols: usize,
    /// Patch side in pixels (14 in OpenVLA).
    pub patch: usize,
    /// Cameras per step.
    pub cameras: usize,
    /// Action dimensions `A`.
    pub action_dim: usize,
    /// Steps per predicted chunk (= action queries).
    pub chunk: usize,
    /// Proprioception values per step (0: no proprio token).
    #[serde(default)]
    pub proprio_dim: usize,
    /// Per-dimension bounds that map normalised actions in `[-1, 1]` back to robot units.
    #[serde(default)]
    pub action_low: Option<Vec<f32>>,
    /// See `action_low`.
    #[serde(default)]
    pub action_high: Option<Vec<f32>>,
    /// The action dimension that opens/closes the gripper (compared by sign in the proxies).
    #[serde(default)]
    pub gripper_dim: Option<usize>,
    /// Per-dimension bounds that map proprio values into `[-1, 1]` before the proprio
    /// projection (absent: the values go in as recorded, as in the 8-layer `fixtures/model-small`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proprio_low: Option<Vec<f32>>,
    /// See `proprio_low`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proprio_high: Option<Vec<f32>>,
    /// Whether the proprio embedding is also added to every action query, beside its own token
    /// (absent: the token only, as in the 8-layer `fixtures/model-small`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub proprio_to_queries: bool,
    /// Width of the training-only auxiliary head's target (0, or absent: no such head): the
    /// episodes' `privileged` state, predicted from the visual tokens' final hidden states.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub aux_dim: usize,
    /// Per-dimension bounds that map the privileged state into `[-1, 1]` for that head.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aux_low: Option<Vec<f32>>,
    /// See `aux_low`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aux_high: Option<Vec<f32>>,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// The validated wrapper configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct VlaConfig {
    /// The visual grid.
    pub grid: VisualGrid,
    /// Action dimensions.
    pub action_dim: usize,
    /// Action queries / chunk length.
    pub chunk: usize,
    /// Proprio width (0 = none).
    pub proprio_dim: usize,
    /// Un-normalisation bounds, if trained.
    pub action_bounds: Option<Bounds>,
    /// The gripper's action dimension, if any.
    pub gripper_dim: Option<usize>,
    /// Proprio normalisation bounds, if the policy normalises its proprio.
    pub proprio_bounds: Option<Bounds>,
    /// The proprio embedding is added to every action query as well as given its own token.
    pub proprio_to_queries: bool,
    /// Width of the auxiliary head's target (0 = no auxiliary head).
    pub aux_dim: usize,
    /// Normalisation bounds of the auxiliary target (with `aux_dim > 0`).
    pub aux_bounds: Option<Bounds>,
}

impl VlaConfig {
    /// Validates `vla.json`; `file` names it in errors.
    pub fn from_file(f: &VlaFile, file: &str) -> Result<Self, ModelError> {
        let bad = |field: &'static str, value: String, reason: &'static str| ModelError::Config {
            file: file.to_owned(),
            field,
            value,
            reason,
        };
        let grid = VisualGrid::new(f.grid_rows, f.grid_cols, f.patch, f.cameras).map_err(|e| {
            bad(
                "grid",
                e.to_string(),
                "every grid dimension must be positive",
            )
        })?;
        if f.action_dim == 0 {
            return Err(bad("action_dim", "0".into(), "must be positive"));
        }
        if f.chunk == 0 {
            return Err(bad("chunk", "0".into(), "must be positive"));
        }
        let action_bounds = bounds(
            (&f.action_low, &f.action_high),
            f.action_dim,
            ("action_low", "action_high"),
            "action_low and action_high need action_dim values each",
            &bad,
        )?;
        let proprio_bounds = bounds(
            (&f.proprio_low, &f.proprio_high),
            f.proprio_dim,
            ("proprio_low", "proprio_high"),
            "proprio_low and proprio_high need proprio_dim values each",
            &bad,
        )?;
        if proprio_bounds.is_some() && f.proprio_dim == 0 {
            return Err(bad(
                "proprio_low",
                format!("{:?}", f.proprio_low),
                "a policy without proprio (proprio_dim 0) has no proprio bounds",
            ));
        }
        if f.proprio_to_queries && f.proprio_dim == 0 {
            return Err(bad(
                "proprio_to_queries",
                "true".into(),
                "a policy without proprio (proprio_dim 0) has nothing to add to its queries",
            ));
        }
        let aux_bounds = bounds(
            (&f.aux_low, &f.aux_high),
            f.aux_dim,
            ("aux_low", "aux_high"),
            "aux_low and aux_high need aux_dim values each",
            &bad,
        )?;
        if f.aux_dim == 0 && aux_bounds.is_some() {
            return Err(bad(
                "aux_low",
                format!("{:?}", f.aux_low),
                "a policy without an auxiliary head (aux_dim 0) has no auxiliary bounds",
            ));
        }
        if f.aux_dim > 0 && aux_bounds.is_none() {
            return Err(bad(
                "aux_low",
                "absent".into(),
                "an auxiliary head (aux_dim > 0) needs aux_low and aux_high",
            ));
        }
        if let Some(g) = f.gripper_dim.filter(|&g| g >= f.action_dim) {
            return Err(bad(
                "gripper_dim",
                g.to_string(),
                "must be below action_dim",
            ));
        }
        Ok(VlaConfig {
            grid,
            action_dim: f.action_dim,
            chunk: f.chunk,
            proprio_dim: f.proprio_dim,
            action_bounds,
            gripper_dim: f.gripper_dim,
            proprio_bounds,
            proprio_to_queries: f.proprio_to_queries,
            aux_dim: f.aux_dim,
            aux_bounds,
        })
    }

    /// The file form.
    pub fn to_file(&self) -> VlaFile {
        VlaFile {
            grid_rows: self.grid.rows(),
            grid_cols: self.grid.cols(),
            patch: self.grid.patch(),
            cameras: self.grid.cameras(),
            action_dim: self.action_dim,
            chunk: self.chunk,
            proprio_dim: self.proprio_dim,
            action_low: self.action_bounds.as_ref().map(|b| b.0.clone()),
            action_high: self.action_bounds.as_ref().map(|b| b.1.clone()),
            gripper_dim: self.gripper_dim,
            proprio_low: self.proprio_bounds.as_ref().map(|b| b.0.clone()),
            proprio_high: self.proprio_bounds.as_ref().map(|b| b.1.clone()),
            proprio_to_queries: self.proprio_to_queries,
            aux_dim: self.aux_dim,
            aux_low: self.aux_bounds.as_ref().map(|b| b.0.clone()),
            aux_high: self.aux_bounds.as_ref().map(|b| b.1.clone()),
        }
    }
}

/// Per-dimension `(low, high)` bounds.
pub type Bounds = (Vec<f32>, Vec<f32>);

/// Per-dimension `(low, high)` bounds from two optional fields of `n` values each: both absent
/// is `None`; one absent, a wrong length, a non-finite value or `high < low` is an error
/// naming the field (made by `bad` from the field, its value and the reason).
fn bounds(
    (low, high): (&Option<Vec<f32>>, &Option<Vec<f32>>),
    n: usize,
    (low_field, high_field): (&'static str, &'static str),
    lengths: &'static str,
    bad: &impl Fn(&'static str, String, &'static str) -> ModelError,
) -> Result<Option<Bounds>, ModelError> {
    match (low, high) {
        (None, None) => Ok(None),
        (Some(lo), Some(hi)) if lo.len() == n && hi.len() == n => {
            if lo
                .iter()
                .zip(hi)
                .any(|(l, h)| !(l.is_finite() && h.is_finite() && h >= l))
            {
                return Err(bad(
                    high_field,
                    format!("{hi:?}"),
                    "bounds must be finite with high ≥ low",
                ));
            }
            Ok(Some((lo.clone(), hi.clone())))
        }
        _ => Err(bad(low_field, format!("{low:?}"), lengths)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file() -> VlaFile {
        VlaFile {
            grid_rows: 2,
            grid_cols: 2,
            patch: 4,
            cameras: 1,
            action_dim: 2,
            chunk: 2,
            proprio_dim: 3,
            action_low: Some(vec![-1.0, -1.0]),
            action_high: Some(vec![1.0, 1.0]),
            gripper_dim: None,
            proprio_low: Some(vec![0.0, 1.0, 2.0]),
            proprio_high: Some(vec![1.0, 1.0, 4.0]),
            proprio_to_queries: true,
            aux_dim: 0,
            aux_low: None,
            aux_high: None,
        }
    }

    /// `proprio_to_queries` round-trips, is false when absent and left out of the file when
    /// false, and needs proprio.
    #[test]
    fn proprio_to_queries_round_trips_and_needs_proprio() {
        let c = VlaConfig::from_file(&file(), "vla.json").unwrap();
        assert!(c.proprio_to_queries);
        assert_eq!(c.to_file(), file());
        let mut json: serde_json::Value = serde_json::to_value(file()).unwrap();
        json.as_object_mut().unwrap().remove("proprio_to_queries");
        let older: VlaFile = serde_json::from_value(json).unwrap();
        let c = VlaConfig::from_file(&older, "vla.json").unwrap();
        assert!(!c.proprio_to_queries);
        let text = serde_json::to_string(&c.to_file()).unwrap();
        assert!(!text.contains("proprio_to_queries"), "{text}");
        let none = VlaFile {
            proprio_dim: 0,
            proprio_low: None,
            proprio_high: None,
            ..file()
        };
        let e = VlaConfig::from_file(&none, "m/vla.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("m/vla.json")
                && e.contains("proprio_to_queries")
                && e.contains("proprio_dim 0"),
            "{e}"
        );
    }

    /// The auxiliary head's fields round-trip, are left out of the file without a head, and
    /// need each other.
    #[test]
    fn aux_fields_round_trip_and_need_each_other() {
        let text = serde_json::to_string(&file()).unwrap();
        assert!(!text.contains("aux"), "{text}");
        let with = VlaFile {
            aux_dim: 2,
            aux_low: Some(vec![-1.0, 0.0]),
            aux_high: Some(vec![1.0, 0.5]),
            ..file()
        };
        let c = VlaConfig::from_file(&with, "vla.json").unwrap();
        assert_eq!(c.aux_dim, 2);
        assert_eq!(c.aux_bounds, Some((vec![-1.0, 0.0], vec![1.0, 0.5])));
        assert_eq!(c.to_file(), with);
        let cases = [
            (
                VlaFile {
                    aux_low: None,
                    aux_high: None,
                    ..with.clone()
                },
                "needs aux_low and aux_high",
            ),
            (
                VlaFile {
                    aux_dim: 0,
                    aux_low: Some(Vec::new()),
                    aux_high: Some(Vec::new()),
                    ..with.clone()
                },
                "aux_dim 0",
            ),
            (
                VlaFile {
                    aux_high: Some(vec![1.0]),
                    ..with.clone()
                },
                "aux_dim values each",
            ),
        ];
        for (f, reason) in cases {
            let e = VlaConfig::from_file(&f, "m/vla.json")
                .unwrap_err()
                .to_string();
            assert!(e.contains("m/vla.json") && e.contains(reason), "{e}");
        }
    }

    #[test]
    fn proprio_bounds_round_trip_and_are_optional() {
        let f = file();
        let c = VlaConfig::from_file(&f, "vla.json").unwrap();
        assert_eq!(
            c.proprio_bounds,
            Some((vec![0.0, 1.0, 2.0], vec![1.0, 1.0, 4.0]))
        );
        assert_eq!(c.to_file(), f);
        // A file without them (every policy trained before proprio was normalised) loads, and
        // is written back without the fields.
        let old = VlaFile {
            proprio_low: None,
            proprio_high: None,
            ..file()
        };
        let c = VlaConfig::from_file(&old, "vla.json").unwrap();
        assert_eq!(c.proprio_bounds, None);
        let json = serde_json::to_string(&c.to_file()).unwrap();
        assert!(!json.contains("proprio_low"), "{json}");
    }

    #[test]
    fn bad_proprio_bounds_name_the_field_and_value() {
        let cases = [
            (
                VlaFile {
                    proprio_high: None,
                    ..file()
                },
                "proprio_low",
            ),
            (
                VlaFile {
                    proprio_low: Some(vec![0.0, 1.0]),
                    ..file()
                },
                "proprio_low",
            ),
            (
                VlaFile {
                    proprio_high: Some(vec![1.0, 0.5, 4.0]),
                    ..file()
                },
                "proprio_high",
            ),
            (
                VlaFile {
                    proprio_high: Some(vec![1.0, f32::NAN, 4.0]),
                    ..file()
                },
                "proprio_high",
            ),
            (
                VlaFile {
                    proprio_dim: 0,
                    proprio_low: Some(vec![]),
                    proprio_high: Some(vec![]),
                    ..file()
                },
                "proprio_low",
            ),
        ];
        for (f, field) in cases {
            let err = VlaConfig::from_file(&f, "m/vla.json")
                .unwrap_err()
                .to_string();
            assert!(err.contains("m/vla.json") && err.contains(field), "{err}");
        }
    }
}
