//! Frame files: their names, and the PNG codec with the header checks that run before any pixel
//! is decoded.

use std::fs::File;
use std::io::{self, BufReader, Write};
use std::path::Path;

use png::{BitDepth, ColorType};

use crate::EpisodeError;
use crate::limits::MAX_IMAGE_SIDE;

/// The file name of frame `t` of a camera: `frame_{t:03}.png` for the single unnamed camera,
/// `frame_{t:03}_{camera}.png` for a named one (episode format v1, "Frames").
///
/// `t` has at least three digits and no more padding than that: `frame_999.png` is followed by
/// `frame_1000.png`.
pub fn frame_file_name(t: usize, camera: Option<&str>) -> String {
    match camera {
        None => format!("frame_{t:03}.png"),
        Some(name) => format!("frame_{t:03}_{name}.png"),
    }
}

/// Opens a PNG and reads its header only, checking it against the limit, the accepted colour
/// types and `expected = (H, W)`. Returns the decoder positioned after the header, and whether
/// the pixels carry an alpha channel.
fn open_checked(
    path: &Path,
    expected: (usize, usize),
) -> Result<(png::Decoder<BufReader<File>>, bool), EpisodeError> {
    let file = File::open(path).map_err(|source| EpisodeError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    let info = decoder
        .read_header_info()
        .map_err(|e| decoding_error(path, e))?;
    let (width, height) = (info.width, info.height);
    // The limit comes first: nothing below may size a buffer from an unchecked header.
    if width as usize > MAX_IMAGE_SIDE || height as usize > MAX_IMAGE_SIDE {
        return Err(EpisodeError::ImageTooLarge {
            path: path.to_path_buf(),
            width,
            height,
        });
    }
    let has_alpha = match (info.color_type, info.bit_depth) {
        (ColorType::Rgb, BitDepth::Eight) => false,
        (ColorType::Rgba, BitDepth::Eight) => true,
        (colour, BitDepth::Eight) => {
            return Err(colour_error(path, format!("{colour:?}")));
        }
        (colour, depth) => {
            return Err(colour_error(
                path,
                format!("{colour:?} at {} bits", depth as u8),
            ));
        }
    };
    if (height as usize, width as usize) != expected {
        return Err(EpisodeError::SizeMismatch {
            path: path.to_path_buf(),
            width,
            height,
            expected,
        });
    }
    Ok((decoder, has_alpha))
}

/// Checks a frame's PNG header (limit, colour type, size) without decoding its pixels.
pub(crate) fn check_header(path: &Path, expected: (usize, usize)) -> Result<(), EpisodeError> {
    open_checked(path, expected).map(|_| ())
}

/// Decodes a whole frame into `buf` as `H·W·3` bytes of row-major RGB, reusing `buf`'s
/// allocation. The stream is read to its end, so a file cut after the last pixel row (a missing
/// checksum or `IEND`) is still reported as truncated.
pub(crate) fn decode_rgb_into(
    path: &Path,
    expected: (usize, usize),
    buf: &mut Vec<u8>,
) -> Result<(), EpisodeError> {
    let (decoder, has_alpha) = open_checked(path, expected)?;
    let mut reader = decoder.read_info().map_err(|e| decoding_error(path, e))?;
    // The header check bounds this by MAX_IMAGE_SIDE² · 4 bytes.
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| decoding_error(path, png::DecodingError::LimitsExceeded))?;
    buf.resize(size, 0);
    reader
        .next_frame(buf)
        .map_err(|e| decoding_error(path, e))?;
    reader.finish().map_err(|e| decoding_error(path, e))?;
    if has_alpha {
        drop_alpha(buf);
    }
    Ok(())
}

/// Compacts RGBA pixels to RGB in place: pixel `p` moves from `4p` to `3p`, which never overtakes
/// a pixel not yet moved.
fn drop_alpha(buf: &mut Vec<u8>) {
    let pixels = buf.len() / 4;
    for p in 1..pixels {
        buf.copy_within(4 * p..4 * p + 3, 3 * p);
    }
    buf.truncate(3 * pixels);
}

