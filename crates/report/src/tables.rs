//! The paper's two tables built from run results, one set per preset: the
//! per-task table (rows model × strategy, one column per task) and the main table
//! (Adroit, MetaWorld, DMC, Mean), each cell beside the paper's value.
//!
//! Aggregation (`aggregate`, ARCHITECTURE.md): a task cell is the mean ± sample std of the runs'
//! scores over seeds; a domain cell is the mean of its task cells' means ± the mean
//! of their stds (the paper's "average standard deviation of each task"); Mean is
//! the mean of the three domain scores. A cell short of seeds, or a domain short
//! of tasks or seeds, is marked with what it holds and never passes for complete.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::aggregate::{domain_score, overall_mean, MeanStd};
use crate::paper::{Paper, PaperRow};
use coinbench_core::stats::{mean, sample_std};
use coinbench_core::{write_atomic, Metric};

use crate::schema::{RowKey, RunResult};
use crate::tasks::{known_task, known_tasks};
use coinbench_core::Domain;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TableOptions {
    /// Seeds a complete cell has (the protocol's 3: 100, 200, 300).
    pub expected_seeds: usize,
}

impl Default for TableOptions {
    fn default() -> Self {
        TableOptions { expected_seeds: 3 }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct TaskColumn {
    pub id: String,
    pub domain: Domain,
    /// The paper's column name for a known task, the id otherwise.
    pub title: String,
    pub metric: Metric,
}

#[derive(Debug, Clone, PartialEq)]
pub struct DomainColumn {
    pub id: Domain,
    pub title: String,
    /// Indices into [`TableSet::tasks`].
    pub tasks: Vec<usize>,
}

/// One row's results for one task.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskCell {
    /// Seeds present, ascending, and each seed's score.
    pub seeds: Vec<u64>,
    pub scores: Vec<f64>,
    pub value: MeanStd,
}

/// A domain or Mean cell.
#[derive(Debug, Clone, PartialEq)]
pub struct AggregateCell {
    pub value: MeanStd,
    /// Runs that count towards completeness (at most the expected seeds per task).
    pub runs: usize,
    pub expected_runs: usize,
}

impl AggregateCell {
    pub fn complete(&self) -> bool {
        self.runs == self.expected_runs
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub key: RowKey,
    pub label: String,
    /// Aligned with [`TableSet::tasks`].
    pub tasks: Vec<Option<TaskCell>>,
    /// Aligned with [`TableSet::domains`].
    pub domains: Vec<Option<AggregateCell>>,
    pub mean: Option<AggregateCell>,
    pub paper: Option<PaperRow>,
}

/// Both tables of one preset.
#[derive(Debug, Clone, PartialEq)]
pub struct TableSet {
    pub preset: String,
    pub expected_seeds: usize,
    pub tasks: Vec<TaskColumn>,
    pub domains: Vec<DomainColumn>,
    pub rows: Vec<Row>,
    /// Runs that went into the tables.
    pub runs: usize,
}

/// One [`TableSet`] per preset found in `runs` (sorted by preset name).
pub fn build_tables(runs: &[RunResult], paper: &Paper, options: TableOptions) -> Vec<TableSet> {
    let presets: BTreeSet<&str> = runs.iter().map(|r| r.preset.as_str()).collect();
    presets
        .into_iter()
        .map(|preset| {
            let of_preset: Vec<&RunResult> = runs.iter().filter(|r| r.preset == preset).collect();
            build_table_set(preset, &of_preset, paper, options)
        })
        .collect()
}

/// Columns: the protocol's 12 tasks always (the paper's layout), then any other task
/// the runs hold; and the domains they group into, in the paper's order.
fn columns(runs: &[&RunResult]) -> (Vec<TaskColumn>, Vec<DomainColumn>) {
    let mut tasks: Vec<TaskColumn> = known_tasks()
        .iter()
        .map(|t| TaskColumn { id: t.id.clone(), domain: t.domain, title: t.paper_name.clone(), metric: t.metric })
        .collect();
    let mut extra: BTreeMap<(Domain, String), Metric> = BTreeMap::new();
    for r in runs {
        if known_task(&r.task).is_none() {
            extra.insert((r.domain, r.task.clone()), r.metric);
        }
    }
    for ((domain, id), metric) in extra {
        tasks.push(TaskColumn { title: id.clone(), id, domain, metric });
    }
    tasks.sort_by_key(|t| t.domain); // stable: keeps the order within a domain

    let mut domains: Vec<DomainColumn> = Vec::new();
    for (i, t) in tasks.iter().enumerate() {
        match domains.iter_mut().find(|d| d.id == t.domain) {
            Some(d) => d.tasks.push(i),
            None => domains.push(DomainColumn { id: t.domain, title: t.domain.display_name().into(), tasks: vec![i] }),
        }
    }
    (tasks, domains)
}

fn build_table_set(preset: &str, runs: &[&RunResult], paper: &Paper, options: TableOptions) -> TableSet {
    let (tasks, domains) = columns(runs);

    // Row → task → (seed, score) of each run.
    type SeedScores = Vec<(u64, f64)>;
    let mut by_row: BTreeMap<RowKey, BTreeMap<&str, SeedScores>> = BTreeMap::new();
    for r in runs {
        let Some(score) = r.score() else { continue };
        by_row.entry(r.row_key()).or_default().entry(r.task.as_str()).or_default().push((r.seed, score));
    }

    let expected = options.expected_seeds;
    let rows = by_row
        .into_iter()
        .map(|(key, by_task)| {
            let task_cells: Vec<Option<TaskCell>> = tasks
                .iter()
                .map(|t| {
                    let mut seeded = by_task.get(t.id.as_str())?.clone();
                    seeded.sort_by_key(|s| s.0);
                    let scores: Vec<f64> = seeded.iter().map(|s| s.1).collect();
                    Some(TaskCell {
                        seeds: seeded.iter().map(|s| s.0).collect(),
                        value: MeanStd { mean: mean(&scores)?, std: sample_std(&scores) },
                        scores,
                    })
                })
                .collect();
            let domain_cells: Vec<Option<AggregateCell>> = domains
                .iter()
                .map(|d| {
                    let present: Vec<&TaskCell> = d.tasks.iter().filter_map(|&i| task_cells[i].as_ref()).collect();
                    let values: Vec<MeanStd> = present.iter().map(|c| c.value).collect();
                    Some(AggregateCell {
                        value: domain_score(&values)?,
                        runs: present.iter().map(|c| c.scores.len().min(expected)).sum(),
                        expected_runs: d.tasks.len() * expected,
                    })
                })
                .collect();
            let mean_cell = {
                let counted: Vec<(&DomainColumn, &Option<AggregateCell>)> = domains.iter().zip(&domain_cells).collect();
                let present: Vec<&AggregateCell> = counted.iter().filter_map(|(_, c)| c.as_ref()).collect();
                let means: Vec<f64> = present.iter().map(|c| c.value.mean).collect();
                overall_mean(&means).map(|m| AggregateCell {
                    value: MeanStd { mean: m, std: None },
                    runs: present.iter().map(|c| c.runs).sum(),
                    expected_runs: counted.iter().map(|(d, _)| d.tasks.len() * expected).sum(),
                })
            };
            let label = key.label();
            Row {
                paper: paper.row(&label).cloned(),
                label,
                key,
                tasks: task_cells,
                domains: domain_cells,
                mean: mean_cell,
            }
        })
        .collect();

    TableSet { preset: preset.to_string(), expected_seeds: expected, tasks, domains, rows, runs: runs.len() }
}

/// One decimal, without a negative zero.
fn one_decimal(x: f64) -> String {
    let s = format!("{x:.1}");
    if s == "-0.0" {
        "0.0".to_string()
    } else {
        s
    }
}

/// A difference with its sign: `+2.7`, `-3.4`, `0.0`.
fn signed(x: f64) -> String {
    let s = one_decimal(x);
    if s == "0.0" || s.starts_with('-') {
        s
    } else {
        format!("+{s}")
    }
}

/// The two output formats; they differ only in how a cell is spelled.
#[derive(Clone, Copy)]
enum Format {
    Markdown,
    Latex,
}

use Format::{Latex as LATEX, Markdown as MARKDOWN};

impl Format {
    fn missing(self) -> &'static str {
        match self {
            Format::Markdown => "—",
            Format::Latex => "--",
        }
    }

