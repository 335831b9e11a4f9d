//! What a chart's axes span and how their ticks are labelled, shared by every chart kind.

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
}
