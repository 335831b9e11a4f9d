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
    pub action_bounds: Option<(Vec<f32>, Vec<f32>)>,
    /// The gripper's action dimension, if any.
    pub gripper_dim: Option<usize>,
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
        let action_bounds = match (&f.action_low, &f.action_high) {
            (None, None) => None,
            (Some(lo), Some(hi)) if lo.len() == f.action_dim && hi.len() == f.action_dim => {
                if lo
                    .iter()
                    .zip(hi)
                    .any(|(l, h)| !(l.is_finite() && h.is_finite() && h >= l))
                {
                    return Err(bad(
                        "action_high",
                        format!("{hi:?}"),
                        "bounds must be finite with high ≥ low",
                    ));
                }
                Some((lo.clone(), hi.clone()))
            }
            _ => {
                return Err(bad(
                    "action_low",
                    format!("{:?}", f.action_low),
                    "action_low and action_high need action_dim values each",
                ));
            }
        };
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
        }
    }
}
