use crate::TypesError;

/// A token-retention ratio `r ∈ (0, 1]`: the fraction of visual tokens a method may compute.
///
/// The paper evaluates `r ∈ {0.5, 0.25, 0.125}` (Table I); `r = 1` is full-token inference.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd)]
pub struct Retention(f64);

impl Retention {
    /// Full-token inference (`r = 1`).
    pub const FULL: Retention = Retention(1.0);

    /// Validates `r ∈ (0, 1]`.
    pub fn new(value: f64) -> Result<Self, TypesError> {
        if value.is_finite() && value > 0.0 && value <= 1.0 {
            Ok(Retention(value))
        } else {
            Err(TypesError::Retention { value })
        }
    }

    /// The ratio as a number.
    pub fn get(self) -> f64 {
        self.0
    }

    /// Tokens a pruning method keeps, and the size of VLA-Cache's task-relevant set:
    /// `⌈r·L_v⌉`, at least one.
    pub fn keep_count(self, visual_tokens: usize) -> usize {
        let keep = ceil_product(self.0, visual_tokens);
        keep.clamp(usize::from(visual_tokens > 0), visual_tokens)
    }

    /// The static budget of eq. (1): `k = ⌊(1 − r)·L_v⌋` tokens may be reused at most.
    pub fn static_budget(self, visual_tokens: usize) -> usize {
        floor_product(1.0 - self.0, visual_tokens).min(visual_tokens)
    }
}

/// `⌊x·n⌋` computed so that products meant to be whole (0.125·256) are not lost to rounding.
fn floor_product(x: f64, n: usize) -> usize {
    let p = x * n as f64;
    // A relative slack of 1e-9 absorbs binary-fraction error (e.g. (1 − 0.875)·256).
    (p + p.abs() * 1e-9 + 1e-12).floor().max(0.0) as usize
}

/// `⌈x·n⌉` with the same protection against rounding.
fn ceil_product(x: f64, n: usize) -> usize {
    let p = x * n as f64;
    (p - p.abs() * 1e-9 - 1e-12).ceil().max(0.0) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(r: f64, visual: usize, keep: usize, budget: usize) {
        let r = Retention::new(r).expect("valid ratio");
        assert_eq!(r.keep_count(visual), keep, "keep_count({visual})");
        assert_eq!(r.static_budget(visual), budget, "static_budget({visual})");
    }

    #[test]
    fn budgets_by_hand() {
        check(1.0, 256, 256, 0);
        check(0.5, 256, 128, 128);
        check(0.25, 256, 64, 192);
        check(0.125, 256, 32, 224);
        check(0.125, 512, 64, 448);
        // 0.3·10 = 3 exactly; 0.7·10 = 7 exactly, though neither is exact in binary.
        check(0.3, 10, 3, 7);
        check(0.33, 10, 4, 6);
        check(0.01, 10, 1, 9);
    }

    #[test]
    fn rejects_outside_unit_interval() {
        for bad in [0.0, -0.1, 1.0000001, f64::NAN, f64::INFINITY] {
            assert!(Retention::new(bad).is_err(), "{bad} accepted");
        }
    }

    proptest::proptest! {
        #[test]
        fn budget_and_keep_cover_the_grid(r in 0.001f64..=1.0, n in 1usize..2048) {
            let r = Retention::new(r).unwrap();
            let keep = r.keep_count(n);
            let budget = r.static_budget(n);
            proptest::prop_assert!(keep >= 1 && keep <= n);
            proptest::prop_assert!(budget + keep <= n + 1);
            proptest::prop_assert!(budget < n);
        }
    }
}
