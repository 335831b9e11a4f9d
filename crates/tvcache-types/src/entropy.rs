//! Shannon entropy of attention rows, the primitive under both the head entropy of eq. (2) and
//! the layer entropy of eq. (3).
//!
//! Routing runs every control step over `layers × L_t × L_v` attention values (32 × 34 × 512 ≈
//! 557 k for OpenVLA-OFT), so the logarithm here is a branch-free polynomial that the compiler
//! vectorises, accurate to a few ulp of `f32`, instead of a libm call per element; and the loops
//! that run it are compiled for the widest vector unit the CPU has ([`vectorized`]).

/// `ln x` for positive normal `x`, branch-free and vectorisable; error below 2e-7 of
/// `max(|ln x|, 1)` (the test sweeps `1e-30..1e30`).
///
/// Splits `x = m · 2^e` with `m ∈ [√½, √2)` — by offsetting the bit pattern with that of `√½`,
/// so no comparison is needed — and evaluates `ln m = 2·atanh(t)`, `t = (m − 1)/(m + 1)`, as
/// `t·(2 + c₁t² + c₂t⁴)`: the series' first term and a two-term fit of the rest over
/// `|t| ≤ (√2 − 1)/(√2 + 1) ≈ 0.172` (weighted least squares iterated towards equal ripple),
/// whose truncation error, 3.4e-8 on `ln m`, is below the rounding of an `f32` result (the
/// series itself needs `t⁹` for that: four more operations per element).
///
/// Of zero, and of a subnormal `x`, it gives a finite value between −89 and −87 (the exponent
/// field reads as −127), never `−∞` or NaN, so `x · fast_ln(x)` is `−0` for a zero and below
/// 1.1e-36 in magnitude for a subnormal, without a branch or a clamp.
#[inline(always)]
pub fn fast_ln(x: f32) -> f32 {
    const SQRT_HALF_BITS: i32 = 0x3f35_04f3;
    let shifted = x.to_bits() as i32 - SQRT_HALF_BITS;
    let e = shifted >> 23;
    let m = f32::from_bits(((shifted & 0x007f_ffff) + SQRT_HALF_BITS) as u32);
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let series = t * (2.0 + t2 * (0.666_534_3 + t2 * 0.412_872_6));
    e as f32 * std::f32::consts::LN_2 + series
}

/// Runs `kernel` compiled for the widest vector unit of this CPU that the build dispatches to (on
/// x86-64: AVX-512 where present, else AVX2 with FMA, else the SSE2 baseline), chosen at run
/// time, so one build is fast on every machine; `TVCACHE_MAX_ISA` caps the width
/// ([`crate::simd`]). The functions of this module are inlined into the kernel; callers
/// mark their closure `#[inline(always)]` so its loops are compiled there too.
///
/// The results are bit-identical at every width: each lane does the same IEEE operations (Rust
/// never fuses `a * b + c` into one rounding on its own), and every reduction here has a fixed
/// order, [`LANES`] accumulators summed in index order, whatever the register width.
#[inline(always)]
pub fn vectorized<R>(kernel: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        use crate::simd::{Isa, ceiling};
        let top = ceiling();
        if top >= Isa::Avx512
            && let Some(simd) = pulp::x86::V4::try_new()
        {
            return pulp::Simd::vectorize(simd, kernel);
        }
        if top >= Isa::Avx2
            && let Some(simd) = pulp::x86::V3::try_new()
        {
            return pulp::Simd::vectorize(simd, kernel);
        }
    }
    kernel()
}

/// Lanes of the accumulators: one AVX-512 register, two AVX2 ones, so the sums vectorise at
/// every width without the width changing the order of the additions.
pub const LANES: usize = 16;

/// `(Σ_j x_j, Σ_j x_j ln x_j)` over `row`, with the `0 · ln 0 = 0` convention: a zero adds
/// `−0`, which changes no sum, and a subnormal entry adds below 1.1e-36 ([`fast_ln`]).
#[inline(always)]
pub fn sum_and_x_ln_x(row: &[f32]) -> (f32, f32) {
    let (s, h, _) = checked_sums(row);
    (s, h)
}

/// [`sum_and_x_ln_x`] and, from the same pass, whether the row may be valid: `false` whenever a
/// value is NaN, infinite or negative (and when the sum of finite values overflows), so a caller
/// that must validate the row reads it once and checks it exactly only when this is `false`.
#[inline(always)]
pub fn checked_sums(row: &[f32]) -> (f32, f32, bool) {
    let mut sum = [0.0f32; LANES];
    let mut xlx = [0.0f32; LANES];
    let mut low = [0.0f32; LANES];
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for i in 0..LANES {
            let x = chunk[i];
            sum[i] += x;
            xlx[i] += x_ln_x(x);
            low[i] = low[i].min(x);
        }
    }
    let mut s: f32 = sum.iter().sum();
    let mut h: f32 = xlx.iter().sum();
    let mut least = low.iter().fold(0.0f32, |a, &b| a.min(b));
    for &x in tail {
        s += x;
        h += x_ln_x(x);
        least = least.min(x);
    }
    // A NaN or an infinity makes the sum NaN or infinite, a negative value the minimum negative
    // (`min` skips NaN, the sum does not). A sum that overflows on finite values is reported too:
    // the caller's exact check then finds nothing wrong.
    (s, h, s.is_finite() && least >= 0.0)
}

