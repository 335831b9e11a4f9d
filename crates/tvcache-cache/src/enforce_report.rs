/// What [`CacheStore::enforce`](crate::CacheStore::enforce) changed in a plan.
///
/// A token is *forced* when its reuse had to start later than planned because some layer it
/// would skip has no usable cache entry; the reason counted is that of the deepest such layer,
/// the one that decided the delay.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EnforceReport {
    /// Tokens the plan asked to reuse at some layer.
    pub requested: usize,
    /// Forced tokens whose deciding entry was never computed since the last reset.
    pub forced_missing: usize,
    /// Forced tokens whose deciding entry is older than the store's `max_age`.
    pub forced_stale: usize,
    /// Forced tokens left with no reuse at all (computed until they are dropped, or throughout).
    pub cancelled: usize,
}

impl EnforceReport {
    /// All forced tokens, whatever the reason.
    pub fn forced(&self) -> usize {
        self.forced_missing + self.forced_stale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(report: EnforceReport, forced: usize) {
        assert_eq!(report.forced(), forced, "{report:?}");
    }

    #[test]
    fn forced_adds_both_reasons() {
        check(EnforceReport::default(), 0);
        check(
            EnforceReport {
                requested: 9,
                forced_missing: 3,
                forced_stale: 2,
                cancelled: 4,
            },
            5,
        );
    }
}
