use tvcache_heads::{
    HeadBudget, ScoreWeights, TaskRule, reuse_tokens, score_summed_heads, select_heads,
    select_task, token_relevance,
};
use tvcache_layers::{
    DepthSchedule, LayersError, SelectionConfig, TvCacheSchedule, VlaCacheSchedule, layer_entropy,
    select_layers, stability_scores,
};
use tvcache_similarity::SimilarityConfig;
use tvcache_types::{
    BackboneInput, BackboneRequest, CaptureRequest, Frame, LayerAttention, Plan, Retention,
    SummedAttention, TextVisionAttention, VisualGrid,
};

use crate::previous_step::LayerInput;
use crate::pruner::Pruner;
use crate::routed::reuse_layers;
use crate::timings::Stopwatch;
use crate::{
    Method, MethodsError, Outcome, PreviousStep, Relevance, ReuseOrder, Routed, RouterConfig,
    RoutingStats, Schedule,
};

/// The per-step decisions of one method, validated for one model and one retention ratio: every
/// method, caching or pruning, is a `Router`.
///
/// Before a step it turns what the previous step left ([`PreviousStep`]) and the current frames
/// into the model's [`Plan`] ([`Router::route`]): `P_static` by patch similarity (§III-B),
/// `P_task` by head-filtered or all-head relevance (§III-C), `P_reuse = P_static \ P_task`, and
/// the layers where `P_reuse` is reused (§III-D, or VLA-Cache's schedule). During the step the
/// model asks it what to capture at each layer ([`Router::request`]) and hands it the visual
/// embeddings before the first layer ([`Router::before_backbone`], DivPrune) and the captured
/// attention after each layer ([`Router::after_layer`], FastV and SparseVLM), where a pruning
/// baseline writes its drops into the plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Router {
    method: Method,
    grid: VisualGrid,
    layers: usize,
    retention: Retention,
    similarity: SimilarityConfig,
    weights: ScoreWeights,
    head_budget: HeadBudget,
    relevance_layer: usize,
    tvcache: TvCacheSchedule,
    vla_cache: VlaCacheSchedule,
    pruner: Option<Pruner>,
    executed_rows: usize,
}

impl Router {
    /// Validates `config` for `method` on a model of `layers` layers over `grid`'s visual tokens,
    /// at retention `retention`.
    ///
    /// Every schedule parameter is checked whatever the method; that `K` reuse layers `d_min`
    /// apart fit into `layers` only for the methods that use TVCache's schedule. The head budget
    /// and the similarity parameters are checked when a step runs (they need `N_H` and frames).
    pub fn new(
        method: Method,
        config: &RouterConfig,
        grid: VisualGrid,
        layers: usize,
        retention: Retention,
    ) -> Result<Self, MethodsError> {
        if layers == 0 {
            return Err(MethodsError::ZeroLayers);
        }
        config.weights.validate()?;
        if config.executed_rows == 0 {
            return Err(MethodsError::MethodParameter {
                method: "router",
                field: "executed_rows",
                value: "0".into(),
                expected: "at least 1",
            });
        }
        let relevance_layer = config.relevance_layer.resolve(layers)?;
        let selection = SelectionConfig::new(config.reuse_layers, config.d_min)?;
        let tvcache = TvCacheSchedule::new(selection, DepthSchedule::new(config.gammas.clone())?)?;
        let vla_cache = VlaCacheSchedule::new(
            config.vla_growth,
            config.vla_layers.clone(),
            config.vla_reference_depth,
        )?;
        let uses_tvcache_schedule = matches!(method.mechanisms(), Some((_, Schedule::TvCache)));
        if uses_tvcache_schedule && selection.layers_needed() > layers {
            return Err(LayersError::Infeasible {
                k: selection.k(),
                d_min: selection.d_min(),
                needed: selection.layers_needed(),
                layers,
            }
            .into());
        }
        let pruner = method
            .pruning()
            .map(|p| Pruner::new(p, layers, grid, retention, config.executed_rows))
            .transpose()?;
        Ok(Router {
            method,
            grid,
            layers,
            retention,
            similarity: config.similarity,
            weights: config.weights,
            head_budget: config.head_budget,
            relevance_layer,
            tvcache,
            vla_cache,
            pruner,
            executed_rows: config.executed_rows,
        })
    }

