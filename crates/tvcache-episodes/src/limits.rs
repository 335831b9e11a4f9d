//! The limits episode format v1 sets on what a reader accepts.

/// The largest width or height a frame may declare. The format fixes it (episode format v1,
/// "Frames"): it is checked from the PNG header before decoding, so a corrupt or hostile header
/// can make the reader allocate at most 4096·4096·4 bytes = 64 MiB for one frame.
pub const MAX_IMAGE_SIDE: usize = 4096;
