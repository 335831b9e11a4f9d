use crate::LayersError;

/// Default reuse-layer budget `K = 4` (paper §V-A, fixed for all models and benchmarks).
pub const DEFAULT_K: usize = 4;

/// Default minimum distance between reuse layers `d_min = 2` (paper §V-A).
pub const DEFAULT_D_MIN: usize = 2;

/// The constraint set of eq. (4): choose `K` layers, pairwise at least `d_min` apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SelectionConfig {
    k: usize,
    d_min: usize,
}

impl SelectionConfig {
    /// Checks `K ≥ 1` and `d_min ≥ 1` (`d_min = 0` would allow choosing a layer twice).
    pub fn new(k: usize, d_min: usize) -> Result<Self, LayersError> {
        if k == 0 {
            return Err(LayersError::ZeroBudget);
        }
        if d_min == 0 {
            return Err(LayersError::ZeroDistance);
        }
        Ok(SelectionConfig { k, d_min })
    }

    /// The layer budget `K`.
    pub fn k(&self) -> usize {
        self.k
    }

    /// The minimum distance `d_min`.
    pub fn d_min(&self) -> usize {
        self.d_min
    }

    /// `(K − 1)·d_min + 1`: the fewest layers that hold `K` layers `d_min` apart.
    pub fn layers_needed(&self) -> usize {
        (self.k - 1).saturating_mul(self.d_min).saturating_add(1)
    }

    /// How many sets eq. (4)'s constraints allow in a model of `layers` layers: `K` layers out
    /// of `layers`, pairwise at least `d_min` apart. Removing the `d_min − 1` layers that must
    /// follow each of the first `K − 1` chosen ones maps these sets one to one onto the
    /// `K`-subsets of `layers − (K − 1)(d_min − 1)` layers, so the count is
    /// `C(layers − (K − 1)(d_min − 1), K)` (0 where the model is too shallow), saturated at
    /// `u128::MAX`.
    pub fn feasible_sets(&self, layers: usize) -> u128 {
        let spare = (self.k - 1).saturating_mul(self.d_min - 1);
        let Some(n) = layers.checked_sub(spare) else {
            return 0;
        };
        if self.k > n {
            return 0;
        }
        // C(n, k) as a running product; each partial product C(n − k + i, i) is an integer.
        let mut count: u128 = 1;
        for i in 1..=self.k as u128 {
            let factor = (n - self.k) as u128 + i;
            count = match count.checked_mul(factor) {
                Some(c) => c / i,
                None => return u128::MAX,
            };
        }
        count
    }

    /// Checks that the constraints can be met in a model of `layers` layers.
    fn check_fits(&self, layers: usize) -> Result<(), LayersError> {
        let needed = self.layers_needed();
        if needed > layers {
            return Err(LayersError::Infeasible {
                k: self.k,
                d_min: self.d_min,
                needed,
                layers,
            });
        }
        Ok(())
    }
}

impl Default for SelectionConfig {
    fn default() -> Self {
        SelectionConfig {
            k: DEFAULT_K,
            d_min: DEFAULT_D_MIN,
        }
    }
}

/// The reuse layers `𝒦_reuse` chosen for one step.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerChoice {
    layers: Vec<usize>,
    objective: f64,
    greedy_stalled: bool,
}

impl LayerChoice {
    /// The chosen layers, ascending (`l_1 < … < l_K`).
    pub fn layers(&self) -> &[usize] {
        &self.layers
    }

    /// `Σ_{l ∈ 𝒦} R^(l)`, the value of eq. (4) reached.
    pub fn objective(&self) -> f64 {
        self.objective
    }

    /// Whether the greedy found fewer than `K` layers and the exact optimum was used instead.
    pub fn greedy_stalled(&self) -> bool {
        self.greedy_stalled
    }
}

/// The paper's solver for eq. (4): the interval-constrained greedy of [`greedy_layers`], falling
/// back to the exact optimum of [`optimal_layers`] when the greedy stalls before `K` layers
/// although `K` layers fit (the result says so in [`LayerChoice::greedy_stalled`]).
pub fn select_layers(scores: &[f32], config: SelectionConfig) -> Result<LayerChoice, LayersError> {
    let greedy = greedy_layers(scores, config)?;
    let (layers, greedy_stalled) = if greedy.len() == config.k {
        (greedy, false)
    } else {
        (optimal_layers(scores, config)?, true)
    };
    let objective = objective(scores, &layers);
    Ok(LayerChoice {
        layers,
        objective,
        greedy_stalled,
    })
}

