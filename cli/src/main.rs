//! `tvcache`: training-free visual-token caching for VLA inference, from the command line.

mod commands;
mod export;
mod replay;
mod report;
mod util;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::commands::{backbone, eval, flops, init_model, merge, run, serve, sweep, train, viz};

/// mimalloc keeps the buffers a forward frees for the next layer; glibc's allocator hands them
/// back to the kernel and faults them in again, a fifth of a step on the 8-layer model.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Training-free visual-token caching for Vision-Language-Action inference.
#[derive(Debug, Parser)]
#[command(name = "tvcache", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the LLaMA backbone alone, e.g. to hold the port against transformers.
    #[command(subcommand)]
    Backbone(backbone::BackboneCommand),
    /// FLOPs of a model or preset under a reuse/drop schedule, exact and by the papers' convention.
    Flops(flops::FlopsArgs),
    /// Replay recorded episodes through a caching method and report proxies, FLOPs and latency.
    Run(run::RunArgs),
    /// Serve the policy to a simulator or robot over openpi's websocket protocol.
    Serve(serve::ServeArgs),
    /// Every method at every retention over a dataset: resumable, shardable, with result tables.
    Sweep(sweep::SweepArgs),
    /// Join the results of sweep shards into one and write its tables.
    Merge(merge::MergeArgs),
    /// Write a randomly initialised policy shaped for a dataset.
    InitModel(init_model::InitModelArgs),
    /// What a policy has learned: action error against the expert and a constant, instruction
    /// sensitivity, text→vision attention entropy per layer and head.
    Eval(eval::EvalArgs),
    /// Train a policy by behaviour cloning on recorded episodes (resumable).
    Train(train::TrainArgs),
    /// Pictures of one episode: which patches a method reused, recomputed or dropped and why.
    Viz(viz::VizArgs),
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            // clap prints help and version to stdout with exit 0, usage errors to stderr with 2.
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    // A bad `TVCACHE_MAX_ISA` is an error before any work, not a panic inside a kernel.
    if let Err(e) = tvcache_types::simd::cap_from_env() {
        eprintln!("error: {e}");
        return ExitCode::from(1);
    }
    // A command that computes on this thread works in rayon's pool, so the forward's parallel
    // regions are joins rather than hand-offs to a pool thread
    // (`tvcache_model::join_thread_pool`). The server computes on its connections' threads and
    // waits here, so it leaves every pool thread to them.
    if !matches!(cli.command, Command::Serve(_)) {
        tvcache_model::join_thread_pool();
    }
    let result = match cli.command {
        Command::Backbone(cmd) => backbone::run(cmd),
        Command::Flops(args) => flops::run(&args),
        Command::Run(args) => run::run(&args),
        Command::Serve(args) => serve::run(&args),
        Command::Sweep(args) => sweep::run(&args),
        Command::Merge(args) => merge::run(&args),
        Command::InitModel(args) => init_model::run(&args),
        Command::Train(args) => train::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Viz(args) => viz::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
