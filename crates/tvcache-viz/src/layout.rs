use crate::{Grid, MAX_PIXELS, VizError};

/// Blank border left, right and below every overlay and heatmap, in pixels.
pub const MARGIN: u32 = 8;
/// Height of the title band; the (scaled) frame's top row is at `y = TITLE_HEIGHT`.
pub const TITLE_HEIGHT: u32 = 28;
/// Baseline of the title, which starts at `x = MARGIN`.
pub const TITLE_BASELINE: u32 = 19;
/// Title size in pixels (per em).
pub const TITLE_FONT_SIZE: f64 = 16.0;
/// Size of legend and colour-bar labels in pixels (per em).
pub const LABEL_FONT_SIZE: f64 = 13.0;
/// Colour of all text.
pub const TEXT_COLOR: [u8; 3] = [0x20, 0x20, 0x20];
/// Space between the frame's bottom row and the legend or colour bar.
pub const GAP: u32 = 8;
/// The narrowest canvas: wide enough for one legend entry or the colour bar's two labels even
/// when the frame is tiny.
pub const MIN_WIDTH: u32 = 240;
/// Width of one legend entry (swatch, class label and count); entries flow left to right.
pub const LEGEND_ENTRY_WIDTH: u32 = 160;
/// Height of one row of legend entries.
pub const LEGEND_ROW_HEIGHT: u32 = 20;
/// Side of a legend swatch, including its one-pixel outline in [`GRID_COLOR`]; the swatch's
/// top-left corner is [`SWATCH_TOP`] px below its row's top, at the entry's left edge.
pub const SWATCH: u32 = 14;
/// Offset of a swatch below the top of its legend row.
pub const SWATCH_TOP: u32 = 3;
/// Baseline of a legend label below the top of its row; the label starts `SWATCH + 6` px right
/// of the entry's left edge.
pub const LEGEND_BASELINE: u32 = 15;
/// Height of a heatmap's colour bar.
pub const COLORBAR_HEIGHT: u32 = 12;
/// Height of the row under the colour bar that holds its min and max labels.
pub const COLORBAR_LABEL_HEIGHT: u32 = 18;
/// Colour of the patch grid lines and swatch outlines (a dark grey, visible on every tint).
pub const GRID_COLOR: [u8; 3] = [0x30, 0x30, 0x30];
/// Grid lines are drawn only when a scaled patch is at least this many pixels wide: below it they
/// would cover a third of the picture or more.
pub const MIN_GRID_PATCH: u32 = 4;

/// The pixel geometry shared by [`overlay`](crate::overlay) and [`heatmap`](crate::heatmap).
///
/// ```text
///  y = 0             title band (TITLE_HEIGHT px), title left-aligned at x = MARGIN
///  y = TITLE_HEIGHT  the frame, scaled by `scale`, left edge at x = MARGIN
///  + frame height + GAP   legend rows / colour bar and its labels
///  + MARGIN          bottom border
/// ```
///
/// The canvas is `max(frame width + 2·MARGIN, MIN_WIDTH)` wide. Patch `j` covers the square of
/// side `patch·scale` whose top-left pixel is `(MARGIN + (j % cols)·patch·scale,
/// TITLE_HEIGHT + (j / cols)·patch·scale)`. Grid lines (when drawn, see [`MIN_GRID_PATCH`]) are
/// the first pixel column and row of every patch plus one closing column and row just right of
/// and below the frame, so each line lies exactly on a patch boundary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLayout {
    grid: Grid,
    scale: u32,
    side: u32,
    frame_width: u32,
    frame_height: u32,
    width: u32,
}

