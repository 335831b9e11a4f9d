//! `tvcache train`: behaviour cloning of a policy on recorded episodes, resumable.
//!
//! Episodes recorded as failed (`success: false`) are skipped: they are no demonstrations,
//! unless their actions are an expert's labels (`"labels": "expert"`, DAgger's rollouts).
//! Every frame of every other episode is a sample; its target is the expert's action chunk at the
//! policy's control rate (`--control-hz`): with 80 Hz recordings and a 20 Hz policy, chunk step
//! `k` of frame `t` is the action of frame `t + 4k`, so a model trained on 80 Hz frames predicts
//! the same 0.4 s chunk that a 20 Hz replay executes. Past an episode's end the last action is
//! repeated (the robot holds still).
//!
//! Samples are grouped by prompt length so a batch needs no padding; each epoch shuffles the
//! samples within the groups and the batches across them, from the seed and the epoch alone,
//! so the batch of every step is known in advance and a resumed run sees the same batches (the
//! pipeline is `tvcache_model::TrainingData`, next to the `Trainer`).
//!
//! With `--init` the run starts from a trained policy's weights instead of random ones
//! (fine-tuning): the shape flags must describe that policy, its action bounds and tokenizer are
//! kept (so its normalised targets mean what they meant), and the optimizer starts afresh with
//! this command's schedule.
//!
//! Files in `--out`: `train.json` (the whole configuration, written first), `loss.csv` (one line
//! per step, synced at every checkpoint), `checkpoints/step-NNNNNN/` (weights, `optimizer.bpk`)
//! with `checkpoints/latest.json` naming the newest, and `model/` (the final policy, with
//! copies of `train.json` and `loss.csv`; after `--init`, `model/init/` holds those of the
//! starting policy, and so on down its own `init/`).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde::{Deserialize, Serialize};
use tvcache_episodes::{Dataset, Labels};
use tvcache_model::{Backend, OptimSettings, Sample, Trainer, TrainingData, Vla, q99_bounds};

use crate::util::files::{write_file, write_json};
use crate::util::model_shape::{ModelShape, ProprioInput, random_model};
use crate::util::paraphrases::Paraphrases;
use crate::util::progress;

/// Arguments of `train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Dataset of recorded episodes to learn from.
    #[arg(long)]
    episodes: PathBuf,
    /// Output directory (see the module documentation for its files).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    shape: ModelShape,
    /// The policy's control rate in Hz; every episode's fps must be a multiple of it.
    #[arg(long, default_value_t = 20.0)]
    control_hz: f64,
    /// Optimizer steps.
    #[arg(long, default_value_t = 6000)]
    steps: usize,
    /// Samples per step.
    #[arg(long, default_value_t = 16)]
    batch_size: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Linear warm-up steps.
    #[arg(long, default_value_t = 200)]
    warmup: usize,
    /// AdamW weight decay.
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// Seed of the weights and of the sample order.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 250)]
    checkpoint_every: usize,
    /// Start from this trained policy's weights instead of random ones (fine-tuning).
    #[arg(long, value_name = "MODEL_DIR")]
    init: Option<PathBuf>,
    /// Also train on these wordings of each task's instruction (the file's `train` lists;
    /// `tvcache_cli::util::paraphrases`): every frame is a sample once per wording. A new
    /// tokenizer learns their words too; one kept by --init does not.
    #[arg(long, value_name = "FILE")]
    paraphrases: Option<PathBuf>,
    /// Also train an auxiliary head on the visual tokens to predict every episode's
    /// `privileged` state, with this weight on its L1 loss beside the action loss (0: no
    /// head). It is never run at inference; it makes the image's tokens carry what the state
    /// says (e.g. where the goal is), which the action queries can then read.
    #[arg(long, default_value_t = 0.0)]
    aux_weight: f64,
    /// Continue from the newest checkpoint in --out.
    #[arg(long)]
    resume: bool,
    /// Stop once this invocation has run N steps (checkpointing there), to split a long run
    /// into sessions; continue it with --resume.
    #[arg(long)]
    stop_after: Option<usize>,
}

/// `train.json`: everything that determines the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The dataset directory as given.
    pub episodes: PathBuf,
    /// Episode directories relative to it, in dataset order, with their frame counts.
    pub episode_frames: Vec<(String, usize)>,
    /// The model's size.
    pub shape: ModelShape,
    /// The policy's control rate.
    pub control_hz: f64,
    /// Samples per step.
    pub batch_size: usize,
    /// Seed of weights and order.
    pub seed: u64,
    /// The optimizer.
    pub optim: OptimSettings,
    /// Action bounds used to normalise: each dimension's 1st and 99th percentile over the
    /// training actions (OpenVLA's "BOUNDS_Q99" normalisation).
    pub action_low: Vec<f32>,
    /// See `action_low`.
    pub action_high: Vec<f32>,
    /// Steps between checkpoints.
    pub checkpoint_every: usize,
    /// The policy the weights started from (`--init`), as given; none: random weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<PathBuf>,
    /// Per task, the instructions trained on besides the recorded ones (`--paraphrases`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub paraphrases: BTreeMap<String, Vec<String>>,
}