/// `Σ_j x_j ln x_j` alone: the same additions in the same order as [`checked_sums`], so the
/// same bits.
#[inline(always)]
pub fn sum_x_ln_x(row: &[f32]) -> f32 {
    scaled_x_ln_x(row, |x| x)
}

/// `Σ_j y_j ln y_j` for `y_j = scale(x_j)`, in [`LANES`] partial sums added in lane order, then
/// the tail: [`checked_sums`]' order.
#[inline(always)]
fn scaled_x_ln_x(row: &[f32], scale: impl Fn(f32) -> f32) -> f32 {
    let mut xlx = [0.0f32; LANES];
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for i in 0..LANES {
            xlx[i] += x_ln_x(scale(chunk[i]));
        }
    }
    let mut h: f32 = xlx.iter().sum();
    for &x in tail {
        h += x_ln_x(scale(x));
    }
    h
}

/// [`sum_x_ln_x`] of a row whose entries from `nonzero` on are zero (a causally masked
/// attention row), with the same bits, reading only the entries up to `nonzero` rounded up to
/// whole [`LANES`] chunks: a zero adds `0 · fast_ln(0) = −0` to a sum that starts at `+0`,
/// which leaves it unchanged (`+0 + −0 = +0`), so the skipped chunks and the tail change
/// nothing.
#[inline(always)]
pub fn sum_x_ln_x_before(row: &[f32], nonzero: usize) -> f32 {
    sum_x_ln_x(readable_prefix(row, nonzero))
}

/// [`sum_x_ln_x_before`] of the row divided by `count` (`x_j / count` for every entry, a head
/// mean from a head sum), with the same bits as dividing the row first, in one pass and without
/// writing it.
#[inline(always)]
pub fn mean_x_ln_x_before(row: &[f32], nonzero: usize, count: f32) -> f32 {
    scaled_x_ln_x(readable_prefix(row, nonzero), |x| x / count)
}

/// [`mean_x_ln_x_before`] of a head sum finished in the same pass, without writing it: the
/// row read is `sum + heads[0] + heads[1] + …`, added element by element in that order, one
/// rounding each (without `sum`, `heads[0] + heads[1] + …`), so the bits are those of adding
/// the rows first and then taking [`mean_x_ln_x_before`] of a row of `len` entries. Every row
/// is zero from `nonzero` on (causally masked probabilities) and holds at least the
/// [`readable_prefix_len`]`(len, nonzero)` entries read; `heads` is not empty.
#[inline(always)]
pub fn mean_x_ln_x_of_heads_before(
    sum: Option<&[f32]>,
    heads: &[&[f32]],
    len: usize,
    nonzero: usize,
    count: f32,
) -> f32 {
    let read = readable_prefix_len(len, nonzero);
    let (first, rest): (&[f32], &[&[f32]]) = match sum {
        Some(sum) => (&sum[..read], heads),
        None => (&heads[0][..read], &heads[1..]),
    };
    heads_x_ln_x(first, rest, read, |x| x / count)
}

/// `Σ y ln y` of `y = scale(first + rest[0] + rest[1] + …)` over the first `read` entries, in
/// [`LANES`] partial sums added in lane order, then the tail: [`scaled_x_ln_x`]'s order.
#[inline(always)]
fn heads_x_ln_x(first: &[f32], rest: &[&[f32]], read: usize, scale: impl Fn(f32) -> f32) -> f32 {
    let mut xlx = [0.0f32; LANES];
    let whole = read - read % LANES;
    for at in (0..whole).step_by(LANES) {
        let t = rows_sum_chunk(first, rest, at);
        for i in 0..LANES {
            xlx[i] += x_ln_x(scale(t[i]));
        }
    }
    let mut h: f32 = xlx.iter().sum();
    for j in whole..read {
        h += x_ln_x(scale(rows_sum_at(first, rest, j)));
    }
    h
}

/// `first[j] + rest[0][j] + rest[1][j] + …` for the [`LANES`] entries from `at`, added in that
/// order, one rounding each: one chunk of a head sum.
#[inline(always)]
pub fn rows_sum_chunk(first: &[f32], rest: &[&[f32]], at: usize) -> [f32; LANES] {
    let mut t: [f32; LANES] = first[at..at + LANES].try_into().expect("one chunk");
    for row in rest {
        for (t, &p) in t.iter_mut().zip(&row[at..at + LANES]) {
            *t += p;
        }
    }
    t
}