/// The interval-constrained greedy (paper §III-D): visit the layers by descending `R^(l)` (ties:
/// lower layer first) and append each one that lies at least `d_min` from every layer chosen so
/// far, until `K` are chosen. Returns the chosen layers ascending; fewer than `K` when it stalls.
pub fn greedy_layers(scores: &[f32], config: SelectionConfig) -> Result<Vec<usize>, LayersError> {
    check_scores(scores)?;
    config.check_fits(scores.len())?;
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    let mut chosen = Vec::with_capacity(config.k);
    for layer in order {
        if chosen.len() == config.k {
            break;
        }
        if keeps_distance(&chosen, layer, config.d_min) {
            chosen.push(layer);
        }
    }
    chosen.sort_unstable();
    Ok(chosen)
}

/// The exact optimum of eq. (4) by dynamic programming in `O(N_L · K)`.
///
/// `best[j][i]` is the largest `Σ R` of `j` layers among layers `0..=i`; either layer `i` is not
/// taken (`best[j][i−1]`) or it is, after `j − 1` layers among `0..=i−d_min`. On equal sums the
/// layer is not taken, so among optima the one whose deepest layer is shallowest wins (and so on
/// down), which is deterministic and agrees with the greedy's lower-index tie-break.
pub fn optimal_layers(scores: &[f32], config: SelectionConfig) -> Result<Vec<usize>, LayersError> {
    check_scores(scores)?;
    config.check_fits(scores.len())?;
    let (n, k, d) = (scores.len(), config.k, config.d_min);
    let width = n;
    let at = |j: usize, i: usize| j * width + i;
    let mut best = vec![f64::NEG_INFINITY; (k + 1) * n];
    let mut took = vec![false; (k + 1) * n];
    best[..n].fill(0.0);
    for j in 1..=k {
        for i in 0..n {
            let skip = if i > 0 {
                best[at(j, i - 1)]
            } else {
                f64::NEG_INFINITY
            };
            let before = match i.checked_sub(d) {
                Some(p) => best[at(j - 1, p)],
                None if j == 1 => 0.0,
                None => f64::NEG_INFINITY,
            };
            let take = before + f64::from(scores[i]);
            if take > skip {
                best[at(j, i)] = take;
                took[at(j, i)] = true;
            } else {
                best[at(j, i)] = skip;
            }
        }
    }
    let mut chosen = Vec::with_capacity(k);
    let (mut j, mut i) = (k, n - 1);
    while j > 0 {
        if took[at(j, i)] {
            chosen.push(i);
            j -= 1;
            if j == 0 {
                break;
            }
            // Feasibility (checked above) guarantees a predecessor at least d_min below.
            i -= d;
        } else {
            i -= 1;
        }
    }
    chosen.reverse();
    Ok(chosen)
}

/// `Σ_{l ∈ 𝒦} R^(l)`: the objective of eq. (4) (paper §III-D).
pub fn objective(scores: &[f32], layers: &[usize]) -> f64 {
    layers
        .iter()
        .filter_map(|&l| scores.get(l))
        .map(|&r| f64::from(r))
        .sum()
}

/// `|l_i − l_j| ≥ d_min` for the candidate against every chosen layer: the constraint of eq. (4).
fn keeps_distance(chosen: &[usize], candidate: usize, d_min: usize) -> bool {
    chosen.iter().all(|&c| c.abs_diff(candidate) >= d_min)
}

