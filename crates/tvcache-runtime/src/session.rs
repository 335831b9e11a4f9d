use std::sync::Arc;
use std::time::{Duration, Instant};

use tvcache_methods::{Method, PreviousStep, Router, RouterConfig, RoutingStats, RoutingTimings};
use tvcache_model::flops::FlopCount;
use tvcache_model::{KvCache, NoProbe, Vla};
use tvcache_types::{Capture, CaptureRequest, Frame, Plan, Retention};

use crate::probe::StepProbe;
use crate::{Observation, RuntimeError, StepOutput, StepTimings};

/// One policy serving one stream of observations with one method: the model, the router, the
/// cache, and what the previous step left for routing the next.
///
/// Build one per episode stream (a replay, a connection) and call [`PolicySession::step`] once
/// per query; [`PolicySession::reset`] starts a new episode, after which the session behaves as
/// a fresh one.
#[derive(Debug)]
pub struct PolicySession {
    model: Arc<Vla>,
    router: Router,
    cache: KvCache,
    /// Captured at every layer besides what the router asks (e.g. for an evaluation).
    extra: CaptureRequest,
    /// The previous step's frames (height, width, pixels), empty on the first step.
    previous: Vec<(usize, usize, Vec<u8>)>,
    /// What the previous step's forward captured; `None` on the first step.
    capture: Option<Capture>,
    /// The last instruction and its prompt ids.
    prompt: Option<(String, Vec<usize>)>,
    /// With [`PolicySession::with_capture_cost`]: a second cache in the same state as `cache`,
    /// on which the same plan runs again with nothing captured.
    twin: Option<KvCache>,
    /// Steps since the episode began, which decide which of the two forwards goes first.
    turns: usize,
}

/// What a capture-free twin forward ran and gave.
struct Twin {
    /// Its model time.
    model: Duration,
    /// The plan as executed (the cache's refusals applied).
    plan: Plan,
    /// Its action chunk.
    actions: Vec<Vec<f32>>,
}

impl Twin {
    /// Runs `plan` on `cache` (the twin cache) with nothing captured and nothing decided.
    fn run(
        model: &Vla,
        cache: &mut KvCache,
        input: &tvcache_model::Observation<'_>,
        mut plan: Plan,
    ) -> Result<Twin, tvcache_model::ModelError> {
        let start = Instant::now();
        let out = model.step(input, &mut plan, cache, &mut NoProbe)?;
        Ok(Twin {
            model: start.elapsed(),
            plan,
            actions: out.actions,
        })
    }
}

impl PolicySession {
    /// A session of `method` at `retention` on `model`, with the routing parameters of
    /// `config`. Every method, caching or pruning, is built here the same way.
    pub fn new(
        model: Arc<Vla>,
        method: Method,
        config: &RouterConfig,
        retention: Retention,
    ) -> Result<Self, RuntimeError> {
        let grid = model.config().grid;
        let router = Router::new(
            method,
            config,
            grid,
            model.backbone.config().layers,
            retention,
        )?;
        let cache = model.backbone.new_cache(grid.num_tokens(), None)?;
        Ok(PolicySession {
            model,
            router,
            cache,
            extra: CaptureRequest::NONE,
            previous: Vec::new(),
            capture: None,
            prompt: None,
            twin: None,
            turns: 0,
        })
    }

    /// Also measures what the captures cost ([`StepTimings::capture_free`]): every step that
    /// runs a forward runs it twice, the method's (timed as `model`) and the same plan's on a
    /// second cache in the same state with nothing captured and nothing decided (timed as
    /// `capture_free`). The two take turns at going first where the plan is known before the
    /// forward (Vanilla and the caching methods); a pruning baseline's plan is only known after
    /// its forward has decided, so its twin always runs second. The twin ends in the state the
    /// method's forward left (the same plan on the same cache), so the actions, the cache and
    /// everything the next step reads are those of a session without it. Each step checks it:
    /// the twin's plan and actions must be the method's, bit for bit, or the step carries no
    /// `capture_free` (and the twin is copied from the cache again).
    pub fn with_capture_cost(mut self, on: bool) -> Self {
        self.set_capture_cost(on);
        self
    }

    /// Turns [`PolicySession::with_capture_cost`] on or off from the next step on.
    pub fn set_capture_cost(&mut self, on: bool) {
        self.twin = on.then(|| self.cache.clone());
        self.turns = 0;
    }

    /// Also captures `extra` at every layer of every step (readable with
    /// [`PolicySession::capture`]); the method's own routing is unchanged.
    pub fn with_capture(mut self, extra: CaptureRequest) -> Self {
        self.extra = extra;
        self
    }

    /// The policy.
    pub fn model(&self) -> &Arc<Vla> {
        &self.model
    }

    /// The method's router.
    pub fn router(&self) -> &Router {
        &self.router
    }

    /// What the last step captured, which the next step's routing reads; `None` before the
    /// first step of an episode.
    pub fn capture(&self) -> Option<&Capture> {
        self.capture.as_ref()
    }

    /// Starts a new episode: the cache is invalidated and nothing of the previous steps is read
    /// again, so the next step computes everything.
    pub fn reset(&mut self) {
        self.cache.reset();
        if let Some(twin) = &mut self.twin {
            twin.reset();
        }
        self.turns = 0;
        self.router.reset();
        self.previous.clear();
        self.capture = None;
    }

