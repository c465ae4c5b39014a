//! The demo store: round trip, integrity errors, render checks, interrupted writes.

use coinbench_core::DemoKeep;
use std::path::Path;

use coinbench_demos::store::{
    gather_frames, inspect, partial_dir_of, DemoMeta, DemoRecipe, DemoSource, DemoStore, DemoWriter, EpisodeData,
    ExpertInfo, VERIFIED_FILE,
};
use serde_json::json;
use tch::Device;

const H: usize = 8;
const W: usize = 8;
const ACTION_DIM: usize = 2;
const PROPRIO_DIM: usize = 3;

fn meta() -> DemoMeta {
    let meta = DemoMeta::new(
        "metaworld-drawer-open",
        coinbench_core::Domain::Metaworld,
        [H, W, 3],
        ACTION_DIM,
        PROPRIO_DIM,
        json!({"camera": "corner", "width": 256, "shadowsize": 1024, "offsamples": 0}),
        ExpertInfo { name: "scripted".into(), quality: json!({"success_rate": 0.9}), weights_sha256: None },
        DemoSource::Generated,
    );
    DemoMeta { horizon: Some(150), ..meta }
}

/// Pixel value of frame `t` (global row) at byte `i`: distinct per frame and position.
fn pixel(t: usize, i: usize) -> u8 {
    ((t * 31 + i * 7) % 251) as u8
}

/// Writes episodes of the given lengths; row values encode the global row index.
fn write_store(dir: &Path, lengths: &[usize]) -> DemoStore {
    write_store_with(dir, lengths, meta())
}

fn write_store_with(dir: &Path, lengths: &[usize], meta: DemoMeta) -> DemoStore {
    let mut writer = DemoWriter::create(dir, meta).unwrap();
    let mut row = 0;
    for (e, &len) in lengths.iter().enumerate() {
        let rows: Vec<usize> = (row..row + len).collect();
        let frames: Vec<u8> = rows.iter().flat_map(|&t| (0..H * W * 3).map(move |i| pixel(t, i))).collect();
        let actions: Vec<f32> = rows.iter().flat_map(|&t| [t as f32, -(t as f32)]).collect();
        let proprio: Vec<f32> = rows.iter().flat_map(|&t| [t as f32 + 0.5; PROPRIO_DIM]).collect();
        let rewards: Vec<f32> = rows.iter().map(|&t| t as f32 * 0.25).collect();
        let successes: Vec<bool> = rows.iter().map(|&t| t == row + len - 1).collect();
        writer
            .push_episode(&EpisodeData {
                seed: 100 + e as u64,
                init_state: &[e as f64, 1.5, -2.0],
                frames: &frames,
                actions: &actions,
                proprio: &proprio,
                rewards: &rewards,
                successes: &successes,
                success: true,
            })
            .unwrap();
        row += len;
    }
    writer.finish().unwrap()
}

