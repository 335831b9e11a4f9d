//! The figures of one replay of a dataset: deterministic ones per task and overall, timing ones
//! over every query after the warm-up.

use serde::{Deserialize, Deserializer, Serialize};
use tvcache_types::stats::{
    BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, bootstrap_interval, mean, quantile,
};

use crate::replay::{EpisodeRecord, StepRecord};

/// The paper's latency protocol excludes the first 10 queries as warm-up (§IV-A).
pub const WARMUP_QUERIES: usize = 10;

/// Deterministic and timing figures, per task and overall.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// One row per task, in dataset order.
    pub tasks: Vec<TaskSummary>,
    /// All episodes together.
    pub overall: TaskSummary,
    /// Latency, over every query after the warm-up.
    pub timing: Timing,
}

/// The deterministic figures of a group of episodes.
#[derive(Debug, Serialize, Deserialize, Clone, PartialEq)]
pub struct TaskSummary {
    /// Task name (`overall` for all).
    pub task: String,
    /// Episodes.
    pub episodes: usize,
    /// Queries.
    pub queries: usize,
    /// Success proxy, % (mean over episodes of the share of executed actions matching the expert).
    pub success_proxy: f64,
    /// Fidelity, % (the same against the full-token model).
    pub fidelity: f64,
    /// 95 % bootstrap interval of `success_proxy` over the episodes (stratified by task for
    /// `overall`; [`interval`]); NaN in results written before intervals were.
    #[serde(default = "no_interval", deserialize_with = "numbers")]
    pub success_proxy_ci: [f64; 2],
    /// 95 % bootstrap interval of `fidelity`, as for `success_proxy_ci`.
    #[serde(default = "no_interval", deserialize_with = "numbers")]
    pub fidelity_ci: [f64; 2],
    /// Each episode's success proxy, %, in dataset order (what paired comparisons resample).
    #[serde(default)]
    pub episode_success_proxy: Vec<f64>,
    /// Each episode's fidelity, %, in dataset order.
    #[serde(default)]
    pub episode_fidelity: Vec<f64>,
    /// Mean range-normalised L1 error to the expert.
    pub l1_expert: f64,
    /// Mean range-normalised L1 error to the full-token model.
    pub l1_full: f64,
    /// Measured mean fraction of visual tokens computed per layer.
    pub effective_retention: f64,
    /// Mean exact FLOPs per query, G.
    pub gflops: f64,
    /// Mean FLOPs per query by VLA-Cache's code formula, G.
    pub gflops_convention: f64,
    /// Mean FLOPs per query by the paper's appendix formula, G (NaN in results written before it
    /// was counted).
    #[serde(default = "not_measured", deserialize_with = "number")]
    pub gflops_paper: f64,
    /// Mean |P_reuse| per query.
    pub mean_reuse: f64,
    /// Reuses the cache refused, in all.
    pub forced: usize,
}

/// Latency figures (ms) and the control frequency. With no query after the warm-up they are
/// not numbers, written `null` in JSON and read back as NaN.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Queries measured (after the warm-up).
    pub measured: usize,
    /// End-to-end latency (routing + model): mean, p50, p95.
    #[serde(deserialize_with = "numbers")]
    pub latency_ms: [f64; 3],
    /// Model-only latency: mean, p50, p95.
    #[serde(deserialize_with = "numbers")]
    pub model_ms: [f64; 3],
    /// What the captures the method reads cost, mean per query: its model latency less that
    /// of the same plan with nothing captured, timed beside it (`StepRecord::capture_free_ms`;
    /// NaN where some query has none, and in results written before it was measured).
    #[serde(default = "not_measured", deserialize_with = "number")]
    pub capture_ms: f64,
    /// The 95 % bootstrap interval of `capture_ms` over the measured queries ([`interval`];
    /// NaN where `capture_ms` is).
    #[serde(default = "no_interval", deserialize_with = "numbers")]
    pub capture_ci_ms: [f64; 2],
    /// Of the model latency, the mean time the forward's own timers see spent assembling the
    /// attention on the host (`StepRecord::capture_ms`; NaN in results written before it).
    #[serde(default = "not_measured", deserialize_with = "number")]
    pub capture_host_ms: f64,
    /// Control frequency 1 / mean end-to-end latency, Hz.
    #[serde(deserialize_with = "number")]
    pub control_hz: f64,
    /// Mean end-to-end latency of the full-token model on the same queries, each timed right
    /// after the method's step (the paired Vanilla timing; NaN where some query has none, and
    /// in results written before it was measured).
    #[serde(default = "not_measured", deserialize_with = "number")]
    pub vanilla_ms: f64,
    /// Mean routing cost by component: patch similarity, head filtering, token selection,
    /// reuse-layer selection, bookkeeping, total.
    #[serde(deserialize_with = "numbers")]
    pub routing_ms: [f64; 6],
}

