use crate::LayersError;

/// Checks a reuse-priority order `P_reuse` (most reusable first): every entry is a visual token
/// and none repeats, so "the first `k` tokens" is well defined.
pub(crate) fn check_priority(p_reuse: &[usize], visual_tokens: usize) -> Result<(), LayersError> {
    let mut seen = vec![false; visual_tokens];
    for (position, &token) in p_reuse.iter().enumerate() {
        let slot = seen.get_mut(token).ok_or(LayersError::TokenIndex {
            position,
            token,
            visual_tokens,
        })?;
        if *slot {
            return Err(LayersError::DuplicateToken { position, token });
        }
        *slot = true;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(p_reuse: &[usize], visual_tokens: usize, expected: Result<(), LayersError>) {
        assert_eq!(
            check_priority(p_reuse, visual_tokens),
            expected,
            "{p_reuse:?} over {visual_tokens}"
        );
    }

    #[test]
    fn priorities() {
        check(&[], 0, Ok(()));
        check(&[3, 0, 2], 4, Ok(()));
        check(
            &[3, 4],
            4,
            Err(LayersError::TokenIndex {
                position: 1,
                token: 4,
                visual_tokens: 4,
            }),
        );
        check(
            &[1, 2, 1],
            4,
            Err(LayersError::DuplicateToken {
                position: 2,
                token: 1,
            }),
        );
    }
}
