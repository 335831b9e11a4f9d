//! One query's input read from a recorded episode.

use anyhow::Result;
use tvcache_episodes::Episode;
use tvcache_model::Vla;
use tvcache_runtime::Observation;
use tvcache_types::Frame;

/// Every camera's frame `t` of `ep`, decoded (RGB8, the model's image size: the dataset was
/// checked against the model when it was opened).
pub fn query_frames(ep: &Episode, t: usize, model: &Vla) -> Result<Vec<Vec<u8>>> {
    let cameras = model.config().grid.cameras();
    Ok((0..cameras)
        .map(|c| ep.load_frame(t, c))
        .collect::<Result<_, _>>()?)
}

/// The frames of [`query_frames`] as the runtime takes them.
pub fn as_frames<'a>(pixels: &'a [Vec<u8>], model: &Vla) -> Result<Vec<Frame<'a>>> {
    let (h, w) = model.config().grid.image_size();
    Ok(pixels
        .iter()
        .map(|p| Frame::new(h, w, p))
        .collect::<Result<_, _>>()?)
}

/// The observation at frame `t` of `ep`: `frames`, the instruction, and the proprio row when
/// the model takes proprio.
pub fn observation<'a>(
    ep: &'a Episode,
    t: usize,
    frames: &'a [Frame<'a>],
    model: &Vla,
) -> Observation<'a> {
    let proprio = ep
        .proprio
        .as_ref()
        .map(|p| p[t].as_slice())
        .filter(|_| model.config().proprio_dim > 0);
    Observation {
        frames,
        instruction: &ep.instruction,
        proprio,
    }
}
