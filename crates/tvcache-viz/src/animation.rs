use gif::{Encoder, Frame, Repeat};

use crate::overlay::WHITE;
use crate::{RgbImage, VizError};

/// NeuQuant's speed for quantising each frame to 256 colours: 1 is best and slowest, 30 fastest;
/// 10 is the gif crate's recommended compromise, well under a second for a 700×800 overlay.
const QUANTISE_SPEED: i32 = 10;

/// A looping animated GIF of `frames`, each shown for `delay_centiseconds` (hundredths of a
/// second, the unit GIF stores), e.g. the overlays of an episode's control steps.
///
/// The animation is as large as the largest frame; smaller frames are padded with white at the
/// right and bottom. Each frame gets its own 256-colour palette.
pub fn gif(frames: &[RgbImage], delay_centiseconds: u16) -> Result<Vec<u8>, VizError> {
    if frames.is_empty() {
        return Err(VizError::Empty {
            name: "frames".into(),
        });
    }
    let width = frames.iter().map(RgbImage::width).max().unwrap_or(0);
    let height = frames.iter().map(RgbImage::height).max().unwrap_or(0);
    let (Ok(w), Ok(h)) = (u16::try_from(width), u16::try_from(height)) else {
        return Err(VizError::TooLarge {
            what: "gif frame",
            width: u64::from(width),
            height: u64::from(height),
            limit: "65535 px a side",
        });
    };
    if w == 0 || h == 0 {
        return Err(VizError::Zero {
            field: "frame size",
        });
    }
    let encode = |e: gif::EncodingError| VizError::Encode {
        format: "gif",
        message: e.to_string(),
    };
    let mut out = Vec::new();
    {
        let mut encoder = Encoder::new(&mut out, w, h, &[]).map_err(encode)?;
        encoder.set_repeat(Repeat::Infinite).map_err(encode)?;
        for img in frames {
            let padded;
            let img = if (img.width(), img.height()) == (width, height) {
                img
            } else {
                let mut canvas = RgbImage::new(width, height, WHITE)?;
                canvas.paste(img, 0, 0);
                padded = canvas;
                &padded
            };
            let mut frame = Frame::from_rgb_speed(w, h, img.data(), QUANTISE_SPEED);
            frame.delay = delay_centiseconds;
            encoder.write_frame(&frame).map_err(encode)?;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(bytes: &[u8]) -> (u16, u16, Vec<(u16, Vec<u8>)>) {
        let mut options = gif::DecodeOptions::new();
        options.set_color_output(gif::ColorOutput::RGBA);
        let mut decoder = options.read_info(bytes).unwrap();
        let (w, h) = (decoder.width(), decoder.height());
        let mut frames = Vec::new();
        while let Some(f) = decoder.read_next_frame().unwrap() {
            frames.push((f.delay, f.buffer.to_vec()));
        }
        (w, h, frames)
    }

    #[test]
    fn frames_come_back_in_order() {
        let red = RgbImage::new(6, 4, [255, 0, 0]).unwrap();
        let blue = RgbImage::new(6, 4, [0, 0, 255]).unwrap();
        let small = RgbImage::new(3, 2, [0, 255, 0]).unwrap();
        let bytes = gif(&[red, blue, small], 25).unwrap();
        assert_eq!(&bytes[..6], b"GIF89a");
        assert!(
            bytes.windows(11).any(|w| w == b"NETSCAPE2.0"),
            "the looping extension is written"
        );
        let (w, h, frames) = decode(&bytes);
        assert_eq!((w, h), (6, 4));
        assert_eq!(frames.len(), 3);
        assert!(frames.iter().all(|(delay, _)| *delay == 25));
        // RGBA output: the first pixel of each frame, then the padding of the small one.
        assert_eq!(&frames[0].1[..3], &[255, 0, 0]);
        assert_eq!(&frames[1].1[..3], &[0, 0, 255]);
        assert_eq!(&frames[2].1[..3], &[0, 255, 0]);
        assert_eq!(&frames[2].1[(5 * 4)..(5 * 4 + 3)], &[255, 255, 255]);
    }

    #[test]
    fn empty_and_oversized_inputs_are_errors() {
        assert_eq!(
            gif(&[], 10),
            Err(VizError::Empty {
                name: "frames".into()
            })
        );
        let wide = RgbImage::new(70_000, 1, [0; 3]).unwrap();
        assert!(matches!(gif(&[wide], 10), Err(VizError::TooLarge { .. })));
        let empty = RgbImage::new(0, 0, [0; 3]).unwrap();
        assert!(matches!(gif(&[empty], 10), Err(VizError::Zero { .. })));
    }
}
