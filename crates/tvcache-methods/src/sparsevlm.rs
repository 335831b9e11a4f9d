//! SparseVLM: text-guided, progressive pruning of the visual tokens at a few layers (a pruning
//! baseline of the paper's Table I).
//!
//! At each pruning layer the text tokens most relevant to the image are elected as *raters*; the
//! visual tokens they attend to least are dropped from the next layer on, down to a budget that
//! shrinks from one pruning layer to the next. SparseVLM's token recycling (the pruned tokens'
//! best 30% merged into `⌊n/10⌋ + 1` cluster tokens) is absent: merging creates new tokens, which
//! a [`Plan`](tvcache_types::Plan) over the original visual tokens cannot express.

use ndarray::ArrayView2;
use tvcache_types::{Retention, TokenSet};

use crate::MethodsError;
use crate::pruning::{add_row, check_attention, column_sums, top_k};

/// SparseVLM's pruning layers, 0-based: its code's `pruning_loc=[2, 6, 15]` for LLaVA's
/// 32-layer Vicuna-7B; the tokens pruned at layer `l` are gone from layer `l + 1` on.
pub const SPARSEVLM_LAYERS: [usize; 3] = [2, 6, 15];

/// The depth [`SPARSEVLM_LAYERS`] were set for.
pub const SPARSEVLM_DEPTH: usize = 32;

/// SparseVLM's decisions for one model depth, retention ratio and number of visual tokens.
///
/// The model's hook after each layer of [`SparseVlm::prune_layers`] hands over that layer's
/// head-mean text→vision attention and the tokens still alive ([`SparseVlm::decide`]); the
/// returned tokens are dropped from the next layer on
/// ([`apply_drops`](crate::apply_drops)`(plan, &dropped, layer + 1)`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SparseVlm {
    prune_layers: Vec<usize>,
    targets: Vec<usize>,
    visual: usize,
}

impl SparseVlm {
    /// SparseVLM's layers {2, 6, 15} of 32, scaled to a model of `layers` layers, with the
    /// budget schedule ending at `⌈r·L_v⌉` for `visual` visual tokens.
    pub fn new(layers: usize, retention: Retention, visual: usize) -> Result<Self, MethodsError> {
        SparseVlm::with_layers(
            &SPARSEVLM_LAYERS,
            SPARSEVLM_DEPTH,
            layers,
            retention,
            visual,
        )
    }

    /// Pruning layers `reference` given for a model of `reference_depth` layers (non-empty,
    /// strictly ascending, below the depth), scaled to `layers` layers by
    /// [`scaled_prune_layers`].
    pub fn with_layers(
        reference: &[usize],
        reference_depth: usize,
        layers: usize,
        retention: Retention,
        visual: usize,
    ) -> Result<Self, MethodsError> {
        if visual == 0 {
            return Err(MethodsError::ZeroVisual {
                method: "SparseVLM",
            });
        }
        let prune_layers = scaled_prune_layers(reference, reference_depth, layers)?;
        let targets = stage_budgets(retention, prune_layers.len(), visual)?;
        Ok(SparseVlm {
            prune_layers,
            targets,
            visual,
        })
    }

    /// The pruning layers at this depth, ascending.
    pub fn prune_layers(&self) -> &[usize] {
        &self.prune_layers
    }

    /// The visual tokens left alive after each pruning layer, one per layer of
    /// [`SparseVlm::prune_layers`]; non-increasing, the last is `⌈r·L_v⌉`.
    pub fn targets(&self) -> &[usize] {
        &self.targets
    }

    /// The number of visual tokens `L_v`.
    pub fn visual(&self) -> usize {
        self.visual
    }