    fn value(self, v: MeanStd) -> String {
        match (v.std, self) {
            (None, _) => one_decimal(v.mean),
            (Some(s), Format::Markdown) => format!("{} ± {}", one_decimal(v.mean), one_decimal(s)),
            (Some(s), Format::Latex) => format!("{} \\small{{$\\pm$ {}}}", one_decimal(v.mean), one_decimal(s)),
        }
    }

    /// A row's label as this format writes text.
    fn text(self, text: &str) -> String {
        match self {
            Format::Markdown => text.to_string(),
            Format::Latex => latex_escape(text),
        }
    }

    fn versus_paper(self, ours: f64, paper: Option<MeanStd>) -> String {
        let Some(p) = paper else { return String::new() };
        let delta = signed(ours - p.mean);
        match self {
            Format::Markdown => format!(" (paper {}, Δ {delta})", self.value(p)),
            Format::Latex => format!(" (paper {}, $\\Delta$ {})", self.value(p), delta.replace('-', "$-$")),
        }
    }

    fn task_cell(self, cell: Option<&TaskCell>, paper: Option<MeanStd>, expected: usize) -> String {
        let Some(cell) = cell else {
            return self.missing().to_string();
        };
        let n = cell.scores.len();
        let note = if n < expected {
            format!(" [{n}/{expected} seeds]")
        } else if n > expected {
            format!(" [{n} seeds]")
        } else {
            String::new()
        };
        format!("{}{note}{}", self.value(cell.value), self.versus_paper(cell.value.mean, paper))
    }

