//! Pictures of what tvcache decided, for people: which patches a control step reused,
//! recomputed or dropped and why, where the text looks, and how the methods compare.
//!
//! TVCache (paper §III) reuses the cached keys and values of static patches (§III-B), except the
//! ones the selected attention heads find task-relevant (§III-C), and reuses only from the chosen
//! layers on (§III-D). This crate draws those decisions; it computes none of them. It knows
//! nothing of the other tvcache crates, of burn, or of files: it takes plain slices and small
//! structs and returns images and bytes, so that the CLI maps its own types onto it and writes
//! the files itself.
//!
//! - [`RgbImage`]: an 8-bit RGB picture, with [`RgbImage::to_png`].
//! - [`overlay`]: a camera frame with every patch tinted by its [`PatchClass`], a grid, a title
//!   and a legend with counts; [`FrameLayout`] documents every pixel of it.
//! - [`heatmap`]: per-patch values (text→vision relevance) in the [`viridis`] colour map over the
//!   greyed frame, with a colour bar.
//! - [`hstack`], [`vstack`], [`grid_of`]: side-by-side views; [`gif`](fn@gif): a looping animation.
//! - [`Chart`]: bar, line and stacked-bar charts (head scores, per-layer entropy with the chosen
//!   reuse layers, success vs retention, routing overhead), each as SVG and as an image.
//!
//! Text in images is set in DejaVu Sans, bundled with the crate, so pictures do not depend on
//! the fonts of the machine. Colours come from Okabe and Ito's palette for colour-blind viewers.
#![deny(missing_docs)]

mod animation;
mod bars;
mod chart;
mod chart_axes;
mod chart_frame;
mod chart_legend;
mod chart_style;
mod color;
mod compose;
mod error;
mod glyph_backend;
mod grid;
mod heatmap;
mod layout;
mod lines;
mod overlay;
mod patch_class;
mod rgb_image;
mod scaled_frame;
mod stacked_bars;
mod text;

pub use animation::gif;
pub use chart::Chart;
pub use chart_style::{CHART_HEIGHT, CHART_WIDTH};
pub use color::{HEATMAP_ALPHA_PERCENT, OVERLAY_ALPHA_PERCENT, blend, grey, viridis};
pub use compose::{grid_of, hstack, vstack};
pub use error::VizError;
pub use grid::Grid;
pub use heatmap::heatmap;
pub use layout::{
    COLORBAR_HEIGHT, COLORBAR_LABEL_HEIGHT, FrameLayout, GAP, GRID_COLOR, LABEL_FONT_SIZE,
    LEGEND_BASELINE, LEGEND_ENTRY_WIDTH, LEGEND_ROW_HEIGHT, MARGIN, MIN_GRID_PATCH, MIN_WIDTH,
    SWATCH, SWATCH_TOP, TEXT_COLOR, TITLE_BASELINE, TITLE_FONT_SIZE, TITLE_HEIGHT,
};
pub use lines::{Series, VerticalMarker};
pub use overlay::overlay;
pub use patch_class::PatchClass;
pub use rgb_image::{MAX_PIXELS, RgbImage};
