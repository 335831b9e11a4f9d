//! `tvcache eval`: what a policy has learned, measured on episodes (with every token computed).
//!
//! - **Action error**: the mean absolute error, in robot units over every action dimension,
//!   of the first action of each predicted chunk against the expert's action at that frame, per
//!   task and overall, beside the best constant predictor's: the per-task mean action of the
//!   evaluated episodes themselves (an oracle constant, so the bar is not lowered by a shift
//!   between training and evaluation data).
//! - **Instruction sensitivity**: the same frames with the next task's instruction (tasks in
//!   dataset order, cyclically): how far the predicted actions move, and the action error then.
//! - **Image dependence**: the same frames' state and instruction with the image of another
//!   episode of the same task at the same step (the task's next episode, cyclically; its last
//!   frame past its end): how far the predicted actions move, and the action error then. A
//!   policy that reads object and goal positions from the picture errs more; one that predicts
//!   from the state alone does not notice. Needs two episodes of the task.
//! - **Wording** (`--paraphrases FILE`): the same frames with each held-out wording of their
//!   task's instruction (the file's `held_out` lists, never trained on; `--wordings validation`
//!   its `validation` lists instead, the ones to choose a recipe on): the action error then,
//!   against that under the recorded instruction, per task and per wording.
//! - **Attention structure**: per layer and head, the text→vision entropy `H_l^(n)` of paper
//!   §III-C (mean over text rows and over every step of every episode) against the uniform
//!   maximum `ln L_v`, and the layers TVCache selects for reuse on these episodes.
//! - **Localisation** (a policy trained with an auxiliary head, `train --aux-weight`, on
//!   episodes that carry `privileged` rows): per task and state dimension, the head's mean
//!   absolute error in the state's units against the best constant's (the per-task mean of the
//!   evaluated episodes' rows, as for the action error): whether the visual tokens locate what
//!   the head was trained to find (the recorder's object and goal positions).
//! - **Depth**: how many reuse-layer sets eq. (4)'s constraints allow in this model (`K` layers
//!   at least `d_min` apart) and how many distinct ones TVCache chose on these episodes.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use ndarray::Array3;
use serde::{Deserialize, Serialize};
use tvcache_heads::{ScoreWeights, score_heads};
use tvcache_methods::Method;
use tvcache_methods::RouterConfig;
use tvcache_runtime::PolicySession;
use tvcache_types::{Capture, CaptureRequest, Retention, TextVisionAttention};

use crate::replay::{ReplayArgs, Session, as_frames, observation, query_frames};
use crate::util::files::write_file;
use crate::util::paraphrases::Paraphrases;

/// Arguments of `eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    #[command(flatten)]
    replay: ReplayArgs,
    /// Retention at which TVCache's reuse layers are counted.
    #[arg(long, default_value_t = 0.5)]
    retention: f64,
    /// Write the report as Markdown here (atomically).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the report as JSON instead of Markdown.
    #[arg(long)]
    json: bool,
    /// Also measure the action error under each task's held-out wordings in this file
    /// (`held_out`; see `train --paraphrases`).
    #[arg(long, value_name = "FILE")]
    paraphrases: Option<PathBuf>,
    /// Which of the file's lists of wordings never trained on to measure: `held-out` (to
    /// report a policy on) or `validation` (to choose between training recipes on, so that no
    /// choice looks at the held-out ones).
    #[arg(long, value_enum, default_value_t = WordingList::HeldOut, requires = "paraphrases")]
    wordings: WordingList,
}

/// The list of wordings of `eval --wordings`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WordingList {
    /// The file's `held_out` lists.
    #[default]
    HeldOut,
    /// The file's `validation` lists.
    Validation,
}

impl WordingList {
    /// The paraphrase file's field that holds the list.
    fn field(self) -> &'static str {
        match self {
            WordingList::HeldOut => "held_out",
            WordingList::Validation => "validation",
        }
    }

    /// The list's wordings in `p`.
    fn of(self, p: Paraphrases) -> BTreeMap<String, Vec<String>> {
        match self {
            WordingList::HeldOut => p.held_out,
            WordingList::Validation => p.validation,
        }
    }
}

/// One wording's action error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WordingError {
    /// The wording.
    pub wording: String,
    /// The mean error over the task's frames under it.
    pub error: f64,
}