/// `checkpoints/latest.json`.
#[derive(Debug, Serialize, Deserialize)]
struct Latest {
    step: usize,
    dir: String,
}

/// Runs the subcommand.
pub fn run(args: &TrainArgs) -> Result<()> {
    if args.batch_size == 0 || args.steps == 0 || args.checkpoint_every == 0 {
        bail!("--batch-size, --steps and --checkpoint-every must be positive");
    }
    if !(args.lr.is_finite() && args.lr > 0.0) {
        bail!("--lr: {} must be positive", args.lr);
    }
    if !(args.aux_weight.is_finite() && args.aux_weight >= 0.0) {
        bail!("--aux-weight: {} must be 0 or positive", args.aux_weight);
    }
    if !(args.control_hz.is_finite() && args.control_hz > 0.0) {
        bail!("--control-hz: {} must be positive", args.control_hz);
    }
    let mut ds = Dataset::open(&args.episodes)?;
    // Behaviour cloning imitates demonstrations of the task: an episode recorded as failed
    // (`success: false`, e.g. the expert timing out) is not one. Unmarked episodes are kept, and
    // so are failed ones whose actions are an expert's labels (`"labels": "expert"`, DAgger's
    // rollouts): the labels say what to do in the states the failing policy reached.
    let recorded = ds.episodes.len();
    ds.episodes
        .retain(|e| e.success != Some(false) || e.labels == Labels::Expert);
    let failed = recorded - ds.episodes.len();
    if failed > 0 {
        eprintln!(
            "{}: skipping {failed} episode(s) recorded with `success: false` (and no expert labels)",
            args.episodes.display()
        );
    }
    if ds.episodes.is_empty() {
        bail!(
            "{}: no episode to learn from: every one is recorded with `success: false`",
            args.episodes.display()
        );
    }
    let device = Trainer::device(Backend::default().device());
    let mut init = match &args.init {
        Some(dir) => Some(load_init(dir, &args.shape, args.aux_weight, &ds, &device)?),
        None => None,
    };
    let (low, high) = match &init {
        Some(model) => model.config().action_bounds.clone().unwrap_or_default(),
        None => q99_bounds(&ds),
    };
    let config = TrainConfig {
        episodes: args.episodes.clone(),
        episode_frames: ds
            .episodes
            .iter()
            .map(|e| {
                let rel = e.dir.strip_prefix(&ds.root).unwrap_or(&e.dir);
                (rel.display().to_string(), e.len())
            })
            .collect(),
        shape: args.shape.clone(),
        control_hz: args.control_hz,
        batch_size: args.batch_size,
        seed: args.seed,
        optim: OptimSettings {
            lr: args.lr,
            warmup: args.warmup,
            steps: args.steps,
            // Our choices: decay to a tenth of the peak; clip at global norm 1 (OpenVLA-OFT
            // fine-tunes with a clip of 1.0).
            final_lr_fraction: 0.1,
            weight_decay: args.weight_decay,
            grad_clip: 1.0,
            aux_weight: args.aux_weight,
        },
        action_low: low,
        action_high: high,
        checkpoint_every: args.checkpoint_every,
        init: args.init.clone(),
        paraphrases: match &args.paraphrases {
            Some(path) => Paraphrases::load(path)?.train,
            None => BTreeMap::new(),
        },
    };
    let config_path = args.out.join("train.json");
    let checkpoints = args.out.join("checkpoints");
    let latest_path = checkpoints.join("latest.json");
    let (mut trainer, start) = if args.resume {
        let saved: TrainConfig = read_json(&config_path)?;
        if saved != config {
            bail!(
                "{}: the saved configuration differs from this command's; resume with the same flags",
                config_path.display()
            );
        }
        let latest: Latest = read_json(&latest_path)?;
        let dir = checkpoints.join(&latest.dir);
        let model = Vla::load(&dir, &device)
            .with_context(|| format!("loading the checkpoint {}", dir.display()))?;
        let mut trainer = Trainer::new(model, config.optim.clone());
        trainer.load_optimizer(&dir.join("optimizer.bpk"))?;
        eprintln!("resuming from step {} ({})", latest.step, dir.display());
        (trainer, latest.step)
    } else {
        if latest_path.exists() {
            bail!(
                "{}: a run is already here; pass --resume to continue it or choose another --out",
                latest_path.display()
            );
        }
        let model = match init.take() {
            Some(model) => model,
            None => {
                let bounds = Some((config.action_low.clone(), config.action_high.clone()));
                let extra = config.paraphrases.values().flatten().map(String::as_str);
                let aux = config.optim.aux_weight > 0.0;
                random_model(&ds, &config.shape, bounds, extra, config.seed, aux, &device)?
            }
        };
        (Trainer::new(model, config.optim.clone()), 0)
    };
    let decoding = progress::bar(
        ds.episodes.iter().map(|e| e.len() as u64).sum(),
        "decoding frames",
    );
    let data = TrainingData::load(
        &ds,
        trainer.model(),
        config.control_hz,
        &config.paraphrases,
        || decoding.inc(1),
    )?;
    decoding.finish_and_clear();
    let per_epoch = data.batches_per_epoch(config.batch_size);
    if per_epoch == 0 {
        bail!(
            "{}: fewer samples of one prompt length than --batch-size {}",
            args.episodes.display(),
            config.batch_size
        );
    }
    if !args.resume {
        // Only now that the data is known to fit: a refused run leaves no directory behind.
        std::fs::create_dir_all(&checkpoints)
            .with_context(|| format!("creating {}", checkpoints.display()))?;
        write_json(&config_path, &config)?;
    }
    let samples = data.samples();
    eprintln!(
        "{} episodes, {samples} samples, {per_epoch} batches of {} per epoch, {} steps",
        ds.episodes.len(),
        config.batch_size,
        config.optim.steps
    );

    let loss_path = args.out.join("loss.csv");
    let mut log = open_log(&loss_path, start)?;
    let bar = progress::bar(config.optim.steps as u64, "training");
    bar.set_position(start as u64);
    let began = Instant::now();
    let mut order: Option<(usize, Vec<Vec<Sample>>)> = None;
    let mut smoothed: Option<f32> = None;
    let end = args
        .stop_after
        .map_or(config.optim.steps, |n| (start + n).min(config.optim.steps));
    for step in start..end {
        let epoch = step / per_epoch;
        if order.as_ref().is_none_or(|(e, _)| *e != epoch) {
            order = Some((
                epoch,
                data.epoch_batches(config.batch_size, config.seed, epoch),
            ));
        }
        let batches = order.as_ref().map(|(_, b)| b.as_slice()).unwrap_or(&[]);
        let batch = data.batch(&batches[step % per_epoch], trainer.model())?;
        let loss = trainer.step(&batch, step)?;
        if !loss.is_finite() {
            bail!("step {step}: the loss is {loss}; lower --lr");
        }
        let lr = tvcache_model::learning_rate(step, trainer.settings());
        writeln!(log, "{step},{loss},{lr}").context("writing loss.csv")?;
        let s = smoothed.map_or(loss, |s| 0.98 * s + 0.02 * loss);
        smoothed = Some(s);
        bar.set_message(format!("training, loss {s:.4}"));
        bar.inc(1);
        let done = step + 1;
        if done % config.checkpoint_every == 0 || done == end {
            log.sync_all().context("syncing loss.csv")?;
            checkpoint(&trainer, &checkpoints, done)?;
        }
    }
    bar.finish_and_clear();
    let ran = end - start;
    let secs = began.elapsed().as_secs_f64();
    let rate = ran as f64 / secs.max(1e-9);
    if end < config.optim.steps {
        println!(
            "stopped after step {end} of {} ({rate:.2} steps/s); continue with --resume",
            config.optim.steps
        );
        return Ok(());
    }
    let model_dir = args.out.join("model");
    trainer
        .model()
        .save(&model_dir)
        .with_context(|| format!("saving {}", model_dir.display()))?;
    for file in ["train.json", "loss.csv"] {
        std::fs::copy(args.out.join(file), model_dir.join(file))
            .with_context(|| format!("copying {file} into {}", model_dir.display()))?;
    }
    if let Some(init) = &config.init {
        copy_lineage(init, &model_dir.join("init"))?;
    }
    println!(
        "trained {ran} steps in {secs:.0} s ({rate:.2} steps/s); final smoothed loss {:.4}; model in {}",
        smoothed.unwrap_or(f32::NAN),
        model_dir.display()
    );
    Ok(())
}

