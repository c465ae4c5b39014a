//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Command;

use tch::Tensor;

/// The venv interpreter: `COINBENCH_VENV` (set by .cargo/config.toml) or the checkout's `.venv`.
pub fn python() -> PathBuf {
    let venv = std::env::var("COINBENCH_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv"));
    venv.join("bin").join("python")
}

pub fn tools_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../python/tools")
}

/// Runs a script of `python/tools` and panics with its stderr on failure.
pub fn run_tool(script: &str, args: &[&str]) {
    let out = Command::new(python()).arg(tools_dir().join(script)).args(args).output().expect("cannot start python");
    assert!(out.status.success(), "{script} {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
}

/// Keeps converted checkpoints of the tests out of the user's cache.
pub fn isolate_cache() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("coinbench-cache");
    // Every test sets the same value, so concurrent calls cannot disagree.
    std::env::set_var("COINBENCH_CACHE", dir);
}

pub fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    let a = a.to_kind(tch::Kind::Double);
    let b = b.to_kind(tch::Kind::Double);
    (&a - &b).norm().double_value(&[]) / b.norm().double_value(&[]).max(1e-30)
}

pub fn tensor_map(path: &std::path::Path) -> std::collections::HashMap<String, Tensor> {
    Tensor::read_safetensors(path).expect("read safetensors").into_iter().collect()
}

/// Fills every variable of a VarStore with random values (deterministic per seed).
pub fn randomize(vs: &tch::nn::VarStore, seed: i64, scale: f64) {
    tch::manual_seed(seed);
    coinbench_models::no_grad(|| {
        let mut vars: Vec<_> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, mut v) in vars {
            if name.ends_with("running_var") {
                let r = Tensor::rand_like(&v) * 0.5 + 0.75;
                v.copy_(&r);
            } else {
                let r = Tensor::randn_like(&v) * scale;
                let _ = v.g_add_(&r);
            }
        }
    });
}

/// [`coinbench_models::weights::perturb_constants`] from libtorch's generator seeded with `seed`.
pub fn perturb_constants(vs: &tch::nn::VarStore, seed: i64) {
    tch::manual_seed(seed);
    coinbench_models::weights::perturb_constants(vs);
}