/// One task's action error under wordings of its instruction never trained on (held out, or
/// for validation: [`PolicyReport::wording_list`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WordingErrors {
    /// Task name.
    pub task: String,
    /// Wordings.
    pub wordings: usize,
    /// Frames judged (each under every wording).
    pub frames: usize,
    /// Under the recorded instruction.
    pub recorded: f64,
    /// Under the wordings, over every frame and wording (the name is the default list's).
    pub held_out: f64,
    /// The worst wording's mean error.
    pub worst: f64,
    /// Each wording's mean error, in the file's order.
    #[serde(default)]
    pub by_wording: Vec<WordingError>,
}

/// One task's auxiliary-head errors, per privileged-state dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AuxErrors {
    /// Task name, or `overall`.
    pub task: String,
    /// Frames judged.
    pub frames: usize,
    /// Per dimension, the head's mean absolute error in the state's units.
    pub policy: Vec<f64>,
    /// Per dimension, the per-task mean state's.
    pub constant: Vec<f64>,
}

/// One task's action errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskErrors {
    /// Task name.
    pub task: String,
    /// Episodes.
    pub episodes: usize,
    /// Frames judged.
    pub frames: usize,
    /// The policy's mean absolute action error.
    pub policy: f64,
    /// The per-task mean action's.
    pub constant: f64,
    /// With the next task's instruction: the mean absolute change of the predicted action.
    pub swap_change: f64,
    /// With the next task's instruction: the action error.
    pub swap_error: f64,
    /// With another episode's image of the same task: the mean absolute change of the
    /// predicted action (none for a task with one episode).
    #[serde(default)]
    pub image_swap_change: Option<f64>,
    /// With another episode's image of the same task: the action error.
    #[serde(default)]
    pub image_swap_error: Option<f64>,
}

/// The whole report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyReport {
    /// Model directory as given.
    pub model: String,
    /// Dataset as given.
    pub episodes: String,
    /// Per task, then `overall`.
    pub tasks: Vec<TaskErrors>,
    /// `[layer][head]` mean text→vision entropy in nats.
    pub entropy: Vec<Vec<f64>>,
    /// `ln L_v`.
    pub max_entropy: f64,
    /// Retention of the TVCache replay.
    pub retention: f64,
    /// Per layer: the fraction of TVCache's queries that chose it as a reuse layer.
    pub reuse_layer_share: Vec<f64>,
    /// Per task with wordings in the measured list (`--paraphrases`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub wording: Vec<WordingErrors>,
    /// Which list `wording` measured (`--wordings`).
    #[serde(default)]
    pub wording_list: WordingList,
    /// Per task whose every episode carries `privileged` rows of the auxiliary head's width,
    /// then `overall` (none without the head).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub aux: Vec<AuxErrors>,
    /// The reuse-layer sets the model allows and TVCache chose.
    pub depth: DepthFacts,
}

/// How much choice entropy-guided layer selection (paper §III-D, eq. 4) has in this model, and
/// how much of it TVCache used on the evaluated episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthFacts {
    /// Decoder layers.
    pub layers: usize,
    /// `K`, the reuse layers per query (`RouterConfig::default()`).
    pub k: usize,
    /// `d_min`, their least distance.
    pub d_min: usize,
    /// Sets of `K` layers at least `d_min` apart (`SelectionConfig::feasible_sets`).
    pub feasible_sets: u64,
    /// TVCache's queries that chose a reuse-layer set (the first query of an episode computes
    /// everything and chooses none).
    pub queries: usize,
    /// Distinct sets among them.
    pub distinct_sets: usize,
    /// The set chosen most often (the first in layer order on a tie) and the share of
    /// `queries` that chose it.
    pub most_chosen: Vec<usize>,
    /// See `most_chosen`.
    pub most_chosen_share: f64,
}

/// Per layer and head, the text→vision entropy summed over the evaluated queries.
struct EntropySums {
    sums: Vec<Vec<f64>>,
    steps: usize,
}

