//! coinbench-report: the result file of a training run (versioned schema,
//! atomic writes), the paper's tables built from a directory of them, plots, and
//! the statistics of the nightly regression. No tch, no Python: it builds fast and
//! runs anywhere the results are.

pub mod aggregate;
pub mod blame;
pub mod history;
pub mod junit;
pub mod nightly_report;
pub mod paper;
pub mod plots;
pub mod regress;
pub mod schema;
pub mod tables;
pub mod tasks;
pub mod trend;

pub use paper::{MeanStd, Paper, PaperRow};
pub use plots::{plot_domain_bars, plot_learning_curves};
pub use regress::{compare, Baseline, BaselineEntry, Outcome, Report, Thresholds, Verdict};
pub use schema::{load_runs, Best, Evaluation, Problem, RowKey, RunResult, Status, Warning, WeightsRecord, RUN_SCHEMA};
pub use tables::{build_tables, TableOptions, TableSet};