/// The trained policy in `dir` that `--init` names, checked against the shape flags and the
/// episodes it is to learn from.
fn load_init(
    dir: &Path,
    shape: &ModelShape,
    aux_weight: f64,
    ds: &Dataset,
    device: &tvcache_model::Device,
) -> Result<Vla> {
    let model =
        Vla::load(dir, device).with_context(|| format!("--init: loading {}", dir.display()))?;
    let backbone = model.backbone.config();
    let cfg = model.config();
    let sizes = [
        ("--layers", shape.layers, backbone.layers),
        ("--hidden", shape.hidden, backbone.hidden),
        ("--heads", shape.heads, backbone.heads),
        ("--kv-heads", shape.kv_heads, backbone.kv_heads),
        (
            "--intermediate",
            shape.intermediate_size(),
            backbone.intermediate,
        ),
        ("--patch", shape.patch, cfg.grid.patch()),
        ("--chunk", shape.chunk, cfg.chunk),
    ];
    for (flag, given, has) in sizes {
        if given != has {
            bail!(
                "--init {}: {flag} is {given} but the model has {has}; give the model's shape",
                dir.display()
            );
        }
    }
    if shape.gripper_dim != cfg.gripper_dim {
        bail!(
            "--init {}: --gripper-dim is {:?} but the model has {:?}; give the model's shape",
            dir.display(),
            shape.gripper_dim,
            cfg.gripper_dim
        );
    }
    let has = ProprioInput::of(cfg.proprio_to_queries);
    if cfg.proprio_dim > 0 && shape.proprio_input != has {
        bail!(
            "--init {}: --proprio-input is {} but the model's is {} (vla.json \
             proprio_to_queries); give the model's shape",
            dir.display(),
            shape.proprio_input.name(),
            has.name(),
        );
    }
    if cfg.action_bounds.is_none() {
        bail!(
            "--init {}: vla.json has no action_low/action_high, so it is no trained policy",
            dir.display()
        );
    }
    if aux_weight > 0.0 {
        if cfg.aux_dim == 0 {
            bail!(
                "--init {}: --aux-weight needs an auxiliary head, and the model has none                  (vla.json aux_dim); train one from random weights",
                dir.display()
            );
        }
        let missing = ds
            .episodes
            .iter()
            .find(|e| e.privileged_dim() != Some(cfg.aux_dim));
        if let Some(ep) = missing {
            bail!(
                "{}: --aux-weight needs `privileged` rows of {} (the model's aux_dim) in every episode",
                ep.dir.join("episode.json").display(),
                cfg.aux_dim
            );
        }
    }
    crate::replay::check_fits(&model, ds)?;
    Ok(model)
}

