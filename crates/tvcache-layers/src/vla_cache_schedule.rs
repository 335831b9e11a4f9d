use tvcache_types::Plan;

use crate::priority::check_priority;
use crate::{LayersError, stability_scores};

/// VLA-Cache's reuse layers, 0-based, for a 32-layer Llama-2 backbone (VLA-Cache's modified
/// `modeling_llama.py`, `self.pruning_loc = [2, 6, 9, 11]`).
pub const VLA_CACHE_LAYERS: [usize; 4] = [2, 6, 9, 11];

/// The depth [`VLA_CACHE_LAYERS`] were set for (Llama-2 7B, OpenVLA and OpenVLA-OFT).
pub const VLA_CACHE_DEPTH: usize = 32;

/// The factor that damps an upward jump of the reuse proportion from one layer to the next
/// (VLA-Cache's `vla_cache_utils.py`, `get_layer_mask_schedule(…, growth_factor=0.55)`).
pub const VLA_CACHE_GROWTH: f64 = 0.55;

/// VLA-Cache's own layer schedule, the baseline TVCache is compared with.
///
/// Per layer the reuse proportion is `1 − Ē^(l)` (the same stability score as TVCache's),
/// smoothed by [`damp_upward_jumps`]. Only at a few fixed layers is it applied: there the first
/// `k_l` tokens of the reusable order are reused from that layer on, provided `k_l` is not below
/// the count applied before (VLA-Cache only ever removes more tokens from its hidden states).
#[derive(Debug, Clone, PartialEq)]
pub struct VlaCacheSchedule {
    growth: f64,
    layers: Vec<usize>,
    reference_depth: usize,
}

impl VlaCacheSchedule {
    /// Checks `growth ∈ [0, 1]` and that `layers` (0-based, for a model of `reference_depth`
    /// layers) are non-empty, in range and distinct; they are kept ascending.
    pub fn new(
        growth: f64,
        layers: Vec<usize>,
        reference_depth: usize,
    ) -> Result<Self, LayersError> {
        if !(0.0..=1.0).contains(&growth) {
            return Err(LayersError::Growth { value: growth });
        }
        if reference_depth == 0 {
            return Err(LayersError::ZeroDepth);
        }
        if layers.is_empty() {
            return Err(LayersError::NoReuseLayers);
        }
        let mut layers = layers;
        layers.sort_unstable();
        if let Some(&layer) = layers.iter().find(|&&l| l >= reference_depth) {
            return Err(LayersError::LayerIndex {
                layer,
                layers: reference_depth,
            });
        }
        if let Some(pair) = layers.windows(2).find(|w| w[0] == w[1]) {
            return Err(LayersError::DuplicateLayer { layer: pair[0] });
        }
        Ok(VlaCacheSchedule {
            growth,
            layers,
            reference_depth,
        })
    }

    /// The damping factor.
    pub fn growth(&self) -> f64 {
        self.growth
    }

    /// The reuse layers at the reference depth, ascending.
    pub fn layers(&self) -> &[usize] {
        &self.layers
    }

    /// The depth the reuse layers were given for.
    pub fn reference_depth(&self) -> usize {
        self.reference_depth
    }

    /// `l' = min(round(l · N_L / D), N_L − 1)` for every reuse layer `l` given at depth `D`,
    /// deduplicated and ascending: the same relative depths in a model of `N_L` layers (our
    /// choice; VLA-Cache only ran 32-layer models). Halves round up. Empty when `N_L = 0`.
    pub fn layers_for(&self, depth: usize) -> Vec<usize> {
        match depth.checked_sub(1) {
            Some(last) => scale_layers(&self.layers, self.reference_depth, depth, last),
            None => Vec::new(),
        }
    }

    /// The damped reuse proportion of every layer, from the entropy `E^(l)` of every layer.
    pub fn reuse_proportions(&self, entropies: &[f32]) -> Result<Vec<f32>, LayersError> {
        Ok(damp_upward_jumps(
            &stability_scores(entropies)?,
            self.growth,
        ))
    }

