use crate::layout::{GRID_COLOR, TEXT_COLOR, TITLE_BASELINE, TITLE_FONT_SIZE};
use crate::text::draw_text;
use crate::{FrameLayout, MARGIN, RgbImage, VizError};

/// Paints `frame`, upscaled by nearest neighbour, into the canvas at the layout's frame origin,
/// passing each source pixel through `color_of(patch index, rgb)`.
///
/// Each source row is built once and copied `scale` times, so the cost is one `color_of` call
/// per source pixel plus a memcpy per canvas row.
pub(crate) fn paint_scaled(
    canvas: &mut RgbImage,
    frame: &RgbImage,
    layout: &FrameLayout,
    mut color_of: impl FnMut(usize, [u8; 3]) -> [u8; 3],
) {
    let grid = layout.grid();
    let scale = layout.scale() as usize;
    let (x0, y0) = layout.frame_origin();
    let src = frame.data();
    let src_width = frame.width() as usize;
    let mut row = vec![0u8; src_width * scale * 3];
    for sy in 0..frame.height() as usize {
        let patch_row = sy / grid.patch;
        for (sx, px) in src[sy * src_width * 3..(sy + 1) * src_width * 3]
            .chunks_exact(3)
            .enumerate()
        {
            let j = patch_row * grid.cols + sx / grid.patch;
            let rgb = color_of(j, [px[0], px[1], px[2]]);
            for dst in row[sx * scale * 3..(sx + 1) * scale * 3].chunks_exact_mut(3) {
                dst.copy_from_slice(&rgb);
            }
        }
        for k in 0..scale {
            canvas.copy_row(x0, y0 + (sy * scale + k) as u32, &row);
        }
    }
}

/// Draws the patch grid: one-pixel lines on the first column and row of every patch, plus a
/// closing column and row just outside the frame (see [`FrameLayout`]). Skipped for patches
/// smaller than [`MIN_GRID_PATCH`](crate::MIN_GRID_PATCH) pixels.
pub(crate) fn draw_grid(canvas: &mut RgbImage, layout: &FrameLayout) {
    if !layout.draws_grid() {
        return;
    }
    let grid = layout.grid();
    let side = layout.patch_side();
    let (x0, y0) = layout.frame_origin();
    let (w, h) = layout.frame_size();
    for c in 0..=grid.cols as u32 {
        canvas.fill_rect(x0 + c * side, y0, 1, h + 1, GRID_COLOR);
    }
    for r in 0..=grid.rows as u32 {
        canvas.fill_rect(x0, y0 + r * side, w + 1, 1, GRID_COLOR);
    }
}

/// Draws the title in the title band.
pub(crate) fn draw_title(canvas: &mut RgbImage, title: &str) -> Result<(), VizError> {
    draw_text(
        canvas,
        title,
        MARGIN as i32,
        TITLE_BASELINE as i32,
        TITLE_FONT_SIZE,
        TEXT_COLOR,
    )
}
