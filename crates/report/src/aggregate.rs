//! How scores aggregate into table cells, for the harness's runs and the paper's
//! numbers alike: a task cell is the mean ± sample std over seeds; a domain cell
//! is the mean of its task cells' means ± the mean of their stds (the paper's
//! "average standard deviation of each task"); Mean is the mean of the domains.

use coinbench_core::stats::mean;

/// A mean with its standard deviation where the source gives one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanStd {
    pub mean: f64,
    pub std: Option<f64>,
}

/// Domain score from its task cells: mean of means ± mean of the stds present.
pub fn domain_score(tasks: &[MeanStd]) -> Option<MeanStd> {
    let means: Vec<f64> = tasks.iter().map(|t| t.mean).collect();
    let stds: Vec<f64> = tasks.iter().filter_map(|t| t.std).collect();
    Some(MeanStd { mean: mean(&means)?, std: mean(&stds) })
}

/// The Mean column: the mean of the domain scores.
pub fn overall_mean(domain_means: &[f64]) -> Option<f64> {
    mean(domain_means)
}