#[test]
fn round_trip_keeps_every_array_and_record() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("demos");
    let written = write_store(&dir, &[3, 5, 2]);
    assert!(!partial_dir_of(&dir).exists(), "the partial directory is renamed away");
    let store = DemoStore::open(&dir).unwrap();
    assert_eq!(store.meta(), written.meta());
    assert_eq!(store.num_episodes(), 3);
    assert_eq!(store.num_frames(), 10);
    assert_eq!(store.episode_range(0), 0..3);
    assert_eq!(store.episode_range(1), 3..8);
    assert_eq!(store.episode_range(2), 8..10);
    assert_eq!(store.episode_of(7), 1);
    assert_eq!(store.episode_of(8), 2);
    assert_eq!(store.episode_start_of(5), 3);
    for t in 0..10 {
        let expected: Vec<u8> = (0..H * W * 3).map(|i| pixel(t, i)).collect();
        assert_eq!(store.frame(t), &expected[..], "frame {t}");
        assert_eq!(store.action(t), &[t as f32, -(t as f32)]);
        assert_eq!(store.proprio(t), &[t as f32 + 0.5; PROPRIO_DIM]);
        assert_eq!(store.rewards()[t], t as f32 * 0.25);
    }
    assert!(store.successes()[2]);
    assert!(!store.successes()[1]);
    let episodes = &store.meta().episodes;
    assert_eq!(episodes[1].seed, 101);
    assert_eq!(episodes[1].len, 5);
    assert_eq!(episodes[1].init_state, vec![1.0, 1.5, -2.0]);
    assert!((episodes[0].ret - (0.0 + 0.25 + 0.5)).abs() < 1e-9);
    store.verify().unwrap();

    let gathered = gather_frames(&store, &[9, 0, 4], Device::Cpu);
    assert_eq!(gathered.size(), [3, H as i64, W as i64, 3]);
    assert_eq!(gathered.kind(), tch::Kind::Uint8);
    let bytes = Vec::<u8>::try_from(&gathered.view([-1])).unwrap();
    let expected: Vec<u8> = [9usize, 0, 4].iter().flat_map(|&t| store.frame(t).to_vec()).collect();
    assert_eq!(bytes, expected);

    let summary = inspect(&store);
    assert!(summary.contains("episodes     3"), "{summary}");
    assert!(summary.contains("checksums    ok"), "{summary}");
    assert!(summary.contains("scripted"), "{summary}");
    assert!(summary.contains("shadowsize"), "{summary}");
}

#[test]
fn truncated_frames_are_refused_with_the_file_and_the_fix() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("demos");
    write_store(&dir, &[3, 2]);
    let frames = dir.join("frames.u8");
    let len = std::fs::metadata(&frames).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&frames).unwrap().set_len(len - 10).unwrap();
    let err = format!("{:#}", DemoStore::open(&dir).unwrap_err());
    assert!(err.contains("frames.u8"), "{err}");
    assert!(err.contains("truncated"), "{err}");
    assert!(err.contains("coinbench demos generate metaworld-drawer-open"), "{err}");
}

#[test]
fn corrupt_small_array_is_caught_on_open() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("demos");
    write_store(&dir, &[4]);
    let path = dir.join("actions.f32");
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[5] ^= 0xff;
    std::fs::write(&path, bytes).unwrap();
    let err = format!("{:#}", DemoStore::open(&dir).unwrap_err());
    assert!(err.contains("actions.f32") && err.contains("corrupt") && err.contains("sha256"), "{err}");
}

#[test]
fn corrupt_frames_are_caught_by_verify_and_inspect() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("demos");
    write_store(&dir, &[4]);
    let path = dir.join("frames.u8");
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[17] ^= 0x01;
    std::fs::write(&path, bytes).unwrap();
    // Same size: opening stays fast and succeeds, the hash check finds it.
    let store = DemoStore::open(&dir).unwrap();
    let err = format!("{:#}", store.verify().unwrap_err());
    assert!(err.contains("frames.u8") && err.contains("corrupt"), "{err}");
    assert!(inspect(&store).contains("checksums    FAILED"));
}

#[test]
fn frames_are_verified_once_per_state_of_the_files() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("demos");
    write_store(&dir, &[4]);
    let store = DemoStore::open(&dir).unwrap();
    store.verify_once().unwrap();
    assert!(dir.join(VERIFIED_FILE).is_file(), "a verified store is stamped");
    // A flipped byte, same size: the next run's check hashes again and refuses it.
    let path = dir.join("frames.u8");
    let mut bytes = std::fs::read(&path).unwrap();
    let mtime = std::fs::metadata(&path).unwrap().modified().unwrap();
    bytes[17] ^= 0x01;
    std::fs::write(&path, &bytes).unwrap();
    let store = DemoStore::open(&dir).unwrap();
    let err = format!("{:#}", store.verify_once().unwrap_err());
    assert!(err.contains("frames.u8") && err.contains("corrupt"), "{err}");
    // The stamp is what saves the hashing: with the old size and time put back, the
    // change is not looked for (the stamp trusts size + mtime, as make does).
    std::fs::File::options().write(true).open(&path).unwrap().set_modified(mtime).unwrap();
    DemoStore::open(&dir).unwrap().verify_once().unwrap();
}

