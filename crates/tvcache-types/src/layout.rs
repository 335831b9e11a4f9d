use std::ops::Range;

/// Where each kind of token sits in one sequence, in OpenVLA's order:
/// `[BOS] [visual …] [text …] [proprio …] [action queries …]`.
///
/// Text rows come after the visual columns, so under the causal mask every text token attends to
/// every visual token: that is what makes the text→vision block `C_l` of §III-C complete.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TokenLayout {
    /// Leading BOS tokens (0 or 1 in practice).
    pub bos: usize,
    /// Visual tokens `L_v`, all cameras concatenated.
    pub visual: usize,
    /// Text (prompt) tokens `L_t`.
    pub text: usize,
    /// Proprioception tokens.
    pub proprio: usize,
    /// Action-query tokens `L_a`.
    pub action: usize,
}

impl TokenLayout {
    /// Total sequence length `L`.
    pub fn len(&self) -> usize {
        self.bos + self.visual + self.text + self.proprio + self.action
    }

    /// Whether the sequence is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Positions of the BOS tokens.
    pub fn bos_range(&self) -> Range<usize> {
        0..self.bos
    }

    /// Positions of the visual tokens.
    pub fn visual_range(&self) -> Range<usize> {
        let start = self.bos;
        start..start + self.visual
    }

    /// Positions of the text tokens.
    pub fn text_range(&self) -> Range<usize> {
        let start = self.bos + self.visual;
        start..start + self.text
    }

    /// Positions of the proprioception tokens.
    pub fn proprio_range(&self) -> Range<usize> {
        let start = self.bos + self.visual + self.text;
        start..start + self.proprio
    }

    /// Positions of the action-query tokens.
    pub fn action_range(&self) -> Range<usize> {
        let start = self.bos + self.visual + self.text + self.proprio;
        start..start + self.action
    }

    /// Sequence position of visual token `j`.
    pub fn visual_position(&self, j: usize) -> usize {
        self.bos + j
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_tile_the_sequence() {
        let l = TokenLayout {
            bos: 1,
            visual: 4,
            text: 3,
            proprio: 1,
            action: 2,
        };
        assert_eq!(l.len(), 11);
        assert_eq!(l.bos_range(), 0..1);
        assert_eq!(l.visual_range(), 1..5);
        assert_eq!(l.text_range(), 5..8);
        assert_eq!(l.proprio_range(), 8..9);
        assert_eq!(l.action_range(), 9..11);
        assert_eq!(l.visual_position(3), 4);
    }
}
