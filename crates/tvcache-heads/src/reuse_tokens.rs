use tvcache_types::TokenSet;

use crate::HeadsError;

/// `P_reuse = P_static \ P_task`  (paper §III-C), in `P_static`'s order.
///
/// `static_ordered` is `P_static` in reuse priority (similarity descending, as the similarity
/// step ranks it): the most static tokens are the safest to reuse at the shallowest layers, so
/// the order is kept rather than sorted. Every index must lie in `task`'s universe and appear once.
pub fn reuse_tokens(static_ordered: &[usize], task: &TokenSet) -> Result<Vec<usize>, HeadsError> {
    let universe = task.universe();
    let mut seen = vec![false; universe];
    let mut reuse = Vec::with_capacity(static_ordered.len());
    for &index in static_ordered {
        match seen.get_mut(index) {
            None => return Err(HeadsError::TokenIndex { index, universe }),
            Some(true) => return Err(HeadsError::DuplicateToken { index }),
            Some(flag) => *flag = true,
        }
        if !task.contains(index) {
            reuse.push(index);
        }
    }
    Ok(reuse)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn check(
        static_ordered: &[usize],
        task: &[usize],
        universe: usize,
        expected: Result<Vec<usize>, HeadsError>,
    ) {
        let task = TokenSet::from_indices(universe, task.iter().copied()).expect("in range");
        assert_eq!(
            reuse_tokens(static_ordered, &task),
            expected,
            "{static_ordered:?} \\ {task:?}"
        );
    }

    #[test]
    fn static_order_is_kept() {
        // P_static by similarity: 4, 0, 3, 1; P_task = {1, 2}: 1 is removed, 2 was never static.
        check(&[4, 0, 3, 1], &[1, 2], 5, Ok(vec![4, 0, 3]));
        check(&[4, 0, 3, 1], &[], 5, Ok(vec![4, 0, 3, 1]));
        check(&[4, 0, 3, 1], &[0, 1, 3, 4], 5, Ok(vec![]));
        check(&[], &[1], 5, Ok(vec![]));
    }

    #[test]
    fn errors_are_typed() {
        check(
            &[0, 7],
            &[1],
            5,
            Err(HeadsError::TokenIndex {
                index: 7,
                universe: 5,
            }),
        );
        check(
            &[3, 0, 3],
            &[1],
            5,
            Err(HeadsError::DuplicateToken { index: 3 }),
        );
    }

    proptest! {
        #[test]
        fn reuse_is_static_minus_task(
            (universe, order, task) in (1usize..200).prop_flat_map(|n| (
                Just(n),
                Just((0..n).collect::<Vec<_>>()).prop_shuffle(),
                proptest::collection::vec(0..n, 0..n),
            )),
            take in 0usize..200,
        ) {
            let static_ordered = &order[..take.min(universe)];
            let task = TokenSet::from_indices(universe, task).expect("in range");
            let reuse = reuse_tokens(static_ordered, &task).expect("valid input");
            prop_assert!(reuse.iter().all(|&j| !task.contains(j)), "P_reuse ∩ P_task = ∅");
            // A subsequence of P_static: same members in the same relative order.
            let mut rest = static_ordered.iter();
            prop_assert!(reuse.iter().all(|j| rest.any(|s| s == j)), "P_reuse ⊆ P_static, in order");
            let kept = static_ordered.iter().filter(|&&j| !task.contains(j)).count();
            prop_assert_eq!(reuse.len(), kept);
        }
    }
}
