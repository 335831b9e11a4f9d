use tvcache_types::Plan;

use crate::LayersError;
use crate::priority::check_priority;

/// Default depth-aware retention proportions `γ = [0.5, 0.65, 0.8, 1.0]`, one per reuse layer
/// from shallow to deep (paper §V-A, fixed for all models and benchmarks).
pub const DEFAULT_GAMMAS: [f64; 4] = [0.5, 0.65, 0.8, 1.0];

/// Guard added before flooring `γ·|P_reuse|`, so that a product such as `0.7 · 10`, which binary
/// floating point may land just below 7, still counts 7 tokens (our choice; far below one token).
const FLOOR_GUARD: f64 = 1e-9;

/// TVCache's depth-aware caching proportions (paper §III-D): at the `i`-th reuse layer (ascending)
/// the first `⌊γ_i·|P_reuse|⌋` tokens of `P_reuse` are reused. The schedule is non-decreasing,
/// every `γ_i ∈ (0, 1]`, and the terminal reuse layer retains everything (`γ_K = 1`).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthSchedule {
    gammas: Vec<f64>,
}

impl DepthSchedule {
    /// Checks the proportions: not empty, each in `(0, 1]`, non-decreasing, last exactly `1.0`.
    pub fn new(gammas: Vec<f64>) -> Result<Self, LayersError> {
        let Some(&last) = gammas.last() else {
            return Err(LayersError::NoGammas);
        };
        if let Some((index, &value)) = gammas
            .iter()
            .enumerate()
            .find(|(_, g)| !(**g > 0.0 && **g <= 1.0))
        {
            return Err(LayersError::GammaRange { index, value });
        }
        if let Some(index) = (1..gammas.len()).find(|&i| gammas[i] < gammas[i - 1]) {
            return Err(LayersError::GammaOrder {
                index,
                previous: gammas[index - 1],
                value: gammas[index],
            });
        }
        if last != 1.0 {
            return Err(LayersError::GammaLast { value: last });
        }
        Ok(DepthSchedule { gammas })
    }

    /// The proportions `γ_1 ≤ … ≤ γ_K = 1`.
    pub fn gammas(&self) -> &[f64] {
        &self.gammas
    }

    /// The plan for one step: token `P_reuse[p]` is reused from the first reuse layer `l_i` with
    /// `p < ⌊γ_i·|P_reuse|⌋`; every other token, and every token before `l_1`, is computed.
    ///
    /// `reuse_layers` are the chosen layers in any order (one per proportion), `layers` the
    /// model depth `N_L`, `p_reuse` the reusable tokens most reusable first.
    pub fn plan(
        &self,
        reuse_layers: &[usize],
        layers: usize,
        visual_tokens: usize,
        p_reuse: &[usize],
    ) -> Result<Plan, LayersError> {
        if reuse_layers.len() != self.gammas.len() {
            return Err(LayersError::GammaCount {
                gammas: self.gammas.len(),
                layers: reuse_layers.len(),
            });
        }
        let mut sorted = reuse_layers.to_vec();
        sorted.sort_unstable();
        if let Some(&layer) = sorted.iter().find(|&&l| l >= layers) {
            return Err(LayersError::LayerIndex { layer, layers });
        }
        if let Some(pair) = sorted.windows(2).find(|w| w[0] == w[1]) {
            return Err(LayersError::DuplicateLayer { layer: pair[0] });
        }
        check_priority(p_reuse, visual_tokens)?;

        let mut plan = Plan::compute_all(layers, visual_tokens);
        let mut start = 0;
        for (&layer, &gamma) in sorted.iter().zip(&self.gammas) {
            // Non-decreasing γ makes the counts non-decreasing: positions [start, end) join here.
            let end = reuse_count(gamma, p_reuse.len()).max(start);
            for &token in &p_reuse[start..end] {
                plan.set_reuse_from(token, layer)?;
            }
            start = end;
        }
        Ok(plan)
    }
}

impl Default for DepthSchedule {
    fn default() -> Self {
        DepthSchedule {
            gammas: DEFAULT_GAMMAS.to_vec(),
        }
    }
}

