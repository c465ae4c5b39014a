//! CortexBench pickle import: a pickle written here in exactly CortexBench's layout.

use coinbench_core::{Domain, SuccessRule};
use coinbench_demos::import::{import_cortexbench, ImportSpec, ProprioSource};
use coinbench_demos::store::{DemoSource, DemoStore};
use serde_json::json;

#[path = "support/cortexbench_pickles.rs"]
mod cortexbench_pickles;
use cortexbench_pickles::{pixel, write_pickle};

fn spec(frame_size: usize, domain: Domain, proprio_dim: usize, rule: SuccessRule) -> ImportSpec {
    ImportSpec {
        task: "adroit-pen".into(),
        domain,
        frame_size,
        proprio: ProprioSource::cortexbench(domain),
        proprio_dim,
        action_dim: 2,
        render: json!({"camera": "vil_camera", "width": 256}),
        success_rule: rule,
        expert_name: "cortexbench".into(),
        first: None,
        set: None,
    }
}

#[test]
fn adroit_pickle_imports_with_centre_crop_and_cortexbenchs_proprio_key() {
    let tmp = tempfile::tempdir().unwrap();
    let pickle = tmp.path().join("pen.pickle");
    write_pickle(&pickle, &[5, 4], 12, false, "proprio");
    let out = tmp.path().join("store");
    let spec = spec(8, Domain::Adroit, 24, SuccessRule::GoalSteps { more_than: 2 });
    import_cortexbench(&pickle, &spec, &out).unwrap();

    let store = DemoStore::open(&out).unwrap();
    store.verify().unwrap();
    let meta = store.meta();
    assert_eq!(meta.frame_shape, [8, 8, 3]);
    assert_eq!(meta.action_dim, 2);
    assert_eq!(meta.proprio_dim, 24);
    assert!(matches!(&meta.source, DemoSource::Imported { from, .. } if from.ends_with("pen.pickle")));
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
    assert_eq!(meta.expert.quality["proprio"], json!(["env_infos['proprio']"]), "the store says where it read it");

    // An older pickle keeps the hand qpos under mjrl's `qp`: read from there, and said so.
    let legacy = tmp.path().join("legacy.pickle");
    write_pickle(&legacy, &[3], 8, false, "qp");
    let store = import_cortexbench(&legacy, &spec, &tmp.path().join("legacy")).unwrap();
    assert!((store.proprio(1)[3] - 1.3).abs() < 1e-6);
    assert_eq!(store.meta().expert.quality["proprio"], json!(["env_infos['qp']"]));
    // Neither: the error names what was tried.
    let bare = tmp.path().join("bare.pickle");
    write_pickle(&bare, &[3], 8, false, "-");
    let err = format!("{:#}", import_cortexbench(&bare, &spec, &tmp.path().join("bare")).unwrap_err());
    assert!(err.contains("no proprio: tried env_infos['proprio'], env_infos['qp']"), "{err}");
}

#[test]
fn a_pickle_of_another_action_size_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let pickle = tmp.path().join("pen.pickle");
    write_pickle(&pickle, &[3], 8, false, "proprio");
    let spec = ImportSpec { action_dim: 24, ..spec(8, Domain::Adroit, 24, SuccessRule::None) };
    let err = format!("{:#}", import_cortexbench(&pickle, &spec, &tmp.path().join("store")).unwrap_err());
    assert!(err.contains("actions have 2 values, the task `adroit-pen` takes 24"), "{err}");
    assert!(DemoStore::open(&tmp.path().join("store")).is_err(), "no store is left behind");
}

#[test]
fn dmc_pickle_has_no_proprio() {
    let tmp = tempfile::tempdir().unwrap();
    let pickle = tmp.path().join("walker.pickle");
    write_pickle(&pickle, &[4], 8, false, "-");
    let spec = ImportSpec { task: "dmc-walker-walk".into(), ..spec(8, Domain::Dmc, 0, SuccessRule::None) };
    let store = import_cortexbench(&pickle, &spec, &tmp.path().join("store")).unwrap();
    assert_eq!(store.meta().proprio_dim, 0);
    assert_eq!(store.num_frames(), 4);
    assert!(store.proprio(2).is_empty());
}

#[test]
fn metaworld_pickle_takes_cortexbenchs_gripper_proprio_or_the_observation() {
    let tmp = tempfile::tempdir().unwrap();
    let pickle = tmp.path().join("drawer.pickle");
    write_pickle(&pickle, &[3], 8, true, "gripper_proprio");
    let mut spec = spec(8, Domain::Metaworld, 4, SuccessRule::FinalStep);
    spec.task = "metaworld-drawer-open".into();
    let store = import_cortexbench(&pickle, &spec, &tmp.path().join("store")).unwrap();
    // CortexBench's `gripper_proprio` (here the qp rows, 0.1·i + t), not the observation.
    let expected = [2.0f32, 2.1, 2.2, 2.3];
    assert!(store.proprio(2).iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-6), "{:?}", store.proprio(2));
    // A pickle without it: the observation's first columns (hand xyz + gripper).
    let plain = tmp.path().join("plain.pickle");
    write_pickle(&plain, &[3], 8, true, "-");
    let store = import_cortexbench(&plain, &spec, &tmp.path().join("plain")).unwrap();
    assert_eq!(store.proprio(2), &[2.0, 3.0, 4.0, 5.0]);
    assert!(store.meta().episodes[0].success);
    assert_eq!(store.frame(0)[..3], [pixel(0, 0, 0, 0), pixel(0, 0, 0, 1), pixel(0, 0, 0, 2)]);
}

#[test]
fn images_smaller_than_the_store_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let pickle = tmp.path().join("small.pickle");
    write_pickle(&pickle, &[2], 6, false, "-");
    let out = tmp.path().join("store");
    let spec = spec(8, Domain::Dmc, 0, SuccessRule::None);
    let err = format!("{:#}", import_cortexbench(&pickle, &spec, &out).unwrap_err());
    assert!(err.contains("6×6") && err.contains("8×8"), "{err}");
    assert!(DemoStore::open(&out).is_err(), "no store is left behind");
}

/// CortexBench trains on `demo_paths[:num_demos]`: the first paths, in the pickle's order;
/// a pickle with fewer than asked for is refused, leaving nothing.
#[test]
fn only_the_first_paths_are_kept_and_too_few_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let pickle = tmp.path().join("walker.pickle");
    write_pickle(&pickle, &[4, 3, 5], 8, false, "-");
    let first_two = ImportSpec { first: Some(2), ..spec(8, Domain::Dmc, 0, SuccessRule::None) };
    let store = import_cortexbench(&pickle, &first_two, &tmp.path().join("store")).unwrap();
    let lengths: Vec<usize> = store.meta().episodes.iter().map(|e| e.len).collect();
    assert_eq!(lengths, [4, 3]);
    assert_eq!((store.meta().expert.quality["paths_in_pickle"].as_u64(), store.action(4)), (Some(3), &[10.0, 0.0][..]));
    let four = ImportSpec { first: Some(4), ..first_two };
    let err = format!("{:#}", import_cortexbench(&pickle, &four, &tmp.path().join("four")).unwrap_err());
    assert!(err.contains("holds 3 paths, fewer than the 4 demos asked for"), "{err}");
    assert!(!tmp.path().join("four").exists() && !tmp.path().join("four.partial").exists());
}
