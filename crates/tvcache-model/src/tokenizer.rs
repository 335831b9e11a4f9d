//! The tokenizer saved next to the weights as `tokenizer.json`, of one of two kinds.
//!
//! A VLA prompt is a fixed template around a short instruction, so a small vocabulary gives
//! sequences of LLaMA-like length without shipping a 32 000-piece model. Both kinds split the
//! text into lower-cased words and single punctuation marks ([`split_words`]):
//! - `"words"`: one id per word of the training instructions, `<unk>` for any other word;
//! - `"bpe"`: byte-pair-encoding pieces (Sennrich et al., 2016) learned from the training
//!   instructions' words, so a word never seen in training still maps to pieces of it (its
//!   characters at worst) rather than to `<unk>`; only a character never seen is `<unk>`.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::ModelError;

/// OpenVLA's prompt; `{instruction}` is replaced by the task instruction (OpenVLA `PurePromptBuilder`).
pub const PROMPT_TEMPLATE: &str = "In: What action should the robot take to {instruction}?\nOut:";

/// Marks a word's last piece in a `"bpe"` vocabulary, so a piece that ends a word (`"er</w>"`)
/// is told from the same letters inside one (`"er"`), as in Sennrich et al.
pub const END_OF_WORD: &str = "</w>";

/// A vocabulary; id 0 is `<unk>`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Tokenizer {
    /// `"words"` or `"bpe"`: the kind of this file.
    pub kind: String,
    /// Words (`"words"`) or pieces (`"bpe"`) by id.
    pub vocab: Vec<String>,
    /// `"bpe"` only: the learned merges in the order they were learned, each the two pieces
    /// whose concatenation is a piece of `vocab`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub merges: Vec<[String; 2]>,
}

/// Splits text into lower-case words and single punctuation marks.
pub fn split_words(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut word = String::new();
    for ch in text.chars() {
        if ch.is_alphanumeric() {
            word.extend(ch.to_lowercase());
        } else {
            if !word.is_empty() {
                out.push(std::mem::take(&mut word));
            }
            if !ch.is_whitespace() {
                out.push(ch.to_string());
            }
        }
    }
    if !word.is_empty() {
        out.push(word);
    }
    out
}

/// The prompt for `instruction`.
pub fn prompt(instruction: &str) -> String {
    PROMPT_TEMPLATE.replace("{instruction}", instruction.trim())
}

