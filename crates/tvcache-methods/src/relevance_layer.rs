use crate::MethodsError;

/// VLA-Cache's relevance layer, 0-based: its `token_attention_merge` reads layer 15 of the
/// previous step's attention.
pub const VLA_CACHE_RELEVANCE_LAYER: usize = 15;

/// The depth [`VLA_CACHE_RELEVANCE_LAYER`] was set for (Llama-2 7B, 32 layers).
pub const VLA_CACHE_RELEVANCE_DEPTH: usize = 32;

/// Which layer's text→vision attention ranks the visual tokens by task relevance.
///
/// The paper writes `C_l` for "the" layer without naming it (§III-C); both TVCache and VLA-Cache
/// read the same layer here, so the comparison isolates the head filtering.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RelevanceLayer {
    /// `layer` given for a model of `reference_depth` layers, moved to the same relative depth
    /// (see [`RelevanceLayer::resolve`]).
    Scaled {
        /// The layer at the reference depth.
        layer: usize,
        /// The depth it was given for.
        reference_depth: usize,
    },
    /// This layer, whatever the depth.
    Fixed(usize),
}

impl Default for RelevanceLayer {
    /// Layer 15 of 32, scaled: VLA-Cache's code reads layer 15 of OpenVLA's 32.
    fn default() -> Self {
        RelevanceLayer::Scaled {
            layer: VLA_CACHE_RELEVANCE_LAYER,
            reference_depth: VLA_CACHE_RELEVANCE_DEPTH,
        }
    }
}

impl RelevanceLayer {
    /// `l_rel = ⌊layer · N_L / reference_depth⌋` for [`RelevanceLayer::Scaled`] (15 of 32 at
    /// `N_L = 32`, 7 at 16, 3 at 8), or the fixed layer, checked against `N_L = layers`.
    ///
    /// The floor keeps a layer of the reference depth inside the model at every depth
    /// (`layer < reference_depth` gives `l_rel < N_L`) and reproduces VLA-Cache's layer at 32.
    pub fn resolve(self, layers: usize) -> Result<usize, MethodsError> {
        if layers == 0 {
            return Err(MethodsError::ZeroLayers);
        }
        match self {
            RelevanceLayer::Scaled {
                layer,
                reference_depth,
            } => {
                if layer >= reference_depth {
                    return Err(MethodsError::RelevanceRule {
                        layer,
                        reference_depth,
                    });
                }
                // Exact in integers; u128 cannot overflow for any usize operands.
                let scaled = layer as u128 * layers as u128 / reference_depth as u128;
                Ok(usize::try_from(scaled)
                    .unwrap_or(usize::MAX)
                    .min(layers - 1))
            }
            RelevanceLayer::Fixed(layer) if layer < layers => Ok(layer),
            RelevanceLayer::Fixed(layer) => Err(MethodsError::RelevanceLayer { layer, layers }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn check(rule: RelevanceLayer, layers: usize, expected: Result<usize, MethodsError>) {
        assert_eq!(
            rule.resolve(layers),
            expected,
            "{rule:?} at {layers} layers"
        );
    }

    #[test]
    fn scaled_by_hand() {
        let default = RelevanceLayer::default();
        // ⌊15·32/32⌋ = 15, ⌊15·16/32⌋ = 7, ⌊15·8/32⌋ = ⌊3.75⌋ = 3, ⌊15·24/32⌋ = ⌊11.25⌋ = 11,
        // ⌊15·40/32⌋ = ⌊18.75⌋ = 18, ⌊15·1/32⌋ = 0.
        for (layers, expected) in [(32, 15), (16, 7), (8, 3), (24, 11), (40, 18), (1, 0)] {
            check(default, layers, Ok(expected));
        }
        check(RelevanceLayer::Fixed(5), 8, Ok(5));
    }

    #[test]
    fn out_of_range_is_typed() {
        check(RelevanceLayer::default(), 0, Err(MethodsError::ZeroLayers));
        check(
            RelevanceLayer::Fixed(8),
            8,
            Err(MethodsError::RelevanceLayer {
                layer: 8,
                layers: 8,
            }),
        );
        let bad = RelevanceLayer::Scaled {
            layer: 4,
            reference_depth: 4,
        };
        check(
            bad,
            32,
            Err(MethodsError::RelevanceRule {
                layer: 4,
                reference_depth: 4,
            }),
        );
        let zero = RelevanceLayer::Scaled {
            layer: 0,
            reference_depth: 0,
        };
        assert!(zero.resolve(8).is_err(), "zero reference depth");
    }

    proptest! {
        #[test]
        fn scaled_layer_is_always_inside(layer in 0usize..64, extra in 1usize..64, layers in 1usize..200) {
            let rule = RelevanceLayer::Scaled { layer, reference_depth: layer + extra };
            let l = rule.resolve(layers).expect("valid rule");
            prop_assert!(l < layers);
        }
    }
}
