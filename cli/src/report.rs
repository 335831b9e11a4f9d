//! What a run or a sweep reports: the per-task summaries, the sweep's `results.jsonl`, the
//! result tables and the plots, all made from the records alone.

pub mod plots;
pub mod results;
pub mod run_report;
pub mod summary;
pub mod tables;