/// `first[j] + rest[0][j] + rest[1][j] + …`, in that order: [`rows_sum_chunk`] of one entry.
#[inline(always)]
pub fn rows_sum_at(first: &[f32], rest: &[&[f32]], j: usize) -> f32 {
    rest.iter().fold(first[j], |t, row| t + row[j])
}

/// The entries [`sum_x_ln_x_before`] reads: up to `nonzero` rounded up to whole [`LANES`]
/// chunks, or the whole row when that reaches into its tail.
#[inline(always)]
fn readable_prefix(row: &[f32], nonzero: usize) -> &[f32] {
    &row[..readable_prefix_len(row.len(), nonzero)]
}

/// How many entries of a row of `len` [`sum_x_ln_x_before`] and [`mean_x_ln_x_before`] read:
/// `nonzero` rounded up to whole [`LANES`] chunks, or `len` when that reaches into the tail.
#[inline(always)]
pub fn readable_prefix_len(len: usize, nonzero: usize) -> usize {
    let whole = len - len % LANES;
    let read = nonzero.div_ceil(LANES) * LANES;
    if read <= whole { read } else { len }
}

/// `x ln x`, no branch: zero and subnormal `x` are handled by [`fast_ln`] staying finite there.
#[inline(always)]
fn x_ln_x(x: f32) -> f32 {
    x * fast_ln(x)
}

/// Shannon entropy (nats) of a non-negative row after normalising it to sum to one:
/// `H = −Σ_j c̃_j ln c̃_j` with `c̃_j = c_j / Σ_k c_k`, computed as `ln s − (1/s)·Σ_j c_j ln c_j`.
///
/// A row with no mass (all zeros, e.g. every visual token dropped) has no distribution to be
/// concentrated; it is given the uniform maximum `ln n`, so it never looks focused (see
/// `docs/method.md`). The result is clamped to `[0, ln n]` against rounding.
#[inline(always)]
pub fn normalized_entropy(row: &[f32]) -> f32 {
    entropy_from_sums(row.len(), sum_and_x_ln_x(row))
}

/// [`normalized_entropy`] and whether the row may be valid, in one pass ([`checked_sums`]):
/// `false` for any NaN, infinite or negative value; the entropy is meaningful only when the row
/// is valid.
#[inline(always)]
pub fn checked_normalized_entropy(row: &[f32]) -> (f32, bool) {
    let (s, h, ok) = checked_sums(row);
    (entropy_from_sums(row.len(), (s, h)), ok)
}