    /// The tokens of `alive` to drop from layer `layer + 1` on, decided at pruning layer `layer`
    /// from its head-mean text→vision attention `text_to_vision` `[L_t, L_v]`.
    ///
    /// With `a_{i,j}` the weight from text row `i` to visual token `j` and `A = alive`:
    ///
    /// 1. rater relevance `ρ_i = (1/|A|) Σ_{j∈A} a_{i,j} / Σ_{i'} a_{i',j}`;
    /// 2. raters `R = {i : ρ_i > mean ρ}` (every row when none is above the mean);
    /// 3. scores `σ_j = (1/|R|) Σ_{i∈R} a_{i,j}` for `j ∈ A`;
    /// 4. all but this layer's target of `A` are dropped, best `σ` kept, ties kept by lower
    ///    index; nothing is dropped when no more than the target is alive.
    ///
    /// Columns of tokens outside `alive` are never read as evidence.
    pub fn decide(
        &self,
        layer: usize,
        text_to_vision: ArrayView2<'_, f32>,
        alive: &TokenSet,
    ) -> Result<TokenSet, MethodsError> {
        let stage = self
            .prune_layers
            .iter()
            .position(|&l| l == layer)
            .ok_or_else(|| MethodsError::NotPruningLayer {
                layer,
                prune_layers: self.prune_layers.clone(),
            })?;
        check_attention("text_to_vision", text_to_vision)?;
        for (input, vision) in [
            ("text_to_vision", text_to_vision.ncols()),
            ("alive", alive.universe()),
        ] {
            if vision != self.visual {
                return Err(MethodsError::PruningVision {
                    input,
                    vision,
                    expected: self.visual,
                });
            }
        }
        let target = self.targets[stage];
        if alive.len() <= target {
            return Ok(TokenSet::empty(self.visual));
        }
        let relevance = rater_relevance(text_to_vision, alive);
        let raters = text_raters(&relevance);
        let scores = visual_scores(text_to_vision, &raters, alive);
        Ok(alive.difference(&top_k(&scores, target)?)?)
    }
}

/// `l' = min(round(l · N_L / D), N_L − 2)` for every pruning layer `l` given at depth `D`,
/// deduplicated: the same relative depths in a model of `N_L` layers, each leaving a layer after
/// it to drop from. Halves round up, as the VLA-Cache schedule's layers are scaled (our choice;
/// SparseVLM only ran 32-layer models): {2, 6, 15} of 32 is {2, 5, 11} at 24 and {1, 3, 8} at 18.
pub fn scaled_prune_layers(
    reference: &[usize],
    reference_depth: usize,
    layers: usize,
) -> Result<Vec<usize>, MethodsError> {
    let valid = !reference.is_empty()
        && reference.windows(2).all(|w| w[0] < w[1])
        && reference.last().is_some_and(|&l| l < reference_depth);
    if !valid {
        return Err(MethodsError::SparseVlmLayers {
            layers: reference.to_vec(),
            reference_depth,
        });
    }
    let Some(last) = layers.checked_sub(2) else {
        return Err(MethodsError::PruningDepth {
            method: "SparseVLM",
            layers,
            needed: 2,
        });
    };
    Ok(tvcache_layers::scale_layers(
        reference,
        reference_depth,
        layers,
        last,
    ))
}

/// `n_s = ⌈r^{s/S} · L_v⌉` for the pruning stages `s = 1 … S`: a geometric shrink that keeps the
/// same fraction `r^{1/S}` of the budget at every stage and ends at `n_S = ⌈r·L_v⌉`
/// (`Retention::keep_count`), the budget every pruning baseline is held to.
///
/// SparseVLM's code has hand-tuned tables for 576 LLaVA tokens instead (`sparse_token_list_192 =
/// [300, 200, 110]` and three more), whose layer-weighted mean, not their last entry, is the
/// retained count; they do not extend to other `L_v` or ratios (see `docs/method.md`).
fn stage_budgets(
    retention: Retention,
    stages: usize,
    visual: usize,
) -> Result<Vec<usize>, MethodsError> {
    (1..=stages)
        .map(|s| {
            let fraction = if s == stages {
                retention
            } else {
                Retention::new(retention.get().powf(s as f64 / stages as f64))?
            };
            Ok(fraction.keep_count(visual))
        })
        .collect()
}

