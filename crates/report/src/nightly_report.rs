//! The morning's report of a nightly (`regress --report DIR`): `DIR/report.md` with
//! tonight's verdicts first, then, for each regression, what changed since the night
//! it last passed (the blame), then each checkpoint's trend plot (`DIR/trend-<n>.png`),
//! and the JSON report beside them.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use coinbench_core::write_atomic;

use crate::blame::blame;
use crate::history::NightRecord;
use crate::plots::save_png;
use crate::regress::{Outcome, Report};
use crate::trend::TrendChart;

fn cell(x: Option<f64>) -> String {
    x.map_or("-".into(), |x| format!("{x:.1}"))
}

/// Markdown table cells cannot hold `|` or newlines.
fn escape(text: &str) -> String {
    text.replace('|', "\\|").replace('\n', " ")
}

fn verdicts(tonight: &NightRecord, out: &mut String) {
    out.push_str("| # | checkpoint | task | baseline | tonight [interval] | bounds of Δ | verdict |\n");
    out.push_str("|---|---|---|---|---|---|---|\n");
    for (i, c) in tonight.checkpoints.iter().enumerate() {
        let tonight = match (c.score, c.score_interval) {
            (Some(s), Some((lo, hi))) => format!("{s:.1} [{lo:.1}, {hi:.1}]"),
            _ => "-".into(),
        };
        let bounds = c.delta_bounds.map_or("-".into(), |(lo, hi)| format!("[{lo:+.1}, {hi:+.1}]"));
        let verdict = match &c.error {
            Some(e) => format!("ERROR: {}", escape(e)),
            None => format!("**{}**", c.outcome.as_str()),
        };
        let _ = writeln!(
            out,
            "| {} | `{}` | {} | {} | {tonight} | {bounds} | {verdict} |",
            i + 1,
            c.checkpoint.display(),
            c.task,
            cell(c.baseline_score)
        );
    }
}

fn blames(history: &[NightRecord], tonight: &NightRecord, out: &mut String) {
    let regressed: Vec<_> = tonight.checkpoints.iter().filter(|c| c.outcome == Outcome::Regressed).collect();
    if regressed.is_empty() {
        return;
    }
    out.push_str("\n## What changed since each regressed checkpoint last passed\n");
    for c in regressed {
        let _ = writeln!(out, "\n### `{}` REGRESSED\n", c.checkpoint.display());
        match blame(history, tonight, &c.checkpoint) {
            Some(b) => match b.last_pass {
                None => out.push_str("It passed on no earlier night of the history.\n"),
                Some((date, night)) if b.changes.is_empty() => {
                    let _ = writeln!(
                        out,
                        "Last passed on night {night} ({date}). Nothing recorded differs (commit, libraries, \
                         renderer, device, demo set): the checkpoint itself, or the evaluation's noise."
                    );
                }
                Some((date, night)) => {
                    let _ = writeln!(out, "Last passed on night {night} ({date}). Since then:\n");
                    for change in b.changes {
                        let _ = writeln!(out, "- {}: `{}` → `{}`", change.what, change.then, change.now);
                    }
                }
            },
            None => out.push_str("It has no record tonight.\n"),
        }
    }
}

/// Writes the report of `tonight` (the last night of `history`) into `dir`; returns the Markdown file.
pub fn write_report(dir: &Path, report: &Report, history: &[NightRecord]) -> anyhow::Result<PathBuf> {
    let (tonight, earlier) = history.split_last().context("a report needs tonight's record")?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut out = format!("# Nightly regression, {}\n\n", tonight.date);
    let _ = writeln!(
        out,
        "Baseline `{}`, night {} of the history: {} passed, {} improved, {} regressed, {} errors.\n",
        report.baseline.display(),
        history.len(),
        report.count(Outcome::Pass),
        report.count(Outcome::Improved),
        report.count(Outcome::Regressed),
        report.count(Outcome::Error)
    );
    out.push_str("## Tonight's verdicts\n\n");
    verdicts(tonight, &mut out);
    blames(earlier, tonight, &mut out);
    out.push_str("\n## Trends\n\nEach checkpoint's score per night with its interval, and the baseline (dashed).\n");
    for (i, c) in tonight.checkpoints.iter().enumerate() {
        let Some(chart) = TrendChart::of(history, &c.checkpoint) else { continue };
        let png = save_png(&chart, &dir.join(format!("trend-{}", i + 1)))?;
        let name = png.file_name().unwrap_or_default().to_string_lossy();
        let _ = writeln!(out, "\n### {}. `{}`\n\n![trend of {}]({name})", i + 1, c.checkpoint.display(), c.task);
    }
    report.save_json(&dir.join("report.json"))?;
    let md = dir.join("report.md");
    write_atomic(&md, out.as_bytes()).with_context(|| format!("writing {}", md.display()))?;
    Ok(md)
}
