use crate::color::{VIRIDIS_FIRST, VIRIDIS_LAST};
use crate::layout::{COLORBAR_HEIGHT, LABEL_FONT_SIZE, TEXT_COLOR};
use crate::overlay::WHITE;
use crate::scaled_frame::{draw_grid, draw_title, paint_scaled};
use crate::text::{draw_text, text_width};
use crate::{FrameLayout, Grid, HEATMAP_ALPHA_PERCENT, RgbImage, VizError, blend, grey, viridis};

/// Per-patch values (e.g. the task relevance `V_j` of paper §III-C from all heads, or from the
/// selected heads only) as a colour map over the greyed frame.
///
/// Each finite value is normalised to `t = (v − min) / (max − min)` over the finite values (all
/// `t = ½` when they are equal) and patch `j` shows `blend(grey(frame), viridis(t),
/// HEATMAP_ALPHA_PERCENT)`, so the minimum gets viridis' first colour and the maximum its last.
/// Non-finite values leave their patch plain grey. Under the frame a colour bar runs from the
/// first colour (left) to the last (right), labelled with the minimum and maximum. The geometry is
/// [`FrameLayout::new(grid, scale)`](FrameLayout); the canvas is `layout.width()` ×
/// `layout.heatmap_height()`.
pub fn heatmap(
    frame: &RgbImage,
    grid: Grid,
    values: &[f32],
    scale: u32,
    title: &str,
) -> Result<RgbImage, VizError> {
    grid.check_frame(frame)?;
    grid.check_len("values", values.len())?;
    let layout = FrameLayout::new(grid, scale)?;

    let range = finite_range(values);
    let shade: Vec<Option<[u8; 3]>> = values
        .iter()
        .map(|&v| {
            let (lo, hi) = range?;
            if !v.is_finite() {
                return None;
            }
            let t = if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
            Some(viridis(t))
        })
        .collect();

    let mut canvas = RgbImage::new(layout.width(), layout.heatmap_height(), WHITE)?;
    paint_scaled(&mut canvas, frame, &layout, |j, rgb| match shade[j] {
        Some(c) => blend(grey(rgb), c, HEATMAP_ALPHA_PERCENT),
        None => grey(rgb),
    });
    draw_grid(&mut canvas, &layout);
    draw_title(&mut canvas, title)?;

    let (bx, by, bw, bh) = layout.colorbar_rect();
    for i in 0..bw {
        let c = match i {
            0 => VIRIDIS_FIRST,
            i if i + 1 == bw => VIRIDIS_LAST,
            i => viridis(i as f32 / (bw - 1) as f32),
        };
        canvas.fill_rect(bx + i, by, 1, bh, c);
    }
    let baseline = (by + COLORBAR_HEIGHT + 14) as i32;
    match range {
        Some((lo, hi)) => {
            let (lo, hi) = (format_value(lo), format_value(hi));
            draw_text(
                &mut canvas,
                &lo,
                bx as i32,
                baseline,
                LABEL_FONT_SIZE,
                TEXT_COLOR,
            )?;
            let w = text_width(&hi, LABEL_FONT_SIZE)?;
            let x = (bx + bw).saturating_sub(w) as i32;
            draw_text(&mut canvas, &hi, x, baseline, LABEL_FONT_SIZE, TEXT_COLOR)?;
        }
        None => draw_text(
            &mut canvas,
            "no finite value",
            bx as i32,
            baseline,
            LABEL_FONT_SIZE,
            TEXT_COLOR,
        )?,
    }
    Ok(canvas)
}

/// Minimum and maximum of the finite values, or `None` when there are none.
fn finite_range(values: &[f32]) -> Option<(f32, f32)> {
    values
        .iter()
        .filter(|v| v.is_finite())
        .fold(None, |acc, &v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// A colour-bar label: four significant digits in plain notation between 10⁻³ and 10⁴,
/// scientific notation outside.
fn format_value(v: f32) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".to_string()
    } else if (1e-3..1e4).contains(&a) {
        let decimals = (3 - a.log10().floor() as i32).clamp(0, 6) as usize;
        format!("{v:.decimals$}")
    } else {
        format!("{v:.3e}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GRID: Grid = Grid {
        rows: 2,
        cols: 3,
        patch: 4,
    };

    fn frame() -> RgbImage {
        // Grey of (200,100,50) is 124 (see color.rs).
        RgbImage::new(12, 8, [200, 100, 50]).unwrap()
    }

    fn check(values: &[f32], expected: [[u8; 3]; 6]) {
        let img = heatmap(&frame(), GRID, values, 3, "relevance").unwrap();
        let layout = FrameLayout::new(GRID, 3).unwrap();
        for (j, want) in expected.iter().enumerate() {
            let (x, y) = layout.patch_center(j).unwrap();
            assert_eq!(img.pixel(x, y), Some(*want), "patch {j} of {values:?}");
        }
    }

    // 60 % colour over grey 124, (124·40 + c·60 + 50) / 100 per channel:
    // first stop (68,1,84): (4960+4080+50)/100 = 90, (4960+60+50)/100 = 50, (4960+5040+50)/100 = 100
    const LOW: [u8; 3] = [90, 50, 100];
    // middle stop (33,144,140): 69, 136, 134
    const MID: [u8; 3] = [69, 136, 134];
    // last stop (253,231,37): 201, 188, 72
    const HIGH: [u8; 3] = [201, 188, 72];
    const GREY: [u8; 3] = [124, 124, 124];

    #[test]
    fn min_gets_the_first_colour_and_max_the_last() {
        check(
            &[1.0, 3.0, 2.0, f32::NAN, 1.0, 2.0],
            [LOW, HIGH, MID, GREY, LOW, MID],
        );
        // Shifting and scaling the values changes nothing.
        check(
            &[-10.0, 90.0, 40.0, f32::INFINITY, -10.0, 40.0],
            [LOW, HIGH, MID, GREY, LOW, MID],
        );
    }

    #[test]
    fn constant_and_non_finite_values_do_not_panic() {
        check(&[5.0; 6], [MID; 6]);
        check(&[f32::NAN; 6], [GREY; 6]);
    }

    #[test]
    fn colour_bar_runs_first_to_last() {
        let img = heatmap(&frame(), GRID, &[0.0, 1.0, 0.0, 0.0, 0.0, 0.0], 3, "").unwrap();
        let layout = FrameLayout::new(GRID, 3).unwrap();
        assert_eq!((img.width(), img.height()), (240, layout.heatmap_height()));
        let (x, y, w, h) = layout.colorbar_rect();
        assert_eq!(img.pixel(x, y + h / 2), Some(VIRIDIS_FIRST));
        assert_eq!(img.pixel(x + w - 1, y + h / 2), Some(VIRIDIS_LAST));
        assert_eq!(img.pixel(x + w, y + h / 2), Some(WHITE));
    }

    #[test]
    fn labels_by_hand() {
        for (v, s) in [
            (0.0, "0"),
            (0.123456, "0.1235"),
            (1.5, "1.500"),
            (1234.5, "1234"),
            (-2.0, "-2.000"),
            (12345.0, "1.234e4"),
            (0.00012, "1.200e-4"),
        ] {
            assert_eq!(format_value(v), s, "{v}");
        }
    }

    #[test]
    fn mismatched_values_are_a_typed_error() {
        assert_eq!(
            heatmap(&frame(), GRID, &[1.0; 7], 3, ""),
            Err(VizError::Length {
                field: "values".into(),
                expected: 6,
                actual: 7
            })
        );
    }
}