impl FrameLayout {
    /// The geometry of `grid`'s frame drawn at `scale`× (nearest neighbour).
    pub fn new(grid: Grid, scale: u32) -> Result<Self, VizError> {
        grid.validate()?;
        if scale == 0 {
            return Err(VizError::Zero { field: "scale" });
        }
        let side = (grid.patch as u64).saturating_mul(u64::from(scale));
        let frame_width = (grid.cols as u64).saturating_mul(side);
        let frame_height = (grid.rows as u64).saturating_mul(side);
        let too_large = VizError::TooLarge {
            what: "scaled frame",
            width: frame_width,
            height: frame_height,
            limit: "2^28 pixels",
        };
        if frame_width.saturating_mul(frame_height) > MAX_PIXELS
            || frame_width > 1 << 24
            || frame_height > 1 << 24
        {
            return Err(too_large);
        }
        // Both fit u32 now: at most 2^24 each.
        let (side, frame_width, frame_height) =
            (side as u32, frame_width as u32, frame_height as u32);
        Ok(FrameLayout {
            grid,
            scale,
            side,
            frame_width,
            frame_height,
            width: (frame_width + 2 * MARGIN).max(MIN_WIDTH),
        })
    }

    /// The grid this layout draws.
    pub fn grid(&self) -> Grid {
        self.grid
    }

    /// The upscaling factor.
    pub fn scale(&self) -> u32 {
        self.scale
    }

    /// Side of one scaled patch, `patch · scale`.
    pub fn patch_side(&self) -> u32 {
        self.side
    }

    /// Top-left pixel of the scaled frame: `(MARGIN, TITLE_HEIGHT)`.
    pub fn frame_origin(&self) -> (u32, u32) {
        (MARGIN, TITLE_HEIGHT)
    }

    /// Width and height of the scaled frame.
    pub fn frame_size(&self) -> (u32, u32) {
        (self.frame_width, self.frame_height)
    }

    /// Width of the whole canvas.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Top row of what comes under the frame (legend or colour bar):
    /// `TITLE_HEIGHT + frame height + GAP`.
    pub fn below_frame(&self) -> u32 {
        TITLE_HEIGHT + self.frame_height + GAP
    }

    /// Whether grid lines are drawn (`patch · scale ≥ MIN_GRID_PATCH`).
    pub fn draws_grid(&self) -> bool {
        self.side >= MIN_GRID_PATCH
    }

    /// Patch `j`'s square on the canvas: `(x, y, side, side)`.
    pub fn patch_rect(&self, j: usize) -> Result<(u32, u32, u32, u32), VizError> {
        if j >= self.grid.len() {
            return Err(VizError::Index {
                field: "patch",
                index: j,
                len: self.grid.len(),
            });
        }
        let (row, col) = ((j / self.grid.cols) as u32, (j % self.grid.cols) as u32);
        Ok((
            MARGIN + col * self.side,
            TITLE_HEIGHT + row * self.side,
            self.side,
            self.side,
        ))
    }

    /// The pixel at the centre of patch `j`: its square's corner plus `side / 2` both ways, which
    /// is off the grid lines whenever they are drawn.
    pub fn patch_center(&self, j: usize) -> Result<(u32, u32), VizError> {
        let (x, y, side, _) = self.patch_rect(j)?;
        Ok((x + side / 2, y + side / 2))
    }

    /// Legend entries per row: `max(1, (width − 2·MARGIN) / LEGEND_ENTRY_WIDTH)`.
    pub fn legend_columns(&self) -> u32 {
        ((self.width - 2 * MARGIN) / LEGEND_ENTRY_WIDTH).max(1)
    }

    /// Top-left corner of the `k`-th legend entry (entries in [`PatchClass::ALL`] order, absent
    /// classes skipped): column `k % legend_columns`, row `k / legend_columns`.
    ///
    /// [`PatchClass::ALL`]: crate::PatchClass::ALL
    pub fn legend_entry(&self, k: usize) -> (u32, u32) {
        let columns = self.legend_columns() as usize;
        let (row, col) = ((k / columns) as u32, (k % columns) as u32);
        (
            MARGIN + col * LEGEND_ENTRY_WIDTH,
            self.below_frame() + row * LEGEND_ROW_HEIGHT,
        )
    }

    /// Height of an overlay whose legend has `entries` entries.
    pub fn overlay_height(&self, entries: usize) -> u32 {
        let columns = self.legend_columns() as usize;
        let rows = entries.div_ceil(columns) as u32;
        self.below_frame() + rows * LEGEND_ROW_HEIGHT + MARGIN
    }