impl EntropySums {
    /// Adds the entropies of every head of every layer of one query's capture.
    fn add(&mut self, capture: &Capture) -> Result<()> {
        for (sums, attention) in self.sums.iter_mut().zip(capture.layers()) {
            if let Some(block) = &attention.per_head {
                for (sum, h) in sums.iter_mut().zip(entropies(block)?) {
                    *sum += h;
                }
            }
        }
        self.steps += 1;
        Ok(())
    }
}

/// The first action of a chunk.
fn first_action(chunk: Vec<Vec<f32>>) -> Vec<f32> {
    chunk.into_iter().next().unwrap_or_default()
}

/// `H_l^(n)` of every head of one captured block (paper §III-C, via [`score_heads`]).
fn entropies(block: &Array3<f32>) -> Result<Vec<f64>> {
    let c = TextVisionAttention::new(block.view())?;
    Ok(score_heads(&c, ScoreWeights::default())?
        .iter()
        .map(|s| f64::from(s.entropy))
        .collect())
}

/// Mean absolute difference over all dimensions.
fn mae(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().max(1) as f64;
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from((x - y).abs()))
        .sum::<f64>()
        / n
}

/// Runs the subcommand.
pub fn run(args: &EvalArgs) -> Result<()> {
    let retention = Retention::new(args.retention)
        .with_context(|| format!("--retention: {}", args.retention))?;
    let wordings = match &args.paraphrases {
        Some(path) => {
            let list = args.wordings.of(Paraphrases::load(path)?);
            if list.values().all(Vec::is_empty) {
                bail!(
                    "{}: field `{}`: no wordings to measure (--wordings {})",
                    path.display(),
                    args.wordings.field(),
                    args.wordings
                        .to_possible_value()
                        .expect("no variant is skipped")
                        .get_name()
                );
            }
            list
        }
        None => BTreeMap::new(),
    };
    let session = Session::open(&args.replay)?;
    let report = evaluate(&session, retention, &wordings, args.wordings)?;
    let text = if args.json {
        serde_json::to_string_pretty(&report)? + "\n"
    } else {
        markdown(&report)
    };
    match &args.out {
        Some(path) => write_file(path, text.as_bytes())?,
        None => print!("{text}"),
    }
    Ok(())
}

