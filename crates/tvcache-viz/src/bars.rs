use plotters::coord::Shift;
use plotters::prelude::*;

use crate::VizError;
use crate::chart_axes::{axis_range, drawable, integer_label, tick_formatter};
use crate::chart_frame::{Titles, builder, frame};
use crate::chart_legend::{LegendEntry, Swatch};
use crate::chart_style::{DESC_SIZE, LABEL_SIZE, PALETTE};
use crate::error::backend;
use crate::text::FAMILY;

/// Colour of ordinary bars: Okabe–Ito sky blue.
const PLAIN: RGBColor = PALETTE[5];
/// Colour of highlighted bars: Okabe–Ito vermillion, which stays apart from sky blue for every
/// kind of colour blindness.
const HIGHLIGHT: RGBColor = PALETTE[1];
/// Half the width of a bar, in x units (one unit per bar): a fifth of the slot stays blank.
const HALF_WIDTH: f64 = 0.4;

/// The data of a bar chart, validated.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Bars {
    values: Vec<f64>,
    highlighted: Vec<bool>,
    highlight_label: String,
}

impl Bars {
    pub(crate) fn new(
        values: &[f64],
        highlighted: &[usize],
        highlight_label: &str,
    ) -> Result<Self, VizError> {
        if values.is_empty() {
            return Err(VizError::Empty {
                name: "values".into(),
            });
        }
        let mut marked = vec![false; values.len()];
        for &i in highlighted {
            let slot = marked.get_mut(i).ok_or(VizError::Index {
                field: "highlighted",
                index: i,
                len: values.len(),
            })?;
            *slot = true;
        }
        Ok(Bars {
            values: values.to_vec(),
            highlighted: marked,
            highlight_label: highlight_label.to_string(),
        })
    }

    pub(crate) fn draw<DB: DrawingBackend>(
        &self,
        titles: &Titles<'_>,
        root: &DrawingArea<DB, Shift>,
    ) -> Result<(), VizError> {
        let n = self.values.len();
        let (y_lo, y_hi) = axis_range(self.values.iter().copied(), true);
        let legend: &[LegendEntry<'_>] = if self.highlighted.contains(&true) {
            &[
                LegendEntry {
                    name: "others",
                    swatch: Swatch::Block(PLAIN),
                },
                LegendEntry {
                    name: &self.highlight_label,
                    swatch: Swatch::Block(HIGHLIGHT),
                },
            ]
        } else {
            &[]
        };
        let area = frame(root, titles.title, legend)?;
        let mut ctx = builder(&area)
            .build_cartesian_2d(-0.5..n as f64 - 0.5, y_lo..y_hi)
            .map_err(backend)?;
        ctx.configure_mesh()
            .disable_x_mesh()
            .x_labels(n.min(16))
            .x_label_formatter(&integer_label)
            .y_label_formatter(&tick_formatter(y_lo, y_hi))
            .x_desc(titles.x_label)
            .y_desc(titles.y_label)
            .label_style((FAMILY, LABEL_SIZE))
            .axis_desc_style((FAMILY, DESC_SIZE))
            .draw()
            .map_err(backend)?;

        let bar = |i: usize, color: RGBColor| {
            let x = i as f64;
            Rectangle::new(
                [(x - HALF_WIDTH, 0.0), (x + HALF_WIDTH, self.values[i])],
                color.filled(),
            )
        };
        let finite = |i: &usize| drawable(self.values[*i]);
        let plain = (0..n).filter(|i| !self.highlighted[*i]).filter(finite);
        let marked = (0..n).filter(|i| self.highlighted[*i]).filter(finite);
        ctx.draw_series(plain.map(|i| bar(i, PLAIN)))
            .map_err(backend)?;
        ctx.draw_series(marked.map(|i| bar(i, HIGHLIGHT)))
            .map_err(backend)?;
        Ok(())
    }
}
