//! The report of one method at one retention: `tvcache run --json` and every sweep cell.

use serde::Serialize;

use crate::replay::{EpisodeRecord, ReplayConfig};
use crate::report::summary::Summary;

/// The report of one run.
#[derive(Debug, Serialize)]
pub struct Report {
    /// What was run.
    pub config: RunConfig,
    /// Per-task and overall summaries.
    pub summary: Summary,
    /// Every query of every episode.
    pub episodes: Vec<EpisodeRecord>,
}

/// The configuration echoed into the report.
#[derive(Debug, Serialize, Clone)]
pub struct RunConfig {
    /// Method name.
    pub method: String,
    /// Nominal retention.
    pub retention: f64,
    /// Dataset, model, query period, tolerance, gripper dimension.
    #[serde(flatten)]
    pub replay: ReplayConfig,
}
