//! Open-loop success proxies: how closely a policy's executed actions follow a reference.
//!
//! No paper defines an open-loop proxy — they all report closed-loop success in simulation — so
//! tvcache defines one (`docs/method.md`, "Success proxy and fidelity"). An executed action
//! *matches* a reference action when every continuous dimension is within `tolerance × range`
//! of it (the range is the spread of the expert's actions in that dimension over the task) and,
//! for the gripper dimension, the open/close sign agrees. Against the recorded expert this is
//! the **success proxy**; against the same model with every token computed it is the
//! **fidelity** (the damage caching alone does).

/// How actions are compared.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchRule {
    /// Fraction of each dimension's range an action may be off (default 0.1, our choice: a tenth
    /// of the range keeps a Meta-World arm within ≈ 1 cm per step of the expert's motion).
    pub tolerance: f64,
    /// The gripper dimension compared by sign, if any.
    pub gripper: Option<usize>,
}

/// `range_d = max_t a_{t,d} − min_t a_{t,d}` over `actions`, floored at `1e-6`.
pub fn action_ranges<'a>(actions: impl IntoIterator<Item = &'a [f32]>) -> Vec<f64> {
    let mut lo: Vec<f64> = Vec::new();
    let mut hi: Vec<f64> = Vec::new();
    for row in actions {
        if lo.is_empty() {
            lo = vec![f64::INFINITY; row.len()];
            hi = vec![f64::NEG_INFINITY; row.len()];
        }
        for (d, &v) in row.iter().enumerate().take(lo.len()) {
            lo[d] = lo[d].min(f64::from(v));
            hi[d] = hi[d].max(f64::from(v));
        }
    }
    lo.iter().zip(&hi).map(|(l, h)| (h - l).max(1e-6)).collect()
}

/// The ranges the rule divides by: a task's own spread, floored at 1 % of the dataset's spread
/// of the same dimension and at 1 % of the policy's action range there (`policy`, its stored
/// bounds `high − low`, when it has them), so a dimension the task barely moves (a gripper held
/// shut, a height held constant) does not turn a tiny absolute error into a huge relative one,
/// also when the dataset holds that one task only.
pub fn floored_ranges(task: &[f64], dataset: &[f64], policy: Option<&[f64]>) -> Vec<f64> {
    task.iter()
        .zip(dataset)
        .enumerate()
        .map(|(d, (&t, &all))| {
            let own = policy.and_then(|p| p.get(d)).copied().unwrap_or(0.0);
            t.max(0.01 * all).max(0.01 * own).max(1e-6)
        })
        .collect()
}

/// Whether `action` matches `reference`: `|a_d − r_d| ≤ tolerance · range_d` for every
/// continuous `d`, and `sign(a_g) = sign(r_g)` for the gripper `g` (zero counts as positive).
pub fn matches(action: &[f32], reference: &[f32], ranges: &[f64], rule: &MatchRule) -> bool {
    action
        .iter()
        .zip(reference)
        .zip(ranges)
        .enumerate()
        .all(|(d, ((&a, &r), &range))| {
            if Some(d) == rule.gripper {
                (a >= 0.0) == (r >= 0.0)
            } else {
                (f64::from(a) - f64::from(r)).abs() <= rule.tolerance * range
            }
        })
}

/// Mean absolute error of `action` against `reference` over the continuous dimensions (the
/// gripper is judged by sign only), each divided by its range.
pub fn normalized_l1(action: &[f32], reference: &[f32], ranges: &[f64], rule: &MatchRule) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for (d, ((&a, &r), &g)) in action.iter().zip(reference).zip(ranges).enumerate() {
        if Some(d) != rule.gripper {
            sum += (f64::from(a) - f64::from(r)).abs() / g;
            n += 1;
        }
    }
    if n == 0 { 0.0 } else { sum / n as f64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(action: &[f32], reference: &[f32], expected: bool) {
        let rule = MatchRule {
            tolerance: 0.1,
            gripper: Some(2),
        };
        let ranges = [2.0, 1.0, 2.0];
        assert_eq!(
            matches(action, reference, &ranges, &rule),
            expected,
            "{action:?} vs {reference:?}"
        );
    }

    #[test]
    fn match_rule_by_hand() {
        // Tolerances: 0.2 on dim 0, 0.1 on dim 1; dim 2 is the gripper, compared by sign.
        check(&[0.19, 0.09, 1.0], &[0.0, 0.0, 0.5], true);
        check(&[0.21, 0.0, 1.0], &[0.0, 0.0, 1.0], false);
        check(&[0.0, 0.11, 1.0], &[0.0, 0.0, 1.0], false);
        check(&[0.0, 0.0, -0.01], &[0.0, 0.0, 0.9], false);
        check(&[0.0, 0.0, 0.0], &[0.0, 0.0, 0.3], true);
    }

    #[test]
    fn ranges_and_errors_by_hand() {
        let rows: Vec<Vec<f32>> = vec![vec![0.0, 5.0], vec![2.0, 5.0], vec![1.0, 5.0]];
        let r = action_ranges(rows.iter().map(Vec::as_slice));
        assert_eq!(r, vec![2.0, 1e-6]);
        // The constant dimension is floored at 1 % of the dataset's spread of 4.
        let r = floored_ranges(&r, &[2.0, 4.0], None);
        assert_eq!(r, vec![2.0, 0.04]);
        // A dataset that holds the dimension constant too: the policy's range of 2 floors it.
        assert_eq!(
            floored_ranges(&[2.0, 1e-6], &[2.0, 1e-6], Some(&[2.0, 2.0])),
            vec![2.0, 0.02]
        );
        assert_eq!(
            floored_ranges(&[2.0, 1e-6], &[2.0, 1e-6], None),
            vec![2.0, 1e-6]
        );
        let rule = MatchRule {
            tolerance: 0.1,
            gripper: None,
        };
        // |1 − 0|/2 and |5.02 − 5|/0.04, averaged over two dimensions.
        let l1 = normalized_l1(&[1.0, 5.02], &[0.0, 5.0], &r, &rule);
        assert!((l1 - 0.5).abs() < 1e-6, "{l1}");
        // With dimension 1 as the gripper only dimension 0 counts.
        let gripper = MatchRule {
            tolerance: 0.1,
            gripper: Some(1),
        };
        assert_eq!(normalized_l1(&[1.0, -3.0], &[0.0, 5.0], &r, &gripper), 0.5);
    }
}
