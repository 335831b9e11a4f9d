use plotters::coord::Shift;
use plotters::prelude::*;

use crate::VizError;
use crate::chart_axes::{axis_range, drawable, tick_formatter};
use crate::chart_frame::{Titles, builder, frame};
use crate::chart_legend::{LegendEntry, Swatch};
use crate::chart_style::{DESC_SIZE, LABEL_SIZE, PALETTE};
use crate::error::backend;
use crate::text::FAMILY;

/// Half the width of a bar, in x units (one unit per category).
const HALF_WIDTH: f64 = 0.3;

/// The data of a stacked bar chart, validated.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Stacked {
    categories: Vec<String>,
    components: Vec<(String, Vec<f64>)>,
}

impl Stacked {
    pub(crate) fn new(
        categories: &[String],
        components: &[(String, Vec<f64>)],
    ) -> Result<Self, VizError> {
        if categories.is_empty() {
            return Err(VizError::Empty {
                name: "categories".into(),
            });
        }
        if components.is_empty() {
            return Err(VizError::Empty {
                name: "components".into(),
            });
        }
        if let Some((name, values)) = components.iter().find(|(_, v)| v.len() != categories.len()) {
            return Err(VizError::Length {
                field: format!("component `{name}`"),
                expected: categories.len(),
                actual: values.len(),
            });
        }
        Ok(Stacked {
            categories: categories.to_vec(),
            components: components.to_vec(),
        })
    }

    /// The `[bottom, top]` of every segment, `segments[c][i]` for component `c` in category `i`:
    /// positive values stack up from zero, negative ones down; NaN is an empty segment.
    fn segments(&self) -> Vec<Vec<(f64, f64)>> {
        let n = self.categories.len();
        let (mut up, mut down) = (vec![0.0f64; n], vec![0.0f64; n]);
        self.components
            .iter()
            .map(|(_, values)| {
                values
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| {
                        if !drawable(v) {
                            (up[i], up[i])
                        } else if v >= 0.0 {
                            up[i] += v;
                            (up[i] - v, up[i])
                        } else {
                            down[i] += v;
                            (down[i], down[i] - v)
                        }
                    })
                    .collect()
            })
            .collect()
    }

    pub(crate) fn draw<DB: DrawingBackend>(
        &self,
        titles: &Titles<'_>,
        root: &DrawingArea<DB, Shift>,
    ) -> Result<(), VizError> {
        let n = self.categories.len();
        let segments = self.segments();
        let ends = segments.iter().flatten().flat_map(|&(a, b)| [a, b]);
        let (y_lo, y_hi) = axis_range(ends, true);
        let legend: Vec<LegendEntry<'_>> = self
            .components
            .iter()
            .enumerate()
            .map(|(c, (name, _))| LegendEntry {
                name,
                swatch: Swatch::Block(PALETTE[c % PALETTE.len()]),
            })
            .collect();
        let area = frame(root, titles.title, &legend)?;
        let mut ctx = builder(&area)
            .build_cartesian_2d(-0.5..n as f64 - 0.5, y_lo..y_hi)
            .map_err(backend)?;
        let category = |x: &f64| {
            let i = x.round();
            if (x - i).abs() < 1e-9 && i >= 0.0 && (i as usize) < n {
                self.categories[i as usize].clone()
            } else {
                String::new()
            }
        };
        ctx.configure_mesh()
            .disable_x_mesh()
            .x_labels(n)
            .x_label_formatter(&category)
            .y_label_formatter(&tick_formatter(y_lo, y_hi))
            .y_desc(titles.y_label)
            .label_style((FAMILY, LABEL_SIZE))
            .axis_desc_style((FAMILY, DESC_SIZE))
            .draw()
            .map_err(backend)?;
        for (c, segs) in segments.iter().enumerate() {
            let color = PALETTE[c % PALETTE.len()];
            ctx.draw_series(segs.iter().enumerate().filter(|(_, s)| s.0 != s.1).map(
                |(i, &(bottom, top))| {
                    let x = i as f64;
                    Rectangle::new(
                        [(x - HALF_WIDTH, bottom), (x + HALF_WIDTH, top)],
                        color.filled(),
                    )
                },
            ))
            .map_err(backend)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(components: &[(&str, &[f64])], expected: &[&[(f64, f64)]]) {
        let categories: Vec<String> = (0..components[0].1.len()).map(|i| i.to_string()).collect();
        let components: Vec<(String, Vec<f64>)> = components
            .iter()
            .map(|(n, v)| (n.to_string(), v.to_vec()))
            .collect();
        let s = Stacked::new(&categories, &components).unwrap();
        assert_eq!(s.segments(), expected);
    }

    #[test]
    fn segments_by_hand() {
        // Category 0: 1 then 2 → [0,1], [1,3]. Category 1: −1 then 4 → [−1,0], [0,4].
        // Category 2: NaN then 2 → empty at 0, [0,2].
        check(
            &[("a", &[1.0, -1.0, f64::NAN]), ("b", &[2.0, 4.0, 2.0])],
            &[
                &[(0.0, 1.0), (-1.0, 0.0), (0.0, 0.0)],
                &[(1.0, 3.0), (0.0, 4.0), (0.0, 2.0)],
            ],
        );
    }
}
