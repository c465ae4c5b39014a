//! Where the checkout, its virtual environment and its Python adapters live.
//!
//! The binary must run from any directory with nothing set by the user, so the
//! checkout's root is found in this order: `COINBENCH_ROOT` at run time, the
//! directory two or three levels above the executable (`target/release/coinbench`,
//! `target/debug/deps/test-…`), and finally the root recorded at build time by
//! `make setup`.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn looks_like_root(dir: &Path) -> bool {
    dir.join("envs").is_dir() && dir.join("python").join("coinbench_envs").is_dir()
}

/// The checkout's root directory (the one holding `envs/`, `python/`, `results/`).
pub fn root() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        if let Ok(dir) = std::env::var("COINBENCH_ROOT") {
            return PathBuf::from(dir);
        }
        if let Ok(exe) = std::env::current_exe() {
            for dir in exe.ancestors().skip(1).take(4) {
                if looks_like_root(dir) {
                    return dir.to_path_buf();
                }
            }
        }
        match option_env!("COINBENCH_ROOT") {
            Some(dir) => PathBuf::from(dir),
            None => std::env::current_dir().unwrap_or_else(|_| PathBuf::from(".")),
        }
    })
}

/// The project's virtual environment (`COINBENCH_VENV` overrides `ROOT/.venv`).
pub fn venv() -> PathBuf {
    match std::env::var("COINBENCH_VENV") {
        Ok(dir) => PathBuf::from(dir),
        Err(_) => root().join(".venv"),
    }
}

/// The venv's interpreter: spawned workers and helper scripts must use it, not
/// `sys.executable`, which inside an embedded interpreter is not the venv's.
pub fn venv_python() -> PathBuf {
    venv().join("bin").join("python")
}

/// The venv's site-packages directory, added to the embedded interpreter's path.
pub fn site_packages() -> PathBuf {
    if let Ok(dir) = std::env::var("COINBENCH_SITE_PACKAGES") {
        return PathBuf::from(dir);
    }
    let lib = venv().join("lib");
    if let Ok(entries) = std::fs::read_dir(&lib) {
        for entry in entries.flatten() {
            let name = entry.file_name();
            if name.to_string_lossy().starts_with("python") {
                return entry.path().join("site-packages");
            }
        }
    }
    // Not there: `python::with_python` reports it and says to run `make setup`.
    lib.join("python3").join("site-packages")
}

/// The cache of converted and fetched checkpoints: `COINBENCH_CACHE`, else
/// `$XDG_CACHE_HOME/coinbench`, else `~/.cache/coinbench`.
pub fn cache_dir() -> PathBuf {
    if let Ok(d) = std::env::var("COINBENCH_CACHE") {
        return PathBuf::from(d);
    }
    if let Ok(d) = std::env::var("XDG_CACHE_HOME") {
        return PathBuf::from(d).join("coinbench");
    }
    match std::env::var("HOME") {
        Ok(h) => PathBuf::from(h).join(".cache").join("coinbench"),
        Err(_) => std::env::temp_dir().join("coinbench-cache"),
    }
}

/// `CACHE/weights`: named checkpoints (`<name>.safetensors`), the files they were
/// converted from (`originals/<name>/`) and the lock file of what was fetched.
pub fn weights_cache_dir() -> PathBuf {
    cache_dir().join("weights")
}

/// `ROOT/python`: the simulator adapters (`coinbench_envs`) and tools.
pub fn python_dir() -> PathBuf {
    root().join("python")
}

/// `ROOT/envs`: one JSON spec per task.
pub fn envs_dir() -> PathBuf {
    root().join("envs")
}

/// `ROOT/results` (`COINBENCH_RESULTS` overrides it, e.g. for tests).
pub fn results_dir() -> PathBuf {
    match std::env::var("COINBENCH_RESULTS") {
        Ok(dir) => PathBuf::from(dir),
        Err(_) => root().join("results"),
    }
}

// The results layout: one function per path, so that every writer and reader of a
// run's files agrees on where they are.
//
// results/
//   demos/<demos-preset>/<task>/                 demo stores
//   demo-sets/<set>/<task>/                      imported public demo sets (CortexBench's)
//   runs/<preset>/<task>/<row>/seed<S>.json      result files
//   checkpoints/<preset>/<task>/<row>/seed<S>/   best checkpoint (and seed<S>-resume/)
//   checkpoints/experts/<task>.resume.safetensors
//   cache/features/                              frozen-encoder feature cache
//   bench/, analysis/, experts.json

/// One run's place under `runs/` and `checkpoints/`: `<preset>/<task>/<row>/seed<S>`.
pub fn run_slot(preset: &str, task: &str, row_slug: &str, seed: u64) -> PathBuf {
    PathBuf::from(preset).join(task).join(row_slug).join(format!("seed{seed}"))
}

/// The per-epoch metrics log beside a run's result file (`seed<S>.json` →
/// `seed<S>.metrics.jsonl`): written by the run, read by the learning-curve plots.
pub fn metrics_log_of(result_file: &Path) -> PathBuf {
    result_file.with_extension("metrics.jsonl")
}

/// `results/logs/<preset>/<task>/<row>/seed<S>/`: a run's TensorBoard and W&B mirrors
/// of its metrics (`--log`), outside `runs/` so that the result files stay alone there.
pub fn logs_dir_of(slot: &Path) -> PathBuf {
    results_dir().join("logs").join(slot)
}

/// `results/demos/<demos-preset>/<task>`: the demo store a preset's runs of a task use.
pub fn demos_dir(demos_preset: &str, task: &str) -> PathBuf {
    results_dir().join("demos").join(demos_preset).join(task)
}

/// `results/demo-sets/<set>/<task>`: the store of a task imported from a public demo set,
/// which every preset with `demo_set: <set>` reads.
pub fn demo_set_dir(set: &str, task: &str) -> PathBuf {
    results_dir().join("demo-sets").join(set).join(task)
}

/// `results/runs`: result files, at `run_slot(...)` + `.json`.
pub fn runs_dir() -> PathBuf {
    results_dir().join("runs")
}

/// A result file under `runs_root`: `<runs_root>/<slot>.json`.
pub fn result_file(runs_root: &Path, preset: &str, task: &str, row_slug: &str, seed: u64) -> PathBuf {
    runs_root.join(run_slot(preset, task, row_slug, seed).with_extension("json"))
}

/// `results/checkpoints`.
pub fn checkpoints_dir() -> PathBuf {
    results_dir().join("checkpoints")
}

/// A run's best checkpoint: `results/checkpoints/<slot>`.
pub fn checkpoint_dir(preset: &str, task: &str, row_slug: &str, seed: u64) -> PathBuf {
    checkpoints_dir().join(run_slot(preset, task, row_slug, seed))
}

/// The snapshot an unfinished run resumes from, beside its best checkpoint: `<slot>-resume`.
pub fn resume_dir(preset: &str, task: &str, row_slug: &str, seed: u64) -> PathBuf {
    checkpoint_dir(preset, task, row_slug, seed).with_file_name(format!("seed{seed}-resume"))
}

/// An expert's SAC training snapshot (the replay buffer: large, never committed).
pub fn expert_resume_file(task: &str) -> PathBuf {
    checkpoints_dir().join("experts").join(format!("{task}.resume.safetensors"))
}

/// `results/cache/features`: frozen-encoder features, keyed by encoder and demo store.
pub fn feature_cache_dir() -> PathBuf {
    results_dir().join("cache").join("features")
}

/// `results/bench/<name>.json`.
pub fn bench_file(name: &str) -> PathBuf {
    results_dir().join("bench").join(format!("{name}.json"))
}