    /// Plans one step from the entropy of every layer (`N_L = entropies.len()`) and the reusable
    /// tokens `R`, most reusable first (VLA-Cache: static patches minus the task-relevant ones).
    pub fn plan(
        &self,
        entropies: &[f32],
        visual_tokens: usize,
        p_reuse: &[usize],
    ) -> Result<Plan, LayersError> {
        let proportions = self.reuse_proportions(entropies)?;
        check_priority(p_reuse, visual_tokens)?;
        let mut plan = Plan::compute_all(entropies.len(), visual_tokens);
        let mut applied = None;
        for layer in self.layers_for(entropies.len()) {
            let k = vla_reuse_count(proportions[layer], p_reuse.len());
            let from = match applied {
                None => 0,
                Some(previous) if k >= previous => previous,
                Some(_) => continue,
            };
            for &token in &p_reuse[from..k] {
                plan.set_reuse_from(token, layer)?;
            }
            applied = Some(k);
        }
        Ok(plan)
    }
}

impl Default for VlaCacheSchedule {
    /// Growth 0.55 and layers {2, 6, 9, 11} of 32, as in VLA-Cache's code.
    fn default() -> Self {
        VlaCacheSchedule {
            growth: VLA_CACHE_GROWTH,
            layers: VLA_CACHE_LAYERS.to_vec(),
            reference_depth: VLA_CACHE_DEPTH,
        }
    }
}

/// `reuse_l ← reuse_{l−1} + g · (reuse_l − reuse_{l−1})` whenever `reuse_l > reuse_{l−1}`, in
/// layer order, where `reuse_{l−1}` is the already damped value (VLA-Cache,
/// `get_layer_mask_schedule`, `apply_weighted_growth`). Downward steps are kept as they are.
///
/// Computed in `f64` and rounded to `f32` at the end, as VLA-Cache damps a Python list of floats.
pub fn damp_upward_jumps(reuse: &[f32], growth: f64) -> Vec<f32> {
    let mut previous: Option<f64> = None;
    reuse
        .iter()
        .map(|&r| {
            let raw = f64::from(r);
            let damped = match previous {
                Some(p) if raw > p => p + growth * (raw - p),
                _ => raw,
            };
            previous = Some(damped);
            damped as f32
        })
        .collect()
}

/// `k_l = max(1, ⌊reuse_l · |R|⌋)`: how many reusable tokens VLA-Cache reuses from layer `l`
/// (its `top_k = max(1, int(proportion * len(reusable_patches)))`, in `f32`); never more than
/// `|R|`, and 0 when `R` is empty.
pub fn vla_reuse_count(proportion: f32, candidates: usize) -> usize {
    let count = (proportion * candidates as f32).floor();
    let count = if count >= 1.0 { count as usize } else { 1 };
    count.min(candidates)
}

/// `l' = min(round(l · N_L / D), cap)` for every layer `l` of an ascending list given for a
/// model of depth `D = reference_depth`, deduplicated: the same relative depths in a model of
/// `N_L = depth` layers. Halves round up; computed exactly in integers as
/// `⌊(2·l·N_L + D) / (2·D)⌋`. Shared by every baseline whose layers were published for one depth
/// (VLA-Cache's reuse layers, SparseVLM's pruning layers).
pub fn scale_layers(
    layers: &[usize],
    reference_depth: usize,
    depth: usize,
    cap: usize,
) -> Vec<usize> {
    let (n, d) = (depth as u128, reference_depth.max(1) as u128);
    let mut scaled: Vec<usize> = layers
        .iter()
        .map(|&l| {
            let rounded = (2 * l as u128 * n + d) / (2 * d);
            usize::try_from(rounded).unwrap_or(usize::MAX).min(cap)
        })
        .collect();
    scaled.dedup();
    scaled
}

#[cfg(test)]
mod tests {
    use super::*;
    use tvcache_types::Fate;

    fn check(
        schedule: &VlaCacheSchedule,
        entropies: &[f32],
        p_reuse: &[usize],
        reused_per_layer: &[usize],
    ) {
        let plan = schedule.plan(entropies, 10, p_reuse).expect("valid");
        let reused: Vec<usize> = (0..entropies.len())
            .map(|l| plan.counts(l)[Fate::Reuse as usize])
            .collect();
        assert_eq!(reused, reused_per_layer, "entropies {entropies:?}");
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
    }

