//! `coinbench tables`: the paper's tables and the plots from the run results.

use anyhow::{bail, Context};
use std::path::PathBuf;

use coinbench_core::progress;
use coinbench_report::{build_tables, load_runs, plot_domain_bars, plot_learning_curves, Paper, TableOptions};

/// Builds the per-task and main tables (Markdown and LaTeX, one set per preset)
/// beside the paper's numbers, and the learning curves and bar charts.
#[derive(clap::Args, Debug, Clone)]
pub struct TablesArgs {
    /// Directory of run results, searched recursively (default: RESULTS/runs, RESULTS = $COINBENCH_RESULTS or ROOT/results).
    #[arg(long, value_name = "DIR")]
    pub results: Option<PathBuf>,
    /// Only this preset (default: one table set per preset found).
    #[arg(long)]
    pub preset: Option<String>,
    /// Where the tables go, under one folder per preset (default: RESULTS/tables).
    #[arg(long, value_name = "DIR")]
    pub out_dir: Option<PathBuf>,
    /// Where the plots go, under one folder per preset (default: RESULTS/plots).
    #[arg(long, value_name = "DIR")]
    pub plots_dir: Option<PathBuf>,
    /// Skip the plots.
    #[arg(long)]
    pub no_plots: bool,
    /// Seeds a complete cell has; cells with fewer are marked.
    #[arg(long, default_value_t = 3)]
    pub expected_seeds: usize,
}

impl TablesArgs {
    pub fn run(self) -> anyhow::Result<()> {
        // The results directory of every other command (COINBENCH_RESULTS or ROOT/results).
        let root = coinbench_core::paths::results_dir();
        let results = self.results.unwrap_or_else(|| root.join("runs"));
        let out = self.out_dir.unwrap_or_else(|| root.join("tables"));
        let plots_out = self.plots_dir.unwrap_or_else(|| root.join("plots"));
        if self.expected_seeds == 0 {
            bail!("--expected-seeds must be at least 1");
        }

        let (mut runs, warnings) = load_runs(&results);
        for w in &warnings {
            eprintln!("warning: {w}");
        }
        if let Some(preset) = &self.preset {
            let found: std::collections::BTreeSet<String> = runs.iter().map(|r| r.preset.clone()).collect();
            if !found.contains(preset) {
                bail!(
                    "no complete runs of preset `{preset}` under {} (presets found: {})",
                    results.display(),
                    if found.is_empty() {
                        "none".to_string()
                    } else {
                        found.into_iter().collect::<Vec<_>>().join(", ")
                    }
                );
            }
            runs.retain(|r| &r.preset == preset);
        }
        if runs.is_empty() {
            println!("no complete runs under {}; nothing to tabulate", results.display());
            return Ok(());
        }

        let sets = build_tables(&runs, Paper::embedded(), TableOptions { expected_seeds: self.expected_seeds });
        for set in &sets {
            let written = set.write(&out).with_context(|| format!("writing tables under {}", out.display()))?;
            println!("{}\n{}", set.main_markdown(), set.per_task_markdown());
            if progress::show_bars() {
                for path in written {
                    eprintln!("wrote {}", path.display());
                }
            }
        }

        if !self.no_plots {
            // The tables are on disk by now, so a plotting failure (for example no
            // fonts on the machine) loses nothing but the figures; it still fails the command.
            let mut figures = plot_learning_curves(&runs, &results, &plots_out).context("drawing learning curves")?;
            for set in &sets {
                figures.extend(plot_domain_bars(set, &plots_out).context("drawing bar charts")?);
            }
            if progress::show_bars() {
                eprintln!("wrote {} plot files under {}", figures.len(), plots_out.display());
            }
        }
        if !warnings.is_empty() {
            eprintln!("{} result files skipped (see the warnings above)", warnings.len());
        }
        Ok(())
    }
}