fn check_scores(scores: &[f32]) -> Result<(), LayersError> {
    if scores.is_empty() {
        return Err(LayersError::NoLayers);
    }
    match scores.iter().enumerate().find(|(_, r)| !r.is_finite()) {
        Some((layer, &value)) => Err(LayersError::Score { layer, value }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(k: usize, d_min: usize) -> SelectionConfig {
        SelectionConfig::new(k, d_min).expect("valid config")
    }

    /// Every `k`-subset of `0..layers` with pairwise distance `≥ d_min`, counted one by one.
    fn enumerate(layers: usize, k: usize, d_min: usize) -> u128 {
        fn extend(from: usize, left: usize, layers: usize, d_min: usize) -> u128 {
            if left == 0 {
                return 1;
            }
            (from..layers)
                .map(|l| extend(l + d_min, left - 1, layers, d_min))
                .sum()
        }
        extend(0, k, layers, d_min)
    }

    #[test]
    fn feasible_sets_count_every_set_the_constraints_allow() {
        for layers in 0..=16 {
            for k in 1..=5 {
                for d_min in 1..=4 {
                    assert_eq!(
                        config(k, d_min).feasible_sets(layers),
                        enumerate(layers, k, d_min),
                        "layers {layers}, k {k}, d_min {d_min}"
                    );
                }
            }
        }
        // The depths the policy reports quote (K = 4, d_min = 2).
        let paper = SelectionConfig::default();
        assert_eq!(paper.feasible_sets(8), 5);
        assert_eq!(paper.feasible_sets(24), 5985);
        assert_eq!(paper.feasible_sets(32), 23751);
    }

    /// Greedy, exact optimum and the paper's solver with its stall flag, all by hand.
    fn check(
        scores: &[f32],
        k: usize,
        d_min: usize,
        greedy: &[usize],
        optimum: &[usize],
        selected: (&[usize], bool),
    ) {
        let c = config(k, d_min);
        assert_eq!(
            greedy_layers(scores, c).expect("feasible"),
            greedy,
            "greedy on {scores:?}"
        );
        assert_eq!(
            optimal_layers(scores, c).expect("feasible"),
            optimum,
            "optimum on {scores:?}"
        );
        let choice = select_layers(scores, c).expect("feasible");
        assert_eq!(
            (choice.layers(), choice.greedy_stalled()),
            selected,
            "selection on {scores:?}"
        );
        assert!((choice.objective() - objective(scores, selected.0)).abs() < 1e-12);
    }

    /// The exact optimum by enumerating every subset (small `N_L` only).
    fn brute_force(scores: &[f32], k: usize, d_min: usize) -> Option<f64> {
        let n = scores.len();
        (0u32..1 << n)
            .filter(|mask| mask.count_ones() as usize == k)
            .map(|mask| (0..n).filter(|&l| mask & (1 << l) != 0).collect::<Vec<_>>())
            .filter(|set| set.windows(2).all(|w| w[1] - w[0] >= d_min))
            .map(|set| objective(scores, &set))
            .max_by(f64::total_cmp)
    }

    #[test]
    fn greedy_by_hand() {
        // Order by R: 5 (1.0), 1 (0.9), 2 (0.8), 4 (0.7), 3 (0.2), 0 (0.1).
        // Take 5; take 1 (4 from 5); skip 2 (1 from 1); skip 4 (1 from 5); take 3 (2 from both).
        // {1, 3, 5} sums to 2.1, and is also the optimum: the only other feasible triples are
        // {0, 2, 4} = 1.6, {0, 2, 5} = 1.9 and {0, 3, 5} = 1.3.
        let r = [0.1, 0.9, 0.8, 0.2, 0.7, 1.0];
        check(&r, 3, 2, &[1, 3, 5], &[1, 3, 5], (&[1, 3, 5], false));
        assert!(
            (select_layers(&r, config(3, 2))
                .expect("feasible")
                .objective()
                - 2.1)
                .abs()
                < 1e-6
        );
    }

    #[test]
    fn greedy_can_be_suboptimal() {
        // Greedy takes 2 (1.0), then 1 and 3 are too close, so it settles for 0: 1.0 in all.
        // The optimum {1, 3} reaches 1.8.
        check(
            &[0.0, 0.9, 1.0, 0.9, 0.0],
            2,
            2,
            &[0, 2],
            &[1, 3],
            (&[0, 2], false),
        );
    }

    #[test]
    fn greedy_stall_falls_back_to_optimum() {
        // Greedy takes the middle layer; both others are 1 away, so it stops at one layer
        // although {0, 2} is feasible (and optimal, 1.8).
        check(&[0.9, 1.0, 0.9], 2, 2, &[1], &[0, 2], (&[0, 2], true));
        // Same with the paper's defaults on 7 layers: only {0, 2, 4, 6} fits.
        let r = [0.0, 0.5, 0.0, 1.0, 0.0, 0.5, 0.0];
        check(&r, 4, 2, &[1, 3, 5], &[0, 2, 4, 6], (&[0, 2, 4, 6], true));
    }

    #[test]
    fn ties_go_to_the_lower_layer() {
        check(&[0.5; 5], 2, 2, &[0, 2], &[0, 2], (&[0, 2], false));
        check(&[0.5; 6], 3, 2, &[0, 2, 4], &[0, 2, 4], (&[0, 2, 4], false));
    }

    #[test]
    fn defaults_follow_the_paper() {
        let c = SelectionConfig::default();
        assert_eq!((c.k(), c.d_min(), c.layers_needed()), (4, 2, 7));
        // Stability rising with depth: the four deepest layers 2 apart.
        let r: Vec<f32> = (0..32).map(|l| l as f32 / 31.0).collect();
        let choice = select_layers(&r, c).expect("feasible");
        assert_eq!(
            (choice.layers(), choice.greedy_stalled()),
            (&[25, 27, 29, 31][..], false)
        );
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        assert_eq!(SelectionConfig::new(0, 2), Err(LayersError::ZeroBudget));
        assert_eq!(SelectionConfig::new(4, 0), Err(LayersError::ZeroDistance));
        let infeasible = LayersError::Infeasible {
            k: 4,
            d_min: 2,
            needed: 7,
            layers: 6,
        };
        assert_eq!(
            select_layers(&[0.5; 6], config(4, 2)),
            Err(infeasible.clone())
        );
        assert_eq!(optimal_layers(&[0.5; 6], config(4, 2)), Err(infeasible));
        assert_eq!(greedy_layers(&[], config(1, 1)), Err(LayersError::NoLayers));
        assert!(matches!(
            select_layers(&[0.1, f32::NAN, 0.3], config(1, 1)),
            Err(LayersError::Score { layer: 1, .. })
        ));
        // Exactly enough layers is fine.
        assert_eq!(
            select_layers(&[0.5; 7], config(4, 2))
                .expect("fits")
                .layers(),
            &[0, 2, 4, 6]
        );
        // Huge budgets saturate instead of overflowing.
        let huge = config(usize::MAX, usize::MAX);
        assert!(matches!(
            greedy_layers(&[0.5], huge),
            Err(LayersError::Infeasible {
                needed: usize::MAX,
                ..
            })
        ));
    }

    proptest::proptest! {
        #[test]
        fn constraints_hold_and_optimum_is_exact(
            scores in proptest::collection::vec(0.0f32..1.0, 1..13),
            k in 1usize..5,
            d_min in 1usize..4,
        ) {
            let c = config(k, d_min);
            let fits = (k - 1) * d_min < scores.len();
            let choice = select_layers(&scores, c);
            proptest::prop_assert_eq!(choice.is_ok(), fits);
            let Ok(choice) = choice else { return Ok(()) };
            let respects = |set: &[usize]| set.windows(2).all(|w| w[1] >= w[0] + d_min);
            let layers = choice.layers();
            proptest::prop_assert_eq!(layers.len(), k);
            proptest::prop_assert!(respects(layers) && layers.iter().all(|&l| l < scores.len()));
            let greedy = greedy_layers(&scores, c).expect("feasible");
            let optimum = optimal_layers(&scores, c).expect("feasible");
            proptest::prop_assert!(respects(&greedy) && greedy.len() <= k);
            proptest::prop_assert!(respects(&optimum) && optimum.len() == k);
            let best = brute_force(&scores, k, d_min).expect("feasible");
            proptest::prop_assert!((objective(&scores, &optimum) - best).abs() < 1e-9);
            proptest::prop_assert!(choice.objective() <= best + 1e-9);
            // A stalled greedy holds fewer layers and may sum higher than any K-set: only a
            // complete one is bounded by the optimum.
            if greedy.len() == k {
                proptest::prop_assert!(objective(&scores, &greedy) <= best + 1e-9);
            }
        }
    }
}
