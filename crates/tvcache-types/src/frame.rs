use crate::TypesError;

/// One camera image: 8-bit RGB, row-major, channels last (`HWC`), borrowed from the caller.
///
/// Only the buffer length is checked here; whether the frame fits a grid is checked where a grid
/// is at hand (patch similarity, the model's patch embedding). Patch similarity, the model and the
/// step runtime all take frames in this form.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame<'a> {
    height: usize,
    width: usize,
    pixels: &'a [u8],
}

impl<'a> Frame<'a> {
    /// Wraps `pixels` as a `height × width` frame; the buffer must hold exactly `height · width · 3`
    /// bytes.
    pub fn new(height: usize, width: usize, pixels: &'a [u8]) -> Result<Self, TypesError> {
        let expected = height.checked_mul(width).and_then(|hw| hw.checked_mul(3));
        if expected != Some(pixels.len()) {
            return Err(TypesError::PixelBuffer {
                height,
                width,
                len: pixels.len(),
            });
        }
        Ok(Frame {
            height,
            width,
            pixels,
        })
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// The `height · width · 3` bytes, row-major, channels last.
    pub fn pixels(&self) -> &'a [u8] {
        self.pixels
    }

    /// The `width · 3` bytes of pixel row `y`.
    pub fn row(&self, y: usize) -> &'a [u8] {
        let stride = self.width * 3;
        &self.pixels[y * stride..(y + 1) * stride]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(height: usize, width: usize, len: usize, ok: bool) {
        let pixels = vec![0u8; len];
        let frame = Frame::new(height, width, &pixels);
        assert_eq!(frame.is_ok(), ok, "{height}×{width} with {len} bytes");
        if let Err(err) = frame {
            assert_eq!(err, TypesError::PixelBuffer { height, width, len });
        }
    }

    #[test]
    fn buffer_length_is_checked() {
        check(4, 6, 72, true);
        check(4, 6, 71, false);
        check(4, 6, 73, false);
        // A grey-scale buffer (one byte a pixel) is not an RGB frame.
        check(4, 6, 24, false);
        check(0, 0, 0, true);
        // height · width · 3 overflows: no buffer can match.
        check(usize::MAX, 2, 0, false);
    }

    #[test]
    fn rows_are_width_times_three_bytes() {
        let pixels: Vec<u8> = (0..24).collect();
        let frame = Frame::new(2, 4, &pixels).expect("2·4·3 bytes");
        assert_eq!(frame.row(1), &pixels[12..24]);
        assert_eq!(
            (frame.height(), frame.width(), frame.pixels().len()),
            (2, 4, 24)
        );
    }
}
