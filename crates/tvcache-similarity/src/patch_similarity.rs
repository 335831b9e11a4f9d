use tvcache_types::entropy::vectorized;
use tvcache_types::{Frame, VisualGrid};

use crate::SimilarityError;

/// Most pixel rows summed per byte position in `u32` before the sums are folded into the patches'
/// `u64` totals: `66 051 · 255² < 2³²`, so the narrow sums never overflow. A band of 14-px
/// patches is 14 rows; taller patches are folded every `FOLD_ROWS` rows.
const FOLD_ROWS: usize = (u32::MAX / (255 * 255)) as usize;

/// Cosine similarity of every patch with the same patch of the previous frame, in token order:
/// camera 0's patches first, each camera row-major (paper §III-B).
///
/// `prev` and `cur` hold one frame per camera of `grid`; every frame must be the grid's
/// `image_size()`. Each patch is the flat vector of its `patch² · 3` byte values, compared by
/// `Sim(a, b) = a·b / (‖a‖·‖b‖ + ε)` with `ε = eps` added to the norm product, as VLA-Cache's code
/// does. A pair of all-black patches, or a black patch against any other, yields `0 / ε = 0`.
///
/// The dot products and squared norms are summed exactly in integers; only the final division is
/// rounded (in `f64`, then to `f32`), so the result is the exact cosine to `f32` precision.
pub fn patch_similarity(
    prev: &[Frame<'_>],
    cur: &[Frame<'_>],
    grid: &VisualGrid,
    eps: f32,
) -> Result<Vec<f32>, SimilarityError> {
    if !(eps.is_finite() && eps > 0.0) {
        return Err(SimilarityError::Epsilon { value: eps });
    }
    check_frames(prev, cur, grid)?;
    let (rows, cols, patch) = (grid.rows(), grid.cols(), grid.patch());
    let span = patch * 3;
    let mut similarity = Vec::with_capacity(grid.num_tokens());
    let mut band = Band::new(grid.image_size().1 * 3, cols, span);
    // Compiled for the CPU's widest vector unit (AVX-512 or AVX2 where present); the sums are
    // exact integers, so every width gives the same bits.
    vectorized(
        #[inline(always)]
        || {
            for (p, c) in prev.iter().zip(cur) {
                for r in 0..rows {
                    band.clear();
                    let ys = r * patch..(r + 1) * patch;
                    band.add_rows(ys.map(|y| (p.row(y), c.row(y))), FOLD_ROWS);
                    similarity.extend(band.patches.iter().map(|acc| cosine(acc, eps)));
                }
            }
        },
    );
    Ok(similarity)
}

/// `Sim(a, b) = a·b / (‖a‖·‖b‖ + ε)`  (paper §III-B, eq. 1: "Sim denotes cosine similarity").
///
/// `ε` is added to the product of the norms, as VLA-Cache's `calculate_patch_similarity` does
/// (`dot / (norm1 * norm2 + 1e-8)`, in numpy), not clamped as in torch's `F.cosine_similarity`
/// (older docs: `max(‖a‖·‖b‖, ε)`; current docs: `max(‖a‖, ε)·max(‖b‖, ε)`). For 8-bit pixels a
/// non-zero norm is at least 1, so the forms differ by under `ε` relative, except where a norm is
/// zero: there every form gives `0 / ε = 0`.
fn cosine(sums: &PatchSums, eps: f32) -> f32 {
    let norms = (sums.prev as f64).sqrt() * (sums.cur as f64).sqrt();
    (sums.dot as f64 / (norms + f64::from(eps))) as f32
}

/// Exact integer sums over one pair of patches: `a·b`, `‖a‖²`, `‖b‖²`.
#[derive(Debug, Clone, Copy, Default)]
struct PatchSums {
    dot: u64,
    prev: u64,
    cur: u64,
}

/// One band of patches being summed: per byte position of a pixel row, the `u32` sums over the
/// rows added since the last fold, and per patch its `u64` totals. Walking whole pixel rows keeps
/// the hot loop contiguous (a patch row alone is only `patch · 3` bytes).
struct Band {
    dot: Vec<u32>,
    prev: Vec<u32>,
    cur: Vec<u32>,
    span: usize,
    patches: Vec<PatchSums>,
}

impl Band {
    fn new(row_len: usize, cols: usize, span: usize) -> Band {
        Band {
            dot: vec![0; row_len],
            prev: vec![0; row_len],
            cur: vec![0; row_len],
            span,
            patches: vec![PatchSums::default(); cols],
        }
    }

    fn clear(&mut self) {
        self.patches.fill(PatchSums::default());
    }

    /// Adds the band's pixel rows `(previous, current)`, folding every `fold_rows` rows.
    #[inline(always)]
    fn add_rows<'a>(&mut self, rows: impl Iterator<Item = (&'a [u8], &'a [u8])>, fold_rows: usize) {
        let mut pending = 0;
        for (before, now) in rows {
            for (((d, p), c), (&a, &b)) in self
                .dot
                .iter_mut()
                .zip(&mut self.prev)
                .zip(&mut self.cur)
                .zip(before.iter().zip(now))
            {
                // 255² fits u16: 16-bit products are exact and cheaper to vectorise than
                // 32-bit ones.
                let (a, b) = (u16::from(a), u16::from(b));
                *d += u32::from(a * b);
                *p += u32::from(a * a);
                *c += u32::from(b * b);
            }
            pending += 1;
            if pending == fold_rows {
                self.fold();
                pending = 0;
            }
        }
        if pending > 0 {
            self.fold();
        }
    }

    /// Adds each patch's `span` positions to its totals and zeroes the row sums.
    #[inline(always)]
    fn fold(&mut self) {
        let runs = self
            .dot
            .chunks_exact(self.span)
            .zip(self.prev.chunks_exact(self.span))
            .zip(self.cur.chunks_exact(self.span));
        for (acc, ((d, p), c)) in self.patches.iter_mut().zip(runs) {
            let wide = |v: &[u32]| v.iter().map(|&n| u64::from(n)).sum::<u64>();
            acc.dot += wide(d);
            acc.prev += wide(p);
            acc.cur += wide(c);
        }
        self.dot.fill(0);
        self.prev.fill(0);
        self.cur.fill(0);
    }
}

/// Every frame must match the grid, and the previous frame its current one.
fn check_frames(
    prev: &[Frame<'_>],
    cur: &[Frame<'_>],
    grid: &VisualGrid,
) -> Result<(), SimilarityError> {
    let cameras = grid.cameras();
    for (which, frames) in [("current", cur), ("previous", prev)] {
        if frames.len() != cameras {
            return Err(SimilarityError::CameraCount {
                which,
                frames: frames.len(),
                cameras,
            });
        }
    }
    let patch = grid.patch();
    let (expected_height, expected_width) = grid.image_size();
    for (camera, (p, c)) in prev.iter().zip(cur).enumerate() {
        let (height, width) = (c.height(), c.width());
        if height % patch != 0 || width % patch != 0 {
            return Err(SimilarityError::NotDivisible {
                camera,
                height,
                width,
                patch,
            });
        }
        if (height, width) != (expected_height, expected_width) {
            return Err(SimilarityError::FrameSize {
                camera,
                height,
                width,
                expected_height,
                expected_width,
            });
        }
        if (p.height(), p.width()) != (height, width) {
            return Err(SimilarityError::FrameMismatch {
                camera,
                previous_height: p.height(),
                previous_width: p.width(),
                height,
                width,
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A `height × width` RGB buffer, black except the listed `(y, x, rgb)` pixels.
    fn paint(height: usize, width: usize, pixels: &[(usize, usize, [u8; 3])]) -> Vec<u8> {
        let mut buf = vec![0u8; height * width * 3];
        for &(y, x, rgb) in pixels {
            buf[(y * width + x) * 3..][..3].copy_from_slice(&rgb);
        }
        buf
    }

    fn frames<'a>(grid: &VisualGrid, buffers: &[&'a [u8]]) -> Vec<Frame<'a>> {
        let (h, w) = grid.image_size();
        buffers
            .iter()
            .map(|b| Frame::new(h, w, b).expect("buffer fits the grid"))
            .collect()
    }

    fn check(grid: VisualGrid, eps: f32, prev: &[&[u8]], cur: &[&[u8]], expected: &[f32]) {
        let sim = patch_similarity(&frames(&grid, prev), &frames(&grid, cur), &grid, eps)
            .expect("valid frames");
        assert_eq!(sim.len(), expected.len(), "one similarity per token");
        for (j, (&got, &want)) in sim.iter().zip(expected).enumerate() {
            assert!(
                (got - want).abs() < 1e-6,
                "token {j}: Sim = {got}, expected {want}"
            );
        }
    }

    fn grid(rows: usize, cols: usize, patch: usize, cameras: usize) -> VisualGrid {
        VisualGrid::new(rows, cols, patch, cameras).expect("positive grid")
    }

    #[test]
    fn cosine_by_hand() {
        // 4×4 frame, 2×2 patches of 12 values: tokens 0 | 1 on top, 2 | 3 below.
        let grey = |v: u8| -> Vec<(usize, usize, [u8; 3])> {
            (2..4)
                .flat_map(|y| (2..4).map(move |x| (y, x, [v; 3])))
                .collect()
        };
        let mut prev_px = vec![(0, 0, [3, 4, 0]), (0, 2, [1, 1, 0])];
        prev_px.extend(grey(100));
        let mut cur_px = vec![(0, 0, [4, 3, 0]), (0, 2, [0, 1, 1])];
        cur_px.extend(grey(200));
        let (prev, cur) = (paint(4, 4, &prev_px), paint(4, 4, &cur_px));
        // Token 0: a = (3, 4, 0…), b = (4, 3, 0…): a·b = 24, ‖a‖‖b‖ = 5·5 → 24/25 = 0.96.
        // Token 1: a = (1, 1, 0), b = (0, 1, 1): a·b = 1, ‖a‖‖b‖ = √2·√2 = 2 → 0.5.
        // Token 2: both black: 0 / (0 + ε) = 0.
        // Token 3: 100·𝟙 vs 200·𝟙 (12 values): 240000 / (√120000·√480000 = 240000) → 1; raw-pixel
        // cosine ignores a uniform change of brightness.
        check(
            grid(2, 2, 2, 1),
            1e-8,
            &[&prev],
            &[&cur],
            &[0.96, 0.5, 0.0, 1.0],
        );
    }

    #[test]
    fn epsilon_is_added_to_the_norm_product() {
        // a = b = (1, 0, …): a·b = 1, ‖a‖‖b‖ = 1. Additive ε = 1 gives 1/(1 + 1) = 0.5, where a
        // clamp max(‖a‖‖b‖, ε) would give 1.
        let one = paint(2, 2, &[(0, 0, [1, 0, 0])]);
        check(grid(1, 1, 2, 1), 1.0, &[&one], &[&one], &[0.5]);
        check(grid(1, 1, 2, 1), 1e-8, &[&one], &[&one], &[1.0]);
    }

    #[test]
    fn black_patches_are_never_similar() {
        let black = paint(2, 2, &[]);
        let lit = paint(2, 2, &[(1, 1, [255, 255, 255])]);
        check(grid(1, 1, 2, 1), 1e-8, &[&black], &[&black], &[0.0]);
        check(grid(1, 1, 2, 1), 1e-8, &[&black], &[&lit], &[0.0]);
        check(grid(1, 1, 2, 1), 1e-8, &[&lit], &[&black], &[0.0]);
    }

    #[test]
    fn tokens_are_row_major_on_non_square_frames() {
        // 4×6 frame, 2×3 grid of 2-px patches. Pixel (3, 5) is in patch row 1, column 2: token 5;
        // pixel (2, 1) is in patch row 1, column 0: token 3.
        let base: Vec<u8> = (0..72).map(|i| 10 + (i * 7 % 200) as u8).collect();
        let mut cur = base.clone();
        cur[(3 * 6 + 5) * 3] = 255;
        cur[(2 * 6 + 1) * 3 + 2] = 0;
        let sim = patch_similarity(
            &frames(&grid(2, 3, 2, 1), &[&base]),
            &frames(&grid(2, 3, 2, 1), &[&cur]),
            &grid(2, 3, 2, 1),
            1e-8,
        )
        .expect("valid frames");
        let changed: Vec<usize> = (0..6).filter(|&j| sim[j] < 1.0 - 1e-6).collect();
        assert_eq!(changed, vec![3, 5], "similarities {sim:?}");
    }

    #[test]
    fn cameras_are_concatenated_in_order() {
        // Two 2×2 patches per camera (2×4 frames). Camera 0: (3, 4, 0) vs (4, 3, 0) → 0.96, then
        // black vs black → 0. Camera 1: black vs lit → 0, then (1, 1, 0) vs (0, 1, 1) → 0.5.
        let g = grid(1, 2, 2, 2);
        let prev0 = paint(2, 4, &[(0, 0, [3, 4, 0])]);
        let cur0 = paint(2, 4, &[(1, 1, [0, 0, 0]), (0, 0, [4, 3, 0])]);
        let prev1 = paint(2, 4, &[(1, 3, [1, 1, 0])]);
        let cur1 = paint(2, 4, &[(0, 0, [9, 9, 9]), (1, 3, [0, 1, 1])]);
        check(
            g,
            1e-8,
            &[&prev0, &prev1],
            &[&cur0, &cur1],
            &[0.96, 0.0, 0.0, 0.5],
        );
        // Swapping the cameras swaps the blocks of tokens, each kept in row-major order.
        check(
            g,
            1e-8,
            &[&prev1, &prev0],
            &[&cur1, &cur0],
            &[0.0, 0.5, 0.96, 0.0],
        );
    }

    #[test]
    fn every_error_is_typed() {
        let g = grid(2, 2, 2, 1);
        let ok = vec![1u8; 4 * 4 * 3];
        let frame = Frame::new(4, 4, &ok).expect("fits");
        let odd = vec![1u8; 5 * 4 * 3];
        let odd = Frame::new(5, 4, &odd).expect("buffer length matches");
        let big = vec![1u8; 6 * 4 * 3];
        let big = Frame::new(6, 4, &big).expect("buffer length matches");
        use SimilarityError::*;
        let cases: Vec<(Vec<Frame<'_>>, Vec<Frame<'_>>, f32, SimilarityError)> = vec![
            (
                vec![frame],
                vec![frame],
                f32::NAN,
                Epsilon { value: f32::NAN },
            ),
            (vec![frame], vec![frame], 0.0, Epsilon { value: 0.0 }),
            (vec![frame], vec![frame], -1e-8, Epsilon { value: -1e-8 }),
            (
                vec![frame],
                vec![],
                1e-8,
                CameraCount {
                    which: "current",
                    frames: 0,
                    cameras: 1,
                },
            ),
            (
                vec![frame, frame],
                vec![frame],
                1e-8,
                CameraCount {
                    which: "previous",
                    frames: 2,
                    cameras: 1,
                },
            ),
            (
                vec![frame],
                vec![odd],
                1e-8,
                NotDivisible {
                    camera: 0,
                    height: 5,
                    width: 4,
                    patch: 2,
                },
            ),
            (
                vec![big],
                vec![big],
                1e-8,
                FrameSize {
                    camera: 0,
                    height: 6,
                    width: 4,
                    expected_height: 4,
                    expected_width: 4,
                },
            ),
            (
                vec![big],
                vec![frame],
                1e-8,
                FrameMismatch {
                    camera: 0,
                    previous_height: 6,
                    previous_width: 4,
                    height: 4,
                    width: 4,
                },
            ),
        ];
        for (prev, cur, eps, expected) in cases {
            let got = patch_similarity(&prev, &cur, &g, eps);
            // NaN ≠ NaN, so compare the messages, which carry the offending value.
            assert_eq!(got.map_err(|e| e.to_string()), Err(expected.to_string()));
        }
    }

    #[test]
    fn folding_often_gives_the_same_totals() {
        // Three rows of two 2-px patches (12 bytes a row): folding after every row must give the
        // totals of one fold at the end.
        let rows: Vec<(Vec<u8>, Vec<u8>)> = (0..3u8)
            .map(|r| {
                let a = (0..12u8).map(|i| 250 - 7 * i - r).collect();
                let b = (0..12u8).map(|i| 3 * i + 11 * r).collect();
                (a, b)
            })
            .collect();
        let sums = |fold_rows| {
            let mut band = Band::new(12, 2, 6);
            band.add_rows(rows.iter().map(|(a, b)| (&a[..], &b[..])), fold_rows);
            band.patches
                .iter()
                .map(|p| (p.dot, p.prev, p.cur))
                .collect::<Vec<_>>()
        };
        let by_hand: Vec<(u64, u64, u64)> = (0..2)
            .map(|patch| {
                let mut t = (0u64, 0u64, 0u64);
                for (a, b) in &rows {
                    for i in patch * 6..(patch + 1) * 6 {
                        let (a, b) = (u64::from(a[i]), u64::from(b[i]));
                        t = (t.0 + a * b, t.1 + a * a, t.2 + b * b);
                    }
                }
                t
            })
            .collect();
        assert_eq!(sums(1), by_hand);
        assert_eq!(sums(2), by_hand);
        assert_eq!(sums(FOLD_ROWS), by_hand);
        // The bound: FOLD_ROWS rows of 255 fit u32, one more would not.
        assert!(FOLD_ROWS as u64 * 65_025 <= u64::from(u32::MAX));
        assert!((FOLD_ROWS as u64 + 1) * 65_025 > u64::from(u32::MAX));
    }

    fn frame_pair() -> impl Strategy<Value = (VisualGrid, Vec<u8>, Vec<u8>)> {
        (1usize..4, 1usize..4, 1usize..5).prop_flat_map(|(rows, cols, patch)| {
            let len = rows * cols * patch * patch * 3;
            (
                Just(grid(rows, cols, patch, 1)),
                proptest::collection::vec(any::<u8>(), len),
                proptest::collection::vec(any::<u8>(), len),
            )
        })
    }

    proptest! {
        #[test]
        fn identical_frames_are_fully_similar((g, pixels, _) in frame_pair(), k in 0usize..12) {
            let f = frames(&g, &[&pixels]);
            let sim = patch_similarity(&f, &f, &g, 1e-8).expect("valid frames");
            // Split the buffer the same way to know which patches are black (similarity 0).
            let (h, w) = g.image_size();
            let mut lit_tokens = 0;
            for (j, &s) in sim.iter().enumerate() {
                let (_, r, c) = g.locate(j);
                let p = g.patch();
                let lit = (r * p..(r + 1) * p)
                    .any(|y| pixels[(y * w + c * p) * 3..(y * w + (c + 1) * p) * 3].iter().any(|&v| v > 0));
                lit_tokens += usize::from(lit);
                let want = if lit { 1.0 } else { 0.0 };
                prop_assert!((s - want).abs() < 1e-6, "token {j} of {h}×{w}: {s}");
            }
            let p_static = crate::select_static(&sim, 0.996, k).expect("finite tau");
            prop_assert_eq!(p_static.ordered.len(), k.min(lit_tokens));
        }

        #[test]
        fn similarity_is_symmetric_and_bounded((g, a, b) in frame_pair()) {
            let (fa, fb) = (frames(&g, &[&a]), frames(&g, &[&b]));
            let ab = patch_similarity(&fa, &fb, &g, 1e-8).expect("valid frames");
            let ba = patch_similarity(&fb, &fa, &g, 1e-8).expect("valid frames");
            prop_assert_eq!(&ab, &ba);
            prop_assert_eq!(ab.len(), g.num_tokens());
            prop_assert!(ab.iter().all(|&s| (0.0..=1.0 + 1e-6).contains(&s)));
        }
    }
}