#[test]
fn missing_or_broken_meta_gives_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let err = format!("{:#}", DemoStore::open(&tmp.path().join("nothing")).unwrap_err());
    assert!(err.contains("no demo store") && err.contains("coinbench demos generate"), "{err}");

    let dir = tmp.path().join("demos");
    write_store(&dir, &[2]);
    std::fs::write(dir.join("meta.json"), "{ not json").unwrap();
    let err = format!("{:#}", DemoStore::open(&dir).unwrap_err());
    assert!(err.contains("meta.json"), "{err}");
}

/// A run's wanted demos, without action noise.
fn recipe<'a>(
    episodes: usize,
    horizon: usize,
    keep: DemoKeep,
    expert: &'a str,
    weights: Option<&'a str>,
) -> DemoRecipe<'a> {
    DemoRecipe { episodes, horizon, keep, expert, expert_weights: weights, action_noise: 0.0 }
}

#[test]
fn an_imported_store_with_fewer_episodes_than_the_run_asks_for_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let imported = DemoMeta { source: DemoSource::Imported { from: "/data/pen.pickle".into(), set: None }, ..meta() };
    let store = write_store_with(&tmp.path().join("demos"), &[2, 3, 2], imported);
    // Its expert and horizon are CortexBench's: not compared. Its size is.
    store.require_generated_like(&recipe(3, 500, DemoKeep::Successful, "sac", None), "paper").unwrap();
    let err = format!(
        "{:#}",
        store.require_generated_like(&recipe(25, 500, DemoKeep::Successful, "sac", None), "paper").unwrap_err()
    );
    assert!(err.contains("holds 3 episodes imported from /data/pen.pickle, the preset `paper` asks for 25"), "{err}");
    assert!(inspect(&store).contains("CortexBench's renderer"), "{}", inspect(&store));
}

#[test]
fn a_store_recorded_with_other_action_noise_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    // A store from before the noise was recorded had none.
    let plain = write_store(&tmp.path().join("plain"), &[2]);
    plain.require_generated_like(&recipe(1, 150, DemoKeep::Successful, "scripted", None), "smoke").unwrap();
    let noisy = DemoRecipe { action_noise: 0.03, ..recipe(1, 150, DemoKeep::Successful, "scripted", None) };
    let err = format!("{:#}", plain.require_generated_like(&noisy, "smoke").unwrap_err());
    assert!(err.contains("recorded with action noise 0, the task's spec says 0.03"), "{err}");
    let dart = write_store_with(&tmp.path().join("dart"), &[2], DemoMeta { action_noise: Some(0.03), ..meta() });
    dart.require_generated_like(&noisy, "smoke").unwrap();
}

#[test]
fn a_store_of_another_size_horizon_or_expert_is_refused_not_reused() {
    let tmp = tempfile::tempdir().unwrap();
    let store = write_store(&tmp.path().join("demos"), &[2, 3]);
    store.require_generated_like(&recipe(2, 150, DemoKeep::Successful, "scripted", None), "smoke").unwrap();
    let err = format!(
        "{:#}",
        store.require_generated_like(&recipe(25, 500, DemoKeep::Successful, "sac", Some("b0b0")), "paper").unwrap_err()
    );
    assert!(err.contains("holds 2 demos, the run wants 25"), "{err}");
    assert!(err.contains("cut at horizon 150, the run uses horizon 500"), "{err}");
    assert!(err.contains("expert is `scripted`, the task's is `sac`"), "{err}");
    assert!(err.contains("--preset paper --force"), "{err}");
    // A store that kept every episode is not one of successes only (nor the other way).
    let all = write_store_with(&tmp.path().join("all"), &[2, 3], DemoMeta { keep: Some(DemoKeep::All), ..meta() });
    all.require_generated_like(&recipe(2, 150, DemoKeep::All, "scripted", None), "smoke").unwrap();
    let err = format!(
        "{:#}",
        all.require_generated_like(&recipe(2, 150, DemoKeep::Successful, "scripted", None), "smoke").unwrap_err()
    );
    assert!(err.contains("it kept All episodes, the task's spec keeps Successful ones"), "{err}");
}

