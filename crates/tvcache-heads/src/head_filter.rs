use tvcache_types::{Retention, TextVisionAttention, TokenSet};

use crate::{
    HeadBudget, HeadScore, HeadsError, ScoreWeights, TaskRule, score_heads, select_heads,
    select_task, token_relevance,
};

/// The runtime configuration of head filtering: score weights, head budget and task rule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadFilter {
    /// `α`, `β` of the head score.
    pub weights: ScoreWeights,
    /// How many heads form `M_l`.
    pub heads: HeadBudget,
    /// Which tokens form `P_task`.
    pub task: TaskRule,
}

/// Everything head filtering decided for one layer's attention block.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskSelection {
    /// Per-head intensity, entropy and score, by head index; empty under [`HeadBudget::All`],
    /// which needs no ranking.
    pub scores: Vec<HeadScore>,
    /// The head set `M_l`, best first (ascending under [`HeadBudget::All`]).
    pub heads: Vec<usize>,
    /// `V_j` for every visual token.
    pub relevance: Vec<f32>,
    /// The interaction-critical set `P_task`.
    pub task: TokenSet,
}

impl HeadFilter {
    /// TVCache's head filtering at retention `r`: `α = β = 0.5`, 14/32 of the heads, and the
    /// `⌈r·L_v⌉` most relevant tokens as `P_task` (see the defaults of each part).
    pub fn new(retention: Retention) -> Self {
        HeadFilter {
            weights: ScoreWeights::default(),
            heads: HeadBudget::default(),
            task: TaskRule::Keep(retention),
        }
    }

    /// VLA-Cache's task relevance: the plain mean over every head, no head scoring.
    pub fn all_heads(task: TaskRule) -> Self {
        HeadFilter {
            weights: ScoreWeights::default(),
            heads: HeadBudget::All,
            task,
        }
    }

