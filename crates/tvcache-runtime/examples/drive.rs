//! Drives a policy through one recorded episode with the step runtime, as another program (a
//! server, a binding) would: one `PolicySession`, one `step` per frame.
//!
//! `cargo run --release -p tvcache-runtime --example drive -- [MODEL_DIR] [EPISODE_DIR] [METHOD]
//! [RETENTION]` (defaults: `fixtures/model`, `fixtures/episodes/reach/ep_100`, `tvcache`, 0.25).

use std::error::Error;
use std::path::PathBuf;
use std::sync::Arc;

use tvcache_episodes::Episode;
use tvcache_methods::{Method, RouterConfig};
use tvcache_model::{Backend, Vla};
use tvcache_runtime::{Observation, PolicySession};
use tvcache_types::{Frame, Retention};

/// A program that steps a policy should use an allocator that keeps freed buffers (glibc's
/// returns them to the kernel each layer and faults them back in; see `docs/method.md`).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> Result<(), Box<dyn Error>> {
    // And should step it from a thread of rayon's pool (`tvcache_model::join_thread_pool`).
    tvcache_model::join_thread_pool();
    let mut args = std::env::args().skip(1);
    let model_dir = PathBuf::from(args.next().unwrap_or_else(|| "fixtures/model".into()));
    let episode_dir = PathBuf::from(
        args.next()
            .unwrap_or_else(|| "fixtures/episodes/reach/ep_100".into()),
    );
    let method: Method = args.next().as_deref().unwrap_or("tvcache").parse()?;
    let retention = Retention::new(args.next().map_or(Ok(0.25), |r| r.parse())?)?;

    let model = Arc::new(Vla::load(&model_dir, &Backend::default().device())?);
    let episode = Episode::open(&episode_dir)?;
    let mut session = PolicySession::new(
        Arc::clone(&model),
        method,
        &RouterConfig::default(),
        retention,
    )?;
    let (height, width) = model.config().grid.image_size();
    let cameras = model.config().grid.cameras();
    println!(
        "{method} at r = {} on {}",
        retention.get(),
        episode_dir.display()
    );
    for t in 0..episode.len() {
        let pixels = (0..cameras)
            .map(|c| episode.load_frame(t, c))
            .collect::<Result<Vec<_>, _>>()?;
        let frames = pixels
            .iter()
            .map(|p| Frame::new(height, width, p))
            .collect::<Result<Vec<_>, _>>()?;
        let proprio = episode.proprio.as_ref().map(|p| p[t].as_slice());
        let out = session.step(&Observation {
            frames: &frames,
            instruction: &episode.instruction,
            proprio: proprio.filter(|_| model.config().proprio_dim > 0),
        })?;
        let reused: usize = out.reused_per_layer().iter().sum();
        println!(
            "t={t:3}  {:?}  reused {reused:5} token-layers  {:.3} GFLOPs  model {:.1} ms  routing {:.2} ms  first action {:.3?}",
            out.stats.outcome,
            out.flops.total() as f64 / 1e9,
            out.timings.model.as_secs_f64() * 1e3,
            out.timings.routing.total.as_secs_f64() * 1e3,
            out.actions[0],
        );
    }
    Ok(())
}