/// A figure a results file does not hold.
fn not_measured() -> f64 {
    f64::NAN
}

/// An interval a results file does not hold.
fn no_interval() -> [f64; 2] {
    [f64::NAN; 2]
}

/// The 95 % percentile bootstrap interval of the mean over the items of `groups`, resampled
/// within each group ([`tvcache_types::stats::bootstrap_interval`] with the tables' fixed
/// replicates and seed); NaN without items.
pub fn interval(groups: &[&[f64]]) -> [f64; 2] {
    bootstrap_interval(groups, 0.95, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED)
        .map_or([f64::NAN; 2], |(lo, hi)| [lo, hi])
}

/// Gives `overall` the intervals stratified by task: tasks are fixed, their episodes vary.
pub fn stratify(overall: &mut TaskSummary, tasks: &[TaskSummary]) {
    let groups = |f: fn(&TaskSummary) -> &Vec<f64>| -> [f64; 2] {
        let g: Vec<&[f64]> = tasks.iter().map(|t| f(t).as_slice()).collect();
        interval(&g)
    };
    overall.success_proxy_ci = groups(|t| &t.episode_success_proxy);
    overall.fidelity_ci = groups(|t| &t.episode_fidelity);
}

/// A number, or NaN for the `null` serde_json writes for one.
fn number<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// `N` numbers, each possibly `null` (NaN).
fn numbers<'de, D: Deserializer<'de>, const N: usize>(d: D) -> Result<[f64; N], D::Error> {
    let values = Vec::<Option<f64>>::deserialize(d)?;
    let n = values.len();
    let values: Vec<f64> = values.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect();
    values
        .try_into()
        .map_err(|_| serde::de::Error::invalid_length(n, &format!("{N} numbers").as_str()))
}

/// The deterministic figures of `episodes`, labelled `task`.
pub fn summarize(task: &str, episodes: &[&EpisodeRecord]) -> TaskSummary {
    let steps: Vec<_> = episodes.iter().flat_map(|e| &e.steps).collect();
    // Per episode, the share of its executed actions that match.
    let rates = |f: &dyn Fn(&StepRecord) -> usize| -> Vec<f64> {
        episodes
            .iter()
            .map(|e| {
                let n: usize = e.steps.iter().map(|s| s.executed).sum();
                let m: usize = e.steps.iter().map(f).sum();
                if n == 0 {
                    0.0
                } else {
                    100.0 * m as f64 / n as f64
                }
            })
            .collect()
    };
    let proxy = rates(&|s| s.match_expert);
    let fidelity = rates(&|s| s.match_full);
    let executed: usize = steps.iter().map(|s| s.executed).sum::<usize>().max(1);
    let per_step = |f: &dyn Fn(&StepRecord) -> f64| {
        mean(&steps.iter().map(|s| f(s)).collect::<Vec<_>>()).unwrap_or(0.0)
    };
    TaskSummary {
        task: task.to_owned(),
        episodes: episodes.len(),
        queries: steps.len(),
        success_proxy: mean(&proxy).unwrap_or(0.0),
        fidelity: mean(&fidelity).unwrap_or(0.0),
        success_proxy_ci: interval(&[&proxy]),
        fidelity_ci: interval(&[&fidelity]),
        episode_success_proxy: proxy,
        episode_fidelity: fidelity,
        l1_expert: steps.iter().map(|s| s.l1_expert).sum::<f64>() / executed as f64,
        l1_full: steps.iter().map(|s| s.l1_full).sum::<f64>() / executed as f64,
        effective_retention: per_step(&|s| s.effective_retention),
        gflops: per_step(&|s| s.flops as f64 / 1e9),
        gflops_convention: per_step(&|s| s.flops_convention / 1e9),
        gflops_paper: per_step(&|s| s.flops_paper / 1e9),
        mean_reuse: per_step(&|s| s.sets.p_reuse as f64),
        forced: steps.iter().map(|s| s.forced).sum(),
    }
}

