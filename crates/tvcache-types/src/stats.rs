//! Order statistics for latency reports and benchmarks, and the bootstrap intervals of the
//! result tables.

/// The `q`-quantile (`q ∈ [0, 1]`) of `samples` by linear interpolation between closest ranks
/// (numpy's default), or `None` for no samples. NaNs sort last.
pub fn quantile(samples: &[f64], q: f64) -> Option<f64> {
    if samples.is_empty() {
        return None;
    }
    let mut sorted = samples.to_vec();
    sorted.sort_by(f64::total_cmp);
    let q = q.clamp(0.0, 1.0);
    let rank = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
    let frac = rank - lo as f64;
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * frac)
}

/// The median of `samples`, or `None` for no samples.
pub fn median(samples: &[f64]) -> Option<f64> {
    quantile(samples, 0.5)
}

/// The arithmetic mean of `samples`, or `None` for no samples.
pub fn mean(samples: &[f64]) -> Option<f64> {
    (!samples.is_empty()).then(|| samples.iter().sum::<f64>() / samples.len() as f64)
}

/// Replicates of every bootstrap interval in the tables: 2 000, our choice (percentile intervals
/// at 95 % want 1 000 or more, Efron & Tibshirani 1993, "An Introduction to the Bootstrap",
/// §13.3; beyond that the few episodes, not the replicates, limit what an interval can say).
pub const BOOTSTRAP_RESAMPLES: usize = 2000;

/// Seed of the bootstrap's generator, fixed so that regenerated tables are byte-identical; our
/// choice (any constant would do).
pub const BOOTSTRAP_SEED: u64 = 0x7456_4361_6368_6531;

/// The percentile bootstrap interval at `level` of the mean over every item of `groups`,
/// resampling within each group (stratified: the groups, e.g. tasks, are fixed; their items,
/// e.g. episodes, vary). Each of `resamples` replicates draws as many items with replacement from
/// every group as it holds and takes the mean of all items drawn; the interval is the
/// `(1 − level)/2` and `(1 + level)/2` [`quantile`]s of the replicate means (Efron & Tibshirani
/// 1993, ch. 13). The generator is splitmix64 from `seed`, so the same input gives the same
/// interval. `None` when no group holds an item.
pub fn bootstrap_interval(
    groups: &[&[f64]],
    level: f64,
    resamples: usize,
    seed: u64,
) -> Option<(f64, f64)> {
    let total: usize = groups.iter().map(|g| g.len()).sum();
    if total == 0 || resamples == 0 {
        return None;
    }
    let mut state = seed;
    let mut next = move || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    };
    let means: Vec<f64> = (0..resamples)
        .map(|_| {
            let mut sum = 0.0;
            for g in groups.iter().filter(|g| !g.is_empty()) {
                for _ in 0..g.len() {
                    // Multiply-shift maps 32 random bits onto 0..len without a division.
                    let i = (((next() >> 32) * g.len() as u64) >> 32) as usize;
                    sum += g[i];
                }
            }
            sum / total as f64
        })
        .collect();
    let tail = (1.0 - level.clamp(0.0, 1.0)) / 2.0;
    Some((quantile(&means, tail)?, quantile(&means, 1.0 - tail)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn by_hand() {
        let s = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(median(&s), Some(2.5));
        assert_eq!(quantile(&s, 0.0), Some(1.0));
        assert_eq!(quantile(&s, 1.0), Some(4.0));
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0, 5.0], 0.95), Some(4.8));
        assert_eq!(mean(&s), Some(2.5));
        assert_eq!(median(&[]), None);
    }

    #[test]
    fn bootstrap_intervals_hold_their_mean_and_shrink_with_the_data() {
        let one = |values: &[f64]| {
            bootstrap_interval(&[values], 0.95, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED).expect("items")
        };
        // Constant data: no spread.
        assert_eq!(one(&[3.0; 5]), (3.0, 3.0));
        // Two values 0 and 100: a replicate mean is 0, 50 or 100 (probabilities 1/4, 1/2, 1/4),
        // so the 2.5 % and 97.5 % quantiles are 0 and 100.
        assert_eq!(one(&[0.0, 100.0]), (0.0, 100.0));
        // Forty of each: the interval narrows around 50 (normal approximation ±1.96·50/√80 ≈ ±11).
        let many: Vec<f64> = (0..80)
            .map(|i| if i % 2 == 0 { 0.0 } else { 100.0 })
            .collect();
        let (lo, hi) = one(&many);
        assert!(
            lo > 35.0 && lo < 45.0 && hi > 55.0 && hi < 65.0,
            "{lo} {hi}"
        );
        // Deterministic, and the seed matters.
        assert_eq!(one(&many), one(&many));
        let spread: Vec<f64> = (0..80).map(|i| f64::from(i) * 1.37).collect();
        let other = bootstrap_interval(&[&spread], 0.95, BOOTSTRAP_RESAMPLES, 1).expect("items");
        assert_ne!(other, one(&spread));
        // Stratified: a group that never varies adds no spread of its own.
        let (lo, hi) = bootstrap_interval(&[&[10.0; 4], &[10.0; 4]], 0.95, 100, 7).expect("items");
        assert_eq!((lo, hi), (10.0, 10.0));
        assert_eq!(bootstrap_interval(&[&[], &[]], 0.95, 100, 7), None);
    }
}
