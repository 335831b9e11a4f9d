use tvcache_types::Plan;

use crate::{
    DepthSchedule, LayerChoice, LayersError, SelectionConfig, select_layers, stability_scores,
};

/// TVCache's whole layer-level routing (paper §III-D): layer entropies → stability scores →
/// `K` reuse layers under `d_min` → depth-aware plan.
#[derive(Debug, Clone, PartialEq)]
pub struct TvCacheSchedule {
    selection: SelectionConfig,
    depth: DepthSchedule,
}

/// What [`TvCacheSchedule::plan`] decided for one step.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerPlan {
    /// The fate of every visual token at every layer.
    pub plan: Plan,
    /// The reuse layers chosen, with the objective reached and whether the greedy stalled.
    pub choice: LayerChoice,
}

impl TvCacheSchedule {
    /// Pairs a selection with a schedule; they must agree on `K` (one `γ` per reuse layer).
    pub fn new(selection: SelectionConfig, depth: DepthSchedule) -> Result<Self, LayersError> {
        if depth.gammas().len() != selection.k() {
            return Err(LayersError::GammaCount {
                gammas: depth.gammas().len(),
                layers: selection.k(),
            });
        }
        Ok(TvCacheSchedule { selection, depth })
    }

    /// The layer-selection constraints.
    pub fn selection(&self) -> SelectionConfig {
        self.selection
    }

    /// The depth-aware proportions.
    pub fn depth(&self) -> &DepthSchedule {
        &self.depth
    }

    /// Plans one step from the entropy `E^(l)` of every layer (`N_L = entropies.len()`) and the
    /// reusable tokens `P_reuse`, most reusable first.
    pub fn plan(
        &self,
        entropies: &[f32],
        visual_tokens: usize,
        p_reuse: &[usize],
    ) -> Result<LayerPlan, LayersError> {
        let scores = stability_scores(entropies)?;
        let choice = select_layers(&scores, self.selection)?;
        let plan = self
            .depth
            .plan(choice.layers(), entropies.len(), visual_tokens, p_reuse)?;
        Ok(LayerPlan { plan, choice })
    }
}

impl Default for TvCacheSchedule {
    /// `K = 4`, `d_min = 2`, `γ = [0.5, 0.65, 0.8, 1.0]` (paper §V-A).
    fn default() -> Self {
        TvCacheSchedule {
            selection: SelectionConfig::default(),
            depth: DepthSchedule::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tvcache_types::Fate;

    fn check(entropies: &[f32], p_reuse: &[usize], layers: &[usize], reused_per_layer: &[usize]) {
        let out = TvCacheSchedule::default()
            .plan(entropies, 16, p_reuse)
            .expect("valid");
        assert_eq!(out.choice.layers(), layers, "entropies {entropies:?}");
        let reused: Vec<usize> = (0..entropies.len())
            .map(|l| out.plan.counts(l)[Fate::Reuse as usize])
            .collect();
        assert_eq!(reused, reused_per_layer);
    }

    #[test]
    fn end_to_end_by_hand() {
        // E = [3, 1, 2, 0.5, 2.5, 1.5, 3, 2]: min 0.5, max 3, so
        // R = [0, 0.8, 0.4, 1, 0.2, 0.6, 0, 0.4].
        // Greedy: 3 (1.0); 1 (0.8, 2 away); 5 (0.6); 2 (0.4) is 1 from 1 and 3, skipped; 7 (0.4).
        // |P_reuse| = 10 → 5, 6, 8, 10 tokens from layers 1, 3, 5, 7.
        let e = [3.0, 1.0, 2.0, 0.5, 2.5, 1.5, 3.0, 2.0];
        let p: Vec<usize> = (3..13).collect();
        check(&e, &p, &[1, 3, 5, 7], &[0, 5, 5, 6, 6, 8, 8, 10]);
        let out = TvCacheSchedule::default().plan(&e, 16, &p).expect("valid");
        assert!((out.choice.objective() - 2.8).abs() < 1e-5);
        assert!(!out.choice.greedy_stalled());
    }

    #[test]
    fn equal_entropies_choose_the_shallowest_spread() {
        // All R = 1: ties go to lower layers, 2 apart.
        check(
            &[1.0; 8],
            &[0, 1, 2, 3],
            &[0, 2, 4, 6],
            &[2, 2, 2, 2, 3, 3, 4, 4],
        );
    }

    #[test]
    fn mismatched_parts_are_typed_errors() {
        let three = SelectionConfig::new(3, 2).expect("valid");
        assert_eq!(
            TvCacheSchedule::new(three, DepthSchedule::default()),
            Err(LayersError::GammaCount {
                gammas: 4,
                layers: 3
            })
        );
        let s = TvCacheSchedule::default();
        assert_eq!(s.plan(&[], 4, &[]), Err(LayersError::NoLayers));
        assert!(matches!(
            s.plan(&[1.0; 5], 4, &[]),
            Err(LayersError::Infeasible {
                needed: 7,
                layers: 5,
                ..
            })
        ));
        assert!(matches!(
            s.plan(&[1.0; 8], 4, &[9]),
            Err(LayersError::TokenIndex { token: 9, .. })
        ));
    }
}