/// `ρ_i = (1/|A|) Σ_{j∈A} a_{i,j} / Σ_{i'} a_{i',j}`: how much of the attention that each alive
/// visual token `j ∈ A` receives from the text comes from text token `i`, averaged over `A`.
///
/// SparseVLM's rater relevance is `mean_j softmax_i(v_j · t_iᵀ)` over the embeddings before the
/// first layer. The captured attention `a_{i,j} = exp(q_i·k_j/√d)/Z_i` normalised over the text
/// is the same softmax over text of this layer's query–key logits, up to the per-row partition
/// functions `Z_i`, which the captured probabilities no longer hold. A column without mass
/// contributes `1/L_t` to every row (no evidence for any rater).
fn rater_relevance(text_to_vision: ArrayView2<'_, f32>, alive: &TokenSet) -> Vec<f32> {
    let text = text_to_vision.nrows();
    let sums = column_sums(text_to_vision);
    let mut inverse = vec![0.0f32; sums.len()];
    let mut empty = 0usize;
    for j in alive.iter() {
        if sums[j] >= f32::MIN_POSITIVE {
            inverse[j] = 1.0 / sums[j];
        } else {
            empty += 1;
        }
    }
    let uniform = empty as f32 / text as f32;
    let alive_count = alive.len() as f32;
    text_to_vision
        .rows()
        .into_iter()
        .map(|row| {
            let share: f32 = match row.as_slice() {
                Some(values) => values.iter().zip(&inverse).map(|(a, w)| a * w).sum(),
                None => row.iter().zip(&inverse).map(|(a, w)| a * w).sum(),
            };
            (share + uniform) / alive_count
        })
        .collect()
}

/// `R = {i : ρ_i > (1/L_t) Σ_{i'} ρ_{i'}}`: the text raters, SparseVLM's "relevance above the
/// mean" (`torch.where(m_v_t > m_v_t.mean())`), ascending.
///
/// When no row is strictly above the mean (all alike, e.g. no attention mass at all), every text
/// row rates: SparseVLM's empty rater set would average over nothing.
fn text_raters(relevance: &[f32]) -> Vec<usize> {
    let mean = relevance.iter().sum::<f32>() / relevance.len() as f32;
    let raters: Vec<usize> = (0..relevance.len())
        .filter(|&i| relevance[i] > mean)
        .collect();
    if raters.is_empty() {
        (0..relevance.len()).collect()
    } else {
        raters
    }
}

