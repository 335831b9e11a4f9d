//! The paraphrase file of `train --paraphrases` and `eval --paraphrases`: per task, other
//! wordings of its instruction to train on, and two lists of wordings never trained on to
//! evaluate with: `validation`, to choose between training recipes on, and `held_out`, to
//! report the chosen one on (so that no choice has looked at it).
//!
//! ```json
//! {
//!   "train":      { "reach-v3": ["reach the goal position", "move the gripper to the goal", …] },
//!   "validation": { "reach-v3": ["bring your hand to the goal spot", …] },
//!   "held_out":   { "reach-v3": ["bring the hand over to the target spot", …] }
//! }
//! ```
//!
//! Tasks are the episodes' `task` names. A held-out or validation sentence may not also be a
//! training one (of any task): it would then not measure wording the policy never saw; and a
//! validation sentence may not be a held-out one, which would then have steered a choice.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::Deserialize;

/// What the file holds.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Paraphrases {
    /// What the file is (free text, ignored).
    #[serde(default)]
    pub about: Option<String>,
    /// Per task, instructions to train on besides each episode's recorded one.
    #[serde(default)]
    pub train: BTreeMap<String, Vec<String>>,
    /// Per task, instructions never trained on, for `eval` (the default list).
    #[serde(default)]
    pub held_out: BTreeMap<String, Vec<String>>,
    /// Per task, instructions never trained on and not held out, for `eval --wordings
    /// validation`: the list that choices between recipes are made on.
    #[serde(default)]
    pub validation: BTreeMap<String, Vec<String>>,
}

impl Paraphrases {
    /// Reads and checks `path`: no sentence is empty, none held out or for validation is also
    /// trained on, and none is both for validation and held out.
    pub fn load(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let p: Paraphrases =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        for (field, lists) in [
            ("train", &p.train),
            ("held_out", &p.held_out),
            ("validation", &p.validation),
        ] {
            for (task, sentences) in lists {
                if let Some(i) = sentences.iter().position(|s| s.trim().is_empty()) {
                    bail!(
                        "{}: field `{field}.{task}[{i}]`: an empty instruction",
                        path.display()
                    );
                }
            }
        }
        let clash = |field: &str,
                     lists: &BTreeMap<String, Vec<String>>,
                     other: &BTreeMap<String, Vec<String>>,
                     what: &str|
         -> Result<()> {
            for (task, sentences) in lists {
                for (i, s) in sentences.iter().enumerate() {
                    if other.values().flatten().any(|t| t.trim() == s.trim()) {
                        bail!(
                            "{}: field `{field}.{task}[{i}]`: {s:?} is also {what}",
                            path.display()
                        );
                    }
                }
            }
            Ok(())
        };
        clash("held_out", &p.held_out, &p.train, "a training instruction")?;
        clash(
            "validation",
            &p.validation,
            &p.train,
            "a training instruction",
        )?;
        clash(
            "validation",
            &p.validation,
            &p.held_out,
            "a held-out instruction",
        )?;
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(json: &str, error: Option<&str>) {
        let dir = std::env::temp_dir().join(format!("tvcache-para-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.json");
        std::fs::write(&path, json).unwrap();
        let got = Paraphrases::load(&path);
        match error {
            None => assert!(got.is_ok(), "{:#}", got.unwrap_err()),
            Some(e) => {
                let msg = format!("{:#}", got.unwrap_err());
                assert!(msg.contains("p.json") && msg.contains(e), "{msg}");
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn loads_and_refuses_what_would_not_measure_wording() {
        check(
            r#"{"train": {"a": ["x y"]}, "held_out": {"a": ["z"]}}"#,
            None,
        );
        check(
            r#"{"train": {"a": ["x", " "]}}"#,
            Some("field `train.a[1]`"),
        );
        check(
            r#"{"train": {"b": ["x y"]}, "held_out": {"a": ["x y"]}}"#,
            Some("field `held_out.a[0]`: \"x y\" is also a training instruction"),
        );
        check(
            r#"{"train": {"a": ["x"]}, "validation": {"a": ["v", ""]}}"#,
            Some("field `validation.a[1]`: an empty instruction"),
        );
        check(
            r#"{"train": {"a": ["x"]}, "validation": {"b": ["x"]}}"#,
            Some("field `validation.b[0]`: \"x\" is also a training instruction"),
        );
        check(
            r#"{"train": {"a": ["x"]}, "held_out": {"a": ["z"]}, "validation": {"a": [" z"]}}"#,
            Some("field `validation.a[0]`: \" z\" is also a held-out instruction"),
        );
        check(
            r#"{"train": {"a": ["x"]}, "held_out": {"a": ["z"]}, "validation": {"a": ["v"]}}"#,
            None,
        );
        check(r#"{"trian": {}}"#, Some("unknown field `trian`"));
    }
}
