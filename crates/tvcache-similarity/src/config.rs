use tvcache_types::{Frame, Retention, VisualGrid};

use crate::{SimilarityError, StaticTokens, patch_similarity, select_static};

/// The two parameters of eq. (1)'s similarity test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimilarityConfig {
    /// Threshold `τ`: a patch is a static candidate when `Sim ≥ τ`.
    pub tau: f32,
    /// The `ε` added to the norm product of the cosine.
    pub eps: f32,
}

impl Default for SimilarityConfig {
    fn default() -> Self {
        SimilarityConfig {
            // VLA-Cache's `find_static_patches(…, sim_threshold=0.996)`; the paper gives no value.
            tau: 0.996,
            // VLA-Cache's `calculate_patch_similarity`: `dot / (norm1 * norm2 + 1e-8)`.
            eps: 1e-8,
        }
    }
}

impl SimilarityConfig {
    /// `P_static` for one control step: [`patch_similarity`] of `prev` against `cur`, then
    /// [`select_static`] with the static budget `k = ⌊(1 − r)·L_v⌋` of `retention`.
    pub fn static_tokens(
        &self,
        prev: &[Frame<'_>],
        cur: &[Frame<'_>],
        grid: &VisualGrid,
        retention: Retention,
    ) -> Result<StaticTokens, SimilarityError> {
        if !self.tau.is_finite() {
            return Err(SimilarityError::Threshold { value: self.tau });
        }
        let similarity = patch_similarity(prev, cur, grid, self.eps)?;
        select_static(
            &similarity,
            self.tau,
            retention.static_budget(grid.num_tokens()),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(retention: f64, changed: &[usize], expected: &[usize]) {
        // 4×4 frames of 2×2 patches (4 tokens); the listed tokens get one pixel changed.
        let grid = VisualGrid::new(2, 2, 2, 1).expect("positive grid");
        let prev: Vec<u8> = (0..48).map(|i| 20 + i as u8).collect();
        let mut cur = prev.clone();
        for &j in changed {
            let (_, r, c) = grid.locate(j);
            cur[(r * 2 * 4 + c * 2) * 3] = 255;
        }
        let prev = [Frame::new(4, 4, &prev).expect("4·4·3 bytes")];
        let cur = [Frame::new(4, 4, &cur).expect("4·4·3 bytes")];
        let retention = Retention::new(retention).expect("valid ratio");
        let got = SimilarityConfig::default()
            .static_tokens(&prev, &cur, &grid, retention)
            .expect("valid input");
        assert_eq!(
            got.ordered, expected,
            "r = {retention:?}, changed {changed:?}"
        );
    }

    #[test]
    fn identical_frames_fill_the_budget() {
        // Every similarity is 1 (a tie), so the budget ⌊(1 − r)·4⌋ takes the lowest indices.
        check(0.25, &[], &[0, 1, 2]);
        check(0.5, &[], &[0, 1]);
        check(1.0, &[], &[]);
    }

    #[test]
    fn identical_openvla_frames_fill_the_budget() {
        // 224×224 frames, 256 tokens: r = 0.125 gives ⌊0.875·256⌋ = 224 static tokens.
        let grid = VisualGrid::default();
        let pixels: Vec<u8> = (0..224 * 224 * 3).map(|i| (i % 251) as u8 + 1).collect();
        let frames = [Frame::new(224, 224, &pixels).expect("224·224·3 bytes")];
        let retention = Retention::new(0.125).expect("valid ratio");
        let got = SimilarityConfig::default()
            .static_tokens(&frames, &frames, &grid, retention)
            .expect("valid input");
        assert_eq!(got.ordered, (0..224).collect::<Vec<_>>());
    }

    #[test]
    fn a_changed_patch_is_excluded() {
        check(0.25, &[1], &[0, 2, 3]);
        check(0.25, &[0, 3], &[1, 2]);
    }

    #[test]
    fn non_finite_tau_is_rejected_before_any_work() {
        let config = SimilarityConfig {
            tau: f32::NAN,
            ..SimilarityConfig::default()
        };
        let grid = VisualGrid::default();
        let err = config
            .static_tokens(&[], &[], &grid, Retention::FULL)
            .expect_err("NaN tau");
        assert!(matches!(err, SimilarityError::Threshold { .. }));
    }
}
