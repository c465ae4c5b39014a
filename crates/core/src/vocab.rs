//! The project's vocabulary: the three suites, what a score measures, how an
//! encoder is trained. Specs, result files, demo stores and tables all name them
//! through these types, so a name is spelled in one place.

use std::fmt;

use serde::{Deserialize, Serialize};

/// A benchmark suite, as specs and result files name it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Domain {
    Adroit,
    Metaworld,
    Dmc,
}

impl Domain {
    pub fn name(self) -> &'static str {
        match self {
            Domain::Adroit => "adroit",
            Domain::Metaworld => "metaworld",
            Domain::Dmc => "dmc",
        }
    }
}

impl fmt::Display for Domain {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl Domain {
    pub const ALL: [Domain; 3] = [Domain::Adroit, Domain::Metaworld, Domain::Dmc];

    /// The suite as the paper's tables name it.
    pub fn display_name(self) -> &'static str {
        match self {
            Domain::Adroit => "Adroit",
            Domain::Metaworld => "MetaWorld",
            Domain::Dmc => "DMC",
        }
    }

    pub fn parse(name: &str) -> Option<Domain> {
        Domain::ALL.into_iter().find(|d| d.name() == name)
    }
}

/// What a task's score measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    /// Success rate in % over the evaluation episodes (Adroit, MetaWorld).
    Success,
    /// Return / 1000 × 100, averaged over the evaluation episodes (DMC).
    NormalizedReturn,
}

impl Metric {
    pub fn name(self) -> &'static str {
        match self {
            Metric::Success => "success",
            Metric::NormalizedReturn => "normalized_return",
        }
    }
}

/// How the encoder is trained. The order (frozen, finetune, peft) is the paper's row order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    Frozen,
    Finetune,
    Peft,
}

impl Strategy {
    /// The name users type and files store: `frozen`, `finetune`, `peft`.
    pub fn name(self) -> &'static str {
        match self {
            Strategy::Frozen => "frozen",
            Strategy::Finetune => "finetune",
            Strategy::Peft => "peft",
        }
    }

    /// Whether the encoder has parameters to train (finetune, and PEFT's added modules).
    pub fn trains_encoder(self) -> bool {
        self != Strategy::Frozen
    }

    /// The word the paper's row names use.
    pub fn paper_word(self) -> &'static str {
        match self {
            Strategy::Frozen => "Frozen",
            Strategy::Finetune => "Finetuned",
            Strategy::Peft => "PEFT",
        }
    }
}

impl fmt::Display for Strategy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Strategy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "frozen" => Ok(Strategy::Frozen),
            "finetune" => Ok(Strategy::Finetune),
            "peft" => Ok(Strategy::Peft),
            other => Err(format!("unknown strategy `{other}`: use frozen, finetune or peft")),
        }
    }
}

/// Which demonstrations a preset's runs train on (the preset setting `demo_set`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DemoSet {
    /// The harness's own, made on first use by each task's expert.
    #[default]
    Generated,
    /// CortexBench's released sets (three zips), imported with `coinbench demos fetch cortexbench`.
    Cortexbench,
}

impl DemoSet {
    /// The name presets and files use: `generated`, `cortexbench`.
    pub fn name(self) -> &'static str {
        match self {
            DemoSet::Generated => "generated",
            DemoSet::Cortexbench => "cortexbench",
        }
    }

    /// Whose demos they are, as messages and tables name them.
    pub fn display_name(self) -> &'static str {
        match self {
            DemoSet::Generated => "the harness's",
            DemoSet::Cortexbench => "CortexBench",
        }
    }

    pub fn is_generated(&self) -> bool {
        *self == DemoSet::Generated
    }
}

impl fmt::Display for DemoSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The candidate closest to a mistyped `given` (fewest single-character edits, case
/// ignored), if it is close enough to be what was meant: at most a third of its length away.
pub fn nearest<'a, S: AsRef<str>>(given: &str, candidates: &'a [S]) -> Option<&'a str> {
    let given = given.to_ascii_lowercase();
    candidates
        .iter()
        .map(|c| (edit_distance(&given, &c.as_ref().to_ascii_lowercase()), c.as_ref()))
        .min_by_key(|(distance, _)| *distance)
        .filter(|(distance, candidate)| *distance > 0 && *distance * 3 <= candidate.chars().count().max(3))
        .map(|(_, candidate)| candidate)
}

/// Levenshtein distance between `a` and `b`, in characters.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let substituted = diagonal + usize::from(ca != cb);
            diagonal = row[j + 1];
            row[j + 1] = substituted.min(row[j] + 1).min(diagonal + 1);
        }
    }
    row[b.len()]
}

#[cfg(test)]
mod nearest_tests {
    use super::nearest;

    #[test]
    fn a_typo_finds_the_id_it_meant_and_nonsense_finds_none() {
        let ids = ["vit-ti16", "vit-b16", "vit-b16+coin", "resnet50"];
        assert_eq!(nearest("vit-tiny16", &ids), Some("vit-ti16"));
        assert_eq!(nearest("VIT-B16+COIN", &ids), None, "an exact match (case aside) is no typo");
        assert_eq!(nearest("resnet-50", &ids), Some("resnet50"));
        assert_eq!(nearest("alexnet", &ids), None);
    }
}