/// Builds the report; `listed` holds, per task, the wordings of the wording measurement,
/// taken from the file's `list`.
pub fn evaluate(
    session: &Session,
    retention: Retention,
    listed: &BTreeMap<String, Vec<String>>,
    list: WordingList,
) -> Result<PolicyReport> {
    let model = &session.model;
    let cfg = model.config();
    let layers = model.backbone.config().layers;
    let heads = model.backbone.config().heads;
    let visual = cfg.grid.num_tokens();
    let ds = &session.dataset;
    let tasks = ds.tasks();
    if tasks.is_empty() {
        bail!("{}: no episodes", ds.root.display());
    }
    let mut entropy = EntropySums {
        sums: vec![vec![0.0; heads]; layers],
        steps: 0,
    };
    let wordings_of = |task: &str| listed.get(task).map_or(&[][..], Vec::as_slice);
    // The auxiliary head's error, for a task whose every episode has the state it predicts.
    let aux_dim = cfg.aux_dim;
    let aux_task = |idx: &[usize]| {
        model.aux_head.is_some()
            && aux_dim > 0
            && idx
                .iter()
                .all(|&i| ds.episodes[i].privileged_dim() == Some(aux_dim))
    };
    let extra: usize = tasks
        .iter()
        .map(|(task, idx)| {
            let frames: usize = idx.iter().map(|&i| ds.episodes[i].len()).sum();
            let runs = wordings_of(task.as_str()).len()
                + usize::from(idx.len() > 1)
                + usize::from(aux_task(idx));
            frames * runs
        })
        .sum();
    let bar = crate::util::progress::bar(session.queries() as u64 * 2 + extra as u64, "evaluating");
    let mut wording: Vec<WordingErrors> = Vec::new();
    let mut aux_rows: Vec<AuxErrors> = Vec::new();
    let mut rows: Vec<TaskErrors> = Vec::new();
    // Every token computed: the full-token method, capturing every head's text→vision block at
    // every layer for the entropies; the swapped instruction without capture.
    let vanilla = |capture| -> Result<PolicySession> {
        let s = PolicySession::new(
            std::sync::Arc::clone(model),
            Method::Vanilla,
            &RouterConfig::default(),
            Retention::FULL,
        )?;
        Ok(s.with_capture(capture))
    };
    let mut own_session = vanilla(CaptureRequest {
        per_head: true,
        ..CaptureRequest::NONE
    })?;
    let mut swap_session = vanilla(CaptureRequest::NONE)?;
    for (ti, (task, idx)) in tasks.iter().enumerate() {
        let other = &ds.episodes[tasks[(ti + 1) % tasks.len()].1[0]].instruction;
        let a = cfg.action_dim;
        let mut mean = vec![0.0f64; a];
        let mut count = 0usize;
        for &i in idx {
            for row in &ds.episodes[i].actions {
                for (m, &v) in mean.iter_mut().zip(row) {
                    *m += f64::from(v);
                }
                count += 1;
            }
        }
        let constant: Vec<f32> = mean.iter().map(|m| (m / count as f64) as f32).collect();
        let wordings = wordings_of(task.as_str());
        let mut per_wording = vec![0.0f64; wordings.len()];
        let mut aux = aux_task(idx).then(|| {
            let rows = || {
                idx.iter()
                    .flat_map(|&i| ds.episodes[i].privileged.iter().flatten())
            };
            let n = rows().count().max(1) as f64;
            let mut mean = vec![0.0f64; aux_dim];
            for row in rows() {
                for (m, &v) in mean.iter_mut().zip(row) {
                    *m += f64::from(v) / n;
                }
            }
            (
                mean,
                AuxErrors {
                    task: task.clone(),
                    frames: 0,
                    policy: vec![0.0; aux_dim],
                    constant: vec![0.0; aux_dim],
                },
            )
        });
        let mut e = TaskErrors {
            task: task.clone(),
            episodes: idx.len(),
            frames: 0,
            policy: 0.0,
            constant: 0.0,
            swap_change: 0.0,
            swap_error: 0.0,
            image_swap_change: None,
            image_swap_error: None,
        };
        let (mut image_change, mut image_error) = (0.0f64, 0.0f64);
        for (k, &i) in idx.iter().enumerate() {
            let ep = &ds.episodes[i];
            // The task's next episode, whose picture replaces this one's (none if alone).
            let donor = (idx.len() > 1).then(|| &ds.episodes[idx[(k + 1) % idx.len()]]);
            // The auxiliary head's forward takes prompt ids (the session tokenizes its own).
            let prompt = if aux.is_some() {
                model.encode(&ep.instruction)
            } else {
                Vec::new()
            };
            for t in 0..ep.len() {
                let pixels = query_frames(ep, t, model)?;
                let frames = as_frames(&pixels, model)?;
                let obs = observation(ep, t, &frames, model);
                // Each frame on its own, as a first step: nothing is carried between queries.
                own_session.reset();
                let mine = first_action(own_session.step(&obs)?.actions);
                if let Some(capture) = own_session.capture() {
                    entropy.add(capture)?;
                }
                bar.inc(1);
                swap_session.reset();
                let theirs = first_action(
                    swap_session
                        .step(&tvcache_runtime::Observation {
                            instruction: other,
                            ..obs
                        })?
                        .actions,
                );
                bar.inc(1);
                let expert = &ep.actions[t];
                if let Some((mean, errors)) = &mut aux {
                    let truth = &ep.privileged.as_ref().context("privileged rows")?[t];
                    let predicted = model
                        .predict_aux(&tvcache_model::Observation {
                            frames: &frames,
                            prompt: &prompt,
                            proprio: obs.proprio,
                        })?
                        .context("the auxiliary head")?;
                    for d in 0..aux_dim {
                        let x = f64::from(truth[d]);
                        errors.policy[d] += (f64::from(predicted[d]) - x).abs();
                        errors.constant[d] += (mean[d] - x).abs();
                    }
                    errors.frames += 1;
                    bar.inc(1);
                }
                if let Some(donor) = donor {
                    let pixels = query_frames(donor, t.min(donor.len() - 1), model)?;
                    let frames = as_frames(&pixels, model)?;
                    swap_session.reset();
                    let seen = first_action(
                        swap_session
                            .step(&tvcache_runtime::Observation {
                                frames: &frames,
                                ..obs
                            })?
                            .actions,
                    );
                    image_change += mae(&seen, &mine);
                    image_error += mae(&seen, expert);
                    bar.inc(1);
                }
                for (w, instruction) in wordings.iter().enumerate() {
                    swap_session.reset();
                    let reworded = first_action(
                        swap_session
                            .step(&tvcache_runtime::Observation { instruction, ..obs })?
                            .actions,
                    );
                    per_wording[w] += mae(&reworded, expert);
                    bar.inc(1);
                }
                e.frames += 1;
                e.policy += mae(&mine, expert);
                e.constant += mae(&constant, expert);
                e.swap_change += mae(&theirs, &mine);
                e.swap_error += mae(&theirs, expert);
            }
        }
        if idx.len() > 1 {
            e.image_swap_change = Some(image_change);
            e.image_swap_error = Some(image_error);
        }
        if !wordings.is_empty() {
            let n = e.frames.max(1) as f64;
            wording.push(WordingErrors {
                task: task.clone(),
                wordings: wordings.len(),
                frames: e.frames,
                recorded: e.policy / n,
                held_out: per_wording.iter().sum::<f64>() / (n * wordings.len() as f64),
                worst: per_wording.iter().fold(0.0f64, |m, &x| m.max(x / n)),
                by_wording: wordings
                    .iter()
                    .zip(&per_wording)
                    .map(|(w, &e)| WordingError {
                        wording: w.clone(),
                        error: e / n,
                    })
                    .collect(),
            });
        }
        rows.push(e);
        if let Some((_, errors)) = aux {
            aux_rows.push(errors);
        }
    }
    bar.finish_and_clear();
    if let Some(first) = aux_rows.first() {
        let dims = first.policy.len();
        let mut overall = AuxErrors {
            task: "overall".into(),
            frames: 0,
            policy: vec![0.0; dims],
            constant: vec![0.0; dims],
        };
        for r in &mut aux_rows {
            overall.frames += r.frames;
            let n = r.frames.max(1) as f64;
            for d in 0..dims {
                overall.policy[d] += r.policy[d];
                overall.constant[d] += r.constant[d];
                r.policy[d] /= n;
                r.constant[d] /= n;
            }
        }
        let n = overall.frames.max(1) as f64;
        for d in 0..dims {
            overall.policy[d] /= n;
            overall.constant[d] /= n;
        }
        aux_rows.push(overall);
    }
    let mut overall = TaskErrors {
        task: "overall".into(),
        episodes: 0,
        frames: 0,
        policy: 0.0,
        constant: 0.0,
        swap_change: 0.0,
        swap_error: 0.0,
        image_swap_change: None,
        image_swap_error: None,
    };
    // Overall image dependence: only when every task has it, so the ratio to the overall policy
    // error compares the same frames.
    let mut image_frames = 0usize;
    let (mut image_change, mut image_error) = (0.0f64, 0.0f64);
    for r in &mut rows {
        overall.episodes += r.episodes;
        overall.frames += r.frames;
        overall.policy += r.policy;
        overall.constant += r.constant;
        overall.swap_change += r.swap_change;
        overall.swap_error += r.swap_error;
        let n = r.frames.max(1) as f64;
        r.policy /= n;
        r.constant /= n;
        r.swap_change /= n;
        r.swap_error /= n;
        if let (Some(c), Some(e)) = (r.image_swap_change, r.image_swap_error) {
            image_frames += r.frames;
            image_change += c;
            image_error += e;
            r.image_swap_change = Some(c / n);
            r.image_swap_error = Some(e / n);
        }
    }
    if image_frames > 0 && image_frames == overall.frames {
        overall.image_swap_change = Some(image_change / image_frames as f64);
        overall.image_swap_error = Some(image_error / image_frames as f64);
    }
    let n = overall.frames.max(1) as f64;
    overall.policy /= n;
    overall.constant /= n;
    overall.swap_change /= n;
    overall.swap_error /= n;
    rows.push(overall);

    let steps = entropy.steps.max(1) as f64;
    let entropy = entropy
        .sums
        .iter()
        .map(|l| l.iter().map(|s| s / steps).collect())
        .collect();

    let records = session.replay(Method::TvCache, retention, None, || {})?;
    let mut chosen = vec![0usize; layers];
    let mut queries = 0usize;
    let mut sets: BTreeMap<Vec<usize>, usize> = BTreeMap::new();
    for step in records.iter().flat_map(|r| &r.steps) {
        queries += 1;
        // The layers the selection chose (eq. 4), not only those where some token's reuse
        // began: a chosen layer that no token joins still counts, and a set is always K long.
        for &l in &step.chosen_layers {
            if let Some(c) = chosen.get_mut(l) {
                *c += 1;
            }
        }
        if !step.chosen_layers.is_empty() {
            *sets.entry(step.chosen_layers.clone()).or_default() += 1;
        }
    }
    let router = RouterConfig::default();
    let selection = tvcache_layers::SelectionConfig::new(router.reuse_layers, router.d_min)
        .context("RouterConfig::default()'s K and d_min")?;
    let with_set: usize = sets.values().sum();
    // The most frequent set; on a tie the first in layer order (max_by_key keeps the last).
    let (most_chosen, most) = sets
        .iter()
        .rev()
        .max_by_key(|(_, n)| **n)
        .map_or((Vec::new(), 0), |(set, &n)| (set.clone(), n));
    let depth = DepthFacts {
        layers,
        k: router.reuse_layers,
        d_min: router.d_min,
        feasible_sets: u64::try_from(selection.feasible_sets(layers)).unwrap_or(u64::MAX),
        queries: with_set,
        distinct_sets: sets.len(),
        most_chosen,
        most_chosen_share: most as f64 / with_set.max(1) as f64,
    };
    Ok(PolicyReport {
        model: session.config.model.clone(),
        episodes: session.config.episodes.clone(),
        tasks: rows,
        entropy,
        max_entropy: (visual as f64).ln(),
        retention: retention.get(),
        reuse_layer_share: chosen
            .iter()
            .map(|&c| c as f64 / queries.max(1) as f64)
            .collect(),
        wording,
        wording_list: list,
        aux: aux_rows,
        depth,
    })
}

