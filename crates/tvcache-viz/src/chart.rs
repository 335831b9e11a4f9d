use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::glyph_backend::GlyphBackend;
use crate::overlay::WHITE;
use crate::text::{FAMILY, ensure_font};
use crate::{RgbImage, VizError, bars, lines, stacked_bars};

/// Width of every chart, in pixels (SVG user units and PNG pixels alike).
pub const CHART_WIDTH: u32 = 800;
/// Height of every chart.
pub const CHART_HEIGHT: u32 = 500;

/// Okabe–Ito colours for series, components and bars, in the order they are handed out: readable
/// by colour-blind viewers, and the pale yellow last because it is faint on white.
pub(crate) const PALETTE: [RGBColor; 8] = [
    RGBColor(0x00, 0x72, 0xB2),
    RGBColor(0xD5, 0x5E, 0x00),
    RGBColor(0x00, 0x9E, 0x73),
    RGBColor(0xCC, 0x79, 0xA7),
    RGBColor(0xE6, 0x9F, 0x00),
    RGBColor(0x56, 0xB4, 0xE9),
    RGBColor(0x00, 0x00, 0x00),
    RGBColor(0xF0, 0xE4, 0x42),
];

/// Caption size in pixels.
pub(crate) const CAPTION_SIZE: u32 = 22;
/// Axis-description size in pixels.
pub(crate) const DESC_SIZE: u32 = 16;
/// Tick-label and legend size in pixels.
pub(crate) const LABEL_SIZE: u32 = 13;

/// One named curve of a line chart; NaN coordinates are skipped (the line breaks there).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend name, e.g. a method or "entropy".
    pub name: String,
    /// `(x, y)` points, joined in the given order.
    pub points: Vec<(f64, f64)>,
}

/// A labelled vertical line across a line chart, e.g. a chosen reuse layer.
#[derive(Debug, Clone, PartialEq)]
pub struct VerticalMarker {
    /// Where the line stands on the x axis (NaN: not drawn).
    pub x: f64,
    /// Text written beside the top of the line.
    pub label: String,
}

/// A chart, validated when built and rendered to SVG or PNG on demand, both
/// [`CHART_WIDTH`] × [`CHART_HEIGHT`].
///
/// Inputs with nothing to draw (no values, no series, a series without points, no categories or
/// components) are refused with [`VizError::Empty`] naming them, since such a chart is a mistake
/// upstream rather than a picture. NaN values are skipped; a chart whose values are all NaN
/// draws empty axes over `0..1`. A range whose ends are equal is padded (±10 %, ±1 around 0).
#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    pub(crate) title: String,
    pub(crate) x_label: String,
    pub(crate) y_label: String,
    kind: Kind,
}

#[derive(Debug, Clone, PartialEq)]
enum Kind {
    Bars(bars::Bars),
    Lines(lines::Lines),
    Stacked(stacked_bars::Stacked),
}

impl Chart {
    /// One bar per value (e.g. the head scores `S_head(n) = α·I − β·H` of paper §III-C, one per
    /// head), x = the value's index; bars at `highlighted` indices (the selected heads) are drawn
    /// in vermillion and named `highlight_label` in the legend, the others in sky blue ("others").
    pub fn bars(
        title: &str,
        x_label: &str,
        y_label: &str,
        values: &[f64],
        highlighted: &[usize],
        highlight_label: &str,
    ) -> Result<Chart, VizError> {
        let bars = bars::Bars::new(values, highlighted, highlight_label)?;
        Ok(Chart::with(title, x_label, y_label, Kind::Bars(bars)))
    }

    /// Curves, points joined in order and marked with dots, with labelled vertical markers (e.g.
    /// per-layer entropy with the chosen reuse layers of paper §III-D, or success vs retention
    /// per method). Series take the palette's colours in order.
    pub fn lines(
        title: &str,
        x_label: &str,
        y_label: &str,
        series: &[Series],
        markers: &[VerticalMarker],
    ) -> Result<Chart, VizError> {
        let lines = lines::Lines::new(series, markers)?;
        Ok(Chart::with(title, x_label, y_label, Kind::Lines(lines)))
    }

