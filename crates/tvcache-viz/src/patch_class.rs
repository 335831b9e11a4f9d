/// Why a visual patch was or was not computed at one control step; one colour each in overlays.
///
/// The colours are Okabe and Ito's palette for colour-blind viewers, chosen so that the three
/// classes that matter most in TVCache (reused, task-relevant, changed) differ in lightness as
/// well as hue: dark blue, mid vermillion, light yellow. They stay apart under protanopia,
/// deuteranopia and tritanopia and even in greyscale.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PatchClass {
    /// Static patch whose keys/values are reused from the cache (`P_reuse`, paper §III-C).
    Reused,
    /// Static patch recomputed anyway because the selected heads find it task-relevant
    /// (`P_static ∩ P_task`, paper §III-C).
    TaskRelevant,
    /// Recomputed because it changed since the previous step (not in `P_static`, paper §III-B).
    Changed,
    /// Pruned away altogether (the token-pruning baselines).
    Dropped,
    /// Computed for no special reason: full-token inference, or the first step of an episode.
    Computed,
}

impl PatchClass {
    /// Every class, in legend order.
    pub const ALL: [PatchClass; 5] = [
        PatchClass::Reused,
        PatchClass::TaskRelevant,
        PatchClass::Changed,
        PatchClass::Dropped,
        PatchClass::Computed,
    ];

    /// The class's colour: its tint in overlays and its legend swatch.
    ///
    /// Okabe–Ito blue `#0072B2`, vermillion `#D55E00`, yellow `#F0E442` and black; `Computed` is
    /// white, the swatch of "no tint" (see [`PatchClass::tint`]).
    pub fn color(self) -> [u8; 3] {
        match self {
            PatchClass::Reused => [0x00, 0x72, 0xB2],
            PatchClass::TaskRelevant => [0xD5, 0x5E, 0x00],
            PatchClass::Changed => [0xF0, 0xE4, 0x42],
            PatchClass::Dropped => [0x00, 0x00, 0x00],
            PatchClass::Computed => [0xFF, 0xFF, 0xFF],
        }
    }

    /// The colour blended over the patch in overlays, or `None` for `Computed`, which keeps the
    /// frame's own colours so that an all-computed step (vanilla inference) shows the plain frame.
    pub fn tint(self) -> Option<[u8; 3]> {
        match self {
            PatchClass::Computed => None,
            other => Some(other.color()),
        }
    }

    /// The legend's word for the class.
    pub fn label(self) -> &'static str {
        match self {
            PatchClass::Reused => "reused",
            PatchClass::TaskRelevant => "task-relevant",
            PatchClass::Changed => "changed",
            PatchClass::Dropped => "dropped",
            PatchClass::Computed => "computed",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colours_and_labels_are_distinct() {
        for (i, a) in PatchClass::ALL.iter().enumerate() {
            for b in &PatchClass::ALL[i + 1..] {
                assert_ne!(a.color(), b.color(), "{a:?} vs {b:?}");
                assert_ne!(a.label(), b.label(), "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn only_computed_is_untinted() {
        let untinted: Vec<_> = PatchClass::ALL
            .into_iter()
            .filter(|c| c.tint().is_none())
            .collect();
        assert_eq!(untinted, vec![PatchClass::Computed]);
    }
}
