use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, GlyphId, PxScale, ScaleFont, point};
use plotters::style::{FontStyle, register_font};

use crate::{RgbImage, VizError};

/// DejaVu Sans (Bitstream Vera licence, `assets/DejaVuSans-LICENSE`), bundled so that pictures
/// look the same on every machine and need no installed fonts.
const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// The family name the bundled font is registered under; plotters' charts ask for it by default.
pub(crate) const FAMILY: &str = "sans-serif";

/// Registers the bundled font with plotters, once per process. Plotters lays out every chart
/// (SVG included) with it; every drawing entry point calls this first.
pub(crate) fn ensure_font() -> Result<(), VizError> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            register_font(FAMILY, FontStyle::Normal, FONT).map_err(|_| invalid_font().to_string())
        })
        .clone()
        .map_err(VizError::Backend)
}

/// The bundled font, parsed once, for our own glyph rasterising.
fn font() -> Result<&'static FontRef<'static>, VizError> {
    static PARSED: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    PARSED
        .get_or_init(|| FontRef::try_from_slice(FONT).ok())
        .as_ref()
        .ok_or_else(|| VizError::Backend(invalid_font().to_string()))
}

fn invalid_font() -> &'static str {
    "the bundled DejaVuSans.ttf is not a valid font"
}

/// Rasterises `text` set at `size` px (ab_glyph's scale: ascent − descent) with the pen starting
/// at `(0, 0)` on the baseline, calling `put(x, y, coverage)` for every touched pixel.
///
/// Glyphs are placed at sub-pixel pen positions with kerning and their own side bearings.
pub(crate) fn rasterise(
    text: &str,
    size: f64,
    mut put: impl FnMut(i32, i32, f32),
) -> Result<(), VizError> {
    let scaled = font()?.as_scaled(PxScale::from(size as f32));
    let mut pen = 0.0f32;
    let mut prev: Option<GlyphId> = None;
    for c in text.chars() {
        let id = scaled.glyph_id(c);
        if let Some(p) = prev {
            pen += scaled.kern(p, id);
        }
        let glyph = id.with_scale_and_position(scaled.scale(), point(pen, 0.0));
        if let Some(outline) = scaled.outline_glyph(glyph) {
            let b = outline.px_bounds();
            let (bx, by) = (b.min.x as i32, b.min.y as i32);
            outline.draw(|x, y, coverage| put(bx + x as i32, by + y as i32, coverage));
        }
        pen += scaled.h_advance(id);
        prev = Some(id);
    }
    Ok(())
}

/// Width in pixels of `text` set at `size`: the sum of advances and kerning, rounded up.
pub(crate) fn text_width(text: &str, size: f64) -> Result<u32, VizError> {
    let scaled = font()?.as_scaled(PxScale::from(size as f32));
    let mut width = 0.0f32;
    let mut prev: Option<GlyphId> = None;
    for c in text.chars() {
        let id = scaled.glyph_id(c);
        if let Some(p) = prev {
            width += scaled.kern(p, id);
        }
        width += scaled.h_advance(id);
        prev = Some(id);
    }
    Ok(width.max(0.0).ceil() as u32)
}

/// Draws `text` left-aligned with its baseline at `(x, baseline)`, anti-aliased onto `img`
/// (coverage blended over what is there) and clipped at the border.
pub(crate) fn draw_text(
    img: &mut RgbImage,
    text: &str,
    x: i32,
    baseline: i32,
    size: f64,
    color: [u8; 3],
) -> Result<(), VizError> {
    rasterise(text, size, |dx, dy, coverage| {
        let (px, py) = (x + dx, baseline + dy);
        let (Ok(px), Ok(py)) = (u32::try_from(px), u32::try_from(py)) else {
            return;
        };
        if let Some(under) = img.pixel(px, py) {
            let a = coverage.clamp(0.0, 1.0);
            let mix =
                |u: u8, c: u8| (f32::from(u) + (f32::from(c) - f32::from(u)) * a).round() as u8;
            img.put(
                px,
                py,
                [
                    mix(under[0], color[0]),
                    mix(under[1], color[1]),
                    mix(under[2], color[2]),
                ],
            );
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ink_columns(img: &RgbImage) -> Vec<u32> {
        (0..img.width())
            .filter(|&x| (0..img.height()).any(|y| img.pixel(x, y).is_some_and(|p| p[0] < 128)))
            .collect()
    }

    #[test]
    fn text_marks_pixels_near_its_baseline_only() {
        let mut img = RgbImage::new(60, 30, [255; 3]).unwrap();
        draw_text(&mut img, "Hg", 2, 20, 16.0, [0; 3]).unwrap();
        let dark_rows: Vec<u32> = (0..30)
            .filter(|&y| (0..60).any(|x| img.pixel(x, y).is_some_and(|p| p[0] < 128)))
            .collect();
        let (top, bottom) = (dark_rows[0], dark_rows[dark_rows.len() - 1]);
        // DejaVu's cap height is 0.729 em of an ascent − descent of 1.164 em: 10 px at 16 px;
        // its "g" descends about 3 px.
        assert!((9..=11).contains(&top), "top {top}");
        assert!((21..=24).contains(&bottom), "bottom {bottom}");
    }

    #[test]
    fn side_bearings_are_kept() {
        // "1" has a wide left side bearing: its ink starts well right of the pen, so "11"
        // has a blank column between the two strokes and none before the first one's width.
        let mut img = RgbImage::new(40, 24, [255; 3]).unwrap();
        draw_text(&mut img, "11", 0, 18, 16.0, [0; 3]).unwrap();
        let cols = ink_columns(&img);
        assert!(cols[0] >= 1, "first ink at {}", cols[0]);
        let gaps = cols.windows(2).filter(|w| w[1] > w[0] + 1).count();
        assert_eq!(gaps, 1, "two separate glyphs: {cols:?}");
    }

    #[test]
    fn wider_text_measures_wider() {
        let a = text_width("reused 1", 13.0).unwrap();
        let b = text_width("reused 1000", 13.0).unwrap();
        assert!(a > 20 && b > a, "{a} {b}");
        assert_eq!(text_width("", 13.0).unwrap(), 0);
    }

    #[test]
    fn the_font_registers() {
        assert_eq!(ensure_font(), Ok(()));
        assert_eq!(ensure_font(), Ok(()));
    }
}