    /// One stacked bar per category (e.g. a method), one segment per component (e.g. the
    /// routing overhead of patch similarity, head filtering, token and layer selection).
    /// `components[c].1[i]` is component `c`'s value for category `i`; positive values stack
    /// upwards from zero, negative ones downwards.
    pub fn stacked_bars(
        title: &str,
        y_label: &str,
        categories: &[String],
        components: &[(String, Vec<f64>)],
    ) -> Result<Chart, VizError> {
        let stacked = stacked_bars::Stacked::new(categories, components)?;
        Ok(Chart::with(title, "", y_label, Kind::Stacked(stacked)))
    }

    /// The chart as an SVG document; text is plain `<text>` in `sans-serif`.
    pub fn svg(&self) -> Result<String, VizError> {
        ensure_font()?;
        let mut out = String::new();
        {
            let root =
                SVGBackend::with_string(&mut out, (CHART_WIDTH, CHART_HEIGHT)).into_drawing_area();
            self.draw(&root)?;
            root.present().map_err(backend)?;
        }
        Ok(out)
    }

    /// The chart as an RGB image, text set in the bundled font.
    pub fn png(&self) -> Result<RgbImage, VizError> {
        ensure_font()?;
        let mut img = RgbImage::new(CHART_WIDTH, CHART_HEIGHT, WHITE)?;
        {
            let bitmap = BitMapBackend::with_buffer(img.data_mut(), (CHART_WIDTH, CHART_HEIGHT));
            let root = GlyphBackend(bitmap).into_drawing_area();
            self.draw(&root)?;
            root.present().map_err(backend)?;
        }
        Ok(img)
    }

    fn with(title: &str, x_label: &str, y_label: &str, kind: Kind) -> Chart {
        Chart {
            title: title.to_string(),
            x_label: x_label.to_string(),
            y_label: y_label.to_string(),
            kind,
        }
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), VizError> {
        root.fill(&WHITE_RGB).map_err(backend)?;
        match &self.kind {
            Kind::Bars(b) => b.draw(self, root),
            Kind::Lines(l) => l.draw(self, root),
            Kind::Stacked(s) => s.draw(self, root),
        }
    }

    /// The chart frame every kind shares: the caption across the whole width, then, when
    /// `legend` has entries, a legend column at the right edge (top-aligned with the plot, so
    /// that it never covers data). Returns the area left for the plot and its axes.
    pub(crate) fn frame<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        legend: &[LegendEntry<'_>],
    ) -> Result<DrawingArea<DB, Shift>, VizError> {
        let area = root
            .titled(&self.title, (FAMILY, CAPTION_SIZE))
            .map_err(backend)?;
        let (area_width, _) = area.dim_in_pixel();
        let Some(width) = legend_width(root, legend, area_width / LEGEND_SHARE)? else {
            return Ok(area);
        };
        let (plot, column) = area.split_horizontally(area_width.saturating_sub(width + MARGIN));
        draw_legend(&column, legend, width)?;
        Ok(plot)
    }

    /// The plot and its axis label areas inside `area` (from [`Chart::frame`]).
    pub(crate) fn builder<'a, 'b, DB: DrawingBackend>(
        area: &'a DrawingArea<DB, Shift>,
    ) -> ChartBuilder<'a, 'b, DB> {
        let mut b = ChartBuilder::on(area);
        b.margin(MARGIN).x_label_area_size(48).y_label_area_size(72);
        b
    }
}

/// Space around the plot, in pixels.
const MARGIN: u32 = 16;
/// Width of the legend's swatch column, in pixels.
const LEGEND_SWATCH: u32 = 26;
/// The legend's inner margin, in pixels.
const LEGEND_MARGIN: u32 = 6;
/// The legend column takes at most `1 / LEGEND_SHARE` of the chart's width (our choice: the
/// plot keeps two thirds however long a series name is); longer names are cut short with "…".
const LEGEND_SHARE: u32 = 3;
/// Height of one legend entry, in pixels.
const LEGEND_ROW: u32 = LABEL_SIZE + 7;

