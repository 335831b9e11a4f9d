use tvcache_types::Frame;

/// What the robot sends at one query: the camera frames, the instruction and the
/// proprioception.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// One frame per camera of the model's grid, in camera order, each the grid's image size.
    pub frames: &'a [Frame<'a>],
    /// The task instruction, as the user wrote it; the session tokenizes it (once while it stays
    /// the same).
    pub instruction: &'a str,
    /// The proprio values, when the model takes them (`None` otherwise).
    pub proprio: Option<&'a [f32]>,
}
