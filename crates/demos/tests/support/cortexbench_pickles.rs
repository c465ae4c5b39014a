//! Pickles in exactly CortexBench's layout, written by the venv's Python: what the
//! importer tests (`demos`) and the demo-set tests (`cli`) read. Included by path.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// Pixel of image (t, y, x, c) of every path, before any crop.
pub fn pixel(t: usize, y: usize, x: usize, c: usize) -> u8 {
    ((t * 7 + y * 3 + x * 5 + c * 11) % 256) as u8
}

/// One pickle of `lengths.len()` paths with `size × size` images, as CortexBench's
/// `train_loop.py` reads them: `images`, `actions` (`action_dim` columns: `t + 10·e`,
/// `-t`, then `0.1·j`), `rewards` (`0.5·t + e`), `observations`, and `env_infos` holding
/// the proprio under `proprio_key` ("-": none; 30 columns `0.1·i + t`), success flags and
/// DMC's `internal_state`. `env_infos` is a dict of arrays (mjrl's stacked layout) or a
/// list of per-step dicts.
#[derive(Clone, Debug)]
pub struct Pickle {
    pub path: PathBuf,
    pub lengths: Vec<usize>,
    pub size: usize,
    pub env_infos_as_list: bool,
    pub proprio_key: String,
    pub action_dim: usize,
}

const WRITER: &str = r#"
import json, pickle, sys
import numpy as np
for job in json.loads(sys.argv[1]):
    size, as_list, key, A = job["size"], job["env_infos_as_list"], job["proprio_key"], job["action_dim"]
    paths = []
    for e, T in enumerate(job["lengths"]):
        t, y, x, c = np.meshgrid(np.arange(T), np.arange(size), np.arange(size), np.arange(3), indexing="ij")
        images = ((t * 7 + y * 3 + x * 5 + c * 11) % 256).astype(np.uint8)
        columns = [np.arange(T) + 10 * e, -np.arange(T)] + [np.full(T, 0.1 * j) for j in range(A - 2)]
        actions = np.stack(columns[:A], 1).astype(np.float64)
        rewards = (np.arange(T) * 0.5 + e).astype(np.float64)
        observations = np.tile(np.arange(39, dtype=np.float64), (T, 1)) + 100 * e + np.arange(T)[:, None]
        qp = np.tile(np.arange(30, dtype=np.float64), (T, 1)) * 0.1 + np.arange(T)[:, None]
        goal = np.arange(T) >= T - 3
        if as_list:
            env_infos = [{"success": float(goal[i]), "internal_state": observations[i]} for i in range(T)]
            if key != "-":
                for i in range(T):
                    env_infos[i][key] = qp[i]
        else:
            env_infos = {"goal_achieved": goal, "internal_state": observations}
            if key != "-":
                env_infos[key] = qp
        path = {"images": images, "actions": actions, "rewards": rewards,
                "observations": observations, "env_infos": env_infos}
        if not as_list:
            path["init_state_dict"] = {"qpos": observations[0, :30], "qvel": np.zeros(30)}
        paths.append(path)
    with open(job["path"], "wb") as f:
        pickle.dump(paths, f)
"#;

/// Writes every pickle of `pickles` in one Python process.
pub fn write_pickles(pickles: &[Pickle]) {
    let jobs: Vec<serde_json::Value> = pickles
        .iter()
        .map(|p| {
            serde_json::json!({
                "path": p.path, "lengths": p.lengths, "size": p.size, "env_infos_as_list": p.env_infos_as_list,
                "proprio_key": p.proprio_key, "action_dim": p.action_dim,
            })
        })
        .collect();
    let status = Command::new(coinbench_core::paths::venv_python())
        .arg("-c")
        .arg(WRITER)
        .arg(serde_json::to_string(&jobs).unwrap())
        .status()
        .expect("the venv's python runs");
    assert!(status.success());
}

/// One pickle with 2 action columns.
pub fn write_pickle(path: &Path, lengths: &[usize], size: usize, env_infos_as_list: bool, proprio_key: &str) {
    write_pickles(&[Pickle {
        path: path.to_path_buf(),
        lengths: lengths.to_vec(),
        size,
        env_infos_as_list,
        proprio_key: proprio_key.into(),
        action_dim: 2,
    }]);
}