/// Latency and routing cost over every query of `episodes` after the first [`WARMUP_QUERIES`].
pub fn timing(episodes: &[EpisodeRecord]) -> Timing {
    let steps: Vec<_> = episodes
        .iter()
        .flat_map(|e| &e.steps)
        .skip(WARMUP_QUERIES)
        .collect();
    let e2e: Vec<f64> = steps
        .iter()
        .map(|s| s.model_ms + s.routing_ms.total)
        .collect();
    let model: Vec<f64> = steps.iter().map(|s| s.model_ms).collect();
    let capture: Option<Vec<f64>> = steps
        .iter()
        .map(|s| s.capture_free_ms.map(|free| s.model_ms - free))
        .collect();
    let host: Vec<f64> = steps.iter().map(|s| s.capture_ms).collect();
    let three = |v: &[f64]| -> [f64; 3] {
        [
            mean(v).unwrap_or(f64::NAN),
            quantile(v, 0.5).unwrap_or(f64::NAN),
            quantile(v, 0.95).unwrap_or(f64::NAN),
        ]
    };
    let mut routing = [0.0; 6];
    for (i, r) in routing.iter_mut().enumerate() {
        *r = mean(
            &steps
                .iter()
                .map(|s| s.routing_ms.in_order()[i])
                .collect::<Vec<_>>(),
        )
        .unwrap_or(f64::NAN);
    }
    let latency = three(&e2e);
    let paired: Option<Vec<f64>> = steps.iter().map(|s| s.vanilla_ms).collect();
    Timing {
        measured: steps.len(),
        latency_ms: latency,
        model_ms: three(&model),
        capture_ms: capture.as_ref().and_then(|c| mean(c)).unwrap_or(f64::NAN),
        capture_ci_ms: capture.map_or([f64::NAN; 2], |c| interval(&[&c])),
        capture_host_ms: mean(&host).unwrap_or(f64::NAN),
        control_hz: 1e3 / latency[0],
        vanilla_ms: paired.and_then(|v| mean(&v)).unwrap_or(f64::NAN),
        routing_ms: routing,
    }
}