/// The report as Markdown.
pub fn markdown(r: &PolicyReport) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "<!-- generated by `cargo xtask reproduce` (or `tvcache eval`), do not edit -->\n"
    );
    let _ = writeln!(s, "# Policy evaluation\n");
    let _ = writeln!(
        s,
        "Model `{}`, episodes `{}`, every token computed.\n",
        r.model, r.episodes
    );
    let _ = writeln!(s, "## Action error against the expert\n");
    let _ = writeln!(
        s,
        "Mean absolute error of the first action of each chunk, robot units, every dimension. \
         Constant: the per-task mean action of these episodes. Swapped: the same frames with \
         the next task's instruction. Other image: the same state and instruction with the \
         image of the task's next episode at the same step (– for a task with one episode); \
         a policy that ignores the picture hardly notices.\n"
    );
    let _ = writeln!(
        s,
        "| task | episodes | frames | policy | constant | policy / constant | swapped: change | swapped: error | other image: change | other image: error | other image / policy |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for t in &r.tasks {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.4} | {:.4} | {:.2} | {:.4} | {:.4} | {} | {} | {} |",
            t.task,
            t.episodes,
            t.frames,
            t.policy,
            t.constant,
            t.policy / t.constant.max(1e-12),
            t.swap_change,
            t.swap_error,
            t.image_swap_change
                .map_or("–".into(), |v| format!("{v:.4}")),
            t.image_swap_error.map_or("–".into(), |v| format!("{v:.4}")),
            t.image_swap_error
                .map_or("–".into(), |v| format!("{:.2}", v / t.policy.max(1e-12))),
        );
    }
    if !r.wording.is_empty() {
        let _ = writeln!(s, "\n## Wording\n");
        let (text, head) = match r.wording_list {
            WordingList::HeldOut => (
                "each held-out wording of the task's instruction (never trained on)",
                "held out",
            ),
            WordingList::Validation => (
                "each wording of the task's instruction in the file's `validation` list (never \
                 trained on; the list to choose between training recipes on)",
                "validation",
            ),
        };
        let _ = writeln!(
            s,
            "The same frames with {text}: the action error then, against that under the \
             recorded instruction.\n"
        );
        let _ = writeln!(
            s,
            "| task | wordings | frames | recorded: error | {head}: error | {head} / recorded | worst wording |"
        );
        let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|");
        for w in &r.wording {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.4} | {:.4} | {:.2} | {:.4} |",
                w.task,
                w.wordings,
                w.frames,
                w.recorded,
                w.held_out,
                w.held_out / w.recorded.max(1e-12),
                w.worst
            );
        }
        if r.wording.iter().any(|w| !w.by_wording.is_empty()) {
            let _ = writeln!(s, "\nPer wording:\n");
            let _ = writeln!(s, "| task | wording | error | / recorded |");
            let _ = writeln!(s, "|---|---|---:|---:|");
            for w in &r.wording {
                for b in &w.by_wording {
                    let _ = writeln!(
                        s,
                        "| {} | {} | {:.4} | {:.2} |",
                        w.task,
                        b.wording.replace('|', "\\|"),
                        b.error,
                        b.error / w.recorded.max(1e-12)
                    );
                }
            }
        }
    }
    if let Some(first) = r.aux.first() {
        let _ = writeln!(s, "\n## Localisation: the auxiliary head\n");
        let _ = writeln!(
            s,
            "The auxiliary head's prediction of each frame's `privileged` state from the visual \
             tokens (training only; inference never runs it), mean absolute error per dimension \
             in the state's units, against the per-task mean state of these episodes \
             (policy / constant). In episodes from `tools/record_metaworld.py --privileged` they \
             are the object's position (s0–s2) and the goal's (s3–s5), in metres.\n"
        );
        let dims = first.policy.len();
        let _ = write!(s, "| task | frames |");
        for d in 0..dims {
            let _ = write!(s, " s{d} |");
        }
        let _ = writeln!(s);
        let _ = writeln!(s, "|---|---:|{}", "---:|".repeat(dims));
        for a in &r.aux {
            let _ = write!(s, "| {} | {} |", a.task, a.frames);
            for (p, c) in a.policy.iter().zip(&a.constant) {
                let _ = write!(s, " {p:.4} / {c:.4} |");
            }
            let _ = writeln!(s);
        }
    }
    let _ = writeln!(s, "\n## Text→vision attention entropy per layer and head\n");
    let _ = writeln!(
        s,
        "`H_l^(n)` in nats (paper §III-C), mean over text rows and every step; the uniform \
         maximum is ln L_v = {:.3}. Last column: the share of TVCache's queries at retention \
         {} that chose the layer for reuse.\n",
        r.max_entropy, r.retention
    );
    let heads = r.entropy.first().map_or(0, Vec::len);
    let _ = write!(s, "| layer |");
    for h in 0..heads {
        let _ = write!(s, " h{h} |");
    }
    let _ = writeln!(s, " mean | mean / ln L_v | reuse share |");
    let _ = writeln!(s, "|---:|{}---:|---:|---:|", "---:|".repeat(heads));
    for (l, row) in r.entropy.iter().enumerate() {
        let _ = write!(s, "| {l} |");
        for h in row {
            let _ = write!(s, " {h:.3} |");
        }
        let mean = row.iter().sum::<f64>() / row.len().max(1) as f64;
        let _ = writeln!(
            s,
            " {mean:.3} | {:.3} | {:.2} |",
            mean / r.max_entropy,
            r.reuse_layer_share.get(l).copied().unwrap_or(0.0)
        );
    }
    let d = &r.depth;
    let _ = writeln!(s, "\n## Depth: how much choice layer selection has\n");
    let _ = writeln!(
        s,
        "TVCache reuses at K = {} layers pairwise at least d_min = {} apart (paper §III-D, \
         eq. 4). In {} layers C({} − (K − 1)(d_min − 1), K) = {} such sets exist. Over the {} \
         queries of the retention-{} replay that chose a set (an episode's first query chooses \
         none), TVCache chose {} distinct sets; the most frequent, {{{}}}, in {:.1} % of them.",
        d.k,
        d.d_min,
        d.layers,
        d.layers,
        d.feasible_sets,
        d.queries,
        r.retention,
        d.distinct_sets,
        d.most_chosen
            .iter()
            .map(usize::to_string)
            .collect::<Vec<_>>()
            .join(", "),
        100.0 * d.most_chosen_share
    );
    s
}
