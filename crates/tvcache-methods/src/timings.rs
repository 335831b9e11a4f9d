use std::time::{Duration, Instant};

/// Wall-clock cost of one routing step, split as the paper's runtime table splits it (§V,
/// "Runtime overhead"): the components sum to [`RoutingTimings::total`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RoutingTimings {
    /// Patch similarity and `P_static` (§III-B).
    pub patch_similarity: Duration,
    /// Head scores and the head set `M_l` (§III-C); zero for the all-head methods.
    pub head_filtering: Duration,
    /// Relevance `V_j`, `P_task` and `P_reuse` (§III-C).
    pub token_selection: Duration,
    /// Layer entropies and the choice of reuse layers (§III-D); for VLA-Cache's schedule also
    /// the plan, which its schedule writes in the same call.
    pub layer_selection: Duration,
    /// Everything else: input checks, building the plan (TVCache's schedule), statistics.
    pub bookkeeping: Duration,
    /// The whole routing call.
    pub total: Duration,
}

impl RoutingTimings {
    /// Component names and durations in table order, `total` last.
    pub fn components(&self) -> [(&'static str, Duration); 6] {
        [
            ("patch similarity", self.patch_similarity),
            ("head filtering", self.head_filtering),
            ("token selection", self.token_selection),
            ("reuse-layer selection", self.layer_selection),
            ("bookkeeping", self.bookkeeping),
            ("total", self.total),
        ]
    }
}

/// Splits one routing call into laps; what no lap claims is bookkeeping.
#[derive(Debug)]
pub(crate) struct Stopwatch {
    start: Instant,
    last: Instant,
    timings: RoutingTimings,
}

impl Stopwatch {
    /// Starts the clock of one routing call.
    pub(crate) fn start() -> Self {
        let now = Instant::now();
        Stopwatch {
            start: now,
            last: now,
            timings: RoutingTimings::default(),
        }
    }

    /// The time since the previous lap (or the start), charged to `component`.
    pub(crate) fn lap(&mut self, component: fn(&mut RoutingTimings) -> &mut Duration) {
        let now = Instant::now();
        *component(&mut self.timings) += now - self.last;
        self.last = now;
    }

    /// The time since the previous lap, charged to nothing (it ends up in bookkeeping).
    pub(crate) fn skip(&mut self) {
        self.last = Instant::now();
    }

    /// Stops the clock: `total` is the whole call, `bookkeeping` what no lap claimed.
    pub(crate) fn stop(mut self) -> RoutingTimings {
        let t = &mut self.timings;
        t.total = self.start.elapsed();
        let claimed = t.patch_similarity + t.head_filtering + t.token_selection + t.layer_selection;
        t.bookkeeping = t.total.saturating_sub(claimed);
        self.timings
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(timings: RoutingTimings, claimed: Duration) {
        let c = timings.components();
        let parts: Duration = c[..5].iter().map(|(_, d)| *d).sum();
        assert_eq!(parts, timings.total, "components sum to the total");
        assert_eq!(timings.total - timings.bookkeeping, claimed);
    }

    #[test]
    fn laps_and_bookkeeping_sum_to_the_total() {
        let mut clock = Stopwatch::start();
        clock.skip();
        clock.lap(|t| &mut t.patch_similarity);
        clock.lap(|t| &mut t.layer_selection);
        clock.lap(|t| &mut t.layer_selection);
        std::hint::black_box(0..1000).for_each(drop);
        let timings = clock.stop();
        check(timings, timings.patch_similarity + timings.layer_selection);
        assert_eq!(timings.head_filtering, Duration::ZERO);
        assert_eq!(timings.token_selection, Duration::ZERO);
    }

    #[test]
    fn names_in_table_order() {
        let names: Vec<&str> = RoutingTimings::default()
            .components()
            .iter()
            .map(|(n, _)| *n)
            .collect();
        assert_eq!(
            names,
            [
                "patch similarity",
                "head filtering",
                "token selection",
                "reuse-layer selection",
                "bookkeeping",
                "total"
            ]
        );
    }
}
