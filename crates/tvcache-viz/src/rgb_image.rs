use crate::VizError;

/// The largest image this crate builds, in pixels: 2²⁸ (about 800 MB of RGB). Our largest
/// pictures (a grid of a dozen 3×-scaled 224×224 overlays) are a few megapixels; the cap turns an
/// absurd size (a `u32::MAX` gap) into an error instead of an allocation failure.
pub const MAX_PIXELS: u64 = 1 << 28;

/// An 8-bit RGB picture, rows top to bottom, three bytes per pixel.
///
/// The fields are private so that `data.len() == width · height · 3` always holds: every
/// function of this crate that takes an image can then index it without checking.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl RgbImage {
    /// A `width × height` image filled with `fill`.
    pub fn new(width: u32, height: u32, fill: [u8; 3]) -> Result<Self, VizError> {
        let len = checked_len(width, height)?;
        let mut data = Vec::with_capacity(len);
        for _ in 0..(len / 3) {
            data.extend_from_slice(&fill);
        }
        Ok(RgbImage {
            width,
            height,
            data,
        })
    }

    /// Wraps an existing row-major RGB8 buffer, which must hold exactly `width · height · 3` bytes.
    pub fn from_rgb(width: u32, height: u32, data: Vec<u8>) -> Result<Self, VizError> {
        let expected = checked_len(width, height)?;
        if data.len() != expected {
            return Err(VizError::BufferSize {
                width,
                height,
                expected,
                actual: data.len(),
            });
        }
        Ok(RgbImage {
            width,
            height,
            data,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The row-major RGB8 bytes.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// The bytes, giving up the image.
    pub fn into_data(self) -> Vec<u8> {
        self.data
    }

    /// The colour at column `x`, row `y`; `None` outside the image.
    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = self.offset(x, y);
        Some([self.data[i], self.data[i + 1], self.data[i + 2]])
    }

    /// The image as a PNG file (8-bit RGB, no metadata).
    pub fn to_png(&self) -> Result<Vec<u8>, VizError> {
        let encode = |e: png::EncodingError| VizError::Encode {
            format: "png",
            message: e.to_string(),
        };
        let mut out = Vec::new();
        let mut encoder = png::Encoder::new(&mut out, self.width, self.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(encode)?;
        writer.write_image_data(&self.data).map_err(encode)?;
        writer.finish().map_err(encode)?;
        Ok(out)
    }

    /// Sets one pixel; outside the image it does nothing, so drawing code may clip freely.
    pub(crate) fn put(&mut self, x: u32, y: u32, color: [u8; 3]) {
        if x < self.width && y < self.height {
            let i = self.offset(x, y);
            self.data[i..i + 3].copy_from_slice(&color);
        }
    }

    /// Fills the rectangle `[x, x + w) × [y, y + h)`, clipped to the image.
    pub(crate) fn fill_rect(&mut self, x: u32, y: u32, w: u32, h: u32, color: [u8; 3]) {
        let x_end = x.saturating_add(w).min(self.width);
        let y_end = y.saturating_add(h).min(self.height);
        for row in y.min(y_end)..y_end {
            for col in x.min(x_end)..x_end {
                self.put(col, row, color);
            }
        }
    }

    /// Copies `src` with its top-left corner at `(x, y)`, clipped to this image.
    pub(crate) fn paste(&mut self, src: &RgbImage, x: u32, y: u32) {
        let cols = src.width.min(self.width.saturating_sub(x)) as usize;
        for row in 0..src.height {
            let Some(dst_row) = y.checked_add(row).filter(|r| *r < self.height) else {
                break;
            };
            if cols == 0 {
                break;
            }
            let s = src.offset(0, row);
            let d = self.offset(x, dst_row);
            self.data[d..d + 3 * cols].copy_from_slice(&src.data[s..s + 3 * cols]);
        }
    }

    /// Overwrites the pixels of row `y` from column `x` on with `rgb` (three bytes a pixel),
    /// clipped to the image.
    pub(crate) fn copy_row(&mut self, x: u32, y: u32, rgb: &[u8]) {
        if x >= self.width || y >= self.height {
            return;
        }
        let n = (rgb.len() / 3).min((self.width - x) as usize) * 3;
        let d = self.offset(x, y);
        self.data[d..d + n].copy_from_slice(&rgb[..n]);
    }

    /// The bytes, for drawing backends that write into an RGB buffer in place.
    pub(crate) fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    fn offset(&self, x: u32, y: u32) -> usize {
        (y as usize * self.width as usize + x as usize) * 3
    }
}

/// `width · height · 3`, or an error above [`MAX_PIXELS`].
pub(crate) fn checked_len(width: u32, height: u32) -> Result<usize, VizError> {
    let pixels = u64::from(width) * u64::from(height);
    if pixels > MAX_PIXELS {
        return Err(VizError::TooLarge {
            what: "image",
            width: u64::from(width),
            height: u64::from(height),
            limit: "2^28 pixels",
        });
    }
    // At most 3·2²⁸ bytes, which fits usize on every target this crate builds for.
    usize::try_from(pixels * 3).map_err(|_| VizError::TooLarge {
        what: "image",
        width: u64::from(width),
        height: u64::from(height),
        limit: "the address space",
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(width: u32, height: u32, len: usize, ok: bool) {
        let got = RgbImage::from_rgb(width, height, vec![7; len]);
        assert_eq!(
            got.is_ok(),
            ok,
            "{width}×{height} with {len} bytes: {got:?}"
        );
        if !ok {
            assert_eq!(
                got,
                Err(VizError::BufferSize {
                    width,
                    height,
                    expected: width as usize * height as usize * 3,
                    actual: len
                })
            );
        }
    }

    #[test]
    fn from_rgb_checks_the_length() {
        check(2, 3, 18, true);
        check(2, 3, 17, false);
        check(2, 3, 19, false);
        check(0, 5, 0, true);
        check(1, 1, 0, false);
    }

    #[test]
    fn pixels_are_row_major() {
        // 2×2: (0,0) red, (1,0) green, (0,1) blue, (1,1) white.
        let img =
            RgbImage::from_rgb(2, 2, vec![255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255]).unwrap();
        assert_eq!(img.pixel(1, 0), Some([0, 255, 0]));
        assert_eq!(img.pixel(0, 1), Some([0, 0, 255]));
        assert_eq!(img.pixel(2, 0), None);
        assert_eq!(img.pixel(0, 2), None);
    }

    #[test]
    fn new_fills_and_refuses_absurd_sizes() {
        let img = RgbImage::new(3, 2, [1, 2, 3]).unwrap();
        assert_eq!(img.data().len(), 18);
        assert_eq!(img.pixel(2, 1), Some([1, 2, 3]));
        assert!(matches!(
            RgbImage::new(u32::MAX, u32::MAX, [0; 3]),
            Err(VizError::TooLarge { .. })
        ));
    }

    #[test]
    fn png_round_trips() {
        let mut img = RgbImage::new(5, 4, [10, 20, 30]).unwrap();
        img.put(4, 3, [200, 100, 0]);
        let bytes = img.to_png().unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (5, 4));
        assert_eq!(&buf[..info.buffer_size()], img.data());
    }

    #[test]
    fn paste_and_fill_clip_at_the_border() {
        let mut img = RgbImage::new(3, 3, [0; 3]).unwrap();
        let src = RgbImage::new(2, 2, [9; 3]).unwrap();
        img.paste(&src, 2, 2);
        assert_eq!(img.pixel(2, 2), Some([9; 3]));
        assert_eq!(img.pixel(1, 1), Some([0; 3]));
        img.fill_rect(1, 0, 10, 1, [5; 3]);
        assert_eq!(img.pixel(0, 0), Some([0; 3]));
        assert_eq!(img.pixel(2, 0), Some([5; 3]));
        assert_eq!(img.pixel(1, 1), Some([0; 3]));
    }
}