    /// The method this router runs.
    pub fn method(&self) -> Method {
        self.method
    }

    /// The visual grid.
    pub fn grid(&self) -> VisualGrid {
        self.grid
    }

    /// The model depth `N_L`.
    pub fn layers(&self) -> usize {
        self.layers
    }

    /// The retention ratio `r`.
    pub fn retention(&self) -> Retention {
        self.retention
    }

    /// The layer whose attention ranks the tokens by relevance.
    pub fn relevance_layer(&self) -> usize {
        self.relevance_layer
    }

    /// What the model must capture at `layer` of this step's forward: what the next step's
    /// routing reads (the per-head block of the relevance layer; every layer's head mean for
    /// TVCache's schedule or full entropy for VLA-Cache's) and what a pruning baseline decides on
    /// inside this step.
    pub fn request(&self, layer: usize) -> CaptureRequest {
        let routing = match self.method.mechanisms() {
            None => CaptureRequest::NONE,
            Some((_, schedule)) => CaptureRequest {
                per_head: layer == self.relevance_layer,
                head_mean: schedule == Schedule::TvCache,
                full_entropy: schedule == Schedule::VlaCache,
                ..CaptureRequest::NONE
            },
        };
        let pruning = self
            .pruner
            .as_ref()
            .map_or(CaptureRequest::NONE, |p| p.request(layer));
        routing.union(pruning)
    }

    /// What [`Router::before_backbone`] reads of the step's input (DivPrune the visual
    /// embeddings), so the model copies only that to the host.
    pub fn backbone_request(&self) -> BackboneRequest {
        self.pruner
            .as_ref()
            .map_or(BackboneRequest::NONE, Pruner::backbone_request)
    }

