use crate::layout::{GRID_COLOR, LABEL_FONT_SIZE, LEGEND_BASELINE, SWATCH, SWATCH_TOP, TEXT_COLOR};
use crate::scaled_frame::{draw_grid, draw_title, paint_scaled};
use crate::text::draw_text;
use crate::{FrameLayout, Grid, OVERLAY_ALPHA_PERCENT, PatchClass, RgbImage, VizError, blend};

/// Background of every canvas.
pub(crate) const WHITE: [u8; 3] = [0xFF; 3];

/// The frame, upscaled `scale`× by nearest neighbour, with every patch tinted by its class:
/// what one control step reused, recomputed and why (paper §III-B and §III-C).
///
/// A patch of class `c` shows `blend(frame, c.color(), OVERLAY_ALPHA_PERCENT)` pixel by pixel;
/// [`PatchClass::Computed`] patches keep the frame's colours. One-pixel grid lines mark the patch
/// boundaries, the title sits above, and the legend below lists every class present (in
/// [`PatchClass::ALL`] order) with its swatch and patch count, e.g. "reused 180". The geometry is
/// [`FrameLayout::new(grid, scale)`](FrameLayout); the canvas is `layout.width()` ×
/// `layout.overlay_height(number of classes present)`.
///
/// `classes[j]` is patch `j` in row-major order; the frame must be `cols·patch × rows·patch`.
pub fn overlay(
    frame: &RgbImage,
    grid: Grid,
    classes: &[PatchClass],
    scale: u32,
    title: &str,
) -> Result<RgbImage, VizError> {
    grid.check_frame(frame)?;
    grid.check_len("classes", classes.len())?;
    let layout = FrameLayout::new(grid, scale)?;

    let mut counts = [0usize; PatchClass::ALL.len()];
    for class in classes {
        counts[*class as usize] += 1;
    }
    let present: Vec<(PatchClass, usize)> = PatchClass::ALL
        .into_iter()
        .zip(counts)
        .filter(|(_, n)| *n > 0)
        .collect();

    let mut canvas = RgbImage::new(layout.width(), layout.overlay_height(present.len()), WHITE)?;
    paint_scaled(&mut canvas, frame, &layout, |j, rgb| {
        match classes[j].tint() {
            Some(tint) => blend(rgb, tint, OVERLAY_ALPHA_PERCENT),
            None => rgb,
        }
    });
    draw_grid(&mut canvas, &layout);
    draw_title(&mut canvas, title)?;
    for (k, (class, count)) in present.iter().enumerate() {
        let (x, y) = layout.legend_entry(k);
        canvas.fill_rect(x, y + SWATCH_TOP, SWATCH, SWATCH, GRID_COLOR);
        canvas.fill_rect(
            x + 1,
            y + SWATCH_TOP + 1,
            SWATCH - 2,
            SWATCH - 2,
            class.color(),
        );
        draw_text(
            &mut canvas,
            &format!("{} {count}", class.label()),
            (x + SWATCH + 6) as i32,
            (y + LEGEND_BASELINE) as i32,
            LABEL_FONT_SIZE,
            TEXT_COLOR,
        )?;
    }
    Ok(canvas)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::MARGIN;
    use PatchClass::*;
    use proptest::prelude::*;

    const GRID: Grid = Grid {
        rows: 2,
        cols: 3,
        patch: 4,
    };

    /// Patch `j` of the 2×3 test frame is filled with `COLORS[j]`.
    const COLORS: [[u8; 3]; 6] = [
        [200, 100, 50],
        [100, 100, 100],
        [0, 0, 0],
        [255, 255, 255],
        [10, 200, 30],
        [50, 60, 70],
    ];
    const CLASSES: [PatchClass; 6] = [Reused, Changed, TaskRelevant, Dropped, Computed, Reused];

    fn patchy_frame() -> RgbImage {
        let mut f = RgbImage::new(12, 8, [0; 3]).unwrap();
        for (j, c) in COLORS.iter().enumerate() {
            f.fill_rect((j % 3) as u32 * 4, (j / 3) as u32 * 4, 4, 4, *c);
        }
        f
    }

    fn check(img: &RgbImage, layout: &FrameLayout, j: usize, expected: [u8; 3]) {
        let (x, y) = layout.patch_center(j).unwrap();
        assert_eq!(
            img.pixel(x, y),
            Some(expected),
            "centre of patch {j} at ({x}, {y})"
        );
    }

    #[test]
    fn patch_centres_show_the_blend_by_hand() {
        let img = overlay(&patchy_frame(), GRID, &CLASSES, 3, "step 7").unwrap();
        let layout = FrameLayout::new(GRID, 3).unwrap();
        // 45 % class colour over 55 % frame, (base·55 + class·45 + 50) / 100 per channel:
        // (200,100,50) + blue (0,114,178):  110, (5500+5130+50)/100 = 106, (2750+8010+50)/100 = 108
        check(&img, &layout, 0, [110, 106, 108]);
        // (100,100,100) + yellow (240,228,66): 163, 158, 85
        check(&img, &layout, 1, [163, 158, 85]);
        // (0,0,0) + vermillion (213,94,0): (9585+50)/100 = 96, (4230+50)/100 = 42, 0
        check(&img, &layout, 2, [96, 42, 0]);
        // white + black: (14025+50)/100 = 140
        check(&img, &layout, 3, [140, 140, 140]);
        // computed: untouched
        check(&img, &layout, 4, [10, 200, 30]);
        // (50,60,70) + blue: (2750+50)/100 = 28, (3300+5130+50)/100 = 84, (3850+8010+50)/100 = 119
        check(&img, &layout, 5, [28, 84, 119]);
    }

    #[test]
    fn grid_lines_sit_on_patch_boundaries() {
        let img = overlay(&patchy_frame(), GRID, &CLASSES, 3, "").unwrap();
        // Patch 0 spans x = 8..20, patch 1 starts at x = 20; centre row of the top patches y = 34.
        assert_eq!(img.pixel(20, 34), Some(GRID_COLOR));
        assert_eq!(
            img.pixel(19, 34),
            Some([110, 106, 108]),
            "last column of patch 0"
        );
        assert_eq!(
            img.pixel(21, 34),
            Some([163, 158, 85]),
            "second column of patch 1"
        );
        // The boundary between the patch rows is y = 28 + 12 = 40; the closing lines are at
        // x = 8 + 36 = 44 and y = 28 + 24 = 52, just outside the frame.
        assert_eq!(img.pixel(14, 40), Some(GRID_COLOR));
        assert_eq!(img.pixel(14, 39), Some([110, 106, 108]));
        assert_eq!(img.pixel(44, 34), Some(GRID_COLOR));
        assert_eq!(img.pixel(14, 52), Some(GRID_COLOR));
        assert_eq!(img.pixel(45, 34), Some(WHITE));
        assert_eq!(img.pixel(MARGIN - 1, 34), Some(WHITE));
    }

    #[test]
    fn size_and_legend_are_as_documented() {
        let img = overlay(&patchy_frame(), GRID, &CLASSES, 3, "step 7").unwrap();
        // All five classes present, one legend column on the 240-px canvas:
        // 28 + 24 + 8 + 5·20 + 8 = 168.
        assert_eq!((img.width(), img.height()), (240, 168));
        let layout = FrameLayout::new(GRID, 3).unwrap();
        for (k, class) in PatchClass::ALL.iter().enumerate() {
            let (x, y) = layout.legend_entry(k);
            let inside = img.pixel(x + SWATCH / 2, y + SWATCH_TOP + SWATCH / 2);
            assert_eq!(inside, Some(class.color()), "swatch of {class:?}");
            assert_eq!(
                img.pixel(x, y + SWATCH_TOP),
                Some(GRID_COLOR),
                "outline of {class:?}"
            );
            // The label right of the swatch puts some dark pixels into the row.
            let label_ink = (x + SWATCH + 6..img.width())
                .flat_map(|px| (y..y + 20).map(move |py| (px, py)))
                .filter(|&(px, py)| img.pixel(px, py).is_some_and(|p| p[0] < 100))
                .count();
            assert!(
                label_ink > 10,
                "label of {class:?} has {label_ink} dark pixels"
            );
        }
    }

    #[test]
    fn legend_lists_only_present_classes() {
        let classes = [Computed, Computed, Reused, Computed, Computed, Computed];
        let img = overlay(&patchy_frame(), GRID, &classes, 3, "").unwrap();
        assert_eq!(img.height(), 28 + 24 + 8 + 2 * 20 + 8);
        let legend_top = FrameLayout::new(GRID, 3).unwrap().below_frame();
        let has = |color: [u8; 3]| {
            (legend_top..img.height())
                .any(|y| (0..img.width()).any(|x| img.pixel(x, y) == Some(color)))
        };
        assert!(has(Reused.color()));
        assert!(!has(TaskRelevant.color()));
        assert!(!has(Changed.color()));
        assert!(
            !has(Dropped.color()),
            "black appears only as a swatch, never in text"
        );
    }

    #[test]
    fn scaling_is_nearest_neighbour() {
        // A 8×4 gradient, one row of two 4-px patches, at 2×: patches of 8 px with grid lines.
        let grid = Grid {
            rows: 1,
            cols: 2,
            patch: 4,
        };
        let data: Vec<u8> = (0..32u8).flat_map(|i| [i * 8, 255 - i * 8, i]).collect();
        let frame = RgbImage::from_rgb(8, 4, data).unwrap();
        let img = overlay(&frame, grid, &[Computed, Computed], 2, "").unwrap();
        for (sx, sy) in [(1u32, 1u32), (3, 2), (5, 3), (7, 0)] {
            let want = frame.pixel(sx, sy);
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let (x, y) = (8 + 2 * sx + dx, 28 + 2 * sy + dy);
                if x == 8 || x == 16 || y == 28 {
                    continue;
                }
                assert_eq!(img.pixel(x, y), want, "({x}, {y}) from ({sx}, {sy})");
            }
        }
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let frame = patchy_frame();
        assert_eq!(
            overlay(&frame, GRID, &CLASSES[..5], 3, ""),
            Err(VizError::Length {
                field: "classes".into(),
                expected: 6,
                actual: 5
            })
        );
        assert_eq!(
            overlay(&frame, GRID, &CLASSES, 0, ""),
            Err(VizError::Zero { field: "scale" })
        );
        let wrong = Grid { patch: 2, ..GRID };
        assert!(matches!(
            overlay(&frame, wrong, &CLASSES, 3, ""),
            Err(VizError::FrameSize { .. })
        ));
    }

    proptest! {
        #[test]
        fn every_patch_shows_its_own_class(
            rows in 1usize..5,
            cols in 1usize..5,
            patch in 1usize..6,
            scale in 1u32..4,
            seed in any::<u64>(),
        ) {
            let grid = Grid { rows, cols, patch };
            let (w, h) = ((cols * patch) as u32, (rows * patch) as u32);
            let mut x = seed | 1;
            let mut next = || {
                // xorshift64: a cheap deterministic stream for pixels and classes.
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                x
            };
            let data: Vec<u8> = (0..w * h * 3).map(|_| next() as u8).collect();
            let frame = RgbImage::from_rgb(w, h, data).unwrap();
            let classes: Vec<PatchClass> =
                (0..rows * cols).map(|_| PatchClass::ALL[(next() % 5) as usize]).collect();
            let img = overlay(&frame, grid, &classes, scale, "p").unwrap();
            let layout = FrameLayout::new(grid, scale).unwrap();
            let present = PatchClass::ALL.iter().filter(|c| classes.contains(c)).count();
            prop_assert_eq!((img.width(), img.height()), (layout.width(), layout.overlay_height(present)));
            for (j, class) in classes.iter().enumerate() {
                let (cx, cy) = layout.patch_center(j).unwrap();
                let (x0, y0) = layout.frame_origin();
                let src = frame.pixel((cx - x0) / scale, (cy - y0) / scale).unwrap();
                let want = match class.tint() {
                    Some(t) => blend(src, t, OVERLAY_ALPHA_PERCENT),
                    None => src,
                };
                let on_line = layout.draws_grid()
                    && ((cx - x0) % layout.patch_side() == 0 || (cy - y0) % layout.patch_side() == 0);
                prop_assert!(!on_line, "centre of patch {} is on a grid line", j);
                prop_assert_eq!(img.pixel(cx, cy), Some(want), "patch {}", j);
            }
        }
    }
}
