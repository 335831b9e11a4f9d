//! The word-level tokenizer saved next to the weights as `tokenizer.json`.
//!
//! A VLA prompt is a fixed template around a short instruction, so a small word vocabulary
//! gives sequences of LLaMA-like length (about one token per word) without shipping a
//! 32 000-piece model: lower-cased words and single punctuation marks, `<unk>` for the rest.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::ModelError;

/// OpenVLA's prompt; `{instruction}` is replaced by the task instruction (OpenVLA `PurePromptBuilder`).
pub const PROMPT_TEMPLATE: &str = "In: What action should the robot take to {instruction}?\nOut:";

/// A word vocabulary; id 0 is `<unk>`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Tokenizer {
    /// Always `"words"`: the format of this file.
    pub kind: String,
    /// Words by id.
    pub vocab: Vec<String>,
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
        split_words(&prompt(instruction))
            .iter()
            .map(|w| self.vocab.iter().position(|v| v == w).unwrap_or(0))
            .collect()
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
        if t.kind != "words" || t.vocab.first().map(String::as_str) != Some("<unk>") {
            return Err(ModelError::Config {
                file: path.display().to_string(),
                field: "kind",
                value: format!("{:?}", t.kind),
                reason: "expected a \"words\" tokenizer whose first entry is <unk>",
            });
        }
        Ok(t)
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
}