    /// The decision before the first layer, on what [`Router::backbone_request`] asked of the
    /// step's input: DivPrune drops all but a diverse `⌈r·L_v⌉` from layer 0. A no-op for every
    /// method that asks nothing.
    pub fn before_backbone(
        &mut self,
        frames: &[Frame<'_>],
        input: BackboneInput,
        plan: &mut Plan,
    ) -> Result<(), MethodsError> {
        match &mut self.pruner {
            Some(p) => p.before_backbone(frames, input, plan),
            None => Ok(()),
        }
    }

    /// The decision after `layer`, on what was captured there: FastV after `K − 1`, SparseVLM
    /// after each of its pruning layers drop tokens from the deeper layers. A no-op elsewhere
    /// and for every other method.
    pub fn after_layer(
        &mut self,
        layer: usize,
        attention: &LayerAttention,
        plan: &mut Plan,
    ) -> Result<(), MethodsError> {
        match &mut self.pruner {
            Some(p) => p.after_layer(layer, attention, plan),
            None => Ok(()),
        }
    }

    /// Records what the finished step leaves for the next: its frames, the action chunk the
    /// policy predicted (robot units, `[chunk][action_dim]`) and the plan it executed. The
    /// methods that carry state across steps (history, windows, motion) update it here; the
    /// others keep nothing.
    pub fn end_step(
        &mut self,
        frames: &[Frame<'_>],
        actions: &[Vec<f32>],
        plan: &Plan,
    ) -> Result<(), MethodsError> {
        match &mut self.pruner {
            Some(p) => p.end_step(frames, actions, plan, self.executed_rows),
            None => Ok(()),
        }
    }

    /// The chunk to act with instead of running this step (FlashVLA's action reuse: the last
    /// two computed steps agreed in action and kept tokens), or `None`: run the forward. A
    /// caller that acts with it calls [`Router::action_reused`] instead of
    /// [`Router::end_step`].
    pub fn reused_actions(&self) -> Option<Vec<Vec<f32>>> {
        self.pruner.as_ref().and_then(Pruner::reused_actions)
    }

    /// Records that this step acted with [`Router::reused_actions`]'s chunk without a forward.
    pub fn action_reused(&mut self) {
        if let Some(p) = &mut self.pruner {
            p.action_reused();
        }
    }

    /// Starts an episode: forgets every state carried across steps, so the router behaves as a
    /// fresh one.
    pub fn reset(&mut self) {
        if let Some(p) = &mut self.pruner {
            p.reset();
        }
    }

    /// Routes one step: `previous` is what the previous step left (`None` on the first step of
    /// an episode), `current` this step's frames, one per camera.
    ///
    /// Vanilla, the first step and a step whose previous attention was not captured get the
    /// compute-all plan; their frames are not read.
    pub fn route(
        &self,
        previous: Option<&PreviousStep<'_>>,
        current: &[Frame<'_>],
    ) -> Result<Routed, MethodsError> {
        let mut clock = Stopwatch::start();
        let Some((relevance, schedule)) = self.method.mechanisms() else {
            return Ok(self.compute_all(Outcome::Vanilla, clock));
        };
        let Some(previous) = previous else {
            return Ok(self.compute_all(Outcome::FirstStep, clock));
        };
        let visual = self.grid.num_tokens();
        let Some(attention) =
            previous.attention(schedule, self.relevance_layer, visual, self.layers)?
        else {
            return Ok(self.compute_all(Outcome::NoAttention, clock));
        };
        clock.skip();

        // §III-B: the static candidates, similarity descending.
        let p_static =
            self.similarity
                .static_tokens(previous.frames, current, &self.grid, self.retention)?;
        clock.lap(|t| &mut t.patch_similarity);

        // §III-C: the head set M_l. Head filtering checks the block's values in the pass that
        // scores it; without it, the check is a pass of its own (bookkeeping).
        let (c, heads) = match relevance {
            Relevance::AllHeads => {
                let c = TextVisionAttention::new(attention.per_head)?;
                clock.skip();
                (c, (0..c.heads()).collect())
            }
            Relevance::FilteredHeads => {
                let summed = SummedAttention::new(attention.per_head)?;
                let scores: Vec<f32> = score_summed_heads(&summed, self.weights)?
                    .iter()
                    .map(|h| h.score)
                    .collect();
                (summed.attention(), select_heads(&scores, self.head_budget)?)
            }
        };
        clock.lap(|t| &mut t.head_filtering);

        // §III-C: V_j over M_l, P_task, and P_reuse in the order the schedule consumes.
        let v = token_relevance(&c, &heads)?;
        let p_task = select_task(&v, TaskRule::Keep(self.retention))?;
        let mut p_reuse = reuse_tokens(&p_static.ordered, &p_task)?;
        if schedule.reuse_order() == ReuseOrder::Ascending {
            p_reuse.sort_unstable();
        }
        clock.lap(|t| &mut t.token_selection);

        // §III-D (or VLA-Cache's schedule): where P_reuse is reused.
        let (plan, entropies, layer_choice) = match attention.layers {
            LayerInput::HeadMean(blocks) => {
                let entropies = blocks
                    .iter()
                    .map(|block| layer_entropy(*block))
                    .collect::<Result<Vec<f32>, _>>()?;
                let scores = stability_scores(&entropies)?;
                let choice = select_layers(&scores, self.tvcache.selection())?;
                clock.lap(|t| &mut t.layer_selection);
                let plan =
                    self.tvcache
                        .depth()
                        .plan(choice.layers(), self.layers, visual, &p_reuse)?;
                (plan, entropies, Some(choice))
            }
            LayerInput::FullEntropy(entropies) => {
                let plan = self.vla_cache.plan(&entropies, visual, &p_reuse)?;
                clock.lap(|t| &mut t.layer_selection);
                (plan, entropies, None)
            }
        };

        let stats = RoutingStats {
            outcome: Outcome::Routed,
            relevance_layer: Some(self.relevance_layer),
            p_static: p_static.ordered,
            similarity: p_static.similarity,
            heads,
            p_task,
            p_reuse,
            entropies,
            layer_choice,
            reuse_layers: reuse_layers(&plan),
        };
        Ok(Routed {
            plan,
            timings: clock.stop(),
            stats,
        })
    }

    fn compute_all(&self, outcome: Outcome, clock: Stopwatch) -> Routed {
        let visual = self.grid.num_tokens();
        let plan = Plan::compute_all(self.layers, visual);
        let stats = RoutingStats::compute_all(outcome, visual);
        Routed {
            plan,
            timings: clock.stop(),
            stats,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SparseVlm;
    use crate::fixture::{Scenario, random_case};
    use proptest::prelude::*;
    use std::time::Duration;
    use tvcache_heads::HeadFilter;
    use tvcache_types::{Fate, TextVisionAttention};

    fn router(method: Method) -> Router {
        Scenario::new().router(method).expect("valid router")
    }

    /// What the hand-built scenario must give for `method`: `P_static`, `M_l`, `P_task`,
    /// `P_reuse` and, per token, the first layer of its reuse.
    struct Expected {
        p_static: &'static [usize],
        heads: &'static [usize],
        p_task: &'static [usize],
        p_reuse: &'static [usize],
        reuse_from: [Option<usize>; 8],
    }

    fn check(method: Method, expected: Expected) {
        let s = Scenario::new();
        let routed = s.route(&router(method)).expect("valid scenario");
        let st = &routed.stats;
        assert_eq!(st.outcome, Outcome::Routed, "{method}");
        assert_eq!(st.p_static, expected.p_static, "{method}: P_static");
        assert_eq!(st.heads, expected.heads, "{method}: M_l");
        assert_eq!(st.p_task.as_slice(), expected.p_task, "{method}: P_task");
        assert_eq!(st.p_reuse, expected.p_reuse, "{method}: P_reuse");
        let reuse_from: Vec<Option<usize>> = (0..8).map(|j| routed.plan.reuse_start(j)).collect();
        assert_eq!(reuse_from, expected.reuse_from, "{method}: reuse starts");
        assert!(
            (0..8).all(|j| routed.plan.drop_start(j).is_none()),
            "no drops"
        );
    }

    // The scenario (see `fixture.rs`): 8 tokens, 8 layers, 4 heads, r = 0.25.
    // P_static (budget ⌊0.75·8⌋ = 6) = [1, 4, 6, 3, 0, 5]: tokens 1 and 4 unchanged (tie, lower
    // index first), then by growing perturbation; token 2 is a candidate cut by the budget, 7 is
    // not a candidate.
    // Filtered heads: S = 0.15 for the one-hot heads 0, 1 and −0.174 for the diffuse heads 2, 3;
    // ⌈14/32·4⌉ = 2 heads → M = [0, 1], V = 0.3 on tokens 3 and 4 → P_task = {3, 4}.
    // All heads: V = 0.25 on tokens 0, 2, 6 and 0.15 on 3, 4 → top ⌈0.25·8⌉ = 2: {0, 2}.
    // TVCache's layers: E = [ln 8, ln 2, ln 4, 0, ln 6, ln 3, ln 8, ln 4] → R = [0, .667, .333,
    // 1, .138, .472, 0, .333] → greedy {3, 1, 5, 7}; counts ⌊γ·|P_reuse|⌋.
    // VLA-Cache's layers {2, 6, 9, 11} of 32 → {1, 2, 3} of 8; full entropies [1, .5, 0, 0, 1, 1,
    // 1, 1] → R = [0, .5, 1, 1, 0, …] → damped p1 = .275, p2 = .67375, p3 = .8531875;
    // k_l = max(1, ⌊p_l·|P_reuse|⌋).

    #[test]
    fn vla_cache_by_hand() {
        // P_reuse = {1, 4, 6, 3, 5} ascending = [1, 3, 4, 5, 6]; k = 1, ⌊3.37⌋ = 3, ⌊4.27⌋ = 4:
        // token 1 from layer 1, tokens 3 and 4 from 2, token 5 from 3; token 6 never.
        check(
            Method::VlaCache,
            Expected {
                p_static: &[1, 4, 6, 3, 0, 5],
                heads: &[0, 1, 2, 3],
                p_task: &[0, 2],
                p_reuse: &[1, 3, 4, 5, 6],
                reuse_from: [None, Some(1), None, Some(2), Some(2), Some(3), None, None],
            },
        );
    }

    #[test]
    fn tvcache_by_hand() {
        // P_reuse = [1, 6, 0, 5] in P_static order; ⌊.5·4⌋ = 2, ⌊.65·4⌋ = 2, ⌊.8·4⌋ = 3, 4:
        // tokens 1 and 6 from layer 1, none new at 3, token 0 from 5, token 5 from 7.
        check(
            Method::TvCache,
            Expected {
                p_static: &[1, 4, 6, 3, 0, 5],
                heads: &[0, 1],
                p_task: &[3, 4],
                p_reuse: &[1, 6, 0, 5],
                reuse_from: [Some(5), Some(1), None, None, None, Some(7), Some(1), None],
            },
        );
    }

    #[test]
    fn ablations_by_hand() {
        // +head: P_task {3, 4}, ascending P_reuse [0, 1, 5, 6]; k = 1, ⌊2.695⌋ = 2, ⌊3.41⌋ = 3.
        check(
            Method::VlaCacheHead,
            Expected {
                p_static: &[1, 4, 6, 3, 0, 5],
                heads: &[0, 1],
                p_task: &[3, 4],
                p_reuse: &[0, 1, 5, 6],
                reuse_from: [Some(1), Some(2), None, None, None, Some(3), None, None],
            },
        );
        // +layer: P_task {0, 2}, P_reuse [1, 4, 6, 3, 5]; ⌊2.5⌋ = 2, ⌊3.25⌋ = 3, 4, 5 at 1, 3, 5, 7.
        check(
            Method::VlaCacheLayer,
            Expected {
                p_static: &[1, 4, 6, 3, 0, 5],
                heads: &[0, 1, 2, 3],
                p_task: &[0, 2],
                p_reuse: &[1, 4, 6, 3, 5],
                reuse_from: [
                    None,
                    Some(1),
                    None,
                    Some(5),
                    Some(1),
                    Some(7),
                    Some(3),
                    None,
                ],
            },
        );
    }

    #[test]
    fn ablations_differ_from_both_parents() {
        let s = Scenario::new();
        let plan = |m| s.route(&router(m)).expect("valid").plan;
        let (vla, tv) = (plan(Method::VlaCache), plan(Method::TvCache));
        for ablation in [Method::VlaCacheHead, Method::VlaCacheLayer] {
            let p = plan(ablation);
            assert_ne!(p, vla, "{ablation} equals vla-cache");
            assert_ne!(p, tv, "{ablation} equals tvcache");
        }
    }

    #[test]
    fn tvcache_never_reuses_what_the_focused_heads_attend() {
        // Tokens 3 and 4 are static, and the one-hot heads 0 and 1 put all their attention on
        // them; the diffuse heads outvote them in the all-head mean.
        let s = Scenario::new();
        let reused = |m, token| {
            let plan = s.route(&router(m)).expect("valid").plan;
            (0..8).any(|l| plan.fate(l, token) == Fate::Reuse)
        };
        for token in [3, 4] {
            assert!(!reused(Method::TvCache, token), "tvcache reuses {token}");
            assert!(!reused(Method::VlaCacheHead, token), "+head reuses {token}");
            assert!(reused(Method::VlaCache, token), "vla-cache keeps {token}");
        }
    }

    #[test]
    fn stats_name_the_layers() {
        let s = Scenario::new();
        let tv = s.route(&router(Method::TvCache)).expect("valid").stats;
        let choice = tv.layer_choice.expect("TVCache's schedule ran");
        assert_eq!(choice.layers(), &[1, 3, 5, 7]);
        // No token joins at layer 3 (⌊.65·4⌋ = ⌊.5·4⌋), so reuse begins at 1, 5 and 7 only.
        assert_eq!(tv.reuse_layers, [1, 5, 7]);
        assert_eq!(tv.relevance_layer, Some(3), "⌊15·8/32⌋");
        assert_eq!(tv.entropies.len(), 8);
        assert!(tv.entropies[3].abs() < 1e-6, "one-hot layer");
        let vla = s.route(&router(Method::VlaCache)).expect("valid").stats;
        assert_eq!(
            (&vla.layer_choice, &vla.reuse_layers),
            (&None, &vec![1, 2, 3])
        );
        assert_eq!(vla.entropies, s.full_entropy);
        assert_eq!(
            (vla.static_count(), vla.task_count(), vla.reuse_count()),
            (6, 2, 5)
        );
    }

    #[test]
    fn vanilla_is_compute_all() {
        let s = Scenario::new();
        let r = router(Method::Vanilla);
        let routed = s.route(&r).expect("vanilla never fails");
        assert_eq!(routed.plan, Plan::compute_all(8, 8));
        assert_eq!(routed.stats, RoutingStats::compute_all(Outcome::Vanilla, 8));
        let t = routed.timings;
        let routing = [
            t.patch_similarity,
            t.head_filtering,
            t.token_selection,
            t.layer_selection,
        ];
        assert_eq!(routing, [Duration::ZERO; 4], "no routing at all");
        assert!((0..8).all(|l| !r.request(l).any()), "nothing captured");
        // Not even the frames are read: a vanilla step with no frames is fine.
        assert!(r.route(None, &[]).is_ok());
    }

    #[test]
    fn first_step_and_missing_attention_compute_all() {
        let s = Scenario::new();
        let (prev, cur) = (s.prev_frames(), s.cur_frames());
        for method in [
            Method::VlaCache,
            Method::TvCache,
            Method::VlaCacheHead,
            Method::VlaCacheLayer,
        ] {
            let r = router(method);
            let first = r.route(None, &cur).expect("first step");
            assert_eq!(first.plan, Plan::compute_all(8, 8), "{method}");
            assert_eq!(first.stats.outcome, Outcome::FirstStep);
            let bare = r
                .route(Some(&PreviousStep::frames_only(&prev)), &cur)
                .expect("frames only");
            assert_eq!(bare.plan, Plan::compute_all(8, 8), "{method}");
            assert_eq!(bare.stats.outcome, Outcome::NoAttention);
            // Relevance present, but not what this method's schedule reads.
            let tvcache_schedule = matches!(method.mechanisms(), Some((_, Schedule::TvCache)));
            let other = s.capture(r.relevance_layer(), !tvcache_schedule, tvcache_schedule);
            let previous = PreviousStep {
                frames: &prev,
                capture: &other,
            };
            let routed = r
                .route(Some(&previous), &cur)
                .expect("other schedule's input");
            assert_eq!(routed.stats.outcome, Outcome::NoAttention, "{method}");
            // The per-head block at another layer than the relevance layer is not relevance.
            let elsewhere = s.capture(r.relevance_layer() + 1, true, true);
            let previous = PreviousStep {
                frames: &prev,
                capture: &elsewhere,
            };
            let routed = r.route(Some(&previous), &cur).expect("no relevance block");
            assert_eq!(routed.stats.outcome, Outcome::NoAttention, "{method}");
        }
    }

    #[test]
    fn requests_per_method() {
        // (per_head, head_mean, action_mean, full_entropy) at every layer of 8.
        let requests = |m| -> Vec<(bool, bool, bool, bool)> {
            let r = router(m);
            (0..8)
                .map(|l| r.request(l))
                .map(|q| (q.per_head, q.head_mean, q.action_mean, q.full_entropy))
                .collect()
        };
        let at = |layers: &[usize], f: fn(bool) -> (bool, bool, bool, bool)| {
            (0..8).map(|l| f(layers.contains(&l))).collect::<Vec<_>>()
        };
        // The relevance layer is 3 = ⌊15·8/32⌋.
        assert_eq!(
            requests(Method::Vanilla),
            at(&[], |_| (false, false, false, false))
        );
        for m in [Method::VlaCache, Method::VlaCacheHead] {
            assert_eq!(requests(m), at(&[3], |x| (x, false, false, true)), "{m}");
        }
        for m in [Method::TvCache, Method::VlaCacheLayer] {
            assert_eq!(requests(m), at(&[3], |x| (x, true, false, false)), "{m}");
        }
        // FastV ranks with layer K − 1 = 1; SparseVLM prunes after {2, 6, 15} of 32 → {0, 2, 4}
        // of 8 (`scaled_prune_layers`); DivPrune reads the embeddings, no attention.
        assert_eq!(
            requests(Method::FastV),
            at(&[1], |x| (false, false, x, false))
        );
        let sparse = SparseVlm::new(8, s_retention(), 8).expect("valid");
        assert_eq!(
            requests(Method::SparseVlm),
            at(sparse.prune_layers(), |x| (false, x, false, false))
        );
        assert_eq!(
            requests(Method::DivPrune),
            at(&[], |_| (false, false, false, false))
        );
        // Before the backbone on a fresh router: DivPrune and FastVLA read the embeddings; ADP
        // starts in a fine phase and VLA-Pruner with an empty history, so neither reads yet.
        let reads = |m| router(m).backbone_request();
        let embeddings: Vec<Method> = Method::ALL
            .into_iter()
            .filter(|&m| reads(m).embeddings)
            .collect();
        assert_eq!(embeddings, [Method::DivPrune, Method::FastVla]);
        assert!(
            Method::ALL
                .iter()
                .all(|&m| !reads(m).text_vision_qk && !reads(m).normed)
        );
    }

    fn s_retention() -> Retention {
        Scenario::new().retention
    }

    #[test]
    fn mismatched_inputs_are_typed_errors() {
        let err = |method, edit: fn(&mut Scenario)| {
            let mut s = Scenario::new();
            let r = router(method);
            edit(&mut s);
            s.route(&r).expect_err("mismatched input")
        };
        // One shape error end to end; the others are checked in `previous_step.rs`.
        assert_eq!(
            err(Method::TvCache, |s| {
                s.head_mean.pop();
                s.full_entropy.pop();
            }),
            MethodsError::HeadMeanCount {
                blocks: 7,
                layers: 8
            }
        );
        // A NaN entropy reaches VLA-Cache's schedule, which names the layer.
        assert!(matches!(
            err(Method::VlaCacheHead, |s| s.full_entropy[2] = f32::NAN),
            MethodsError::Layers(LayersError::Entropy { layer: 2, .. })
        ));
        // A current frame from another camera size.
        let s = Scenario::new();
        let small = vec![0u8; 2 * 2 * 3];
        let wrong = [Frame::new(2, 2, &small).expect("2·2·3 bytes")];
        let prev = s.prev_frames();
        let capture = s.full_capture(&router(Method::TvCache));
        let previous = PreviousStep {
            frames: &prev,
            capture: &capture,
        };
        let e = router(Method::TvCache)
            .route(Some(&previous), &wrong)
            .expect_err("wrong frame");
        assert!(matches!(e, MethodsError::Similarity(_)), "{e:?}");
        // Two current frames for a one-camera grid.
        let cur = s.cur_frames();
        let two = [cur[0], cur[0]];
        let e = router(Method::VlaCache)
            .route(Some(&previous), &two)
            .expect_err("two cameras");
        assert!(matches!(e, MethodsError::Similarity(_)), "{e:?}");
        // A head budget larger than N_H = 4.
        let mut s = Scenario::new();
        s.config.head_budget = HeadBudget::Count(5);
        let r = s.router(Method::TvCache).expect("checked per step");
        assert!(matches!(s.route(&r), Err(MethodsError::Heads(_))));
    }

    #[test]
    fn invalid_configurations_are_typed_errors() {
        let s = Scenario::new();
        let new = |method, config: &RouterConfig, layers| {
            Router::new(method, config, s.grid, layers, s.retention)
        };
        let config = RouterConfig::default();
        assert_eq!(
            new(Method::Vanilla, &config, 0),
            Err(MethodsError::ZeroLayers)
        );
        // A caller that executes no row of a chunk.
        let none_executed = RouterConfig {
            executed_rows: 0,
            ..RouterConfig::default()
        };
        assert!(matches!(
            new(Method::Adp, &none_executed, 8),
            Err(MethodsError::MethodParameter {
                field: "executed_rows",
                ..
            })
        ));
        // K = 4 layers 2 apart need 7: a 5-layer model is too shallow for TVCache's schedule,
        // not for VLA-Cache's.
        assert_eq!(
            new(Method::VlaCacheLayer, &config, 5),
            Err(MethodsError::Layers(LayersError::Infeasible {
                k: 4,
                d_min: 2,
                needed: 7,
                layers: 5
            }))
        );
        assert!(new(Method::VlaCache, &config, 5).is_ok());
        let bad_gammas = RouterConfig {
            gammas: vec![0.5, 0.65, 0.8, 0.9],
            ..RouterConfig::default()
        };
        assert_eq!(
            new(Method::Vanilla, &bad_gammas, 8),
            Err(MethodsError::Layers(LayersError::GammaLast { value: 0.9 }))
        );
        let fixed = RouterConfig {
            relevance_layer: crate::RelevanceLayer::Fixed(8),
            ..RouterConfig::default()
        };
        assert_eq!(
            new(Method::TvCache, &fixed, 8),
            Err(MethodsError::RelevanceLayer {
                layer: 8,
                layers: 8
            })
        );
        let bad_growth = RouterConfig {
            vla_growth: 1.5,
            ..RouterConfig::default()
        };
        assert_eq!(
            new(Method::TvCache, &bad_growth, 8),
            Err(MethodsError::Layers(LayersError::Growth { value: 1.5 }))
        );
        let bad_weight = RouterConfig {
            weights: ScoreWeights {
                alpha: 0.5,
                beta: f32::INFINITY,
            },
            ..RouterConfig::default()
        };
        assert!(matches!(
            new(Method::TvCache, &bad_weight, 8),
            Err(MethodsError::Heads(_))
        ));
    }

    const ROUTED: [Method; 4] = [
        Method::VlaCache,
        Method::TvCache,
        Method::VlaCacheHead,
        Method::VlaCacheLayer,
    ];

    proptest! {
        #[test]
        fn routed_plans_are_safe(case in random_case()) {
            let visual = case.grid.num_tokens();
            let budget = case.retention.static_budget(visual);
            for method in ROUTED {
                let routed = case.route(method).expect("valid case");
                let (plan, st) = (&routed.plan, &routed.stats);
                prop_assert_eq!(st.outcome, Outcome::Routed);
                prop_assert!(st.p_static.len() <= budget, "|P_static| ≤ k");
                prop_assert_eq!(st.p_task.len(), case.retention.keep_count(visual));
                prop_assert!(st.p_reuse.iter().all(|&j| !st.p_task.contains(j)), "P_reuse ∩ P_task = ∅");
                prop_assert!(st.p_reuse.iter().all(|j| st.p_static.contains(j)), "P_reuse ⊆ P_static");
                for layer in 0..case.layers {
                    let reused = plan.tokens_with(layer, Fate::Reuse);
                    prop_assert!(reused.len() <= budget, "{} reused at layer {}", reused.len(), layer);
                    prop_assert!(reused.iter().all(|j| st.p_reuse.contains(&j)), "reused ⊆ P_reuse");
                }
                for token in 0..visual {
                    // Nested: once a token stops being computed it is never computed again.
                    let fates: Vec<Fate> = (0..case.layers).map(|l| plan.fate(l, token)).collect();
                    prop_assert!(
                        fates.windows(2).all(|w| w[0] == Fate::Compute || w[1] != Fate::Compute),
                        "token {} fates {:?}", token, fates
                    );
                }
                match method.mechanisms().map(|(_, s)| s.reuse_order()) {
                    Some(ReuseOrder::Ascending) => {
                        prop_assert!(st.p_reuse.windows(2).all(|w| w[0] < w[1]), "ascending");
                    }
                    _ => {
                        let in_static: Vec<usize> =
                            st.p_static.iter().copied().filter(|j| st.p_reuse.contains(j)).collect();
                        prop_assert_eq!(&in_static, &st.p_reuse, "P_static order");
                    }
                }
            }
        }

        #[test]
        fn composition_equals_the_algorithm_crates_bundles(case in random_case()) {
            let visual = case.grid.num_tokens();
            let c = TextVisionAttention::new(case.per_head.view()).expect("valid");
            for method in ROUTED {
                let routed = case.route(method).expect("valid case");
                let Some((relevance, schedule)) = method.mechanisms() else { continue };
                let filter = match relevance {
                    Relevance::AllHeads => HeadFilter::all_heads(TaskRule::Keep(case.retention)),
                    Relevance::FilteredHeads => HeadFilter::new(case.retention),
                };
                let selection = filter.select(&c).expect("valid block");
                prop_assert_eq!(&routed.stats.p_task, &selection.task, "{}", method);
                prop_assert_eq!(&routed.stats.heads, &selection.heads, "{}", method);
                let p_reuse = &routed.stats.p_reuse;
                let plan = match schedule {
                    Schedule::TvCache => {
                        let entropies: Vec<f32> = case.head_mean.iter()
                            .map(|b| layer_entropy(b.view()).expect("valid block"))
                            .collect();
                        TvCacheSchedule::default().plan(&entropies, visual, p_reuse).expect("valid").plan
                    }
                    Schedule::VlaCache => VlaCacheSchedule::default()
                        .plan(&case.full_entropy, visual, p_reuse)
                        .expect("valid"),
                };
                prop_assert_eq!(&routed.plan, &plan, "{}", method);
            }
        }
    }
}
