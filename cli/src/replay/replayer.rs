//! Replaying recorded episodes through one method, on the step runtime.
//!
//! One [`Replayer`] serves a whole run: two [`PolicySession`]s, the method's and the full-token
//! reference's, are built once and reset at every episode start, so nothing grows with episode
//! length but the per-step records themselves. The full-token reference is the same for every
//! method and retention, so a sweep computes it once ([`Replayer::reference`]) and hands it to
//! every replay instead of recomputing it.

use std::sync::Arc;

use anyhow::{Result, bail};
use tvcache_episodes::Episode;
use tvcache_methods::{Method, RouterConfig};
use tvcache_model::Vla;
use tvcache_runtime::PolicySession;
use tvcache_types::Retention;

use crate::replay::proxy::{MatchRule, matches, normalized_l1};
use crate::replay::query::{as_frames, observation, query_frames};
use crate::replay::record::end_to_end_ms;
use crate::replay::{Chunk, EpisodeRecord, StepRecord};

/// Replays episodes through one method.
pub struct Replayer {
    model: Arc<Vla>,
    session: PolicySession,
    reference: PolicySession,
    rule: MatchRule,
    query_every: usize,
    /// Whether the full-token model runs beside the method at every query to time it (the
    /// paired Vanilla latency). Off, it runs only where its actions are needed (no
    /// [`Replayer::reference`] chunks for a method other than Vanilla), and a record carries a
    /// paired latency only where it ran: for runs that check the deterministic figures only.
    /// On by default; on, the method's session also measures what its captures cost
    /// ([`PolicySession::with_capture_cost`]). Set with [`Replayer::set_paired_timing`].
    paired_timing: bool,
}

impl Replayer {
    /// A replayer for `method` at `retention` on `model`.
    pub fn new(
        model: &Arc<Vla>,
        method: Method,
        retention: Retention,
        rule: MatchRule,
        query_every: usize,
    ) -> Result<Self> {
        // The motion signals read the rows executed before the next query.
        let config = RouterConfig {
            executed_rows: query_every.max(1),
            ..RouterConfig::default()
        };
        let session = PolicySession::new(Arc::clone(model), method, &config, retention)?
            .with_capture_cost(true);
        let reference =
            PolicySession::new(Arc::clone(model), Method::Vanilla, &config, Retention::FULL)?;
        if query_every == 0 || query_every > model.config().chunk {
            bail!(
                "--query-every: {query_every} must be between 1 and the model's chunk length {}",
                model.config().chunk
            );
        }
        Ok(Replayer {
            model: Arc::clone(model),
            session,
            reference,
            rule,
            query_every,
            paired_timing: true,
        })
    }

    /// Turns the paired timing (and with it the capture cost's twin forward) on or off.
    pub fn set_paired_timing(&mut self, on: bool) {
        if on != self.paired_timing {
            self.paired_timing = on;
            self.session.set_capture_cost(on);
        }
    }

    /// The full-token model's chunk at every query of `ep`, on the reference session;
    /// `on_step` runs after every query.
    pub fn reference(&mut self, ep: &Episode, mut on_step: impl FnMut()) -> Result<Vec<Chunk>> {
        self.reference.reset();
        let model = Arc::clone(&self.model);
        let mut chunks = Vec::with_capacity(ep.len().div_ceil(self.query_every));
        for t in (0..ep.len()).step_by(self.query_every) {
            let pixels = query_frames(ep, t, &model)?;
            let frames = as_frames(&pixels, &model)?;
            let out = self.reference.step(&observation(ep, t, &frames, &model))?;
            chunks.push(out.actions);
            on_step();
        }
        Ok(chunks)
    }

    /// Replays one episode; `ranges` are the expert action ranges of its task. The full-token
    /// model runs beside the method at every query, for the paired timing; `reference`, if
    /// given, holds its chunk of every query ([`Replayer::reference`]), which the match is
    /// then taken against.
    pub fn episode(
        &mut self,
        ep: &Episode,
        ranges: &[f64],
        reference: Option<&[Chunk]>,
        mut on_step: impl FnMut(),
    ) -> Result<EpisodeRecord> {
        let queries = ep.len().div_ceil(self.query_every);
        if let Some(r) = reference.filter(|r| r.len() != queries) {
            bail!(
                "the reference holds {} chunks for {queries} queries",
                r.len()
            );
        }
        self.session.reset();
        self.reference.reset();
        let model = Arc::clone(&self.model);
        let vanilla = self.session.router().method().is_full_token();
        let mut steps = Vec::with_capacity(queries);
        for (q, t) in (0..ep.len()).step_by(self.query_every).enumerate() {
            let pixels = query_frames(ep, t, &model)?;
            let frames = as_frames(&pixels, &model)?;
            let obs = observation(ep, t, &frames, &model);
            // The full-token model on the same query beside the method: besides its actions
            // (unless the reference holds them), its latency is this query's paired Vanilla
            // timing (the same work at the same moment of a shared machine). The two take turns
            // at going first, so neither gains from the other having warmed the caches. Without
            // paired timing it runs only where its actions are needed.
            let beside = self.paired_timing || (reference.is_none() && !vanilla);
            let (out, full) = if !beside {
                (self.session.step(&obs)?, None)
            } else if q % 2 == 0 {
                let out = self.session.step(&obs)?;
                (out, Some(self.reference.step(&obs)?))
            } else {
                let full = self.reference.step(&obs)?;
                (self.session.step(&obs)?, Some(full))
            };
            let full_actions = match (reference, &full) {
                _ if vanilla => out.actions.clone(),
                (Some(chunks), _) => chunks[q].clone(),
                (None, Some(full)) => full.actions.clone(),
                (None, None) => unreachable!("`beside` runs the full-token model without chunks"),
            };
            let executed = self.query_every.min(ep.len() - t);
            let mut rec = StepRecord::new(t, executed, &out);
            rec.vanilla_ms = full.as_ref().map(end_to_end_ms);
            let executed_rows = out
                .actions
                .iter()
                .zip(&ep.actions[t..])
                .zip(&full_actions)
                .take(executed);
            for ((a, expert), full) in executed_rows {
                rec.match_expert += usize::from(matches(a, expert, ranges, &self.rule));
                rec.match_full += usize::from(matches(a, full, ranges, &self.rule));
                rec.l1_expert += normalized_l1(a, expert, ranges, &self.rule);
                rec.l1_full += normalized_l1(a, full, ranges, &self.rule);
            }
            steps.push(rec);
            on_step();
        }
        Ok(EpisodeRecord {
            dir: ep.dir.display().to_string(),
            task: ep.task.clone(),
            steps,
        })
    }
}