/// `|P_reuse^(l_i)| = ⌊γ_i · |P_reuse|⌋`: how many of the reusable tokens a reuse layer with
/// proportion `γ_i` reuses (paper §III-D, "depth-aware caching proportions"). Never more than
/// `|P_reuse|`.
pub fn reuse_count(gamma: f64, candidates: usize) -> usize {
    let count = (gamma * candidates as f64 + FLOOR_GUARD).floor();
    if count > 0.0 {
        (count as usize).min(candidates)
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tvcache_types::Fate;

    /// The number of reused tokens at every layer of the plan.
    fn check(
        schedule: &DepthSchedule,
        reuse_layers: &[usize],
        layers: usize,
        p_reuse: &[usize],
        expected: &[usize],
    ) {
        let plan = schedule
            .plan(reuse_layers, layers, 12, p_reuse)
            .expect("valid");
        let reused: Vec<usize> = (0..layers)
            .map(|l| plan.counts(l)[Fate::Reuse as usize])
            .collect();
        assert_eq!(
            reused,
            expected,
            "layers {reuse_layers:?}, γ {:?}",
            schedule.gammas()
        );
    }

    #[test]
    fn counts_by_hand() {
        // ⌊0.5·10⌋ = 5, ⌊0.65·10⌋ = ⌊6.5⌋ = 6, ⌊0.8·10⌋ = 8, ⌊1.0·10⌋ = 10.
        let counts: Vec<usize> = DEFAULT_GAMMAS.iter().map(|&g| reuse_count(g, 10)).collect();
        assert_eq!(counts, [5, 6, 8, 10]);
        assert_eq!(reuse_count(0.7, 10), 7, "0.7·10 is 6.999… in binary");
        assert_eq!(reuse_count(0.5, 3), 1);
        assert_eq!(reuse_count(1.0, 0), 0);
        assert_eq!(reuse_count(0.01, 50), 0);
    }

    #[test]
    fn plan_by_hand() {
        // |P_reuse| = 10 over 12 tokens, reuse layers {1, 3, 5, 7} of 8: nothing reused at
        // layer 0, then 5, 6, 8 and 10 tokens from layers 1, 3, 5 and 7 on.
        let p: Vec<usize> = vec![11, 0, 9, 2, 7, 4, 5, 6, 3, 8];
        let schedule = DepthSchedule::default();
        check(&schedule, &[1, 3, 5, 7], 8, &p, &[0, 5, 5, 6, 6, 8, 8, 10]);
        // The layer order given does not matter.
        check(&schedule, &[7, 1, 5, 3], 8, &p, &[0, 5, 5, 6, 6, 8, 8, 10]);
        let plan = schedule.plan(&[1, 3, 5, 7], 8, 12, &p).expect("valid");
        let starts: Vec<Option<usize>> = (0..12).map(|j| plan.reuse_start(j)).collect();
        // Position k of P_reuse starts at 1 for k < 5 (tokens 11, 0, 9, 2, 7), at 3 for k = 5
        // (token 4), at 5 for k ∈ {6, 7} (tokens 5, 6) and at 7 for k ∈ {8, 9} (tokens 3, 8);
        // tokens 1 and 10 are not in P_reuse and are always computed.
        let (a, b, c, d) = (Some(1), Some(3), Some(5), Some(7));
        assert_eq!(starts, vec![a, None, a, d, b, c, c, a, d, a, None, a]);
        // Every reused token is in P_reuse.
        assert!(
            plan.tokens_with(7, Fate::Reuse)
                .iter()
                .all(|j| p.contains(&j))
        );
    }

    #[test]
    fn flat_schedule_reuses_all_at_once() {
        let schedule = DepthSchedule::new(vec![1.0, 1.0]).expect("valid");
        check(&schedule, &[2, 4], 6, &[3, 1, 2], &[0, 0, 3, 3, 3, 3]);
        check(&schedule, &[2, 4], 6, &[], &[0; 6]);
    }

    #[test]
    fn bad_schedules_are_typed_errors() {
        assert_eq!(DepthSchedule::new(vec![]), Err(LayersError::NoGammas));
        assert_eq!(
            DepthSchedule::new(vec![0.0, 1.0]),
            Err(LayersError::GammaRange {
                index: 0,
                value: 0.0
            })
        );
        assert_eq!(
            DepthSchedule::new(vec![0.5, 1.2]),
            Err(LayersError::GammaRange {
                index: 1,
                value: 1.2
            })
        );
        assert!(matches!(
            DepthSchedule::new(vec![f64::NAN, 1.0]),
            Err(LayersError::GammaRange { index: 0, .. })
        ));
        assert_eq!(
            DepthSchedule::new(vec![0.8, 0.5, 1.0]),
            Err(LayersError::GammaOrder {
                index: 1,
                previous: 0.8,
                value: 0.5
            })
        );
        assert_eq!(
            DepthSchedule::new(vec![0.5, 0.9]),
            Err(LayersError::GammaLast { value: 0.9 })
        );
    }

    #[test]
    fn bad_plan_inputs_are_typed_errors() {
        let s = DepthSchedule::default();
        assert_eq!(
            s.plan(&[1, 3, 5], 8, 4, &[]),
            Err(LayersError::GammaCount {
                gammas: 4,
                layers: 3
            })
        );
        assert_eq!(
            s.plan(&[1, 3, 5, 8], 8, 4, &[]),
            Err(LayersError::LayerIndex {
                layer: 8,
                layers: 8
            })
        );
        assert_eq!(
            s.plan(&[1, 3, 3, 5], 8, 4, &[]),
            Err(LayersError::DuplicateLayer { layer: 3 })
        );
        assert_eq!(
            s.plan(&[1, 3, 5, 7], 8, 4, &[0, 4]),
            Err(LayersError::TokenIndex {
                position: 1,
                token: 4,
                visual_tokens: 4
            })
        );
        assert_eq!(
            s.plan(&[1, 3, 5, 7], 8, 4, &[2, 2]),
            Err(LayersError::DuplicateToken {
                position: 1,
                token: 2
            })
        );
    }

    proptest::proptest! {
        #[test]
        fn plans_are_nested_prefixes_of_p_reuse(
            steps in proptest::collection::vec(0.0f64..0.4, 1..5),
            first in 1usize..4,
            gap in 1usize..4,
            take in 0usize..40,
            seed in proptest::collection::vec(0usize..1000, 40),
        ) {
            // A valid γ: cumulative steps scaled so that the last one is exactly 1.
            let total: f64 = steps.iter().sum::<f64>() + 0.1;
            let mut acc = 0.1;
            let mut gammas: Vec<f64> = steps.iter().map(|s| { acc += s; acc / total }).collect();
            *gammas.last_mut().expect("non-empty") = 1.0;
            let schedule = DepthSchedule::new(gammas.clone()).expect("valid by construction");
            let reuse_layers: Vec<usize> = (0..gammas.len()).map(|i| first + i * gap).collect();
            let layers = reuse_layers[reuse_layers.len() - 1] + 2;
            // A permutation prefix of the 40 tokens as P_reuse.
            let mut order: Vec<usize> = (0..40).collect();
            order.sort_by_key(|&j| seed[j]);
            let p = &order[..take];
            let plan = schedule.plan(&reuse_layers, layers, 40, p).expect("valid");
            let mut previous = 0;
            for l in 0..layers {
                let reused = plan.tokens_with(l, Fate::Reuse);
                // Reused tokens at every layer are exactly a prefix of P_reuse, growing with depth.
                let mut prefix = p[..reused.len()].to_vec();
                prefix.sort_unstable();
                proptest::prop_assert_eq!(reused.as_slice(), &prefix[..]);
                proptest::prop_assert!(reused.len() >= previous);
                previous = reused.len();
                if l < first {
                    proptest::prop_assert_eq!(reused.len(), 0);
                }
            }
            proptest::prop_assert_eq!(previous, take, "the terminal layer reuses all of P_reuse");
        }
    }
}