    /// Runs one query: routes it from the previous step, executes the plan (with the router's
    /// in-forward decisions), and keeps its frames and capture for the next query.
    pub fn step(&mut self, obs: &Observation<'_>) -> Result<StepOutput, RuntimeError> {
        if let Some(actions) = self.router.reused_actions() {
            return self.reuse_actions(actions);
        }
        let routed = match &self.capture {
            None => self.router.route(None, obs.frames)?,
            Some(capture) => {
                let frames = self
                    .previous
                    .iter()
                    .map(|(h, w, pixels)| Frame::new(*h, *w, pixels))
                    .collect::<Result<Vec<_>, _>>()?;
                let previous = PreviousStep {
                    frames: &frames,
                    capture,
                };
                self.router.route(Some(&previous), obs.frames)?
            }
        };
        if self
            .prompt
            .as_ref()
            .is_none_or(|(text, _)| text != obs.instruction)
        {
            let ids = self.model.encode(obs.instruction);
            self.prompt = Some((obs.instruction.to_owned(), ids));
        }
        let prompt = self
            .prompt
            .as_ref()
            .map_or(&[][..], |(_, ids)| ids.as_slice());
        let input = tvcache_model::Observation {
            frames: obs.frames,
            prompt,
            proprio: obs.proprio,
        };
        let mut plan = routed.plan;
        // The twin goes first every other pair of steps, where the plan is known before the
        // forward: with a caller that alternates another forward before and after the step
        // (the replay's paired Vanilla), the four orders then come in turn.
        let twin_first = self.twin.is_some()
            && (self.turns / 2) % 2 == 1
            && self.router.method().pruning().is_none();
        self.turns += 1;
        let first = match self.twin.as_mut().filter(|_| twin_first) {
            Some(cache) => match Twin::run(&self.model, cache, &input, plan.clone()) {
                Ok(twin) => Some(twin),
                Err(e) => {
                    self.reset();
                    return Err(e.into());
                }
            },
            None => None,
        };
        let mut capture = self.capture.take().unwrap_or_default();
        capture.clear();
        let mut probe = StepProbe {
            router: &mut self.router,
            frames: obs.frames,
            extra: self.extra,
            capture: &mut capture,
            decisions: Duration::ZERO,
        };
        let start = Instant::now();
        let out = self
            .model
            .step(&input, &mut plan, &mut self.cache, &mut probe);
        let elapsed = start.elapsed();
        let decisions = probe.decisions;
        let out = match out {
            Ok(out) => out,
            Err(e) => {
                // The cache may hold a half-written step: what follows starts afresh.
                self.reset();
                return Err(e.into());
            }
        };
        if let Err(e) = self.router.end_step(obs.frames, &out.actions, &plan) {
            self.reset();
            return Err(e.into());
        }
        let mut capture_free = None;
        if let Some(cache) = self.twin.as_mut() {
            let twin = match first {
                Some(twin) => twin,
                None => match Twin::run(&self.model, cache, &input, plan.clone()) {
                    Ok(twin) => twin,
                    Err(e) => {
                        self.reset();
                        return Err(e.into());
                    }
                },
            };
            // The same plan on the same state gives the same bits: then the twin did the
            // method's work, less the captures, and holds the state the step left. Otherwise
            // (not expected) nothing is measured for this step and the twin is made equal to
            // the cache again.
            if twin.plan == plan && twin.actions == out.actions {
                capture_free = Some(twin.model);
            } else {
                self.twin = Some(self.cache.clone());
            }
        }
        self.keep_frames(obs.frames);
        self.capture = Some(capture);
        let mut routing = routed.timings;
        routing.token_selection += decisions;
        routing.total += decisions;
        Ok(StepOutput {
            actions: out.actions,
            plan,
            stats: routed.stats,
            timings: StepTimings {
                model: elapsed.saturating_sub(decisions),
                capture: out.planned.capture,
                capture_free,
                routing,
            },
            forced: out.planned.enforced.forced(),
            flops: out.flops,
        })
    }

    /// A step that runs no forward and acts with `actions`, the last computed chunk (the
    /// router's action reuse): nothing is computed, so every visual token counts as dropped at
    /// every layer and the FLOPs are zero; the cache, the frames and the capture the next step
    /// reads stay those of the last computed step.
    fn reuse_actions(&mut self, actions: Vec<Vec<f32>>) -> Result<StepOutput, RuntimeError> {
        let start = Instant::now();
        self.router.action_reused();
        let (layers, visual) = (self.router.layers(), self.router.grid().num_tokens());
        let mut plan = Plan::compute_all(layers, visual);
        for j in 0..visual {
            plan.set_drop_from(j, 0)?;
        }
        let decided = start.elapsed();
        let routing = RoutingTimings {
            token_selection: decided,
            total: decided,
            ..RoutingTimings::default()
        };
        Ok(StepOutput {
            actions,
            plan,
            stats: RoutingStats::action_reused(visual),
            timings: StepTimings {
                model: Duration::ZERO,
                capture: Duration::ZERO,
                capture_free: self.twin.is_some().then_some(Duration::ZERO),
                routing,
            },
            forced: 0,
            flops: FlopCount::new(layers),
        })
    }

    /// Copies this step's frames into the buffers of the previous ones, reusing their memory.
    fn keep_frames(&mut self, frames: &[Frame<'_>]) {
        self.previous.resize_with(frames.len(), Default::default);
        for ((h, w, pixels), frame) in self.previous.iter_mut().zip(frames) {
            (*h, *w) = (frame.height(), frame.width());
            pixels.clear();
            pixels.extend_from_slice(frame.pixels());
        }
    }
}
