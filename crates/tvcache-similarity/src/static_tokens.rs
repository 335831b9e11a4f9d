use tvcache_types::TokenSet;

use crate::SimilarityError;

/// The static candidate set `P_static` of eq. (1), in two views of the same tokens.
#[derive(Debug, Clone, PartialEq)]
pub struct StaticTokens {
    /// Members by similarity, highest first, ties by lower token index: the reuse priority (the
    /// most static tokens are the safest to reuse at the shallowest layers).
    pub ordered: Vec<usize>,
    /// The same members as a set over the `L_v` tokens.
    pub set: TokenSet,
    /// The similarity of every visual token that the members were chosen by, in token order
    /// (kept so reports and pictures can tell a changed patch from one over the budget).
    pub similarity: Vec<f32>,
}

/// `P_static = Top-k({p_j^t | Sim(p_j^t, p_j^{t−1}) ≥ τ})`  (paper §III-B, eq. 1).
///
/// `similarity` holds one value per visual token (as from
/// [`patch_similarity`](crate::patch_similarity)); tokens at or above `tau` are ranked by
/// similarity, highest first, ties by lower index, and the first `k` are kept (all of them when
/// fewer qualify). A NaN similarity never qualifies. `k` is normally the static budget
/// `⌊(1 − r)·L_v⌋` ([`tvcache_types::Retention::static_budget`]).
pub fn select_static(
    similarity: &[f32],
    tau: f32,
    k: usize,
) -> Result<StaticTokens, SimilarityError> {
    if !tau.is_finite() {
        return Err(SimilarityError::Threshold { value: tau });
    }
    let mut ordered: Vec<usize> = (0..similarity.len())
        .filter(|&j| similarity[j] >= tau)
        .collect();
    // Members are all ≥ τ (finite), so `total_cmp` orders them as plain numbers.
    let rank = |a: &usize, b: &usize| similarity[*b].total_cmp(&similarity[*a]).then(a.cmp(b));
    if k < ordered.len() {
        // Only the first k need sorting: partition around the k-th, then sort the head.
        ordered.select_nth_unstable_by(k, rank);
        ordered.truncate(k);
    }
    ordered.sort_unstable_by(rank);
    let set = TokenSet::from_indices(similarity.len(), ordered.iter().copied())?;
    Ok(StaticTokens {
        ordered,
        set,
        similarity: similarity.to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn check(similarity: &[f32], tau: f32, k: usize, expected: &[usize]) {
        let got = select_static(similarity, tau, k).expect("finite tau");
        assert_eq!(
            got.ordered, expected,
            "Top-{k} of {similarity:?} at τ = {tau}"
        );
        let mut sorted = expected.to_vec();
        sorted.sort_unstable();
        assert_eq!(got.set.as_slice(), sorted.as_slice());
        assert_eq!(got.set.universe(), similarity.len());
    }

    #[test]
    fn ordering_and_tie_break() {
        let sim = [0.997, 1.0, 0.9, 0.999, 1.0, 0.996, 0.9959];
        // Candidates ≥ 0.996: 1 and 4 (1.0, tie → lower index first), 3 (0.999), 0 (0.997),
        // 5 (0.996: the threshold is inclusive); 2 and 6 fall below.
        check(&sim, 0.996, 10, &[1, 4, 3, 0, 5]);
        check(&sim, 0.996, 4, &[1, 4, 3, 0]);
        check(&sim, 0.996, 1, &[1]);
        check(&sim, 0.996, 0, &[]);
        check(&sim, 0.9999, 10, &[1, 4]);
        check(&sim, 0.0, 3, &[1, 4, 3]);
        check(&[], 0.996, 5, &[]);
    }

    #[test]
    fn nan_never_qualifies() {
        check(&[f32::NAN, 1.0, f32::NAN], -1.0, 3, &[1]);
    }

    #[test]
    fn threshold_must_be_finite() {
        for tau in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let err = select_static(&[1.0], tau, 1).expect_err("non-finite tau");
            assert_eq!(
                err.to_string(),
                SimilarityError::Threshold { value: tau }.to_string()
            );
        }
    }

    proptest! {
        #[test]
        fn top_k_invariants(
            sim in proptest::collection::vec(prop_oneof![0.98f32..=1.0, Just(0.996f32), Just(1.0f32)], 0..300),
            tau in 0.98f32..1.0,
            k in 0usize..320,
        ) {
            let s = select_static(&sim, tau, k).expect("finite tau");
            let candidates = sim.iter().filter(|&&v| v >= tau).count();
            prop_assert_eq!(s.ordered.len(), k.min(candidates));
            prop_assert_eq!(s.set.len(), s.ordered.len(), "members are unique");
            prop_assert!(s.ordered.iter().all(|&j| sim[j] >= tau));
            for pair in s.ordered.windows(2) {
                let (a, b) = (pair[0], pair[1]);
                prop_assert!(sim[a] > sim[b] || (sim[a] == sim[b] && a < b), "order {a} before {b}");
            }
            // Top-k: no candidate left out outranks a member.
            if let Some(&last) = s.ordered.last() {
                for j in (0..sim.len()).filter(|&j| sim[j] >= tau && !s.set.contains(j)) {
                    prop_assert!(sim[j] < sim[last] || (sim[j] == sim[last] && j > last));
                }
            }
        }
    }
}