/// How a legend entry shows its series.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Swatch {
    /// A stroke, for a curve.
    Line(RGBColor),
    /// A filled square, for bars.
    Block(RGBColor),
}

/// One entry of a chart's legend.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LegendEntry<'a> {
    pub(crate) name: &'a str,
    pub(crate) swatch: Swatch,
}

fn label_style() -> TextStyle<'static> {
    TextStyle::from((FAMILY, LABEL_SIZE).into_font())
}

/// The legend box's width for these entries (none: no legend), from the label font's measure,
/// at most `max`.
fn legend_width<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    legend: &[LegendEntry<'_>],
    max: u32,
) -> Result<Option<u32>, VizError> {
    let style = label_style();
    let mut widest = None;
    for entry in legend {
        let (w, _) = root
            .estimate_text_size(entry.name, &style)
            .map_err(backend)?;
        widest = Some(widest.unwrap_or(0).max(w));
    }
    Ok(widest.map(|w| (w + LEGEND_SWATCH + 2 * LEGEND_MARGIN).min(max)))
}

/// `name` as drawn in a legend box `width` wide: whole when it fits, else its longest prefix
/// that fits with "…" appended.
fn fitted_name<DB: DrawingBackend>(
    column: &DrawingArea<DB, Shift>,
    name: &str,
    width: u32,
) -> Result<String, VizError> {
    let room = width.saturating_sub(LEGEND_SWATCH + 2 * LEGEND_MARGIN);
    let style = label_style();
    let fits = |text: &str| -> Result<bool, VizError> {
        let (w, _) = column.estimate_text_size(text, &style).map_err(backend)?;
        Ok(w <= room)
    };
    if fits(name)? {
        return Ok(name.to_owned());
    }
    // `ends[k]` is where the prefix of `k` characters ends; the whole name (k = len) does not
    // fit, so the longest prefix that does has 0 to len − 1 characters (the fit is monotone in
    // the prefix length).
    let ends: Vec<usize> = name.char_indices().map(|(i, _)| i).collect();
    let (mut lo, mut hi) = (0, ends.len().saturating_sub(1));
    while lo < hi {
        let mid = (lo + hi).div_ceil(2);
        if fits(&format!("{}…", &name[..ends[mid]]))? {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    Ok(format!("{}…", &name[..ends.get(lo).copied().unwrap_or(0)]))
}

/// The legend: a white box with a black border at the column's top left, level with the plot's
/// top edge, one row per entry (swatch, then name).
fn draw_legend<DB: DrawingBackend>(
    column: &DrawingArea<DB, Shift>,
    legend: &[LegendEntry<'_>],
    width: u32,
) -> Result<(), VizError> {
    let top = MARGIN as i32;
    let (w, m, row) = (width as i32, LEGEND_MARGIN as i32, LEGEND_ROW as i32);
    let bottom = top + 2 * m + row * legend.len() as i32;
    let outline = [(0, top), (w - 1, bottom)];
    column
        .draw(&Rectangle::new(outline, WHITE_RGB.filled()))
        .map_err(backend)?;
    column
        .draw(&Rectangle::new(outline, BLACK))
        .map_err(backend)?;
    let text = label_style().pos(Pos::new(HPos::Left, VPos::Center));
    for (i, entry) in legend.iter().enumerate() {
        let y = top + m + row * i as i32 + row / 2;
        match entry.swatch {
            Swatch::Line(color) => column.draw(&PathElement::new(
                [(m, y), (m + LEGEND_SWATCH as i32 - 8, y)],
                color.stroke_width(2),
            )),
            Swatch::Block(color) => column.draw(&Rectangle::new(
                [(m + 2, y - 5), (m + 14, y + 5)],
                color.filled(),
            )),
        }
        .map_err(backend)?;
        let name = fitted_name(column, entry.name, width)?;
        column
            .draw(&Text::new(name, (m + LEGEND_SWATCH as i32, y), &text))
            .map_err(backend)?;
    }
    Ok(())
}

const WHITE_RGB: RGBColor = RGBColor(WHITE[0], WHITE[1], WHITE[2]);

/// A plotters error as ours.
pub(crate) fn backend<E: std::fmt::Display>(e: E) -> VizError {
    VizError::Backend(e.to_string())
}

/// Chart values beyond ±1e300 are skipped like NaN and infinities: an axis spanning them would
/// overflow, and plotters' tick search never ends on an infinite span.
const LIMIT: f64 = 1e300;

/// Whether a chart value is drawn: finite and within ±[`LIMIT`].
pub(crate) fn drawable(v: f64) -> bool {
    v.is_finite() && v.abs() <= LIMIT
}

/// The axis range for `values`, undrawable ones skipped: the min..max widened by 5 % on each
/// side, except that an end at exactly zero stays there when `include_zero` (so bars start on
/// the axis). Zero is part of the range when `include_zero`. Ends equal up to rounding (closer
/// than 1e-12 of their size, or 1e-200) are padded by ±10 % of their size (±1 around zero); no
/// drawable value gives `0..1`.
pub(crate) fn axis_range(values: impl Iterator<Item = f64>, include_zero: bool) -> (f64, f64) {
    let Some((mut lo, mut hi)) = values
        .filter(|v| drawable(*v))
        .fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((f64::min(lo, v), f64::max(hi, v))),
        })
    else {
        return (0.0, 1.0);
    };
    if include_zero {
        (lo, hi) = (lo.min(0.0), hi.max(0.0));
    }
    let size = lo.abs().max(hi.abs());
    if hi - lo <= (size * 1e-12).max(1e-200) {
        let centre = lo + (hi - lo) / 2.0;
        let pad = if centre.abs() <= 1e-200 {
            1.0
        } else {
            centre.abs() * 0.1
        };
        return (centre - pad, centre + pad);
    }
    let pad = (hi - lo) * 0.05;
    let keep = |end: f64| include_zero && end == 0.0;
    (
        if keep(lo) { lo } else { lo - pad },
        if keep(hi) { hi } else { hi + pad },
    )
}

/// Tick labels with as many decimals as the axis needs, `⌈−log10(span / 10)⌉` (0 to 6;
/// scientific notation beyond), and never "-0".
pub(crate) fn tick_formatter(lo: f64, hi: f64) -> impl Fn(&f64) -> String {
    let step = (hi - lo) / 10.0;
    let decimals = if step > 0.0 && step.is_finite() {
        (-step.log10()).ceil().max(0.0)
    } else {
        2.0
    };
    move |v: &f64| {
        let s = if decimals > 6.0 {
            format!("{v:.2e}")
        } else {
            format!("{v:.prec$}", prec = decimals as usize)
        };
        match s.strip_prefix('-') {
            Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
            _ => s,
        }
    }
}

/// Tick labels for integer positions on a float axis (bar indices); other positions stay blank.
pub(crate) fn integer_label(x: &f64) -> String {
    if (x - x.round()).abs() < 1e-9 {
        format!("{}", x.round() as i64)
    } else {
        String::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(values: &[f64], include_zero: bool, expected: (f64, f64)) {
        let (lo, hi) = axis_range(values.iter().copied(), include_zero);
        assert!(
            (lo - expected.0).abs() < 1e-12 && (hi - expected.1).abs() < 1e-12,
            "{values:?} zero={include_zero}: got ({lo}, {hi}), expected {expected:?}"
        );
    }

    #[test]
    fn ranges_by_hand() {
        // 1..3 widened by 0.1 each side.
        check(&[1.0, 3.0], false, (0.9, 3.1));
        // With zero: 0..3, the zero end kept, the top widened by 0.15.
        check(&[1.0, 3.0], true, (0.0, 3.15));
        // −2..3 straddles zero: both ends widened by 0.25.
        check(&[-2.0, 3.0], true, (-2.25, 3.25));
        check(&[2.0, 2.0], false, (1.8, 2.2));
        check(&[0.0], false, (-1.0, 1.0));
        check(&[0.0], true, (-1.0, 1.0));
        check(&[f64::NAN, 2.0, f64::INFINITY, 1.0], false, (0.95, 2.05));
        check(&[f64::NAN], false, (0.0, 1.0));
        check(&[1e308, -1e308, 5.0], false, (4.5, 5.5));
        check(&[0.0, 1e-300], false, (-1.0, 1.0));
        check(&[f64::NAN], true, (0.0, 1.0));
        check(&[], false, (0.0, 1.0));
    }

    #[test]
    fn ticks_by_hand() {
        // Span 1.28: step 0.128, ⌈0.89⌉ = 1 decimal; −0.0 loses its sign.
        let f = tick_formatter(-0.44, 0.84);
        assert_eq!([f(&0.8), f(&-0.0), f(&-0.2)], ["0.8", "0.0", "-0.2"]);
        // Span 31: step 3.1, no decimals.
        let f = tick_formatter(-1.55, 32.55);
        assert_eq!([f(&5.0), f(&30.0)], ["5", "30"]);
        // Span 0.49: two decimals.
        assert_eq!(tick_formatter(0.0, 0.49)(&0.05), "0.05");
        // Span 1e-9: scientific.
        assert_eq!(tick_formatter(0.0, 1e-9)(&5e-10), "5.00e-10");
    }

    #[test]
    fn integer_labels_only() {
        assert_eq!(integer_label(&3.0), "3");
        assert_eq!(integer_label(&-0.0), "0");
        assert_eq!(integer_label(&2.5), "");
    }

    fn series(name: &str, points: &[(f64, f64)]) -> Series {
        Series {
            name: name.into(),
            points: points.to_vec(),
        }
    }

    /// Renders both ways, checks the SVG names every `words` and the PNG's size and ink, and
    /// returns the PNG for further checks.
    fn render(chart: &Chart, words: &[&str]) -> RgbImage {
        let svg = chart.svg().unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..40.min(svg.len())]);
        for w in words {
            assert!(svg.contains(w), "svg lacks {w:?}");
        }
        let png = chart.png().unwrap();
        assert_eq!((png.width(), png.height()), (CHART_WIDTH, CHART_HEIGHT));
        let ink = png.data().chunks_exact(3).filter(|p| *p != WHITE).count();
        assert!(ink > 1000, "only {ink} non-white pixels");
        png
    }

    fn count(img: &RgbImage, color: RGBColor) -> usize {
        let c = [color.0, color.1, color.2];
        img.data().chunks_exact(3).filter(|p| *p == c).count()
    }

    #[test]
    fn bars_mark_the_highlighted() {
        let values = [0.3, -0.1, 0.8, 0.5, f64::NAN, 0.2];
        let chart = Chart::bars(
            "Head scores",
            "head",
            "S_head",
            &values,
            &[2, 3],
            "selected heads",
        )
        .unwrap();
        let png = render(
            &chart,
            &["Head scores", "S_head", "selected heads", "others"],
        );
        let plain = Chart::bars("Head scores", "head", "S_head", &values, &[], "selected").unwrap();
        let plain_png = render(&plain, &["Head scores"]);
        assert!(
            count(&png, PALETTE[1]) > 1000,
            "highlighted bars are vermillion"
        );
        assert_eq!(count(&plain_png, PALETTE[1]), 0, "nothing highlighted");
        assert!(
            !plain.svg().unwrap().contains("others"),
            "no legend without highlights"
        );
    }

    #[test]
    fn lines_survive_nan_single_points_and_flat_data() {
        let chart = Chart::lines(
            "Per-layer entropy",
            "layer",
            "normalised entropy",
            &[
                series(
                    "entropy",
                    &[(0.0, 0.9), (1.0, f64::NAN), (2.0, 0.4), (3.0, 0.5)],
                ),
                series("single", &[(1.5, 0.7)]),
                series("flat-nan", &[(f64::NAN, 1.0)]),
            ],
            &[VerticalMarker {
                x: 2.0,
                label: "reuse from 2".into(),
            }],
        )
        .unwrap();
        let png = render(
            &chart,
            &[
                "Per-layer entropy",
                "entropy",
                "single",
                "flat-nan",
                "reuse from 2",
            ],
        );
        assert!(
            count(&png, PALETTE[1]) > 10,
            "the one-point series has its dot"
        );
        let one = Chart::bars("one head", "head", "S", &[0.4], &[0], "selected").unwrap();
        render(&one, &["one head", "selected"]);
        let flat = Chart::lines(
            "flat",
            "x",
            "y",
            &[series("c", &[(1.0, 2.0), (2.0, 2.0)])],
            &[],
        )
        .unwrap();
        render(&flat, &["flat"]);
    }

    #[test]
    fn the_legend_covers_no_data() {
        const DOT_RIM: u32 = 4;
        // A curve along the top of the plot runs where a legend inside the plot's upper right
        // would sit; a second one along the bottom shows the curves' horizontal extent.
        let chart = Chart::lines(
            "Legend placement",
            "x",
            "y",
            &[
                series("vanilla (full-token reference)", &[(0.0, 1.0), (1.0, 1.0)]),
                series("bottom", &[(0.0, 0.0), (1.0, 0.0)]),
            ],
            &[],
        )
        .unwrap();
        let png = render(&chart, &["vanilla (full-token reference)", "bottom"]);
        let rgb = |c: RGBColor| [c.0, c.1, c.2];
        let row_of = |c: [u8; 3]| {
            (0..png.height())
                .max_by_key(|&y| {
                    (0..png.width())
                        .filter(|&x| png.pixel(x, y) == Some(c))
                        .count()
                })
                .unwrap()
        };
        let (top, bottom) = (rgb(PALETTE[0]), rgb(PALETTE[1]));
        let row = row_of(bottom);
        let xs: Vec<u32> = (0..png.width())
            .filter(|&x| png.pixel(x, row) == Some(bottom))
            .collect();
        let (first, last) = (xs[0], xs[xs.len() - 1]);
        assert!(last - first > 300, "bottom curve spans {first}..{last}");
        let row = row_of(top);
        // The end dots' rims may round a pixel differently on the two rows.
        let gaps: Vec<u32> = (first + DOT_RIM..=last - DOT_RIM)
            .filter(|&x| png.pixel(x, row) != Some(top))
            .collect();
        assert!(gaps.is_empty(), "top curve covered at x = {gaps:?}");
    }

    #[test]
    fn a_long_series_name_is_cut_short_and_leaves_the_plot_its_width() {
        let long = format!("{} end", "a very long series name ".repeat(20));
        let chart = Chart::lines(
            "Long legend",
            "x",
            "y",
            &[series(&long, &[(0.0, 0.0), (1.0, 0.0)])],
            &[],
        )
        .unwrap();
        let svg = chart.svg().unwrap();
        assert!(
            svg.contains("a very long series name a very"),
            "the name begins"
        );
        assert!(svg.contains('…'), "the name is marked as cut");
        assert!(!svg.contains(" end"), "the name's end is cut off");
        let png = render(&chart, &["Long legend"]);
        let line = [PALETTE[0].0, PALETTE[0].1, PALETTE[0].2];
        let row = (0..png.height())
            .max_by_key(|&y| {
                (0..png.width())
                    .filter(|&x| png.pixel(x, y) == Some(line))
                    .count()
            })
            .unwrap();
        let span = (0..png.width())
            .filter(|&x| png.pixel(x, row) == Some(line))
            .count() as u32;
        assert!(
            // Two thirds of the width, less the axes and the curve's 5 % padding each side.
            span > png.width() * 2 / 5,
            "the curve spans {span} of {} px",
            png.width()
        );
    }

    #[test]
    fn fitted_names_fit_at_every_width() {
        ensure_font().unwrap();
        let mut out = String::new();
        let root =
            SVGBackend::with_string(&mut out, (CHART_WIDTH, CHART_HEIGHT)).into_drawing_area();
        let style = label_style();
        for name in [
            "a",
            "aW",
            "a@",
            "a—",
            "i—",
            "a very long series name",
            "é—ü",
        ] {
            for width in 0..200 {
                let got = fitted_name(&root, name, width).unwrap();
                if got != name {
                    let kept = got.strip_suffix('…').unwrap();
                    assert!(name.starts_with(kept), "{name:?} at {width}: {got:?}");
                    let (w, _) = root.estimate_text_size(&got, &style).unwrap();
                    let room = width.saturating_sub(LEGEND_SWATCH + 2 * LEGEND_MARGIN);
                    assert!(
                        kept.is_empty() || w <= room,
                        "{name:?} at {width}: {got:?} is {w} px"
                    );
                }
            }
        }
    }

    #[test]
    fn stacked_bars_show_every_component() {
        let categories: Vec<String> = ["vla-cache", "tvcache"].map(String::from).to_vec();
        let components = vec![
            ("similarity".to_string(), vec![0.12, 0.12]),
            ("heads".to_string(), vec![0.0, 0.30]),
            ("layers".to_string(), vec![f64::NAN, 0.05]),
        ];
        let chart =
            Chart::stacked_bars("Routing overhead", "ms per step", &categories, &components)
                .unwrap();
        let png = render(
            &chart,
            &[
                "Routing overhead",
                "ms per step",
                "similarity",
                "heads",
                "tvcache",
                "vla-cache",
            ],
        );
        for (c, (name, _)) in components.iter().enumerate() {
            assert!(count(&png, PALETTE[c]) > 50, "component {name} is drawn");
        }
        let single = Chart::stacked_bars(
            "one",
            "ms",
            &["only".to_string()],
            &[("all".to_string(), vec![f64::NAN])],
        )
        .unwrap();
        render(&single, &["only", "all"]);
    }

    #[test]
    fn extreme_values_and_markup_do_not_break_rendering() {
        let chart = Chart::bars("a<b & c", "x", "y", &[1e308, -1e308, 1e-300], &[0], "h").unwrap();
        let svg = chart.svg().unwrap();
        assert!(svg.contains("a&lt;b &amp; c"), "title escaped");
        chart.png().unwrap();
        let tiny = Chart::lines(
            "t",
            "x",
            "y",
            &[series("s", &[(0.0, 1e-12), (1e-12, 0.0)])],
            &[],
        )
        .unwrap();
        render(&tiny, &["s"]);
    }

    #[test]
    fn empty_and_mismatched_inputs_are_typed_errors() {
        let empty = |name: &str| Err(VizError::Empty { name: name.into() });
        assert_eq!(Chart::bars("t", "x", "y", &[], &[], "h"), empty("values"));
        assert_eq!(
            Chart::bars("t", "x", "y", &[1.0, 2.0], &[2], "h"),
            Err(VizError::Index {
                field: "highlighted",
                index: 2,
                len: 2
            })
        );
        assert_eq!(Chart::lines("t", "x", "y", &[], &[]), empty("series"));
        assert_eq!(
            Chart::lines(
                "t",
                "x",
                "y",
                &[series("a", &[(0.0, 1.0)]), series("b", &[])],
                &[]
            ),
            empty("b")
        );
        let cats = vec!["a".to_string(), "b".to_string()];
        assert_eq!(Chart::stacked_bars("t", "y", &[], &[]), empty("categories"));
        assert_eq!(
            Chart::stacked_bars("t", "y", &cats, &[]),
            empty("components")
        );
        assert_eq!(
            Chart::stacked_bars("t", "y", &cats, &[("heads".into(), vec![1.0])]),
            Err(VizError::Length {
                field: "component `heads`".into(),
                expected: 2,
                actual: 1
            })
        );
    }
}
