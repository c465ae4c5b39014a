//! A run's per-epoch metrics: `seed<S>.metrics.jsonl` beside its result file, one line
//! per trained epoch (the trainer's `EpochReport`: mean loss, learning rates, epoch
//! time, samples/s, peak memory, and the evaluation score where one ran), kept across
//! a resume up to the epoch it resumes after. `--log tensorboard,wandb` mirrors each
//! line to TensorBoard event files and to an offline W&B run under
//! `results/logs/<preset>/<task>/<row>/seed<S>/{tensorboard,wandb}/`, written by the
//! Python packages themselves.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use coinbench_train::trainer::EpochReport;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Where the metrics are mirrored besides the log.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mirror {
    /// TensorBoard event files (`tensorboard --logdir results/runs`).
    Tensorboard,
    /// An offline Weights & Biases run (`wandb sync` uploads it).
    Wandb,
}

impl Mirror {
    fn name(self) -> &'static str {
        match self {
            Mirror::Tensorboard => "tensorboard",
            Mirror::Wandb => "wandb",
        }
    }

    pub const ALL: [Mirror; 2] = [Mirror::Tensorboard, Mirror::Wandb];

    /// `<logs>/tensorboard/`, `<logs>/wandb/` in the run's logs directory.
    pub fn dir_in(self, logs: &Path) -> PathBuf {
        logs.join(self.name())
    }
}

impl std::str::FromStr for Mirror {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Mirror::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            format!("`{s}` is not a metrics mirror; choose from: {}", Mirror::ALL.map(Mirror::name).join(", "))
        })
    }
}

/// The scalar each mirror records per epoch: (field of the log line, tag).
pub const SCALARS: [(&str, &str); 7] = [
    ("mean_loss", "train/loss"),
    ("score", "eval/score"),
    ("policy_lr", "lr/policy"),
    ("encoder_lr", "lr/encoder"),
    ("seconds", "time/epoch_s"),
    ("samples_per_s", "speed/samples_per_s"),
    ("peak_rss_mb", "memory/peak_rss_mb"),
];

pub struct MetricsLog {
    path: PathBuf,
    mirrors: Vec<(Mirror, Py<PyAny>)>,
}

impl MetricsLog {
    /// The log of the run whose result is at `result_file`, holding the epochs up to
    /// `after`, with `mirrors` opened in `logs` (a run from its start, `after` 0, starts
    /// them afresh).
    pub fn open(
        result_file: &Path,
        after: usize,
        mirrors: &[Mirror],
        logs: &Path,
        run_name: &str,
        config: &serde_json::Value,
    ) -> Result<MetricsLog> {
        let path = coinbench_core::paths::metrics_log_of(result_file);
        let kept: Vec<String> = std::fs::read_to_string(&path)
            .unwrap_or_default()
            .lines()
            .filter(|line| {
                let epoch = serde_json::from_str::<serde_json::Value>(line).ok().and_then(|v| v["epoch"].as_u64());
                epoch.is_some_and(|e| e as usize <= after)
            })
            .map(|line| format!("{line}\n"))
            .collect();
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        coinbench_core::write_atomic(&path, kept.concat().as_bytes())?;
        let mut opened = Vec::new();
        for &mirror in mirrors {
            let dir = mirror.dir_in(logs);
            if after == 0 && dir.exists() {
                std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
            }
            let handle = open_mirror(mirror, &dir, run_name, config)
                .with_context(|| format!("--log {}: opening {}", mirror.name(), dir.display()))?;
            opened.push((mirror, handle));
        }
        Ok(MetricsLog { path, mirrors: opened })
    }

    /// Appends the epoch's line, then mirrors it.
    pub fn append(&self, report: &EpochReport) -> Result<()> {
        use std::io::Write;
        let line = serde_json::to_value(report)?;
        let mut file = std::fs::OpenOptions::new().append(true).create(true).open(&self.path)?;
        writeln!(file, "{line}")?;
        let scalars: Vec<(&str, f64)> =
            SCALARS.iter().filter_map(|(field, tag)| Some((*tag, line.get(*field)?.as_f64()?))).collect();
        for (mirror, handle) in &self.mirrors {
            coinbench_sim::python::with_python(|py| {
                let values = PyDict::new(py);
                for (tag, value) in &scalars {
                    values.set_item(tag, value)?;
                }
                handle.call_method1(py, "log", (report.epoch, values)).map(|_| ())
            })
            .with_context(|| format!("--log {}: epoch {}", mirror.name(), report.epoch))?;
        }
        Ok(())
    }
}

impl Drop for MetricsLog {
    /// Closes the mirrors (W&B finishes its offline run), whether the run ended or failed.
    fn drop(&mut self) {
        for (mirror, handle) in self.mirrors.drain(..) {
            if let Err(e) = coinbench_sim::python::with_python(|py| handle.call_method0(py, "close").map(|_| ())) {
                eprintln!("--log {}: closing: {e}", mirror.name());
            }
        }
    }
}

fn open_mirror(mirror: Mirror, dir: &Path, run_name: &str, config: &serde_json::Value) -> Result<Py<PyAny>> {
    let config = serde_json::to_string(config)?;
    let dir = dir.to_string_lossy().into_owned();
    let handle = coinbench_sim::python::with_python(|py| {
        let module = py.import("coinbench_envs.metrics_mirror")?;
        Ok(module.call_method1("open_mirror", (mirror.name(), dir, run_name, config))?.unbind())
    })?;
    Ok(handle)
}