/// Encodes `rgb` (`H·W·3` bytes, row-major) as an 8-bit RGB PNG. `path` only names the file in
/// errors; the bytes go to `out`.
pub(crate) fn encode_rgb<W: Write>(
    out: W,
    path: &Path,
    (height, width): (usize, usize),
    rgb: &[u8],
) -> Result<(), EpisodeError> {
    let encoding = |source| EpisodeError::Encode {
        path: path.to_path_buf(),
        source,
    };
    // Lossless: the caller has validated both sides against MAX_IMAGE_SIDE.
    let mut encoder = png::Encoder::new(out, width as u32, height as u32);
    encoder.set_color(ColorType::Rgb);
    encoder.set_depth(BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(encoding)?;
    writer.write_image_data(rgb).map_err(encoding)?;
    writer.finish().map_err(encoding)
}

fn colour_error(path: &Path, colour: String) -> EpisodeError {
    EpisodeError::ColourType {
        path: path.to_path_buf(),
        colour,
    }
}

/// An operating-system failure while reading stays an I/O error; running out of bytes and every
/// format error mean the file itself is bad.
fn decoding_error(path: &Path, error: png::DecodingError) -> EpisodeError {
    match error {
        png::DecodingError::IoError(source) if source.kind() != io::ErrorKind::UnexpectedEof => {
            EpisodeError::Io {
                path: path.to_path_buf(),
                source,
            }
        }
        source => EpisodeError::Corrupt {
            path: path.to_path_buf(),
            source,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(t: usize, camera: Option<&str>, expected: &str) {
        assert_eq!(frame_file_name(t, camera), expected, "t = {t}, {camera:?}");
    }

    #[test]
    fn names_pad_to_three_digits_and_no_further() {
        check(0, None, "frame_000.png");
        check(7, None, "frame_007.png");
        check(42, None, "frame_042.png");
        check(999, None, "frame_999.png");
        check(1000, None, "frame_1000.png");
        check(12345, None, "frame_12345.png");
    }

    #[test]
    fn named_cameras_follow_the_index() {
        check(0, Some("corner"), "frame_000_corner.png");
        check(12, Some("wrist"), "frame_012_wrist.png");
        check(1000, Some("cam-2"), "frame_1000_cam-2.png");
    }

    fn check_drop_alpha(rgba: &[u8], rgb: &[u8]) {
        let mut buf = rgba.to_vec();
        drop_alpha(&mut buf);
        assert_eq!(buf, rgb);
    }

    #[test]
    fn alpha_is_dropped_in_place() {
        check_drop_alpha(&[], &[]);
        check_drop_alpha(&[1, 2, 3, 255], &[1, 2, 3]);
        // Three pixels; each alpha (9, 99, 199) disappears, colours keep their order.
        check_drop_alpha(
            &[1, 2, 3, 9, 4, 5, 6, 99, 7, 8, 10, 199],
            &[1, 2, 3, 4, 5, 6, 7, 8, 10],
        );
    }

    #[test]
    fn encoded_frames_decode_to_the_same_bytes() {
        let dir = std::env::temp_dir().join(format!("tvcache-frame-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("frame_000.png");
        // 2×3 (H×W): 18 distinct bytes, so a transposed or shifted decode would differ.
        let rgb: Vec<u8> = (0..18).map(|i| i * 13).collect();
        let file = File::create(&path).expect("create");
        encode_rgb(file, &path, (2, 3), &rgb).expect("encode");
        let mut buf = vec![0xAA; 100];
        decode_rgb_into(&path, (2, 3), &mut buf).expect("decode");
        assert_eq!(buf, rgb);
        assert!(matches!(
            decode_rgb_into(&path, (3, 2), &mut buf),
            Err(EpisodeError::SizeMismatch {
                width: 3,
                height: 2,
                ..
            })
        ));
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}