/// Copies the `train.json` and `loss.csv` of the policy `src` (those it has) into `dst`, and so
/// on down its own `init/`: a fine-tuned model carries the record of every run it came from.
fn copy_lineage(src: &Path, dst: &Path) -> Result<()> {
    std::fs::create_dir_all(dst).with_context(|| format!("creating {}", dst.display()))?;
    for file in ["train.json", "loss.csv"] {
        let from = src.join(file);
        if from.is_file() {
            std::fs::copy(&from, dst.join(file))
                .with_context(|| format!("copying {} into {}", from.display(), dst.display()))?;
        }
    }
    if src.join("init").is_dir() {
        copy_lineage(&src.join("init"), &dst.join("init"))?;
    }
    Ok(())
}

/// Writes the checkpoint of step `step` and points `latest.json` at it; older checkpoints are
/// removed once the pointer has moved.
fn checkpoint(trainer: &Trainer, dir: &Path, step: usize) -> Result<()> {
    let name = format!("step-{step:06}");
    let target = dir.join(&name);
    trainer
        .model()
        .save(&target)
        .with_context(|| format!("writing the checkpoint {}", target.display()))?;
    trainer.save_optimizer(&target.join("optimizer.bpk"))?;
    write_json(
        &dir.join("latest.json"),
        &Latest {
            step,
            dir: name.clone(),
        },
    )?;
    if let Ok(entries) = std::fs::read_dir(dir) {
        for entry in entries.flatten() {
            let n = entry.file_name().to_string_lossy().into_owned();
            if n.starts_with("step-") && n != name {
                let _ = std::fs::remove_dir_all(entry.path());
            }
        }
    }
    Ok(())
}

/// `loss.csv` opened for appending, holding only the steps before `start` (a resumed run drops
/// the lines written after its checkpoint, and a torn last line).
fn open_log(path: &Path, start: usize) -> Result<File> {
    let mut kept = String::from("step,loss,lr\n");
    if start > 0 {
        let f = File::open(path).with_context(|| format!("opening {}", path.display()))?;
        for line in BufReader::new(f).lines().skip(1) {
            let line = line.with_context(|| format!("reading {}", path.display()))?;
            let step = line.split(',').next().and_then(|s| s.parse::<usize>().ok());
            if line.split(',').count() == 3 && step.is_some_and(|s| s < start) {
                kept.push_str(&line);
                kept.push('\n');
            }
        }
    }
    write_file(path, kept.as_bytes())?;
    OpenOptions::new()
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}
