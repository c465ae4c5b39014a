//! Blame: what differs between the last night a checkpoint passed and tonight, when it
//! regressed. The usual causes of a drop that is not in the policy are a harness
//! commit, a library bump (mujoco, torch), another renderer or device, or another demo
//! set; each is compared as the evaluating process recorded it.

use std::collections::BTreeSet;
use std::path::Path;

use crate::history::{EvalProvenance, NightCheckpoint, NightRecord};
use crate::regress::Outcome;

/// One thing that changed: what, its value then and now (`-` where not recorded).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Change {
    pub what: String,
    pub then: String,
    pub now: String,
}

/// The blame of one regressed checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct Blame {
    /// The date and the 1-based number of the last night it passed (or improved), if any.
    pub last_pass: Option<(String, usize)>,
    pub changes: Vec<Change>,
}

fn text(value: Option<&str>) -> String {
    value.unwrap_or("-").to_string()
}

fn commit(checkpoint: &NightCheckpoint, night: &NightRecord) -> Option<String> {
    checkpoint.provenance.as_ref().and_then(|p| p.harness_commit.clone()).or_else(|| night.harness_commit.clone())
}

/// The fields of two provenances that differ, in a fixed order: libraries, renderer, device.
fn provenance_changes(then: Option<&EvalProvenance>, now: Option<&EvalProvenance>) -> Vec<Change> {
    let mut changes = Vec::new();
    let libraries: BTreeSet<&String> = then.iter().chain(now.iter()).flat_map(|p| p.libraries.keys()).collect();
    for library in libraries {
        let version = |p: Option<&EvalProvenance>| text(p.and_then(|p| p.libraries.get(library)).map(String::as_str));
        changes.push(Change { what: library.clone(), then: version(then), now: version(now) });
    }
    changes.push(Change {
        what: "renderer".into(),
        then: text(then.and_then(|p| p.renderer.as_deref())),
        now: text(now.and_then(|p| p.renderer.as_deref())),
    });
    changes.push(Change {
        what: "device".into(),
        then: text(then.map(|p| p.device.as_str())),
        now: text(now.map(|p| p.device.as_str())),
    });
    changes
}

/// What differs for `checkpoint` between the last earlier night of `history` on which
/// it passed and `tonight`; None unless it regressed tonight.
pub fn blame(history: &[NightRecord], tonight: &NightRecord, checkpoint: &Path) -> Option<Blame> {
    let now = tonight.checkpoint(checkpoint)?;
    if now.outcome != Outcome::Regressed {
        return None;
    }
    let passed = history.iter().enumerate().rev().find_map(|(i, night)| {
        let c = night.checkpoint(checkpoint)?;
        matches!(c.outcome, Outcome::Pass | Outcome::Improved).then_some((i, night, c))
    });
    let Some((i, night, then)) = passed else {
        return Some(Blame { last_pass: None, changes: Vec::new() });
    };
    let mut changes = vec![
        Change {
            what: "harness commit".into(),
            then: text(commit(then, night).as_deref()),
            now: text(commit(now, tonight).as_deref()),
        },
        Change { what: "demo set".into(), then: text(then.demo_set.as_deref()), now: text(now.demo_set.as_deref()) },
    ];
    changes.extend(provenance_changes(then.provenance.as_ref(), now.provenance.as_ref()));
    changes.retain(|c| c.then != c.now);
    Some(Blame { last_pass: Some((night.date.clone(), i + 1)), changes })
}