    #[test]
    fn damping_by_hand() {
        // 0.2 → 1.0 jumps by 0.8: 0.2 + 0.55·0.8 = 0.64. 0.5 is a drop: kept.
        // 0.9 jumps by 0.4 from 0.5: 0.5 + 0.22 = 0.72.
        assert!(close(
            &damp_upward_jumps(&[0.2, 1.0, 0.5, 0.9], 0.55),
            &[0.2, 0.64, 0.5, 0.72]
        ));
        // The previous value is the damped one: [0, 1, 1] → 0.55, then 0.55 + 0.55·0.45 = 0.7975.
        // (Against the raw previous value, the third would stay 1.)
        assert!(close(
            &damp_upward_jumps(&[0.0, 1.0, 1.0], 0.55),
            &[0.0, 0.55, 0.7975]
        ));
        assert!(
            close(&damp_upward_jumps(&[0.3, 0.9], 1.0), &[0.3, 0.9]),
            "growth 1 is no damping"
        );
        assert!(
            close(&damp_upward_jumps(&[0.3, 0.9], 0.0), &[0.3, 0.3]),
            "growth 0 forbids rising"
        );
        assert!(damp_upward_jumps(&[], 0.55).is_empty());
    }

    #[test]
    fn counts_by_hand() {
        assert_eq!(vla_reuse_count(0.275, 10), 2);
        assert_eq!(vla_reuse_count(0.05, 10), 1, "at least one token");
        assert_eq!(vla_reuse_count(0.0, 10), 1, "at least one token");
        assert_eq!(vla_reuse_count(1.0, 10), 10);
        assert_eq!(vla_reuse_count(0.5, 0), 0, "nothing to reuse");
    }

    #[test]
    fn plan_by_hand() {
        // 4 layers, reuse layers {1, 2, 3} at depth 4. E = [1, 0.5, 0.9, 0]: min 0, max 1,
        // R = [0, 0.5, 0.1, 1]; damped: 0.5 → 0 + 0.55·0.5 = 0.275, 0.1 kept,
        // 1 → 0.1 + 0.55·0.9 = 0.595. With |R| = 10: k_1 = ⌊2.75⌋ = 2 (applied),
        // k_2 = max(1, ⌊1.0⌋) = 1 < 2 (skipped), k_3 = ⌊5.95⌋ = 5 (applied).
        let s = VlaCacheSchedule::new(0.55, vec![3, 1, 2], 4).expect("valid");
        let e = [1.0, 0.5, 0.9, 0.0];
        assert!(close(
            &s.reuse_proportions(&e).expect("valid"),
            &[0.0, 0.275, 0.1, 0.595]
        ));
        let p = [9, 8, 7, 6, 5, 4, 3, 2, 1, 0];
        check(&s, &e, &p, &[0, 2, 2, 5]);
        let plan = s.plan(&e, 10, &p).expect("valid");
        assert_eq!(
            (plan.reuse_start(9), plan.reuse_start(8)),
            (Some(1), Some(1))
        );
        assert_eq!(
            (
                plan.reuse_start(7),
                plan.reuse_start(5),
                plan.reuse_start(4)
            ),
            (Some(3), Some(3), None)
        );
    }

    #[test]
    fn default_applies_at_layers_2_6_9_11_of_32() {
        // All entropies equal: every proportion is 1, so all of R is reused from layer 2 on.
        let s = VlaCacheSchedule::default();
        let mut expected = vec![3; 32];
        expected[..2].fill(0);
        check(&s, &[2.0; 32], &[4, 1, 7], &expected);
        // Entropy falling with depth: reuse rises (damped) and each applied layer adds tokens.
        let e: Vec<f32> = (0..32).map(|l| 1.0 - l as f32 / 31.0).collect();
        let r = s.reuse_proportions(&e).expect("valid");
        let p: Vec<usize> = (0..10).collect();
        let plan = s.plan(&e, 10, &p).expect("valid");
        let reused: Vec<usize> = (0..32)
            .map(|l| plan.counts(l)[Fate::Reuse as usize])
            .collect();
        for (l, &count) in reused.iter().enumerate() {
            let expected = match l {
                0..2 => 0,
                2..6 => vla_reuse_count(r[2], 10),
                6..9 => vla_reuse_count(r[6], 10),
                9..11 => vla_reuse_count(r[9], 10),
                _ => vla_reuse_count(r[11], 10),
            };
            assert_eq!(count, expected, "layer {l}");
        }
        assert!(reused[11] > reused[2]);
    }

