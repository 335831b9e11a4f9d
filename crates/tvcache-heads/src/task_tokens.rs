use tvcache_types::{Retention, TokenSet};

use crate::HeadsError;

/// Which visual tokens are interaction-critical, given their relevance `V_j`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TaskRule {
    /// The `⌈r·L_v⌉` most relevant tokens ([`Retention::keep_count`]): the default. The paper
    /// names a threshold `τ_task` without a value (§III-C); VLA-Cache's code keeps a top-`k`.
    Keep(Retention),
    /// The `k` most relevant tokens, `k ≤ L_v` (VLA-Cache's code: 100 per camera for OpenVLA-OFT).
    TopK(usize),
    /// Every token with `V_j > τ_task` (paper §III-C: "tokens exceeding the threshold").
    Threshold(f32),
}

/// `P_task`: the tokens whose relevance `V_j` passes `rule` (paper §III-C). Top-`k` rules rank by
/// relevance, highest first, ties by lower token index.
pub fn select_task(relevance: &[f32], rule: TaskRule) -> Result<TokenSet, HeadsError> {
    let n = relevance.len();
    if let Some((index, &value)) = relevance.iter().enumerate().find(|(_, v)| v.is_nan()) {
        return Err(HeadsError::Relevance { index, value });
    }
    let members = match rule {
        TaskRule::Keep(retention) => top_k(relevance, retention.keep_count(n)),
        TaskRule::TopK(k) if k <= n => top_k(relevance, k),
        TaskRule::TopK(k) => return Err(HeadsError::TaskCount { k, visual: n }),
        TaskRule::Threshold(tau) if tau.is_finite() => {
            (0..n).filter(|&j| relevance[j] > tau).collect()
        }
        TaskRule::Threshold(value) => return Err(HeadsError::TaskThreshold { value }),
    };
    Ok(TokenSet::from_indices(n, members)?)
}

/// The `k ≤ n` indices of the largest values (no NaN), ties by lower index, in no set order.
fn top_k(values: &[f32], k: usize) -> Vec<usize> {
    let mut indices: Vec<usize> = (0..values.len()).collect();
    if k < indices.len() {
        indices.select_nth_unstable_by(k, |&a, &b| values[b].total_cmp(&values[a]).then(a.cmp(&b)));
        indices.truncate(k);
    }
    indices
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn check(relevance: &[f32], rule: TaskRule, expected: &[usize]) {
        let got = select_task(relevance, rule).expect("valid rule");
        assert_eq!(got.as_slice(), expected, "{rule:?} of {relevance:?}");
        assert_eq!(got.universe(), relevance.len());
    }

    #[test]
    fn top_k_and_threshold() {
        let v = [0.1, 0.5, 0.5, 0.2, 0.9];
        check(&v, TaskRule::TopK(1), &[4]);
        // 1 and 2 tie at 0.5: the lower index wins the last place.
        check(&v, TaskRule::TopK(2), &[1, 4]);
        check(&v, TaskRule::TopK(3), &[1, 2, 4]);
        check(&v, TaskRule::TopK(0), &[]);
        check(&v, TaskRule::TopK(5), &[0, 1, 2, 3, 4]);
        // ⌈0.5·5⌉ = 3 tokens; ⌈0.125·5⌉ = 1.
        check(
            &v,
            TaskRule::Keep(Retention::new(0.5).expect("ratio")),
            &[1, 2, 4],
        );
        check(
            &v,
            TaskRule::Keep(Retention::new(0.125).expect("ratio")),
            &[4],
        );
        // Strictly above: 0.2 itself is not "exceeding" 0.2.
        check(&v, TaskRule::Threshold(0.2), &[1, 2, 4]);
        check(&v, TaskRule::Threshold(0.19), &[1, 2, 3, 4]);
        check(&v, TaskRule::Threshold(1.0), &[]);
        // All ties (all-zero attention): the lowest indices.
        check(&[0.0; 6], TaskRule::TopK(2), &[0, 1]);
        check(&[], TaskRule::Keep(Retention::FULL), &[]);
    }

    #[test]
    fn errors_are_typed() {
        let v = [0.1, 0.5];
        assert_eq!(
            select_task(&v, TaskRule::TopK(3)),
            Err(HeadsError::TaskCount { k: 3, visual: 2 })
        );
        assert!(matches!(
            select_task(&v, TaskRule::Threshold(f32::NAN)),
            Err(HeadsError::TaskThreshold { .. })
        ));
        assert_eq!(
            select_task(&v, TaskRule::Threshold(f32::INFINITY)),
            Err(HeadsError::TaskThreshold {
                value: f32::INFINITY
            })
        );
        assert!(matches!(
            select_task(&[0.1, f32::NAN], TaskRule::TopK(1)),
            Err(HeadsError::Relevance { index: 1, .. })
        ));
    }

    proptest! {
        #[test]
        fn top_k_is_exact(
            v in proptest::collection::vec(prop_oneof![Just(0.0f32), Just(0.5f32), 0.0f32..1.0], 0..300),
            k in 0usize..300,
        ) {
            let k = k.min(v.len());
            let p = select_task(&v, TaskRule::TopK(k)).expect("k ≤ L_v");
            prop_assert_eq!(p.len(), k);
            // Every member outranks every non-member.
            for j in p.iter() {
                for o in (0..v.len()).filter(|&o| !p.contains(o)) {
                    prop_assert!(v[j] > v[o] || (v[j] == v[o] && j < o), "{j} kept over {o}");
                }
            }
        }
    }
}