#[test]
fn a_store_made_before_its_learned_expert_was_retrained_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let sac = |weights: Option<&str>| DemoMeta {
        expert: ExpertInfo { name: "sac".into(), quality: json!(null), weights_sha256: weights.map(String::from) },
        ..meta()
    };
    let store = write_store_with(&tmp.path().join("demos"), &[2], sac(Some("a1a1")));
    store.require_generated_like(&recipe(1, 150, DemoKeep::Successful, "sac", Some("a1a1")), "smoke").unwrap();
    let err = format!(
        "{:#}",
        store.require_generated_like(&recipe(1, 150, DemoKeep::Successful, "sac", Some("c2c2")), "smoke").unwrap_err()
    );
    assert!(err.contains("sha256 a1a1") && err.contains("sha256 c2c2") && err.contains("retrained"), "{err}");
    assert!(err.contains("--force"), "the message says how to regenerate: {err}");
    // A store from before weights were recorded cannot show it was made by these weights.
    let old = write_store_with(&tmp.path().join("old"), &[2], sac(None));
    let err = format!(
        "{:#}",
        old.require_generated_like(&recipe(1, 150, DemoKeep::Successful, "sac", Some("c2c2")), "smoke").unwrap_err()
    );
    assert!(err.contains("(unrecorded)"), "{err}");
}

#[test]
fn render_mismatch_is_refused_naming_the_keys() {
    let tmp = tempfile::tempdir().unwrap();
    let store = write_store(&tmp.path().join("demos"), &[2]);
    store.require_render(&json!({"camera": "corner", "width": 256.0, "shadowsize": 1024, "offsamples": 0})).unwrap();
    let err = format!(
        "{:#}",
        store
            .require_render(&json!({"camera": "corner", "width": 256, "shadowsize": 4096, "shadows": false}))
            .unwrap_err()
    );
    assert!(err.contains("`shadowsize` (demos: 1024, now: 4096)"), "{err}");
    assert!(err.contains("`offsamples`"), "{err}");
    assert!(err.contains("`shadows`"), "{err}");
    assert!(!err.contains("`camera`"), "{err}");
    assert!(err.contains("regenerate the demos") && err.contains("preset"), "{err}");
}

#[test]
fn an_unfinished_store_never_opens() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("demos");
    let mut writer = DemoWriter::create(&dir, meta()).unwrap();
    let frames = vec![0u8; 2 * H * W * 3];
    writer
        .push_episode(&EpisodeData {
            seed: 1,
            init_state: &[],
            frames: &frames,
            actions: &[0.0; 4],
            proprio: &[0.0; 6],
            rewards: &[0.0; 2],
            successes: &[false; 2],
            success: false,
        })
        .unwrap();
    drop(writer); // interrupted before finish()
    assert!(!dir.exists());
    let err = format!("{:#}", DemoStore::open(&dir).unwrap_err());
    assert!(err.contains("interrupted"), "{err}");
    let err = format!("{:#}", DemoStore::open(&partial_dir_of(&dir)).unwrap_err());
    assert!(err.contains("unfinished"), "{err}");

    // A new writer discards the stale partial directory and completes.
    write_store(&dir, &[2]);
    assert!(DemoStore::open(&dir).is_ok());
    assert!(DemoWriter::create(&dir, meta()).is_err(), "an existing store is never overwritten");
}

#[test]
fn episodes_with_inconsistent_arrays_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let mut writer = DemoWriter::create(&tmp.path().join("demos"), meta()).unwrap();
    let frames = vec![0u8; 2 * H * W * 3];
    let err = writer
        .push_episode(&EpisodeData {
            seed: 1,
            init_state: &[],
            frames: &frames,
            actions: &[0.0; 3],
            proprio: &[0.0; 6],
            rewards: &[0.0; 2],
            successes: &[false; 2],
            success: false,
        })
        .unwrap_err();
    assert!(err.to_string().contains("actions has 3 values, expected 4"), "{err}");
}