/// [`normalized_entropy`] of a row of `n` values from its sums `(s, Σ x ln x)` (as
/// [`sum_and_x_ln_x`] or [`checked_sums`] give them): `ln s − (Σ x ln x)/s`, the same bits.
#[inline(always)]
pub fn entropy_from_sums(n: usize, (s, xlx): (f32, f32)) -> f32 {
    if n <= 1 {
        return 0.0;
    }
    let max = (n as f32).ln();
    if s.is_nan() || s < f32::MIN_POSITIVE {
        return max;
    }
    let h = fast_ln(s) - xlx / s;
    h.clamp(0.0, max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(row: &[f32], expected: f32) {
        let h = normalized_entropy(row);
        assert!(
            (h - expected).abs() < 1e-5,
            "H({row:?}) = {h}, expected {expected}"
        );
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

    /// Every prefix length of rows that are not multiples of LANES long (and one that is), with
    /// values from tiny to one: the same bits as the whole row.
    #[test]
    fn a_zero_tail_is_skipped_to_the_bit() {
        for n in [1, 15, 16, 17, 40, 48, 75] {
            for nonzero in 0..=n {
                let row: Vec<f32> = (0..n)
                    .map(|j| {
                        if j < nonzero {
                            ((j * 37 % 101) as f32 / 101.0).powi(1 + (j % 5) as i32 * 6)
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let (whole, part) = (sum_x_ln_x(&row), sum_x_ln_x_before(&row, nonzero));
                assert_eq!(whole.to_bits(), part.to_bits(), "n {n}, nonzero {nonzero}");
            }
        }
    }

    /// The head mean's sum from the head sum, in one pass: the bits of dividing first.
    #[test]
    fn a_mean_is_the_divided_row_to_the_bit() {
        for n in [1, 15, 16, 17, 40, 282] {
            for nonzero in [0, 1, n / 2, n] {
                let row: Vec<f32> = (0..n)
                    .map(|j| {
                        if j < nonzero {
                            (j * 53 % 97) as f32 / 13.0
                        } else {
                            0.0
                        }
                    })
                    .collect();
                for count in [1.0f32, 3.0, 8.0] {
                    let divided: Vec<f32> = row.iter().map(|&x| x / count).collect();
                    let (one_pass, two) = (
                        mean_x_ln_x_before(&row, nonzero, count),
                        sum_x_ln_x_before(&divided, nonzero),
                    );
                    assert_eq!(
                        one_pass.to_bits(),
                        two.to_bits(),
                        "n {n}, {nonzero}, {count}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_head_sum_is_added_first_to_the_bit() {
        for n in [1, 15, 16, 17, 40, 282] {
            for nonzero in [0, 1, n / 2, n] {
                let part = |seed: usize| -> Vec<f32> {
                    (0..n + 9)
                        .map(|j| {
                            if j < nonzero {
                                ((j + seed) * 53 % 97) as f32 / 13.0
                            } else {
                                0.0
                            }
                        })
                        .collect()
                };
                let (row, add, more) = (part(0)[..n].to_vec(), part(5), part(11));
                let added: Vec<f32> = row.iter().zip(&add).map(|(&x, &y)| x + y).collect();
                let thrice: Vec<f32> = added.iter().zip(&more).map(|(&x, &y)| x + y).collect();
                for count in [1.0f32, 3.0, 8.0] {
                    let want = mean_x_ln_x_before(&added, nonzero, count).to_bits();
                    let got = mean_x_ln_x_of_heads_before(Some(&row), &[&add], n, nonzero, count);
                    assert_eq!(got.to_bits(), want, "n {n}, {nonzero}, {count}");
                    let got = mean_x_ln_x_of_heads_before(None, &[&row, &add], n, nonzero, count);
                    assert_eq!(got.to_bits(), want, "n {n}, {nonzero}, {count}, no sum");
                    let want = mean_x_ln_x_before(&thrice, nonzero, count).to_bits();
                    let got =
                        mean_x_ln_x_of_heads_before(Some(&row), &[&add, &more], n, nonzero, count);
                    assert_eq!(got.to_bits(), want, "n {n}, {nonzero}, {count}, three");
                    let one = mean_x_ln_x_of_heads_before(None, &[&row], n, nonzero, count);
                    let want = mean_x_ln_x_before(&row, nonzero, count).to_bits();
                    assert_eq!(one.to_bits(), want, "n {n}, {nonzero}, {count}, one");
                }
            }
        }
    }

    #[test]
    fn fast_ln_matches_libm() {
        let mut x = 1e-30f32;
        while x < 1e30 {
            let (fast, exact) = (fast_ln(x), f64::from(x).ln());
            assert!(
                (f64::from(fast) - exact).abs() <= 2e-7 * exact.abs().max(1.0),
                "ln({x}): {fast} vs {exact}"
            );
            x *= 1.0137;
        }
    }

    /// Zero and every subnormal class: finite, so `x · fast_ln(x)` is `−0` or tiny.
    #[test]
    fn fast_ln_is_finite_below_the_normal_range() {
        for bits in [0u32, 1, 2, 0x0000_ffff, 0x0040_0000, 0x007f_ffff] {
            let x = f32::from_bits(bits);
            let l = fast_ln(x);
            assert!((-89.0..-87.0).contains(&l), "fast_ln({x:e}) = {l}");
            assert!((x * l).abs() < 1.1e-36, "{x:e} · {l}");
        }
        assert_eq!((0.0f32 * fast_ln(0.0)).to_bits(), (-0.0f32).to_bits());
        assert_eq!(sum_x_ln_x(&[0.0; 40]).to_bits(), 0.0f32.to_bits());
    }

    proptest::proptest! {
        /// The kernel compiled for the CPU's vector unit (AVX-512 or AVX2 where present) and the
        /// baseline build give the same bits.
        #[test]
        fn every_width_gives_the_same_bits(row in proptest::collection::vec(
            proptest::prop_oneof![proptest::strategy::Just(0.0f32), 0.0f32..1.0, 1e-30f32..1e-20],
            0..700,
        )) {
            let baseline = (normalized_entropy(&row), sum_and_x_ln_x(&row));
            let wide = vectorized(
                #[inline(always)]
                || (normalized_entropy(&row), sum_and_x_ln_x(&row)),
            );
            proptest::prop_assert_eq!(baseline.0.to_bits(), wide.0.to_bits());
            proptest::prop_assert_eq!(baseline.1.0.to_bits(), wide.1.0.to_bits());
            proptest::prop_assert_eq!(baseline.1.1.to_bits(), wide.1.1.to_bits());
        }

        #[test]
        fn entropy_is_bounded(row in proptest::collection::vec(0.0f32..1.0, 1..600)) {
            let h = normalized_entropy(&row);
            proptest::prop_assert!(h.is_finite());
            proptest::prop_assert!(h >= 0.0 && h <= (row.len() as f32).ln() + 1e-6);
        }
    }
}
