//! CortexBench pickle import: a pickle written here in exactly CortexBench's layout.

use std::path::Path;
use std::process::Command;

use coinbench_core::SuccessRule;
use coinbench_demos::import::{import_cortexbench, ImportSpec, ProprioSource};
use coinbench_demos::store::{DemoSource, DemoStore};
use serde_json::json;

/// Pixel of image (t, y, x, c) in the pickle, before any crop.
fn pixel(t: usize, y: usize, x: usize, c: usize) -> u8 {
    ((t * 7 + y * 3 + x * 5 + c * 11) % 256) as u8
}

/// Writes a pickle of `lengths.len()` paths with `size × size` images. `env_infos` is a
/// dict of arrays (Adroit, mjrl's stacked layout) or a list of dicts (MetaWorld).
fn write_pickle(path: &Path, lengths: &[usize], size: usize, env_infos_as_list: bool) {
    let script = r#"
import pickle, sys
import numpy as np
out, size, as_list = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1"
lengths = [int(v) for v in sys.argv[4:]]
paths = []
for e, T in enumerate(lengths):
    t, y, x, c = np.meshgrid(np.arange(T), np.arange(size), np.arange(size), np.arange(3), indexing="ij")
    images = ((t * 7 + y * 3 + x * 5 + c * 11) % 256).astype(np.uint8)
    actions = np.stack([np.arange(T) + 10 * e, -np.arange(T)], 1).astype(np.float64)
    rewards = (np.arange(T) * 0.5 + e).astype(np.float64)
    observations = np.tile(np.arange(39, dtype=np.float64), (T, 1)) + 100 * e + np.arange(T)[:, None]
    qp = np.tile(np.arange(30, dtype=np.float64), (T, 1)) * 0.1 + np.arange(T)[:, None]
    goal = np.arange(T) >= T - 3
    if as_list:
        env_infos = [{"success": float(goal[i]), "qp": qp[i]} for i in range(T)]
    else:
        env_infos = {"goal_achieved": goal, "qp": qp}
    paths.append({"images": images, "actions": actions, "rewards": rewards,
                  "observations": observations, "env_infos": env_infos})
with open(out, "wb") as f:
    pickle.dump(paths, f)
"#;
    let status = Command::new(coinbench_core::paths::venv_python())
        .arg("-c")
        .arg(script)
        .arg(path)
        .arg(size.to_string())
        .arg(if env_infos_as_list { "1" } else { "0" })
        .args(lengths.iter().map(|l| l.to_string()))
        .status()
        .expect("the venv's python runs");
    assert!(status.success());
}

fn spec(frame_size: usize, proprio: ProprioSource, proprio_dim: usize, rule: SuccessRule) -> ImportSpec {
    ImportSpec {
        task: "adroit-pen".into(),
        domain: coinbench_core::Domain::Adroit,
        frame_size,
        proprio,
        proprio_dim,
        render: json!({"camera": "vil_camera", "width": 256}),
        success_rule: rule,
        expert_name: "cortexbench".into(),
    }
}

#[test]
fn adroit_pickle_imports_with_centre_crop_and_hand_qpos() {
    let tmp = tempfile::tempdir().unwrap();
    let pickle = tmp.path().join("pen.pickle");
    write_pickle(&pickle, &[5, 4], 12, false);
    let out = tmp.path().join("store");
    let spec = spec(8, ProprioSource::EnvInfo("qp".into()), 24, SuccessRule::GoalSteps { more_than: 2 });
    import_cortexbench(&pickle, &spec, &out).unwrap();

    let store = DemoStore::open(&out).unwrap();
    store.verify().unwrap();
    let meta = store.meta();
    assert_eq!(meta.frame_shape, [8, 8, 3]);
    assert_eq!(meta.action_dim, 2);
    assert_eq!(meta.proprio_dim, 24);
    assert!(matches!(&meta.source, DemoSource::Imported { from } if from.ends_with("pen.pickle")));
    assert_eq!(store.num_episodes(), 2);
    assert_eq!(store.num_frames(), 9);
    assert_eq!(meta.episodes[1].seed, 1);
    // 3 goal steps > 2: success.
    assert!(meta.episodes[0].success && meta.episodes[1].success);
    assert_eq!(meta.episodes[1].init_state[..3], [100.0, 101.0, 102.0]);
    assert!((meta.episodes[1].ret - (1.0 + 1.5 + 2.0 + 2.5)).abs() < 1e-6);

    // Row 6 is step 1 of episode 1; the 12×12 image is cropped to its centre 8×8 (offset 2).
    let frame = store.frame(6);
    for y in 0..8 {
        for x in 0..8 {
            for c in 0..3 {
                assert_eq!(frame[(y * 8 + x) * 3 + c], pixel(1, y + 2, x + 2, c), "pixel {y},{x},{c}");
            }
        }
    }
    assert_eq!(store.action(6), &[11.0, -1.0]);
    let proprio = store.proprio(6);
    assert_eq!(proprio.len(), 24);
    assert!((proprio[3] - (0.3 + 1.0)).abs() < 1e-6);
    assert_eq!(store.successes()[..5], [false, false, true, true, true]);
}

#[test]
fn metaworld_pickle_takes_proprio_from_observations() {
    let tmp = tempfile::tempdir().unwrap();
    let pickle = tmp.path().join("drawer.pickle");
    write_pickle(&pickle, &[3], 8, true);
    let out = tmp.path().join("store");
    let mut spec = spec(8, ProprioSource::Observations, 4, SuccessRule::FinalStep);
    spec.task = "metaworld-drawer-open".into();
    spec.domain = coinbench_core::Domain::Metaworld;
    let store = import_cortexbench(&pickle, &spec, &out).unwrap();
    assert_eq!(store.proprio(2), &[2.0, 3.0, 4.0, 5.0]);
    assert!(store.meta().episodes[0].success);
    assert_eq!(store.frame(0)[..3], [pixel(0, 0, 0, 0), pixel(0, 0, 0, 1), pixel(0, 0, 0, 2)]);
}

#[test]
fn images_smaller_than_the_store_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let pickle = tmp.path().join("small.pickle");
    write_pickle(&pickle, &[2], 6, false);
    let out = tmp.path().join("store");
    let spec = spec(8, ProprioSource::None, 0, SuccessRule::None);
    let err = format!("{:#}", import_cortexbench(&pickle, &spec, &out).unwrap_err());
    assert!(err.contains("6×6") && err.contains("8×8"), "{err}");
    assert!(DemoStore::open(&out).is_err(), "no store is left behind");
}
