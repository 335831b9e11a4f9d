use crate::HeadsError;

/// How many heads form the head set `M_l`.
///
/// The paper selects "heads with higher scores" without saying how many (§III-C).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HeadBudget {
    /// Every head: `M_l` is all of them, and `V_j` is the plain head mean (VLA-Cache).
    All,
    /// Exactly this many heads, `1 ≤ count ≤ N_H`.
    Count(usize),
    /// `⌈f·N_H⌉` heads (at least one) for a fraction `f ∈ (0, 1]`.
    Fraction(f64),
}

impl Default for HeadBudget {
    /// 14 of every 32 heads: the paper is silent, and 14 of LLaMA's 32 is the count attributed
    /// to SparseVLM's public code (see `docs/method.md` for how far that was checked). A fraction,
    /// rounded up, carries over to models with other head counts.
    fn default() -> Self {
        HeadBudget::Fraction(14.0 / 32.0)
    }
}

impl HeadBudget {
    /// The size `|M_l|` this budget gives for `heads` heads.
    pub fn resolve(self, heads: usize) -> Result<usize, HeadsError> {
        if heads == 0 {
            return Err(HeadsError::Dimension {
                field: "heads",
                value: 0,
            });
        }
        match self {
            HeadBudget::All => Ok(heads),
            HeadBudget::Count(count) if (1..=heads).contains(&count) => Ok(count),
            HeadBudget::Count(count) => Err(HeadsError::HeadCount { count, heads }),
            HeadBudget::Fraction(f) if f.is_finite() && f > 0.0 && f <= 1.0 => {
                let p = f * heads as f64;
                // A relative slack keeps whole products whole: 0.3·10 is 3.0000000000000004.
                let count = (p - p * 1e-12).ceil() as usize;
                Ok(count.clamp(1, heads))
            }
            HeadBudget::Fraction(value) => Err(HeadsError::HeadFraction { value }),
        }
    }
}

/// The head set `M_l`: the `budget.resolve(N_H)` heads with the highest score `S_head`, best first,
/// ties by lower head index (paper §III-C).
///
/// `scores` holds one score per head (the `score` field of [`score_heads`](crate::score_heads)).
pub fn select_heads(scores: &[f32], budget: HeadBudget) -> Result<Vec<usize>, HeadsError> {
    let count = budget.resolve(scores.len())?;
    if let Some((head, &value)) = scores.iter().enumerate().find(|(_, v)| v.is_nan()) {
        return Err(HeadsError::Score { head, value });
    }
    let mut heads: Vec<usize> = (0..scores.len()).collect();
    heads.sort_unstable_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    heads.truncate(count);
    Ok(heads)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(scores: &[f32], budget: HeadBudget, expected: Result<Vec<usize>, HeadsError>) {
        assert_eq!(
            select_heads(scores, budget),
            expected,
            "{budget:?} of {scores:?}"
        );
    }

    #[test]
    fn best_first_ties_by_lower_index() {
        let scores = [0.1, 0.3, 0.3, -0.2, 0.3];
        check(&scores, HeadBudget::Count(1), Ok(vec![1]));
        check(&scores, HeadBudget::Count(2), Ok(vec![1, 2]));
        check(&scores, HeadBudget::Count(4), Ok(vec![1, 2, 4, 0]));
        check(&scores, HeadBudget::All, Ok(vec![1, 2, 4, 0, 3]));
        // ⌈0.5·5⌉ = 3; ⌈0.01·5⌉ = 1; the default 14/32 of 5 is ⌈2.1875⌉ = 3.
        check(&scores, HeadBudget::Fraction(0.5), Ok(vec![1, 2, 4]));
        check(&scores, HeadBudget::Fraction(0.01), Ok(vec![1]));
        check(&scores, HeadBudget::default(), Ok(vec![1, 2, 4]));
        // Infinite scores rank like any other number.
        check(
            &[-1.0, f32::INFINITY, f32::NEG_INFINITY],
            HeadBudget::Count(2),
            Ok(vec![1, 0]),
        );
    }

    #[test]
    fn budget_sizes() {
        let resolve = |b: HeadBudget, n: usize| b.resolve(n).expect("valid budget");
        // The default: 14 of 32 (OpenVLA's LLaMA-2), 4 of 8 (⌈3.5⌉), at least 1 of 1.
        assert_eq!(resolve(HeadBudget::default(), 32), 14);
        assert_eq!(resolve(HeadBudget::default(), 8), 4);
        assert_eq!(resolve(HeadBudget::default(), 1), 1);
        // 0.3·10 is 3.0000000000000004 in binary, still 3 heads.
        assert_eq!(resolve(HeadBudget::Fraction(0.3), 10), 3);
        assert_eq!(resolve(HeadBudget::Fraction(1.0), 7), 7);
        assert_eq!(resolve(HeadBudget::All, 7), 7);
    }

    #[test]
    fn errors_are_typed() {
        use HeadsError::*;
        check(
            &[0.0; 5],
            HeadBudget::Count(0),
            Err(HeadCount { count: 0, heads: 5 }),
        );
        check(
            &[0.0; 5],
            HeadBudget::Count(6),
            Err(HeadCount { count: 6, heads: 5 }),
        );
        check(
            &[0.0; 5],
            HeadBudget::Fraction(0.0),
            Err(HeadFraction { value: 0.0 }),
        );
        check(
            &[0.0; 5],
            HeadBudget::Fraction(1.5),
            Err(HeadFraction { value: 1.5 }),
        );
        check(
            &[0.0; 5],
            HeadBudget::Fraction(-0.1),
            Err(HeadFraction { value: -0.1 }),
        );
        assert!(matches!(
            select_heads(&[0.0], HeadBudget::Fraction(f64::NAN)),
            Err(HeadFraction { .. })
        ));
        check(
            &[],
            HeadBudget::All,
            Err(Dimension {
                field: "heads",
                value: 0,
            }),
        );
        assert!(matches!(
            select_heads(&[0.0, f32::NAN], HeadBudget::All),
            Err(Score { head: 1, .. })
        ));
    }
}
