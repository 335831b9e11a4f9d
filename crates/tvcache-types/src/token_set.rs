use crate::TypesError;

/// A set of visual-token indices, kept sorted and unique, over a universe of `L_v` tokens.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct TokenSet {
    universe: usize,
    indices: Vec<usize>,
}

impl TokenSet {
    /// The empty set over `universe` tokens.
    pub fn empty(universe: usize) -> Self {
        TokenSet {
            universe,
            indices: Vec::new(),
        }
    }

    /// Every token of the universe.
    pub fn full(universe: usize) -> Self {
        TokenSet {
            universe,
            indices: (0..universe).collect(),
        }
    }

    /// Builds a set from indices in any order; duplicates collapse, out-of-range is an error.
    pub fn from_indices(
        universe: usize,
        indices: impl IntoIterator<Item = usize>,
    ) -> Result<Self, TypesError> {
        let mut indices: Vec<usize> = indices.into_iter().collect();
        if let Some(&index) = indices.iter().find(|&&i| i >= universe) {
            return Err(TypesError::TokenIndex { index, universe });
        }
        indices.sort_unstable();
        indices.dedup();
        Ok(TokenSet { universe, indices })
    }

    /// Number of tokens `L_v` the set is drawn from.
    pub fn universe(&self) -> usize {
        self.universe
    }

    /// Number of members.
    pub fn len(&self) -> usize {
        self.indices.len()
    }

    /// Whether the set has no member.
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    /// Whether `index` is a member.
    pub fn contains(&self, index: usize) -> bool {
        self.indices.binary_search(&index).is_ok()
    }

    /// Members in ascending order.
    pub fn as_slice(&self) -> &[usize] {
        &self.indices
    }

    /// Members in ascending order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = usize> + '_ {
        self.indices.iter().copied()
    }

    /// `self \ other`.
    pub fn difference(&self, other: &TokenSet) -> Result<TokenSet, TypesError> {
        self.same_universe(other)?;
        let indices = self
            .indices
            .iter()
            .copied()
            .filter(|&i| !other.contains(i))
            .collect();
        Ok(TokenSet {
            universe: self.universe,
            indices,
        })
    }

    /// `self ∩ other`.
    pub fn intersection(&self, other: &TokenSet) -> Result<TokenSet, TypesError> {
        self.same_universe(other)?;
        let indices = self
            .indices
            .iter()
            .copied()
            .filter(|&i| other.contains(i))
            .collect();
        Ok(TokenSet {
            universe: self.universe,
            indices,
        })
    }

    /// The universe minus this set.
    pub fn complement(&self) -> TokenSet {
        let indices = (0..self.universe).filter(|&i| !self.contains(i)).collect();
        TokenSet {
            universe: self.universe,
            indices,
        }
    }

    fn same_universe(&self, other: &TokenSet) -> Result<(), TypesError> {
        if self.universe == other.universe {
            Ok(())
        } else {
            Err(TypesError::Universe {
                left: self.universe,
                right: other.universe,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(universe: usize, items: &[usize]) -> TokenSet {
        TokenSet::from_indices(universe, items.iter().copied()).expect("in range")
    }

    #[test]
    fn sorted_and_deduplicated() {
        assert_eq!(set(8, &[5, 1, 5, 3]).as_slice(), &[1, 3, 5]);
    }

    #[test]
    fn set_algebra() {
        let a = set(8, &[1, 2, 3, 6]);
        let b = set(8, &[2, 6, 7]);
        assert_eq!(a.difference(&b).unwrap().as_slice(), &[1, 3]);
        assert_eq!(a.intersection(&b).unwrap().as_slice(), &[2, 6]);
        assert_eq!(b.complement().as_slice(), &[0, 1, 3, 4, 5]);
    }

    #[test]
    fn errors_are_typed() {
        assert_eq!(
            TokenSet::from_indices(4, [4]),
            Err(TypesError::TokenIndex {
                index: 4,
                universe: 4
            })
        );
        assert_eq!(
            set(4, &[1]).difference(&set(5, &[1])),
            Err(TypesError::Universe { left: 4, right: 5 })
        );
    }
}