impl Tokenizer {
    /// A vocabulary holding every word of the prompt template and of `instructions`, in first-seen order.
    pub fn from_instructions<'a>(instructions: impl IntoIterator<Item = &'a str>) -> Self {
        let mut vocab = vec!["<unk>".to_owned()];
        let mut add = |text: &str| {
            for w in split_words(text) {
                if !vocab.contains(&w) {
                    vocab.push(w);
                }
            }
        };
        add(PROMPT_TEMPLATE);
        for i in instructions {
            add(i);
        }
        Tokenizer {
            kind: "words".to_owned(),
            vocab,
            merges: Vec::new(),
        }
    }

    /// A `"bpe"` vocabulary of `vocab_size` ids at most (or of `<unk>` and the characters, when
    /// those are more) learned from the words of the prompt template (without `{instruction}`)
    /// and of `instructions`, each occurrence counted: every character seen, then merges of the
    /// most frequent adjacent pair of pieces, one at a time, until the size is reached or every
    /// word is one piece. Ties go to the pair that sorts first, so the result depends on the
    /// instructions alone.
    pub fn bpe_from_instructions<'a>(
        instructions: impl IntoIterator<Item = &'a str>,
        vocab_size: usize,
    ) -> Self {
        // Each distinct word as its pieces, with its count, in first-seen order.
        let mut words: Vec<(Vec<String>, usize)> = Vec::new();
        let mut index: HashMap<String, usize> = HashMap::new();
        let mut add = |text: &str| {
            for w in split_words(text) {
                match index.get(&w) {
                    Some(&i) => words[i].1 += 1,
                    None => {
                        index.insert(w.clone(), words.len());
                        words.push((characters(&w), 1));
                    }
                }
            }
        };
        // The template's words without its placeholder's name.
        add(&prompt(""));
        for i in instructions {
            add(i);
        }
        let mut base: Vec<String> = words.iter().flat_map(|(p, _)| p.iter().cloned()).collect();
        base.sort();
        base.dedup();
        let mut vocab = vec!["<unk>".to_owned()];
        vocab.extend(base);
        let mut merges = Vec::new();
        while vocab.len() < vocab_size {
            let mut counts: HashMap<(&str, &str), usize> = HashMap::new();
            for (pieces, n) in &words {
                for pair in pieces.windows(2) {
                    *counts.entry((&pair[0], &pair[1])).or_default() += n;
                }
            }
            let best = counts
                .into_iter()
                .max_by(|(a, n), (b, m)| n.cmp(m).then_with(|| b.cmp(a)));
            let Some(((a, b), _)) = best else { break };
            let pair = [a.to_owned(), b.to_owned()];
            for (pieces, _) in &mut words {
                merge_pair(pieces, &pair);
            }
            vocab.push(pair.concat());
            merges.push(pair);
        }
        Tokenizer {
            kind: "bpe".to_owned(),
            vocab,
            merges,
        }
    }

    /// Number of ids.
    pub fn len(&self) -> usize {
        self.vocab.len()
    }

    /// Whether the vocabulary is empty (never, for a valid file).
    pub fn is_empty(&self) -> bool {
        self.vocab.is_empty()
    }

    /// Ids of the full prompt for `instruction`.
    pub fn encode_instruction(&self, instruction: &str) -> Vec<usize> {
        let words = split_words(&prompt(instruction));
        if self.kind != "bpe" {
            return words
                .iter()
                .map(|w| self.vocab.iter().position(|v| v == w).unwrap_or(0))
                .collect();
        }
        let ids: HashMap<&str, usize> = self
            .vocab
            .iter()
            .enumerate()
            .map(|(i, v)| (v.as_str(), i))
            .collect();
        let ranks: HashMap<(&str, &str), usize> = self
            .merges
            .iter()
            .enumerate()
            .map(|(r, [a, b])| ((a.as_str(), b.as_str()), r))
            .collect();
        let mut out = Vec::new();
        for w in &words {
            let mut pieces = characters(w);
            // The learned merges, earliest first, as training applied them.
            loop {
                let best = pieces
                    .windows(2)
                    .filter_map(|p| ranks.get(&(p[0].as_str(), p[1].as_str())))
                    .min();
                let Some(&rank) = best else { break };
                merge_pair(&mut pieces, &self.merges[rank]);
            }
            out.extend(
                pieces
                    .iter()
                    .map(|p| ids.get(p.as_str()).copied().unwrap_or(0)),
            );
        }
        out
    }

    /// Reads `tokenizer.json`.
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io {
            path: path.to_owned(),
            source,
        })?;
        let t: Tokenizer = serde_json::from_str(&text).map_err(|source| ModelError::Json {
            path: path.to_owned(),
            source,
        })?;
        let file = || path.display().to_string();
        if !matches!(t.kind.as_str(), "words" | "bpe")
            || t.vocab.first().map(String::as_str) != Some("<unk>")
        {
            return Err(ModelError::Config {
                file: file(),
                field: "kind",
                value: format!("{:?}", t.kind),
                reason: "expected a \"words\" or \"bpe\" tokenizer whose first entry is <unk>",
            });
        }
        if t.kind == "words" && !t.merges.is_empty() {
            return Err(ModelError::Config {
                file: file(),
                field: "merges",
                value: format!("{} merges", t.merges.len()),
                reason: "a \"words\" tokenizer has no merges",
            });
        }
        for [a, b] in &t.merges {
            let piece = format!("{a}{b}");
            if ![a, b, &piece].iter().all(|p| t.vocab.contains(p)) {
                return Err(ModelError::Config {
                    file: file(),
                    field: "merges",
                    value: format!("{a:?} + {b:?}"),
                    reason: "both pieces and their concatenation must be in vocab",
                });
            }
        }
        Ok(t)
    }
}

/// A word as its characters, the last one marked as ending it ([`END_OF_WORD`]).
fn characters(word: &str) -> Vec<String> {
    let mut pieces: Vec<String> = word.chars().map(String::from).collect();
    if let Some(last) = pieces.last_mut() {
        last.push_str(END_OF_WORD);
    }
    pieces
}

