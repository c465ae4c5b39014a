//! The camera is part of a demo store's render settings: MetaWorld's specs moved from
//! metaworld's `corner` camera turned 180° to CortexBench's `top_cap2`, and a store
//! made before must be refused by name, with the command that regenerates it.

use std::path::Path;

use coinbench_core::{all_tasks, Domain, RenderSettings, TaskSpec};
use coinbench_demos::store::{DemoMeta, DemoSource, DemoStore, DemoWriter, EpisodeData, ExpertInfo};
use serde_json::json;

const CROP: usize = 4;
const STEPS: usize = 2;

/// A one-episode store of `spec`'s task whose meta records `render`.
fn store_rendered_with(dir: &Path, spec: &TaskSpec, render: serde_json::Value) -> DemoStore {
    let expert = ExpertInfo { name: spec.expert.clone(), quality: json!(null), weights_sha256: None };
    let meta = DemoMeta::for_task(spec, CROP, render, expert, DemoSource::Generated);
    let mut writer = DemoWriter::create(dir, DemoMeta { horizon: Some(spec.horizon), ..meta }).unwrap();
    writer
        .push_episode(&EpisodeData {
            seed: 100,
            init_state: &[0.0, 1.0],
            frames: &[7u8; STEPS * CROP * CROP * 3],
            actions: &vec![0.25f32; STEPS * spec.action_dim],
            proprio: &vec![0.5f32; STEPS * spec.proprio.dim],
            rewards: &[0.0; STEPS],
            successes: &[false, true],
            success: true,
        })
        .unwrap();
    writer.finish().unwrap()
}

#[test]
fn metaworld_tasks_render_from_top_cap2_upright() {
    let metaworld: Vec<TaskSpec> = all_tasks().unwrap().into_iter().filter(|t| t.domain == Domain::Metaworld).collect();
    assert_eq!(metaworld.len(), 5);
    for spec in &metaworld {
        assert_eq!(spec.camera.to_string(), "top_cap2", "{}", spec.id);
        assert!(!spec.rotate_180, "{}: mujoco's Renderer draws top_cap2 upright", spec.id);
    }
}

#[test]
fn a_store_from_the_old_corner_camera_is_refused_naming_the_camera_and_the_fix() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = TaskSpec::load("metaworld-drawer-open").unwrap();
    let render = RenderSettings::full(256);
    let now = render.describe(&spec);
    let mut before = now.clone();
    before["camera"] = json!("corner");
    before["rotate_180"] = json!(true);

    let old = store_rendered_with(&tmp.path().join("old"), &spec, before);
    let err = format!("{:#}", old.require_render(&now).unwrap_err());
    assert!(err.contains(r#"`camera` (demos: "corner", now: "top_cap2")"#), "{err}");
    assert!(err.contains("`rotate_180` (demos: true, now: false)"), "{err}");
    assert!(err.contains(&tmp.path().join("old").display().to_string()), "the message names the store: {err}");
    assert!(err.contains("coinbench demos generate metaworld-drawer-open") && err.contains("--force"), "{err}");
    // Only the camera differs: the quality settings are not named.
    for key in ["`width`", "`shadows`", "`reflections`", "`offsamples`"] {
        assert!(!err.contains(key), "{key} named: {err}");
    }

    // A store made from top_cap2 is accepted.
    let current = store_rendered_with(&tmp.path().join("current"), &spec, now.clone());
    current.require_render(&now).unwrap();
}

#[test]
fn a_store_records_whether_only_the_crop_was_drawn_and_is_refused_the_other_way() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = TaskSpec::load("dmc-cheetah-run").unwrap();
    let whole = RenderSettings::fast(256).describe(&spec);
    let viewport = RenderSettings::fast(256).with_crop_viewport(224).describe(&spec);

    let cropped_after = store_rendered_with(&tmp.path().join("whole"), &spec, whole.clone());
    let err = format!("{:#}", cropped_after.require_render(&viewport).unwrap_err());
    assert!(err.contains("`crop_viewport` (demos: null, now: 224)"), "{err}");
    cropped_after.require_render(&whole).unwrap();

    let drawn_cropped = store_rendered_with(&tmp.path().join("viewport"), &spec, viewport.clone());
    let err = format!("{:#}", drawn_cropped.require_render(&whole).unwrap_err());
    assert!(err.contains("`crop_viewport` (demos: 224, now: null)"), "{err}");
    drawn_cropped.require_render(&viewport).unwrap();
}
