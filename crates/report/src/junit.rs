//! The nightly as JUnit XML (`regress --junit FILE`), the format GitLab, Jenkins and
//! GitHub's test reporters read: one `<testsuite>`, one `<testcase>` per checkpoint,
//! a regression as a `<failure>` whose message holds the scores and the interval of
//! the difference, a checkpoint that could not be evaluated as an `<error>`. quick-xml
//! writes it, escaping every attribute and text.

use std::path::Path;

use anyhow::Context;
use quick_xml::events::{BytesDecl, BytesText, Event};
use quick_xml::Writer;

use coinbench_core::write_atomic;

use crate::regress::{Outcome, Report, ReportRow};

/// What a row's test case says: scores, Δ and its one-sided bounds (or why it has none).
pub fn regression_message(row: &ReportRow) -> String {
    let Some(v) = &row.verdict else { return row.error.clone().unwrap_or_default() };
    format!(
        "{} {}: {:.1} tonight against {:.1} in the baseline, Δ {:+.1} with interval [{:+.1}, {:+.1}] ({})",
        row.task,
        row.metric.name(),
        v.current_score,
        v.baseline_score,
        v.delta,
        v.delta_low,
        v.delta_high,
        v.method
    )
}

fn testcase(w: &mut Writer<Vec<u8>>, row: &ReportRow) -> std::io::Result<()> {
    let name = row.checkpoint.display().to_string();
    let classname = format!("coinbench.regress.{}", row.task);
    let element = w.create_element("testcase").with_attribute(("classname", classname.as_str()));
    let element = element.with_attribute(("name", name.as_str()));
    let message = regression_message(row);
    let (tag, kind) = match row.outcome() {
        Outcome::Pass | Outcome::Improved => {
            let said = format!("{}: {message}", row.outcome().as_str());
            element.write_inner_content(|w| {
                w.create_element("system-out").write_text_content(BytesText::new(&said))?;
                Ok(())
            })?;
            return Ok(());
        }
        Outcome::Regressed => ("failure", "regression"),
        Outcome::Error => ("error", "not evaluated"),
    };
    element.write_inner_content(|w| {
        w.create_element(tag)
            .with_attribute(("type", kind))
            .with_attribute(("message", message.as_str()))
            .write_text_content(BytesText::new(&message))?;
        Ok(())
    })?;
    Ok(())
}

/// The report as a JUnit XML document.
pub fn junit_xml(report: &Report) -> anyhow::Result<String> {
    let mut w = Writer::new_with_indent(Vec::new(), b' ', 2);
    w.write_event(Event::Decl(BytesDecl::new("1.0", Some("UTF-8"), None)))?;
    let tests = report.rows.len().to_string();
    let failures = report.count(Outcome::Regressed).to_string();
    let errors = report.count(Outcome::Error).to_string();
    let suite = format!("coinbench regress {}", report.baseline.display());
    w.create_element("testsuites")
        .with_attribute(("name", "coinbench regress"))
        .with_attribute(("tests", tests.as_str()))
        .with_attribute(("failures", failures.as_str()))
        .with_attribute(("errors", errors.as_str()))
        .write_inner_content(|w| {
            w.create_element("testsuite")
                .with_attribute(("name", suite.as_str()))
                .with_attribute(("tests", tests.as_str()))
                .with_attribute(("failures", failures.as_str()))
                .with_attribute(("errors", errors.as_str()))
                .with_attribute(("timestamp", report.created.as_str()))
                .write_inner_content(|w| report.rows.iter().try_for_each(|row| testcase(w, row)))?;
            Ok(())
        })?;
    let mut text = String::from_utf8(w.into_inner()).context("the JUnit XML is UTF-8")?;
    text.push('\n');
    Ok(text)
}

/// Writes the JUnit XML of `report` to `path` atomically.
pub fn write_junit(report: &Report, path: &Path) -> anyhow::Result<()> {
    let text = junit_xml(report)?;
    write_atomic(path, text.as_bytes()).with_context(|| format!("writing JUnit XML {}", path.display()))
}