/// Per layer, the mean over every query of `episodes` of `count(step, layer)` as a fraction of
/// the visual tokens: with [`StepRecord::reused_per_layer`] (or the dropped counts) the schedule
/// a method actually ran.
pub fn per_layer_share(
    episodes: &[EpisodeRecord],
    visual_tokens: usize,
    count: fn(&StepRecord) -> &[usize],
) -> Vec<f64> {
    let steps: Vec<&StepRecord> = episodes.iter().flat_map(|e| &e.steps).collect();
    let layers = steps.first().map_or(0, |s| count(s).len());
    let denom = (steps.len() * visual_tokens).max(1) as f64;
    (0..layers)
        .map(|l| {
            let sum: usize = steps
                .iter()
                .map(|s| count(s).get(l).copied().unwrap_or(0))
                .sum();
            sum as f64 / denom
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::record::{RoutingMs, SetSizes};

    fn step(executed: usize, match_expert: usize, reused: Vec<usize>) -> StepRecord {
        StepRecord {
            t: 0,
            model_ms: 1.0,
            capture_ms: 0.0,
            capture_free_ms: None,
            vanilla_ms: Some(2.0),
            routing_ms: RoutingMs::default(),
            flops: 2_000_000_000,
            flops_convention: 1e9,
            flops_paper: 1e9,
            effective_retention: 0.5,
            sets: SetSizes {
                p_static: 4,
                p_task: 1,
                p_reuse: 3,
            },
            reuse_layers: vec![],
            chosen_layers: vec![],
            dropped_per_layer: vec![0; reused.len()],
            reused_per_layer: reused,
            skipped_layers: vec![],
            action_reused: false,
            forced: 0,
            executed,
            match_expert,
            match_full: executed,
            l1_expert: 0.0,
            l1_full: 0.0,
            actions: Vec::new(),
        }
    }

    fn episode(steps: Vec<StepRecord>) -> EpisodeRecord {
        EpisodeRecord {
            dir: "ep".into(),
            task: "t".into(),
            steps,
        }
    }

    fn check(episodes: &[EpisodeRecord], success: f64, reuse: &[f64]) {
        let refs: Vec<&EpisodeRecord> = episodes.iter().collect();
        let s = summarize("t", &refs);
        assert_eq!(s.success_proxy, success, "success proxy");
        let share = per_layer_share(episodes, 4, |s| &s.reused_per_layer);
        assert_eq!(share, reuse, "reuse per layer");
        let none = per_layer_share(episodes, 4, |s| &s.dropped_per_layer);
        assert!(none.iter().all(|&x| x == 0.0), "{none:?}");
    }

    #[test]
    fn figures_by_hand() {
        // Episode 1: 2 of 4 executed actions match (50 %); episode 2: 1 of 1 (100 %); every
        // episode weighs the same: 75 %. Reuse over 4 tokens: layer 0 (0 + 2 + 4)/(3·4) = 0.5,
        // layer 1 (4 + 4 + 4)/12 = 1.
        let eps = [
            episode(vec![step(2, 1, vec![0, 4]), step(2, 1, vec![2, 4])]),
            episode(vec![step(1, 1, vec![4, 4])]),
        ];
        check(&eps, 75.0, &[0.5, 1.0]);
        check(&[episode(vec![])], 0.0, &[]);
    }

    #[test]
    fn timing_without_measured_queries_round_trips_as_nan() {
        let t = timing(&[episode(vec![step(1, 1, vec![])])]);
        assert_eq!(t.measured, 0);
        let text = serde_json::to_string(&t).unwrap_or_default();
        assert!(text.contains("null"), "{text}");
        let back: Timing = serde_json::from_str(&text).expect("reads back");
        assert!(back.latency_ms[0].is_nan() && back.control_hz.is_nan());
        let bad = text.replace("\"model_ms\":[null,null,null]", "\"model_ms\":[1.0]");
        assert!(serde_json::from_str::<Timing>(&bad).is_err(), "{bad}");
    }

    /// The paired Vanilla latency is the mean over the measured queries; one query without it
    /// leaves it unmeasured rather than averaged over fewer queries.
    #[test]
    fn paired_vanilla_latency_by_hand() {
        let mut steps: Vec<StepRecord> = (0..WARMUP_QUERIES + 2)
            .map(|_| step(1, 1, vec![]))
            .collect();
        steps[WARMUP_QUERIES].vanilla_ms = Some(3.0);
        steps[WARMUP_QUERIES + 1].vanilla_ms = Some(5.0);
        let t = timing(&[episode(steps.clone())]);
        assert_eq!((t.vanilla_ms, t.latency_ms[0]), (4.0, 1.0));
        steps[WARMUP_QUERIES].vanilla_ms = None;
        assert!(timing(&[episode(steps)]).vanilla_ms.is_nan());
    }

    /// The capture is the method's model latency less the capture-free twin's, query by query,
    /// averaged; the host's own timers are kept beside it. A query without a twin leaves it
    /// unmeasured.
    #[test]
    fn capture_cost_by_hand() {
        let mut steps: Vec<StepRecord> = (0..WARMUP_QUERIES + 2)
            .map(|_| step(1, 1, vec![]))
            .collect();
        // The warm-up's queries are not counted, whatever they hold.
        steps[0].capture_free_ms = Some(100.0);
        (
            steps[WARMUP_QUERIES].model_ms,
            steps[WARMUP_QUERIES + 1].model_ms,
        ) = (5.0, 4.0);
        steps[WARMUP_QUERIES].capture_free_ms = Some(4.5);
        steps[WARMUP_QUERIES + 1].capture_free_ms = Some(4.25);
        (
            steps[WARMUP_QUERIES].capture_ms,
            steps[WARMUP_QUERIES + 1].capture_ms,
        ) = (0.25, 0.0);
        let t = timing(&[episode(steps.clone())]);
        // (0.5 − 0.25) / 2: a twin that ran slower counts against the mean.
        assert_eq!((t.capture_ms, t.capture_host_ms), (0.125, 0.125));
        // Resampling the two differences, 0.5 and −0.25: every replicate mean is one of
        // −0.25, 0.125, 0.5, and both ends are reached.
        assert_eq!(t.capture_ci_ms, [-0.25, 0.5]);
        steps[WARMUP_QUERIES + 1].capture_free_ms = None;
        let t = timing(&[episode(steps)]);
        assert!(t.capture_ms.is_nan() && t.capture_host_ms == 0.125);
        assert!(t.capture_ci_ms.iter().all(|v| v.is_nan()));
    }
}