/// `σ_j = (1/|R|) Σ_{i∈R} a_{i,j}` for every alive token `j` (SparseVLM's `relation_vis_text`:
/// the head-mean attention from the raters, averaged over them); `−∞` outside `alive`, so that
/// the top-k never keeps a token that is already gone.
fn visual_scores(
    text_to_vision: ArrayView2<'_, f32>,
    raters: &[usize],
    alive: &TokenSet,
) -> Vec<f32> {
    let mut sums = vec![0.0f32; text_to_vision.ncols()];
    for &i in raters {
        add_row(&mut sums, text_to_vision.row(i));
    }
    let count = raters.len() as f32;
    let mut scores = vec![f32::NEG_INFINITY; sums.len()];
    for j in alive.iter() {
        scores[j] = sums[j] / count;
    }
    scores
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, array};
    use proptest::prelude::*;

    fn set(items: &[usize]) -> TokenSet {
        TokenSet::from_indices(4, items.iter().copied()).expect("in range")
    }

    /// SparseVLM at 32 layers, `r = 0.5`, 4 visual tokens (targets [4, 3, 2] at layers 2, 6,
    /// 15): what it drops at `layer` given `alive`.
    fn check(
        attention: &Array2<f32>,
        layer: usize,
        alive: &[usize],
        expected: Result<&[usize], MethodsError>,
    ) {
        let half = Retention::new(0.5).expect("valid ratio");
        let sparse = SparseVlm::new(32, half, 4).expect("valid");
        let got = sparse.decide(layer, attention.view(), &set(alive));
        assert_eq!(
            got.as_ref().map(|d| d.as_slice()),
            expected.as_ref().map(|e| *e),
            "layer {layer}, alive {alive:?}"
        );
    }

    /// Three text rows over four visual tokens; every column sums to 1.
    ///
    /// All alive: ρ = [0.875, 1.5, 1.625]/4 = [0.21875, 0.375, 0.40625], mean 1/3, raters {1, 2};
    /// σ = [(0.25+0.375)/2, (0+0.75)/2, (0.25+0.5)/2, (1+0)/2] = [0.3125, 0.375, 0.375, 0.5].
    /// Averaging every row instead would score every token 1/3: the raters decide the ranking.
    fn block() -> Array2<f32> {
        array![
            [0.375, 0.25, 0.25, 0.0],
            [0.25, 0.0, 0.25, 1.0],
            [0.375, 0.75, 0.5, 0.0]
        ]
    }

    #[test]
    fn decisions_by_hand() {
        let a = block();
        // Layer 2 keeps 4 of 4: nothing to drop.
        check(&a, 2, &[0, 1, 2, 3], Ok(&[]));
        // Layer 6 keeps 3: token 0 (σ 0.3125) goes.
        check(&a, 6, &[0, 1, 2, 3], Ok(&[0]));
        // Layer 15 keeps 2: token 3 (0.5), then the 0.375 tie of tokens 1 and 2 goes to 1.
        check(&a, 15, &[0, 1, 2, 3], Ok(&[0, 2]));
        // Alive {0, 1, 2}: ρ = [0.875, 0.5, 1.625]/3, mean 1/3, the only rater is row 2, so
        // σ = [0.375, 0.75, 0.5]: token 0 goes (all rows would tie at 1/3 and drop token 2).
        check(&a, 15, &[0, 1, 2], Ok(&[0]));
        // Alive {1, 2, 3}: ρ = [0.5, 1.25, 1.25]/3, raters {1, 2}, σ = [·, 0.375, 0.375, 0.5].
        check(&a, 15, &[1, 2, 3], Ok(&[2]));
        // No more alive than the target: nothing to drop.
        check(&a, 15, &[1, 3], Ok(&[]));
        check(&a, 15, &[], Ok(&[]));
    }

    #[test]
    fn raters_by_hand() {
        let all = TokenSet::full(2);
        // Column 0 = (0.0625, 0, 0) normalises to (1, 0, 0), column 1 already sums to 1:
        // ρ = [(1 + 0.125)/2, 0.375/2, 0.5/2] = [0.5625, 0.1875, 0.25] → raters {0}. Raw row
        // sums [0.1875, 0.375, 0.5] would elect {1, 2}: the normalisation over text matters.
        let a = array![[0.0625f32, 0.125], [0.0, 0.375], [0.0, 0.5]];
        let rho = rater_relevance(a.view(), &all);
        assert_eq!(rho, vec![0.5625, 0.1875, 0.25]);
        assert_eq!(text_raters(&rho), vec![0]);
        // A column without mass adds 1/3 to every row: ρ = [1/6, 7/24, 13/24] → raters {2}.
        let z = array![[0.0f32, 0.0], [0.0, 0.25], [0.0, 0.75]];
        let rho = rater_relevance(z.view(), &all);
        for (got, want) in rho.iter().zip([1.0 / 6.0, 7.0 / 24.0, 13.0 / 24.0]) {
            assert!((got - want).abs() < 1e-6, "{rho:?}");
        }
        assert_eq!(text_raters(&rho), vec![2]);
        // No mass anywhere: every row alike, every row rates.
        let rho = rater_relevance(Array2::zeros((3, 2)).view(), &all);
        assert_eq!(text_raters(&rho), vec![0, 1, 2]);
        // σ from raters {0, 2} of `block()` over alive {1, 3}: (0.25 + 0.75)/2, (0 + 0)/2.
        let alive = set(&[1, 3]);
        let s = visual_scores(block().view(), &[0, 2], &alive);
        assert_eq!(s, vec![f32::NEG_INFINITY, 0.5, f32::NEG_INFINITY, 0.0]);
    }

    #[test]
    fn zero_attention_keeps_the_lowest_indices() {
        check(&Array2::zeros((3, 4)), 15, &[0, 1, 2, 3], Ok(&[2, 3]));
    }

    #[test]
    fn layers_by_hand() {
        let cases: [(usize, &[usize]); 10] = [
            (32, &[2, 6, 15]),
            // 1.5 → 2, 4.5 → 5, 11.25 → 11.
            (24, &[2, 5, 11]),
            // 1.125 → 1, 3.375 → 3, 8.4375 → 8.
            (18, &[1, 3, 8]),
            (16, &[1, 3, 8]),
            // 2.5 → 3, 7.5 → 8, 18.75 → 19.
            (40, &[3, 8, 19]),
            // 0.5 → 1, 1.5 → 2, 3.75 → 4.
            (8, &[1, 2, 4]),
            // 0.25 → 0, 0.75 → 1, 1.875 → 2 ≤ N_L − 2 = 2.
            (4, &[0, 1, 2]),
            // 0.1875 → 0, 0.5625 → 1, 1.40625 → 1: deduplicated.
            (3, &[0, 1]),
            // Everything clamps to N_L − 2 = 0.
            (2, &[0]),
            (64, &[4, 12, 30]),
        ];
        for (layers, expected) in cases {
            assert_eq!(
                scaled_prune_layers(&SPARSEVLM_LAYERS, SPARSEVLM_DEPTH, layers).as_deref(),
                Ok(expected),
                "{layers} layers"
            );
        }
        assert_eq!(
            scaled_prune_layers(&SPARSEVLM_LAYERS, SPARSEVLM_DEPTH, 1),
            Err(MethodsError::PruningDepth {
                method: "SparseVLM",
                layers: 1,
                needed: 2
            })
        );
        for bad in [&[][..], &[6, 2], &[2, 2], &[2, 32]] {
            assert_eq!(
                scaled_prune_layers(bad, 32, 32),
                Err(MethodsError::SparseVlmLayers {
                    layers: bad.to_vec(),
                    reference_depth: 32
                })
            );
        }
    }

    #[test]
    fn budgets_by_hand() {
        let budgets = |r: f64, stages: usize, visual: usize| {
            stage_budgets(Retention::new(r).expect("valid"), stages, visual).expect("valid")
        };
        // 512·0.5^(1/3) = 406.37 → 407, 512·0.5^(2/3) = 322.54 → 323, 512·0.5 = 256.
        assert_eq!(budgets(0.5, 3, 512), vec![407, 323, 256]);
        // 512·0.25^(1/3) = 322.54 → 323, 512·0.25^(2/3) = 203.19 → 204, 128.
        assert_eq!(budgets(0.25, 3, 512), vec![323, 204, 128]);
        // 0.125^(1/3) = 0.5 and 0.125^(2/3) = 0.25 exactly in intent: no rounding up past them.
        assert_eq!(budgets(0.125, 3, 512), vec![256, 128, 64]);
        assert_eq!(budgets(1.0, 3, 256), vec![256, 256, 256]);
        assert_eq!(budgets(0.25, 1, 256), vec![64]);
        // 4·0.5^(1/3) = 3.17 → 4, 4·0.5^(2/3) = 2.52 → 3, 2.
        assert_eq!(budgets(0.5, 3, 4), vec![4, 3, 2]);
        let sparse = SparseVlm::new(18, Retention::new(0.25).expect("valid"), 512).expect("valid");
        assert_eq!(
            (sparse.prune_layers(), sparse.targets(), sparse.visual()),
            (&[1, 3, 8][..], &[323, 204, 128][..], 512)
        );
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let a = block();
        check(
            &a,
            3,
            &[0, 1],
            Err(MethodsError::NotPruningLayer {
                layer: 3,
                prune_layers: vec![2, 6, 15],
            }),
        );
        check(
            &Array2::zeros((2, 5)),
            6,
            &[0],
            Err(MethodsError::PruningVision {
                input: "text_to_vision",
                vision: 5,
                expected: 4,
            }),
        );
        check(
            &Array2::zeros((0, 4)),
            6,
            &[0],
            Err(MethodsError::PruningShape {
                input: "text_to_vision",
                rows: 0,
                cols: 4,
            }),
        );
        let mut nan = block();
        nan[[2, 1]] = f32::NAN;
        let half = Retention::new(0.5).expect("valid");
        let sparse = SparseVlm::new(32, half, 4).expect("valid");
        assert!(matches!(
            sparse.decide(6, nan.view(), &TokenSet::full(4)),
            Err(MethodsError::PruningAttention { row: 2, col: 1, .. })
        ));
        assert_eq!(
            sparse.decide(6, a.view(), &TokenSet::full(5)),
            Err(MethodsError::PruningVision {
                input: "alive",
                vision: 5,
                expected: 4,
            })
        );
        assert_eq!(
            SparseVlm::new(32, half, 0),
            Err(MethodsError::ZeroVisual {
                method: "SparseVLM"
            })
        );
    }

    proptest! {
        #[test]
        fn drops_alive_tokens_down_to_the_target(
            (text, visual, values, alive_mask, noise) in (1usize..6, 1usize..48)
                .prop_flat_map(|(t, v)| (
                    Just(t),
                    Just(v),
                    proptest::collection::vec(0.0f32..1.0, t * v),
                    proptest::collection::vec(any::<bool>(), v),
                    proptest::collection::vec(0.0f32..1.0, t * v),
                )),
            r in 0.05f64..=1.0,
            stage in 0usize..3,
        ) {
            let a = Array2::from_shape_vec((text, visual), values).expect("shape");
            let alive = TokenSet::from_indices(
                visual,
                (0..visual).filter(|&j| alive_mask[j]),
            ).expect("in range");
            let sparse = SparseVlm::new(32, Retention::new(r).expect("valid"), visual).expect("valid");
            let layer = sparse.prune_layers()[stage];
            let target = sparse.targets()[stage];
            let dropped = sparse.decide(layer, a.view(), &alive).expect("valid");
            prop_assert_eq!(dropped.difference(&alive).expect("same universe").len(), 0);
            prop_assert_eq!(alive.len() - dropped.len(), alive.len().min(target));
            // The columns of tokens already gone are not evidence: changing them changes nothing.
            let mut b = a.clone();
            for ((_, j), v) in b.indexed_iter_mut() {
                if !alive.contains(j) {
                    *v = noise[j];
                }
            }
            prop_assert_eq!(sparse.decide(layer, b.view(), &alive).expect("valid"), dropped);
        }

        #[test]
        fn targets_shrink_to_the_budget(r in 0.001f64..=1.0, visual in 1usize..2048, layers in 2usize..80) {
            let retention = Retention::new(r).expect("valid");
            let sparse = SparseVlm::new(layers, retention, visual).expect("valid");
            let t = sparse.targets();
            prop_assert_eq!(t.len(), sparse.prune_layers().len());
            prop_assert!(t.windows(2).all(|w| w[0] >= w[1]));
            prop_assert_eq!(t.last().copied(), Some(retention.keep_count(visual)));
            prop_assert!(t[0] <= visual);
            prop_assert!(sparse.prune_layers().windows(2).all(|w| w[0] < w[1]));
            prop_assert!(sparse.prune_layers().last().is_some_and(|&l| l + 1 < layers));
        }
    }
}
