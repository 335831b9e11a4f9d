//! Shannon entropy of attention rows, the primitive under both the head entropy of eq. (2) and
//! the layer entropy of eq. (3).
//!
//! Routing runs every control step over `layers × L_t × L_v` attention values (32 × 34 × 512 ≈
//! 557 k for OpenVLA-OFT), so the logarithm here is a branch-free polynomial that the compiler
//! vectorises, accurate to a few ulp of `f32`, instead of a libm call per element.

/// `ln x` for positive normal `x`, branch-free and vectorisable; relative error below 1e-6.
///
/// Splits `x = m · 2^e` with `m ∈ [√½, √2)` and evaluates `ln m = 2·atanh(t)`,
/// `t = (m − 1)/(m + 1)`, by its odd series to `t⁹` (`|t| ≤ 0.172`, truncation < 1e-9).
#[inline(always)]
pub fn fast_ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    // Move m from [1, 2) to [√½, √2) so the series converges fast on both sides of 1.
    let big = m > std::f32::consts::SQRT_2;
    m = if big { m * 0.5 } else { m };
    e += i32::from(big);
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let series = t * (2.0 + t2 * (2.0 / 3.0 + t2 * (2.0 / 5.0 + t2 * (2.0 / 7.0 + t2 * (2.0 / 9.0)))));
    e as f32 * std::f32::consts::LN_2 + series
}

/// `Σ_j x_j ln x_j` over the positive entries of `row` (the `0 · ln 0 = 0` convention).
pub fn sum_x_ln_x(row: &[f32]) -> f32 {
    const LANES: usize = 8;
    let mut acc = [0.0f32; LANES];
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (a, &x) in acc.iter_mut().zip(chunk) {
            *a += x_ln_x(x);
        }
    }
    acc.iter().sum::<f32>() + tail.iter().map(|&x| x_ln_x(x)).sum::<f32>()
}

#[inline(always)]
fn x_ln_x(x: f32) -> f32 {
    // Subnormal and zero inputs contribute (essentially) nothing; keep the select branch-free.
    let positive = x >= f32::MIN_POSITIVE;
    let safe = if positive { x } else { 1.0 };
    if positive { x * fast_ln(safe) } else { 0.0 }
}

/// Shannon entropy (nats) of a non-negative row after normalising it to sum to one:
/// `H = −Σ_j c̃_j ln c̃_j` with `c̃_j = c_j / Σ_k c_k`, computed as `ln s − (1/s)·Σ_j c_j ln c_j`.
///
/// A row with no mass (all zeros, e.g. every visual token dropped) has no distribution to be
/// concentrated; it is given the uniform maximum `ln n`, so it never looks focused (see
/// `docs/method.md`). The result is clamped to `[0, ln n]` against rounding.
pub fn normalized_entropy(row: &[f32]) -> f32 {
    let n = row.len();
    if n <= 1 {
        return 0.0;
    }
    let max = (n as f32).ln();
    let s: f32 = row.iter().sum();
    if !(s >= f32::MIN_POSITIVE) {
        return max;
    }
    let h = fast_ln(s) - sum_x_ln_x(row) / s;
    h.clamp(0.0, max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(row: &[f32], expected: f32) {
        let h = normalized_entropy(row);
        assert!((h - expected).abs() < 1e-5, "H({row:?}) = {h}, expected {expected}");
    }

    #[test]
    fn entropy_by_hand() {
        check(&[1.0, 0.0, 0.0, 0.0], 0.0);
        check(&[0.25; 4], 4f32.ln());
        // Unnormalised rows are normalised first: [2, 2] is the same as [0.5, 0.5].
        check(&[2.0, 2.0], 2f32.ln());
        // [0.5, 0.25, 0.25]: −(0.5 ln 0.5 + 2 · 0.25 ln 0.25) = 1.5 ln 2.
        check(&[0.2, 0.1, 0.1], 1.5 * 2f32.ln());
        // No mass: the uniform maximum, never NaN.
        check(&[0.0; 8], 8f32.ln());
        check(&[5.0], 0.0);
    }

    #[test]
    fn fast_ln_matches_libm() {
        let mut x = 1e-30f32;
        while x < 1e30 {
            let (fast, exact) = (fast_ln(x), x.ln());
            assert!((fast - exact).abs() <= 1e-6 * exact.abs().max(1.0), "ln({x}): {fast} vs {exact}");
            x *= 1.37;
        }
    }

    proptest::proptest! {
        #[test]
        fn entropy_is_bounded(row in proptest::collection::vec(0.0f32..1.0, 1..600)) {
            let h = normalized_entropy(&row);
            proptest::prop_assert!(h.is_finite());
            proptest::prop_assert!(h >= 0.0 && h <= (row.len() as f32).ln() + 1e-6);
        }
    }
}