    /// The colour bar of a heatmap, `(x, y, width, height)`: under the frame, spanning the canvas
    /// between the margins; its left column is the colour map's first colour, its right column
    /// the last.
    pub fn colorbar_rect(&self) -> (u32, u32, u32, u32) {
        (
            MARGIN,
            self.below_frame(),
            self.width - 2 * MARGIN,
            COLORBAR_HEIGHT,
        )
    }

    /// Height of a heatmap: colour bar, its label row, and the bottom margin.
    pub fn heatmap_height(&self) -> u32 {
        self.below_frame() + COLORBAR_HEIGHT + COLORBAR_LABEL_HEIGHT + MARGIN
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(rows: usize, cols: usize, patch: usize) -> Grid {
        Grid { rows, cols, patch }
    }

    fn check(g: Grid, scale: u32, j: usize, rect: (u32, u32, u32, u32), center: (u32, u32)) {
        let l = FrameLayout::new(g, scale).unwrap();
        assert_eq!(l.patch_rect(j).unwrap(), rect, "rect of patch {j}");
        assert_eq!(l.patch_center(j).unwrap(), center, "centre of patch {j}");
    }

    #[test]
    fn patches_by_hand() {
        // 2×3 patches of 4 px at 3×: side 12; patch 4 is row 1, column 1:
        // x = 8 + 12 = 20, y = 28 + 12 = 40, centre (26, 46).
        check(grid(2, 3, 4), 3, 4, (20, 40, 12, 12), (26, 46));
        check(grid(2, 3, 4), 3, 0, (8, 28, 12, 12), (14, 34));
        // OpenVLA's 16×16 grid of 14 px at 2×: patch 255 at (8 + 15·28, 28 + 15·28).
        check(grid(16, 16, 14), 2, 255, (428, 448, 28, 28), (442, 462));
    }

    #[test]
    fn sizes_by_hand() {
        // Frame 36×24, canvas max(36 + 16, 240) = 240; one legend column (224 / 160);
        // below the frame at 28 + 24 + 8 = 60.
        let l = FrameLayout::new(grid(2, 3, 4), 3).unwrap();
        assert_eq!(l.width(), 240);
        assert_eq!(l.legend_columns(), 1);
        assert_eq!(l.below_frame(), 60);
        assert_eq!(l.overlay_height(5), 60 + 5 * 20 + 8);
        assert_eq!(l.legend_entry(2), (8, 100));
        assert_eq!(l.heatmap_height(), 60 + 12 + 18 + 8);
        // 224×224 at 3×: 672 + 16 = 688 wide, 4 columns of 160 (672 / 160), 5 entries in 2 rows.
        let l = FrameLayout::new(grid(16, 16, 14), 3).unwrap();
        assert_eq!(l.width(), 688);
        assert_eq!(l.legend_columns(), 4);
        assert_eq!(l.overlay_height(5), 28 + 672 + 8 + 2 * 20 + 8);
        assert_eq!(l.legend_entry(4), (8, 28 + 672 + 8 + 20));
        assert_eq!(l.colorbar_rect(), (8, 708, 672, 12));
    }

    #[test]
    fn bad_geometry_is_an_error() {
        assert_eq!(
            FrameLayout::new(grid(2, 3, 4), 0),
            Err(VizError::Zero { field: "scale" })
        );
        assert_eq!(
            FrameLayout::new(grid(2, 0, 4), 1),
            Err(VizError::Zero { field: "cols" })
        );
        assert!(matches!(
            FrameLayout::new(grid(1 << 20, 1 << 20, 14), 3),
            Err(VizError::TooLarge { .. })
        ));
        let l = FrameLayout::new(grid(2, 3, 4), 1).unwrap();
        assert_eq!(
            l.patch_center(6),
            Err(VizError::Index {
                field: "patch",
                index: 6,
                len: 6
            })
        );
    }
}
