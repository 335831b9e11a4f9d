use crate::LayersError;

/// `Ē^(l) = (E^(l) − min_k E^(k)) / (max_k E^(k) − min_k E^(k))`: min-max normalisation of the
/// layer entropies across all layers (paper §III-D).
///
/// When every layer has the same entropy (`max = min`, one layer included) there is nothing to
/// tell the layers apart and every `Ē` is 0, so every layer is equally, fully stable (`R = 1`).
/// This is also what VLA-Cache's `(e − min)/(max − min + 1e-10)` gives.
pub fn normalised_entropies(entropies: &[f32]) -> Result<Vec<f32>, LayersError> {
    if entropies.is_empty() {
        return Err(LayersError::NoLayers);
    }
    if let Some((layer, &value)) = entropies.iter().enumerate().find(|(_, e)| !e.is_finite()) {
        return Err(LayersError::Entropy { layer, value });
    }
    // In f64 so that the range of any finite f32 inputs is finite too.
    let min = f64::from(entropies.iter().copied().fold(f32::INFINITY, f32::min));
    let max = f64::from(entropies.iter().copied().fold(f32::NEG_INFINITY, f32::max));
    let range = max - min;
    if range <= 0.0 {
        return Ok(vec![0.0; entropies.len()]);
    }
    Ok(entropies
        .iter()
        .map(|&e| ((f64::from(e) - min) / range) as f32)
        .collect())
}

/// `R^(l) = 1 − Ē^(l)`: the layer stability score; low entropy (concentrated text→vision
/// attention) means a stable reuse location (paper §III-D). Each score lies in `[0, 1]`.
///
/// VLA-Cache's per-layer reuse proportion is the same quantity before its damping.
pub fn stability_scores(entropies: &[f32]) -> Result<Vec<f32>, LayersError> {
    let mut scores = normalised_entropies(entropies)?;
    scores.iter_mut().for_each(|e| *e = 1.0 - *e);
    Ok(scores)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(entropies: &[f32], normalised: &[f32], scores: &[f32]) {
        let close = |a: &[f32], b: &[f32]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
        };
        let n = normalised_entropies(entropies).expect("valid");
        assert!(
            close(&n, normalised),
            "Ē({entropies:?}) = {n:?}, expected {normalised:?}"
        );
        let r = stability_scores(entropies).expect("valid");
        assert!(
            close(&r, scores),
            "R({entropies:?}) = {r:?}, expected {scores:?}"
        );
    }

    #[test]
    fn min_max_by_hand() {
        // min 2, max 4, range 2: Ē = [0, 1, ½].
        check(&[2.0, 4.0, 3.0], &[0.0, 1.0, 0.5], &[1.0, 0.0, 0.5]);
        // min 0.5, max 3, range 2.5: (1 − 0.5)/2.5 = 0.2, (2 − 0.5)/2.5 = 0.6.
        check(
            &[3.0, 1.0, 2.0, 0.5],
            &[1.0, 0.2, 0.6, 0.0],
            &[0.0, 0.8, 0.4, 1.0],
        );
        // Equal entropies: no layer is distinguishable, all fully stable.
        check(&[1.5, 1.5, 1.5], &[0.0, 0.0, 0.0], &[1.0, 1.0, 1.0]);
        check(&[0.7], &[0.0], &[1.0]);
        // A range beyond f32::MAX stays finite: −3e38 → 0, 0 → ½, 3e38 → 1.
        check(&[-3e38, 0.0, 3e38], &[0.0, 0.5, 1.0], &[1.0, 0.5, 0.0]);
    }

    #[test]
    fn bad_entropies_are_typed_errors() {
        assert_eq!(stability_scores(&[]), Err(LayersError::NoLayers));
        assert!(matches!(
            stability_scores(&[1.0, f32::NAN]),
            Err(LayersError::Entropy { layer: 1, value }) if value.is_nan()
        ));
        assert_eq!(
            normalised_entropies(&[f32::NEG_INFINITY, 1.0]),
            Err(LayersError::Entropy {
                layer: 0,
                value: f32::NEG_INFINITY
            })
        );
    }

    proptest::proptest! {
        #[test]
        fn scores_span_zero_to_one(entropies in proptest::collection::vec(0.0f32..7.0, 1..40)) {
            let r = stability_scores(&entropies).expect("valid");
            proptest::prop_assert!(r.iter().all(|&x| (0.0..=1.0).contains(&x)));
            // The lowest-entropy layer is the most stable; the highest the least, unless all tie.
            let lowest = entropies.iter().copied().fold(f32::INFINITY, f32::min);
            let highest = entropies.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            for (e, s) in entropies.iter().zip(&r) {
                if *e == lowest {
                    proptest::prop_assert_eq!(*s, 1.0);
                } else if *e == highest {
                    proptest::prop_assert_eq!(*s, 0.0);
                }
            }
        }
    }
}
