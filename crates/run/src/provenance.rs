//! Where a run's numbers came from: the command line, the code (git commit and whether
//! the tree was dirty), the libraries (from the venv the simulators run in), the host and
//! the device. Every result and checkpoint config records it; the stale-result check does
//! not compare it (a rerun elsewhere with the same settings is the same run).

use std::collections::BTreeMap;
use std::process::Command;

use serde::{Deserialize, Serialize};

/// The Python packages whose versions decide a run's numbers.
pub const LIBRARIES: [&str; 7] =
    ["torch", "mujoco", "dm_control", "metaworld", "gymnasium_robotics", "gymnasium", "numpy"];

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub command: Vec<String>,
    pub coinbench: String,
    /// None where the checkout is not a git work tree (or git is missing).
    pub git_commit: Option<String>,
    pub git_dirty: Option<bool>,
    /// Package → version; a package that is not installed is absent.
    pub libraries: BTreeMap<String, String>,
    pub host: String,
    pub device: String,
    /// libtorch's intra-op threads.
    pub torch_threads: i32,
    /// The device kind, fp32 precision (TF32 or not) and deterministic mode the run's
    /// settings chose ([`coinbench_train::numerics`]); empty in results made before.
    #[serde(default)]
    pub numerics: coinbench_train::numerics::Numerics,
}

/// The tch crate's version, as the checkout's Cargo.lock pins it (the binary links the
/// libtorch of the venv's `torch`, recorded beside it).
pub fn tch_version() -> Option<String> {
    let lock = std::fs::read_to_string(coinbench_core::paths::root().join("Cargo.lock")).ok()?;
    let mut lines = lock.lines();
    while let Some(line) = lines.next() {
        if line == "name = \"tch\"" {
            return lines.next()?.strip_prefix("version = \"")?.strip_suffix('"').map(str::to_string);
        }
    }
    None
}

/// The checkout's commit and whether its tracked files differ from it; None where it is
/// not a git work tree (or git is missing).
pub fn git_state() -> (Option<String>, Option<bool>) {
    let root = coinbench_core::paths::root();
    let git = |args: &[&str]| {
        let out = Command::new("git").arg("-C").arg(root).args(args).output().ok()?;
        out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
    };
    let commit = git(&["rev-parse", "HEAD"]);
    let dirty = commit.as_ref().and_then(|_| git(&["status", "--porcelain", "--untracked-files=no"]));
    (commit, dirty.map(|changes| !changes.is_empty()))
}

impl Provenance {
    /// This process, now, running on `device` with `numerics`.
    pub fn now(device: tch::Device, numerics: coinbench_train::numerics::Numerics) -> Provenance {
        let (git_commit, git_dirty) = git_state();
        Provenance {
            command: std::env::args().collect(),
            coinbench: env!("CARGO_PKG_VERSION").to_string(),
            git_dirty,
            git_commit,
            libraries: {
                let mut libraries = coinbench_sim::python::package_versions(&LIBRARIES);
                libraries.extend(tch_version().map(|v| ("tch".to_string(), v)));
                libraries
            },
            host: std::fs::read_to_string("/proc/sys/kernel/hostname")
                .map(|h| h.trim().to_string())
                .unwrap_or_default(),
            device: format!("{device:?}"),
            torch_threads: tch::get_num_threads(),
            numerics,
        }
    }
}