    fn aggregate_cell(self, cell: Option<&AggregateCell>, paper: Option<MeanStd>) -> String {
        let Some(cell) = cell else {
            return self.missing().to_string();
        };
        let note = if cell.complete() {
            String::new()
        } else {
            format!(" [incomplete: {}/{} runs]", cell.runs, cell.expected_runs)
        };
        format!("{}{note}{}", self.value(cell.value), self.versus_paper(cell.value.mean, paper))
    }
}

fn latex_escape(text: &str) -> String {
    let mut out = String::new();
    for c in text.chars() {
        match c {
            '&' | '%' | '$' | '#' | '_' | '{' | '}' => {
                out.push('\\');
                out.push(c);
            }
            '~' => out.push_str("\\textasciitilde{}"),
            '^' => out.push_str("\\textasciicircum{}"),
            '\\' => out.push_str("\\textbackslash{}"),
            _ => out.push(c),
        }
    }
    out
}

impl TableSet {
    fn column_titles(&self) -> Vec<String> {
        self.tasks.iter().map(|t| format!("{} {}", t.domain.display_name(), t.title)).collect()
    }

    fn paper_task(row: &Row, task: &TaskColumn) -> Option<MeanStd> {
        row.paper.as_ref()?.tasks.get(&task.id).copied()
    }

    fn paper_domain(row: &Row, domain: &DomainColumn) -> Option<MeanStd> {
        row.paper.as_ref()?.domains.get(domain.id.name()).copied()
    }

    fn paper_mean(row: &Row) -> Option<MeanStd> {
        Some(MeanStd { mean: row.paper.as_ref()?.mean?, std: None })
    }

    fn runs_text(&self) -> String {
        match self.runs {
            1 => "1 run".to_string(),
            n => format!("{n} runs"),
        }
    }

    fn legend(&self) -> String {
        format!(
            "Cells: ours, mean ± sample std over seeds (expected {}), then the paper's value and Δ = ours − paper. \
             A domain is the mean of its tasks ± their mean std; Mean is the mean of Adroit, MetaWorld and DMC. \
             [k/{} seeds] and [incomplete: runs/expected] mark cells short of runs.",
            self.expected_seeds, self.expected_seeds
        )
    }