/// Every non-overlapping occurrence of `pair` in `pieces`, left to right, as one piece.
fn merge_pair(pieces: &mut Vec<String>, pair: &[String; 2]) {
    let mut i = 0;
    while i + 1 < pieces.len() {
        if pieces[i] == pair[0] && pieces[i + 1] == pair[1] {
            let right = pieces.remove(i + 1);
            pieces[i].push_str(&right);
        }
        i += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_words_and_punctuation() {
        assert_eq!(
            split_words("Pick up the Red-block?\nOut:"),
            ["pick", "up", "the", "red", "-", "block", "?", "out", ":"]
        );
    }

    #[test]
    fn encodes_with_unknowns() {
        let t = Tokenizer::from_instructions(["open the drawer"]);
        let ids = t.encode_instruction("open the window");
        let words = split_words(&prompt("open the window"));
        assert_eq!(ids.len(), words.len());
        let window = words.iter().position(|w| w == "window").unwrap();
        assert_eq!(ids[window], 0);
        assert!(
            ids.iter()
                .enumerate()
                .all(|(i, &id)| i == window || id != 0)
        );
    }

    const TRAINING: [&str; 3] = ["open the drawer", "close the drawer", "press the button"];

    /// The pieces of `instruction`'s prompt as text.
    fn pieces(t: &Tokenizer, instruction: &str) -> Vec<String> {
        let ids = t.encode_instruction(instruction);
        ids.iter().map(|&i| t.vocab[i].clone()).collect()
    }

    /// Merges by hand on a two-word corpus: "aab aab ab" has the pairs (a, a) ×2, (a, b</w>)
    /// ×3, so `a + b</w>` is learned first, then `a + ab</w>` (×2, ahead of the template's
    /// pairs that occur twice, which sort after it).
    #[test]
    fn bpe_merges_by_hand() {
        let mut words = characters("aab");
        assert_eq!(words, ["a", "a", "b</w>"]);
        merge_pair(&mut words, &["a".into(), "b</w>".into()]);
        assert_eq!(words, ["a", "ab</w>"]);
        let t = Tokenizer::bpe_from_instructions(["aab aab ab"], 1000);
        let learned: Vec<[String; 2]> = t
            .merges
            .iter()
            .filter(|[a, b]| !format!("{a}{b}").chars().any(|c| !"ab</w>".contains(c)))
            .cloned()
            .collect();
        assert_eq!(
            learned[..2],
            [
                ["a".to_string(), "b</w>".to_string()],
                ["a".to_string(), "ab</w>".to_string()]
            ]
        );
    }

    /// Every training word is one piece; an unseen word splits into seen pieces, none unknown;
    /// the size cap holds; training twice gives the same tokenizer.
    #[test]
    fn bpe_covers_unseen_words_with_pieces() {
        let t = Tokenizer::bpe_from_instructions(TRAINING, 1000);
        assert_eq!(t, Tokenizer::bpe_from_instructions(TRAINING, 1000));
        for instruction in TRAINING {
            let words = split_words(&prompt(instruction));
            assert_eq!(pieces(&t, instruction).len(), words.len(), "{instruction}");
        }
        let unseen = pieces(&t, "open the drawers");
        let ids = t.encode_instruction("open the drawers");
        assert!(ids.iter().all(|&i| i != 0), "{unseen:?}");
        // "drawers" is not "drawer</w>" (the piece ending a word) but learned pieces of it, fewer
        // than its seven characters.
        let others = split_words(&prompt("open the drawers")).len() - 1;
        assert!(unseen.len() - others < 7, "{unseen:?}");
        let base = Tokenizer::bpe_from_instructions(TRAINING, 0).vocab.len();
        let small = Tokenizer::bpe_from_instructions(TRAINING, base + 5);
        assert_eq!((small.vocab.len(), small.merges.len()), (base + 5, 5));
        assert!(
            t.encode_instruction("open the jazz").contains(&0),
            "j and z never seen"
        );
    }

    /// A saved tokenizer loads back; a merge whose pieces are not in the vocabulary is refused,
    /// naming the file and the merge.
    #[test]
    fn bpe_round_trips_and_bad_merges_are_refused() {
        let dir = std::env::temp_dir().join(format!("tvcache-bpe-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tokenizer.json");
        let t = Tokenizer::bpe_from_instructions(TRAINING, 200);
        std::fs::write(&path, serde_json::to_string(&t).unwrap()).unwrap();
        assert_eq!(Tokenizer::load(&path).unwrap(), t);
        let mut bad = t.clone();
        bad.merges.push(["zz".into(), "q".into()]);
        std::fs::write(&path, serde_json::to_string(&bad).unwrap()).unwrap();
        let err = Tokenizer::load(&path).unwrap_err().to_string();
        assert!(
            err.contains("tokenizer.json") && err.contains("merges") && err.contains("zz"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
