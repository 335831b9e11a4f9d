//! The frame every chart kind draws its plot in: the caption, the legend column beside the plot,
//! and the areas left for the axes' labels.

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::VizError;
use crate::chart_legend::{LegendEntry, draw_legend, legend_width};
use crate::chart_style::{CAPTION_SIZE, MARGIN};
use crate::error::backend;
use crate::text::FAMILY;

/// The legend column takes at most `1 / LEGEND_SHARE` of the chart's width (our choice: the
/// plot keeps two thirds however long a series name is); longer names are cut short with "…".
const LEGEND_SHARE: u32 = 3;

/// The words around a plot, borrowed from the chart being drawn, so that the chart kinds need
/// not know the chart itself.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Titles<'a> {
    /// The caption across the chart's top.
    pub(crate) title: &'a str,
    /// The x axis' description (empty for stacked bars, whose x ticks name the categories).
    pub(crate) x_label: &'a str,
    /// The y axis' description.
    pub(crate) y_label: &'a str,
}

/// The chart frame every kind shares: the caption `title` across the whole width, then, when
/// `legend` has entries, a legend column at the right edge (top-aligned with the plot, so that
/// it never covers data). Returns the area left for the plot and its axes.
pub(crate) fn frame<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    legend: &[LegendEntry<'_>],
) -> Result<DrawingArea<DB, Shift>, VizError> {
    let area = root
        .titled(title, (FAMILY, CAPTION_SIZE))
        .map_err(backend)?;
    let (area_width, _) = area.dim_in_pixel();
    let Some(width) = legend_width(root, legend, area_width / LEGEND_SHARE)? else {
        return Ok(area);
    };
    let (plot, column) = area.split_horizontally(area_width.saturating_sub(width + MARGIN));
    draw_legend(&column, legend, width)?;
    Ok(plot)
}

/// The plot and its axis label areas inside `area` (from [`frame`]).
pub(crate) fn builder<'a, 'b, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
) -> ChartBuilder<'a, 'b, DB> {
    let mut b = ChartBuilder::on(area);
    b.margin(MARGIN).x_label_area_size(48).y_label_area_size(72);
    b
}