    fn markdown_table(header: &[String], rows: &[Vec<String>]) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "| {} |", header.join(" | "));
        let _ = writeln!(out, "|{}", "---|".repeat(header.len()));
        for r in rows {
            let _ = writeln!(out, "| {} |", r.join(" | "));
        }
        out
    }

    /// The main table's header (model, each domain, Mean) and rows, spelled in `format`.
    fn main_cells(&self, format: Format) -> (Vec<String>, Vec<Vec<String>>) {
        let mut header = vec!["Model".to_string()];
        header.extend(self.domains.iter().map(|d| d.title.clone()));
        header.push("Mean".to_string());
        let rows = self
            .rows
            .iter()
            .map(|row| {
                let mut cells = vec![format.text(&row.label)];
                for (d, cell) in self.domains.iter().zip(&row.domains) {
                    cells.push(format.aggregate_cell(cell.as_ref(), Self::paper_domain(row, d)));
                }
                cells.push(format.aggregate_cell(row.mean.as_ref(), Self::paper_mean(row)));
                cells
            })
            .collect();
        (header, rows)
    }

    /// The per-task table's rows (model, then each task), spelled in `format`.
    fn per_task_rows(&self, format: Format) -> Vec<Vec<String>> {
        self.rows
            .iter()
            .map(|row| {
                let mut cells = vec![format.text(&row.label)];
                for (t, cell) in self.tasks.iter().zip(&row.tasks) {
                    cells.push(format.task_cell(cell.as_ref(), Self::paper_task(row, t), self.expected_seeds));
                }
                cells
            })
            .collect()
    }

    /// The main table (domains and Mean) in Markdown.
    pub fn main_markdown(&self) -> String {
        let (header, rows) = self.main_cells(MARKDOWN);
        format!(
            "## Main table — preset `{}` ({})\n\n{}\n\n{}",
            self.preset,
            self.runs_text(),
            self.legend(),
            Self::markdown_table(&header, &rows)
        )
    }

    /// The per-task table in Markdown.
    pub fn per_task_markdown(&self) -> String {
        let mut header = vec!["Model".to_string()];
        header.extend(self.column_titles());
        let rows = self.per_task_rows(MARKDOWN);
        format!(
            "## Per-task table — preset `{}` ({})\n\n{}\n\n{}",
            self.preset,
            self.runs_text(),
            self.legend(),
            Self::markdown_table(&header, &rows)
        )
    }

    fn latex_table(
        &self,
        caption: &str,
        spec: &str,
        group_header: Option<String>,
        header: &[String],
        rows: &[Vec<String>],
    ) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "% {}", self.legend().replace('%', "\\%"));
        let _ = writeln!(out, "\\begin{{table}}[h]");
        let _ = writeln!(out, "\\caption{{{}}}", latex_escape(caption));
        let _ = writeln!(out, "\\resizebox{{\\textwidth}}{{!}}{{");
        let _ = writeln!(out, "\\begin{{tabular}}{{{spec}}}");
        let _ = writeln!(out, "\\toprule");
        if let Some(g) = group_header {
            let _ = writeln!(out, "{g} \\\\");
        }
        let _ = writeln!(out, "{} \\\\", header.iter().map(|h| latex_escape(h)).collect::<Vec<_>>().join(" & "));
        let _ = writeln!(out, "\\midrule");
        for r in rows {
            let _ = writeln!(out, "{} \\\\", r.join(" & "));
        }
        let _ = writeln!(out, "\\bottomrule");
        let _ = writeln!(out, "\\end{{tabular}}}}");
        let _ = writeln!(out, "\\end{{table}}");
        out
    }

    /// The main table as a LaTeX `tabular` (booktabs).
    pub fn main_latex(&self) -> String {
        let (header, rows) = self.main_cells(LATEX);
        let spec = format!("l{}", "c".repeat(self.domains.len() + 1));
        self.latex_table(&format!("Main results, preset {}", self.preset), &spec, None, &header, &rows)
    }

    /// The per-task table as a LaTeX `tabular`, tasks grouped under their domains.
    pub fn per_task_latex(&self) -> String {
        let mut header = vec!["Model".to_string()];
        header.extend(self.tasks.iter().map(|t| t.title.clone()));
        let rows = self.per_task_rows(LATEX);
        let spec =
            format!("l|{}", self.domains.iter().map(|d| "c".repeat(d.tasks.len())).collect::<Vec<_>>().join("|"));
        let last = self.domains.len().saturating_sub(1);
        let group = std::iter::once(String::new())
            .chain(self.domains.iter().enumerate().map(|(i, d)| {
                let rule = if i == last { "c" } else { "c|" };
                format!("\\multicolumn{{{}}}{{{rule}}}{{{}}}", d.tasks.len(), latex_escape(&d.title))
            }))
            .collect::<Vec<_>>()
            .join(" & ");
        self.latex_table(&format!("Per-task results, preset {}", self.preset), &spec, Some(group), &header, &rows)
    }

    /// Writes `main.md`, `per_task.md`, `main.tex`, `per_task.tex` under `out/<preset>/`
    /// (each atomically) and returns their paths.
    pub fn write(&self, out: &Path) -> std::io::Result<Vec<PathBuf>> {
        let dir = out.join(&self.preset);
        let files = [
            ("main.md", self.main_markdown()),
            ("per_task.md", self.per_task_markdown()),
            ("main.tex", self.main_latex()),
            ("per_task.tex", self.per_task_latex()),
        ];
        let mut written = Vec::new();
        for (name, text) in files {
            let path = dir.join(name);
            write_atomic(&path, text.as_bytes())?;
            written.push(path);
        }
        Ok(written)
    }
}