    /// Scores the heads of `c`, selects `M_l`, computes `V_j` and selects `P_task` (§III-C).
    pub fn select(&self, c: &TextVisionAttention<'_>) -> Result<TaskSelection, HeadsError> {
        self.weights.validate()?;
        let (scores, heads) = match self.heads {
            HeadBudget::All => (Vec::new(), (0..c.heads()).collect()),
            budget => {
                let scores = score_heads(c, self.weights)?;
                let s: Vec<f32> = scores.iter().map(|h| h.score).collect();
                let heads = select_heads(&s, budget)?;
                (scores, heads)
            }
        };
        let relevance = token_relevance(c, &heads)?;
        let task = select_task(&relevance, self.task)?;
        Ok(TaskSelection {
            scores,
            heads,
            relevance,
            task,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::block::example;
    use crate::{mean_head_relevance, reuse_tokens};
    use ndarray::Array3;
    use proptest::prelude::*;

    fn check(filter: HeadFilter, heads: &[usize], relevance: &[f32], task: &[usize]) {
        let a = example();
        let c = TextVisionAttention::new(a.view()).expect("valid");
        let got = filter.select(&c).expect("valid configuration");
        assert_eq!(got.heads, heads, "M_l");
        for (j, (&g, &e)) in got.relevance.iter().zip(relevance).enumerate() {
            assert!((g - e).abs() < 1e-6, "V_{j} = {g}, expected {e}");
        }
        assert_eq!(got.task.as_slice(), task, "P_task");
    }

    #[test]
    fn worked_example_end_to_end() {
        // Scores (see head_score): S_0 = −0.170 < S_1 = −0.050, so head 1 ranks first. The default
        // budget keeps ⌈14/32 · 2⌉ = 1 head: M = {1}, V = [.9 0 0]. At r = 1/3, ⌈L_v/3⌉ = 1 token.
        let third = Retention::new(1.0 / 3.0).expect("ratio");
        check(HeadFilter::new(third), &[1], &[0.9, 0.0, 0.0], &[0]);
        // Both heads by score: M = [1, 0], V = [.8 .175 .175]; top-2 breaks the tie at .175 by index.
        let both = HeadFilter {
            heads: HeadBudget::Count(2),
            task: TaskRule::TopK(2),
            ..HeadFilter::new(third)
        };
        check(both, &[1, 0], &[0.8, 0.175, 0.175], &[0, 1]);
        // The all-head mean skips scoring and gives the same V.
        check(
            HeadFilter::all_heads(TaskRule::Threshold(0.1)),
            &[0, 1],
            &[0.8, 0.175, 0.175],
            &[0, 1, 2],
        );
    }

    #[test]
    fn configuration_errors_surface() {
        let a = example();
        let c = TextVisionAttention::new(a.view()).expect("valid");
        let bad_weight = HeadFilter {
            weights: ScoreWeights {
                alpha: f32::NAN,
                beta: 0.5,
            },
            ..HeadFilter::all_heads(TaskRule::TopK(1))
        };
        assert!(matches!(
            bad_weight.select(&c),
            Err(HeadsError::Weight { field: "alpha", .. })
        ));
        let too_many = HeadFilter {
            heads: HeadBudget::Count(3),
            ..HeadFilter::new(Retention::FULL)
        };
        assert_eq!(
            too_many.select(&c),
            Err(HeadsError::HeadCount { count: 3, heads: 2 })
        );
        let too_many_tokens = HeadFilter::all_heads(TaskRule::TopK(4));
        assert_eq!(
            too_many_tokens.select(&c),
            Err(HeadsError::TaskCount { k: 4, visual: 3 })
        );
        let empty = Array3::<f32>::zeros((2, 3, 0));
        let c = TextVisionAttention::new(empty.view()).expect("valid");
        for filter in [
            HeadFilter::new(Retention::FULL),
            HeadFilter::all_heads(TaskRule::TopK(0)),
        ] {
            assert_eq!(
                filter.select(&c),
                Err(HeadsError::Dimension {
                    field: "vision",
                    value: 0
                })
            );
        }
    }

    fn block() -> impl Strategy<Value = Array3<f32>> {
        (1usize..6, 1usize..5, 1usize..60).prop_flat_map(|(h, t, v)| {
            proptest::collection::vec(prop_oneof![Just(0.0f32), 0.0f32..1.0], h * t * v)
                .prop_map(move |values| Array3::from_shape_vec((h, t, v), values).expect("sized"))
        })
    }

    proptest! {
        #[test]
        fn selection_invariants(a in block(), r in 0.01f64..=1.0, seed in any::<u64>()) {
            let c = TextVisionAttention::new(a.view()).expect("valid");
            let retention = Retention::new(r).expect("ratio");
            let got = HeadFilter::new(retention).select(&c).expect("valid block");
            prop_assert!(got.scores.iter().all(|h| !h.score.is_nan()), "no NaN in scores");
            prop_assert_eq!(got.task.len(), retention.keep_count(c.vision()), "|P_task| = k");
            // A pseudo-random P_static in pseudo-random order.
            let n = c.vision();
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by_key(|&j| (j as u64 ^ seed).wrapping_mul(0x9e37_79b9_7f4a_7c15));
            let p_static = &order[..(seed as usize % (n + 1))];
            let reuse = reuse_tokens(p_static, &got.task).expect("valid static set");
            prop_assert!(reuse.iter().all(|&j| !got.task.contains(j)), "P_reuse ∩ P_task = ∅");
            prop_assert!(reuse.iter().all(|j| p_static.contains(j)), "P_reuse ⊆ P_static");
        }

        #[test]
        fn selecting_every_head_is_the_plain_mean(a in block()) {
            let c = TextVisionAttention::new(a.view()).expect("valid");
            // Through the scorer: every head, in score order rather than index order.
            let scored = HeadFilter { heads: HeadBudget::Count(c.heads()), ..HeadFilter::new(Retention::FULL) };
            let via_scores = scored.select(&c).expect("valid block").relevance;
            let mean = mean_head_relevance(&c).expect("valid block");
            for (s, m) in via_scores.iter().zip(&mean) {
                prop_assert!((s - m).abs() <= 1e-5 * m.abs().max(1.0), "{s} vs {m}");
            }
        }
    }
}
