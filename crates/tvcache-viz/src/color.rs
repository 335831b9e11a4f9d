/// Share of the class colour in an overlay's tinted patch, in percent. 45 % keeps the camera frame
/// readable under every tint (our choice: at 50 % and above, the yellow of `Changed` washes out
/// bright table tops, below 40 % the blue of `Reused` is hard to tell from shadow).
pub const OVERLAY_ALPHA_PERCENT: u8 = 45;

/// Share of the colour-map colour in a heatmap patch, in percent. Higher than the overlay's
/// because the values, not the scene, are the point of a heatmap; the greyed frame still shows
/// where the objects are (our choice).
pub const HEATMAP_ALPHA_PERCENT: u8 = 60;

/// Alpha-blends `over` onto `base`, channel by channel, rounding to nearest:
/// `out = (base·(100 − a) + over·a + 50) / 100` with `a = alpha_percent` (at most 100).
///
/// Integer arithmetic, so a test can work out the expected pixel by hand.
pub fn blend(base: [u8; 3], over: [u8; 3], alpha_percent: u8) -> [u8; 3] {
    let a = u32::from(alpha_percent.min(100));
    let mix = |b: u8, o: u8| ((u32::from(b) * (100 - a) + u32::from(o) * a + 50) / 100) as u8;
    [
        mix(base[0], over[0]),
        mix(base[1], over[1]),
        mix(base[2], over[2]),
    ]
}

/// The grey of a colour, by Rec. 601 luma: `Y = (299·R + 587·G + 114·B + 500) / 1000`.
///
/// Heatmaps grey the frame so that its own colours do not compete with the colour map.
pub fn grey(rgb: [u8; 3]) -> [u8; 3] {
    let y =
        (299 * u32::from(rgb[0]) + 587 * u32::from(rgb[1]) + 114 * u32::from(rgb[2]) + 500) / 1000;
    let y = y as u8;
    [y, y, y]
}

/// Nine evenly spaced stops of the viridis colour map (t = 0, 1/8, …, 1): perceptually uniform,
/// readable in greyscale and by colour-blind viewers.
const VIRIDIS: [[u8; 3]; 9] = [
    [0x44, 0x01, 0x54],
    [0x47, 0x2D, 0x7B],
    [0x3B, 0x52, 0x8B],
    [0x2C, 0x72, 0x8E],
    [0x21, 0x90, 0x8C],
    [0x27, 0xAD, 0x81],
    [0x5D, 0xC8, 0x63],
    [0xAA, 0xDC, 0x32],
    [0xFD, 0xE7, 0x25],
];

/// The viridis colour at `t ∈ [0, 1]`, linear between the nine stops: `t = 0` is the first stop
/// (dark purple `#440154`), `t = 1` the last (yellow `#FDE725`). `t` is clamped; NaN gives the first.
pub fn viridis(t: f32) -> [u8; 3] {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let segments = (VIRIDIS.len() - 1) as f32;
    let pos = t * segments;
    let i = (pos.floor() as usize).min(VIRIDIS.len() - 2);
    let f = pos - i as f32;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    let lerp = |x: u8, y: u8| (f32::from(x) + (f32::from(y) - f32::from(x)) * f).round() as u8;
    [lerp(a[0], b[0]), lerp(a[1], b[1]), lerp(a[2], b[2])]
}

/// The first viridis stop, for values at the minimum.
pub(crate) const VIRIDIS_FIRST: [u8; 3] = VIRIDIS[0];
/// The last viridis stop, for values at the maximum.
pub(crate) const VIRIDIS_LAST: [u8; 3] = VIRIDIS[VIRIDIS.len() - 1];

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn check(base: [u8; 3], over: [u8; 3], alpha: u8, expected: [u8; 3]) {
        assert_eq!(
            blend(base, over, alpha),
            expected,
            "{base:?} ← {over:?} @ {alpha}%"
        );
    }

    #[test]
    fn blend_by_hand() {
        // 200·0.55 + 0·0.45 = 110; 100·0.55 + 114·0.45 = 55 + 51.3 = 106.3 → 106;
        // 50·0.55 + 178·0.45 = 27.5 + 80.1 = 107.6 → 108.
        check([200, 100, 50], [0x00, 0x72, 0xB2], 45, [110, 106, 108]);
        check([10, 20, 30], [250, 240, 230], 0, [10, 20, 30]);
        check([10, 20, 30], [250, 240, 230], 100, [250, 240, 230]);
        check([10, 20, 30], [250, 240, 230], 200, [250, 240, 230]);
        // 1·0.5 + 2·0.5 = 1.5 rounds up to 2.
        check([1, 1, 1], [2, 2, 2], 50, [2, 2, 2]);
    }

    #[test]
    fn grey_by_hand() {
        // 0.299·200 + 0.587·100 + 0.114·50 = 59.8 + 58.7 + 5.7 = 124.2 → 124.
        assert_eq!(grey([200, 100, 50]), [124; 3]);
        assert_eq!(grey([255, 255, 255]), [255; 3]);
        assert_eq!(grey([0, 0, 0]), [0; 3]);
    }

    #[test]
    fn viridis_stops_and_midpoints() {
        assert_eq!(viridis(0.0), [0x44, 0x01, 0x54]);
        assert_eq!(viridis(1.0), [0xFD, 0xE7, 0x25]);
        assert_eq!(viridis(0.5), [0x21, 0x90, 0x8C]);
        // Halfway between the first two stops: (68+71)/2 = 69.5 → 70, (1+45)/2 = 23,
        // (84+123)/2 = 103.5 → 104.
        assert_eq!(viridis(1.0 / 16.0), [70, 23, 104]);
        assert_eq!(viridis(-3.0), VIRIDIS_FIRST);
        assert_eq!(viridis(f32::NAN), VIRIDIS_FIRST);
        assert_eq!(viridis(7.0), VIRIDIS_LAST);
    }

    proptest! {
        #[test]
        fn viridis_gets_lighter(a in 0.0f32..1.0, b in 0.0f32..1.0) {
            // Viridis is monotone in lightness; luma is a fair proxy at the stop spacing we use.
            let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
            prop_assume!(hi - lo > 0.02);
            prop_assert!(grey(viridis(lo))[0] <= grey(viridis(hi))[0]);
        }

        #[test]
        fn blend_stays_between(base in any::<[u8; 3]>(), over in any::<[u8; 3]>(), a in 0u8..=100) {
            let out = blend(base, over, a);
            for c in 0..3 {
                prop_assert!(out[c] >= base[c].min(over[c]) && out[c] <= base[c].max(over[c]));
            }
        }
    }
}
