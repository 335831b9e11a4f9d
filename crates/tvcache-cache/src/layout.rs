use crate::CacheError;

/// The shape of the visual-token cache: one key and one value vector per (layer, kv head,
/// visual token), plus one step stamp per (layer, visual token) of bookkeeping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CacheLayout {
    /// Transformer layers `N_L`.
    pub layers: usize,
    /// Key/value heads per layer (fewer than query heads under grouped-query attention).
    pub kv_heads: usize,
    /// Dimension of one head.
    pub head_dim: usize,
    /// Visual tokens `L_v` cached per layer.
    pub visual_tokens: usize,
    /// Bytes of one stored value (2 for bf16/f16, 4 for f32).
    pub bytes_per_value: usize,
}

/// Bytes of one bookkeeping entry: the step at which a (layer, token) was last computed.
pub(crate) const STAMP_BYTES: usize = std::mem::size_of::<u64>();

impl CacheLayout {
    /// Checks that every field is positive and that the total size fits in `usize`.
    pub fn validate(&self) -> Result<(), CacheError> {
        let fields = [
            ("layers", self.layers),
            ("kv_heads", self.kv_heads),
            ("head_dim", self.head_dim),
            ("visual_tokens", self.visual_tokens),
            ("bytes_per_value", self.bytes_per_value),
        ];
        if let Some(&(field, _)) = fields.iter().find(|(_, v)| *v == 0) {
            return Err(CacheError::ZeroField { field });
        }
        let kv = [
            self.layers,
            self.kv_heads,
            self.head_dim,
            self.visual_tokens,
            self.bytes_per_value,
        ]
        .iter()
        .try_fold(2usize, |acc, &v| acc.checked_mul(v));
        let book = self
            .layers
            .checked_mul(self.visual_tokens)
            .and_then(|n| n.checked_mul(STAMP_BYTES));
        match (kv, book) {
            (Some(kv), Some(book)) if kv.checked_add(book).is_some() => Ok(()),
            _ => Err(CacheError::Overflow {
                layers: self.layers,
                kv_heads: self.kv_heads,
                head_dim: self.head_dim,
                visual_tokens: self.visual_tokens,
                bytes_per_value: self.bytes_per_value,
            }),
        }
    }

    /// `2 · N_L · H_kv · d_head · L_v · b`: the bytes of the cached keys and values (saturating;
    /// exact for any layout that passed [`CacheLayout::validate`]).
    pub fn kv_bytes(&self) -> usize {
        [
            self.layers,
            self.kv_heads,
            self.head_dim,
            self.visual_tokens,
            self.bytes_per_value,
        ]
        .iter()
        .fold(2usize, |acc, &v| acc.saturating_mul(v))
    }

    /// `N_L · L_v · 8`: the bytes of the step stamps, allocated once and never grown.
    pub fn bookkeeping_bytes(&self) -> usize {
        self.layers
            .saturating_mul(self.visual_tokens)
            .saturating_mul(STAMP_BYTES)
    }

    /// Keys, values and bookkeeping together.
    pub fn total_bytes(&self) -> usize {
        self.kv_bytes().saturating_add(self.bookkeeping_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout(
        layers: usize,
        kv_heads: usize,
        head_dim: usize,
        visual_tokens: usize,
        bytes: usize,
    ) -> CacheLayout {
        CacheLayout {
            layers,
            kv_heads,
            head_dim,
            visual_tokens,
            bytes_per_value: bytes,
        }
    }

    fn check(l: CacheLayout, kv: usize, book: usize) {
        assert_eq!(l.validate(), Ok(()));
        assert_eq!(
            (l.kv_bytes(), l.bookkeeping_bytes(), l.total_bytes()),
            (kv, book, kv + book),
            "{l:?}"
        );
    }

    #[test]
    fn memory_by_hand() {
        // 12 layers × 4 kv heads × 32 dims × 256 tokens × 4 B × 2 (K and V) = 3 145 728 B;
        // bookkeeping 12 × 256 × 8 B = 24 576 B.
        check(layout(12, 4, 32, 256, 4), 3_145_728, 24_576);
        // Llama-2 7B (OpenVLA): 32 layers × 32 heads × 128 dims × 512 tokens × 2 B (bf16) × 2
        // = 268 435 456 B (256 MiB); bookkeeping 32 × 512 × 8 = 131 072 B.
        check(layout(32, 32, 128, 512, 2), 268_435_456, 131_072);
        check(layout(1, 1, 1, 1, 1), 2, 8);
    }

    #[test]
    fn bad_layouts_are_typed_errors() {
        assert_eq!(
            layout(0, 4, 32, 256, 4).validate(),
            Err(CacheError::ZeroField { field: "layers" })
        );
        assert_eq!(
            layout(12, 4, 32, 256, 0).validate(),
            Err(CacheError::ZeroField {
                field: "bytes_per_value"
            })
        );
        let huge = layout(usize::MAX / 2, 2, 1, 1, 1);
        assert!(matches!(huge.validate(), Err(CacheError::Overflow { .. })));
        assert_eq!(huge.kv_bytes(), usize::MAX, "saturates instead of wrapping");
    }
}