    #[test]
    fn layers_scale_with_depth() {
        let s = VlaCacheSchedule::default();
        assert_eq!(s.layers_for(32), [2, 6, 9, 11]);
        // 16 layers: 1, 3, 4.5 → 5, 5.5 → 6.
        assert_eq!(s.layers_for(16), [1, 3, 5, 6]);
        // 24 layers: 1.5 → 2, 4.5 → 5, 6.75 → 7, 8.25 → 8.
        assert_eq!(s.layers_for(24), [2, 5, 7, 8]);
        // 4 layers: 0.25 → 0, 0.75 → 1, 1.125 → 1, 1.375 → 1: deduplicated.
        assert_eq!(s.layers_for(4), [0, 1]);
        assert_eq!(s.layers_for(1), [0]);
        assert!(s.layers_for(0).is_empty());
        // 31 of 32 scaled to 8 layers is 7.75 → 8, clamped to the last layer 7.
        let deep = VlaCacheSchedule::new(0.55, vec![31], 32).expect("valid");
        assert_eq!(deep.layers_for(8), [7]);
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        assert_eq!(
            VlaCacheSchedule::new(1.5, vec![2], 32),
            Err(LayersError::Growth { value: 1.5 })
        );
        assert!(matches!(
            VlaCacheSchedule::new(f64::NAN, vec![2], 32),
            Err(LayersError::Growth { .. })
        ));
        assert_eq!(
            VlaCacheSchedule::new(0.5, vec![], 32),
            Err(LayersError::NoReuseLayers)
        );
        assert_eq!(
            VlaCacheSchedule::new(0.5, vec![2], 0),
            Err(LayersError::ZeroDepth)
        );
        assert_eq!(
            VlaCacheSchedule::new(0.5, vec![2, 32], 32),
            Err(LayersError::LayerIndex {
                layer: 32,
                layers: 32
            })
        );
        assert_eq!(
            VlaCacheSchedule::new(0.5, vec![6, 2, 6], 32),
            Err(LayersError::DuplicateLayer { layer: 6 })
        );
        let s = VlaCacheSchedule::default();
        assert_eq!(s.plan(&[], 4, &[]), Err(LayersError::NoLayers));
        assert!(matches!(
            s.plan(&[1.0, f32::NAN], 4, &[]),
            Err(LayersError::Entropy { layer: 1, .. })
        ));
        assert!(matches!(
            s.plan(&[1.0; 32], 4, &[4]),
            Err(LayersError::TokenIndex { token: 4, .. })
        ));
        assert!(matches!(
            s.plan(&[1.0; 32], 4, &[1, 1]),
            Err(LayersError::DuplicateToken { token: 1, .. })
        ));
    }

    proptest::proptest! {
        #[test]
        fn plans_are_nested_prefixes(
            entropies in proptest::collection::vec(0.0f32..6.0, 1..40),
            take in 0usize..30,
        ) {
            let s = VlaCacheSchedule::default();
            let p: Vec<usize> = (0..take).rev().collect();
            let plan = s.plan(&entropies, 30, &p).expect("valid");
            let mut previous = 0;
            for l in 0..entropies.len() {
                let reused = plan.tokens_with(l, Fate::Reuse);
                let mut prefix = p[..reused.len()].to_vec();
                prefix.sort_unstable();
                proptest::prop_assert_eq!(reused.as_slice(), &prefix[..]);
                proptest::prop_assert!(reused.len() >= previous);
                previous = reused.len();
            }
            let r = s.reuse_proportions(&entropies).expect("valid");
            proptest::prop_assert!(r.iter().all(|x| x.is_finite() && (0.0..=1.0).contains(x)));
        }
    }
}
