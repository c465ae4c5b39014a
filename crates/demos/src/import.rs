//! CortexBench import: a demo pickle of the public sets (a list of path dicts) made
//! into a demo store, for users who have the pickles; the harness makes its own demos
//! otherwise.

use std::borrow::Cow;
use std::path::Path;

use anyhow::{bail, Context, Result};
use coinbench_core::protocol::center_crop;
use coinbench_core::{Domain, RenderSettings, SuccessRule, TaskSpec};

use crate::store::{DemoMeta, DemoSource, DemoStore, DemoWriter, EpisodeData, ExpertInfo, SetOrigin};

/// Imports a CortexBench pickle as the demo store `dir` of `spec` (the task as the
/// preset runs it). The pickle's images must have been rendered the way the preset
/// evaluates (camera, 256×256), with `render`.
pub fn import_demos(dir: &Path, spec: &TaskSpec, render: &RenderSettings, pickle: &Path) -> Result<DemoStore> {
    anyhow::ensure!(!dir.exists(), "{} already exists; remove it to import again", dir.display());
    std::fs::create_dir_all(dir.parent().context("demo dir has a parent")?)?;
    import_cortexbench(pickle, &ImportSpec::for_task(spec, render), dir)
}

/// Where a CortexBench path keeps the domain's proprio.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ProprioSource {
    /// The domain has none (DMC).
    None,
    /// The first `proprio_dim` columns of `env_infos[key]`.
    EnvInfo(String),
    /// The first `proprio_dim` columns of `observations` (MetaWorld's state starts with
    /// hand xyz + gripper, what `gripper_proprio` holds).
    Observations,
}

impl ProprioSource {
    /// Where CortexBench's `train_loop.py` reads the proprio of a suite's pickles
    /// (`env_infos[proprio_key]`, `proprio_key` from `{Adroit,Metaworld,DMC}_BC_config.yaml`:
    /// `proprio`, `gripper_proprio`, none), then what older pickles of the suite hold
    /// instead (mjrl's Adroit paths: `qp`, the hand qpos; MetaWorld: the observation's
    /// first columns). The first one a path has is used.
    pub fn cortexbench(domain: Domain) -> Vec<ProprioSource> {
        match domain {
            Domain::Adroit => vec![ProprioSource::EnvInfo("proprio".into()), ProprioSource::EnvInfo("qp".into())],
            Domain::Metaworld => vec![ProprioSource::EnvInfo("gripper_proprio".into()), ProprioSource::Observations],
            Domain::Dmc => vec![ProprioSource::None],
        }
    }

    /// `(kind, key)` as the Python reader takes it.
    fn as_pair(&self) -> (&'static str, &str) {
        match self {
            ProprioSource::None => ("none", ""),
            ProprioSource::EnvInfo(key) => ("env_info", key.as_str()),
            ProprioSource::Observations => ("observations", ""),
        }
    }
}

/// What the importer needs to know about the task beyond the pickle itself.
#[derive(Clone, Debug)]
pub struct ImportSpec {
    pub task: String,
    pub domain: coinbench_core::Domain,
    /// Stored frames are `frame_size × frame_size × 3`; larger images are centre-cropped.
    pub frame_size: usize,
    /// Where to read the proprio, in order of preference ([`ProprioSource::cortexbench`]).
    pub proprio: Vec<ProprioSource>,
    pub proprio_dim: usize,
    /// The task's action size, which every path's actions must have.
    pub action_dim: usize,
    /// Render settings the pickle's images correspond to (the task's evaluation settings).
    pub render: serde_json::Value,
    /// How an episode's success follows from its per-step flags (the task's rule; a
    /// return-scored task's episodes are recorded as not successful).
    pub success_rule: SuccessRule,
    pub expert_name: String,
    /// Keep only the first `first` paths, as CortexBench's `train_loop.py` does with
    /// `demo_paths[:num_demos]` (None: every path of the pickle).
    pub first: Option<usize>,
    /// The public set the pickle belongs to, recorded in the store.
    pub set: Option<SetOrigin>,
}

impl ImportSpec {
    /// What a CortexBench pickle of `spec`'s task (as the preset runs it) is imported as:
    /// 224×224 frames (the crop), the suite's proprio key, `render` recorded as the
    /// settings the frames correspond to.
    pub fn for_task(spec: &TaskSpec, render: &RenderSettings) -> ImportSpec {
        ImportSpec {
            task: spec.id.clone(),
            domain: spec.domain,
            frame_size: coinbench_core::protocol::CROP,
            proprio: ProprioSource::cortexbench(spec.domain),
            action_dim: spec.action_dim,
            proprio_dim: spec.proprio.dim,
            render: render.describe(spec),
            success_rule: spec.success_rule,
            expert_name: "cortexbench".into(),
            first: None,
            set: None,
        }
    }
}

/// A path's T×H×W×3 images as `size`×`size` frames: as they are, or centre-cropped
/// when larger and square (the crop generated demos and evaluation frames get).
fn frames_at_size<'a>(images: &'a [u8], shape: &[usize], size: usize, path: &str) -> Result<Cow<'a, [u8]>> {
    let (h, w) = (shape[1], shape[2]);
    if shape[3] != 3 {
        bail!("{path}: images are {shape:?}, not T×H×W×3");
    }
    if h < size || w < size || (h > size) != (w > size) {
        bail!("{path}: images are {h}×{w}; the store needs {size}×{size} (larger square images are centre-cropped)");
    }
    if h == size && w == size {
        return Ok(Cow::Borrowed(images));
    }
    let frames = images.chunks_exact(h * w * 3).flat_map(|frame| center_crop(frame, h, w, size));
    Ok(Cow::Owned(frames.collect()))
}

/// What an imported store records: CortexBench's expert, the pickle it came from.
fn imported_meta(spec: &ImportSpec, pickle: &str, action_dim: usize) -> DemoMeta {
    let size = spec.frame_size;
    let expert = ExpertInfo { name: spec.expert_name.clone(), quality: serde_json::Value::Null, weights_sha256: None };
    // A set's pickle was unpacked to a scratch file: the archive and entry say where it is.
    let from = match &spec.set {
        Some(origin) => format!("{} ({})", origin.archive, origin.entry),
        None => pickle.to_string(),
    };
    let source = DemoSource::Imported { from, set: spec.set.clone() };
    DemoMeta::new(
        &spec.task,
        spec.domain,
        [size, size, 3],
        action_dim,
        spec.proprio_dim,
        spec.render.clone(),
        expert,
        source,
    )
}

/// What an import records in place of an expert's quality: the pickle's episodes, how
/// many succeeded, and where their proprio was read.
fn import_record(
    paths_in_pickle: usize,
    episodes: usize,
    successful: usize,
    proprio: std::collections::BTreeSet<String>,
) -> serde_json::Value {
    serde_json::json!({
        "paths_in_pickle": paths_in_pickle,
        "episodes": episodes,
        "successful": successful,
        "success_rate": successful as f64 / episodes as f64,
        "seeds": "episode index in the pickle (CortexBench records none)",
        "proprio": proprio.into_iter().collect::<Vec<_>>(),
    })
}

/// How many of a pickle's `in_pickle` paths are imported: the `first` asked for, or all.
fn paths_to_import(in_pickle: usize, first: Option<usize>, pickle: &str) -> Result<usize> {
    match first {
        Some(first) if first > in_pickle => {
            bail!("{pickle} holds {in_pickle} paths, fewer than the {first} demos asked for")
        }
        Some(first) => Ok(first),
        None => Ok(in_pickle),
    }
}

/// Reads a CortexBench pickle (a list of path dicts: `images` T×H×W×3 uint8, `actions`,
/// `rewards`, `observations`, `env_infos`) into a new store at `out`.
///
/// The pickles record no reset seeds: an episode's seed is its index in the pickle, and
/// its initial state is `observations[0]` (the task's full state vector). Per-step
/// success comes from `env_infos['success']` or `env_infos['goal_achieved']` when present.
pub fn import_cortexbench(pickle: &Path, spec: &ImportSpec, out: &Path) -> Result<DemoStore> {
    use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray4, PyUntypedArrayMethods};
    use pyo3::prelude::*;

    let pickle_text = pickle.display().to_string();
    if !pickle.is_file() {
        bail!("CortexBench pickle {pickle_text} not found");
    }
    let proprio_sources: Vec<(&str, &str)> = spec.proprio.iter().map(ProprioSource::as_pair).collect();
    let size = spec.frame_size;
    let imported = coinbench_sim::python::with_python(|py| -> PyResult<Result<DemoStore>> {
        let module = py.import("coinbench_envs.importers")?;
        let paths = module.call_method1("load_paths", (pickle_text.as_str(),))?;
        let in_pickle: usize = paths.len()?;
        let count = match paths_to_import(in_pickle, spec.first, &pickle_text) {
            Ok(count) => count,
            Err(e) => return Ok(Err(e)),
        };
        let mut writer: Option<DemoWriter> = None;
        let mut successes_kept = 0usize;
        let mut proprio_read_from = std::collections::BTreeSet::new();
        for index in 0..count {
            let episode = module.call_method1(
                "episode_arrays",
                (paths.get_item(index)?, proprio_sources.clone(), spec.proprio_dim, index),
            )?;
            let images: PyReadonlyArray4<u8> = episode.get_item("images")?.extract()?;
            let actions: PyReadonlyArray2<f32> = episode.get_item("actions")?.extract()?;
            let proprio: PyReadonlyArray2<f32> = episode.get_item("proprio")?.extract()?;
            let rewards: PyReadonlyArray1<f32> = episode.get_item("rewards")?.extract()?;
            let flags: PyReadonlyArray1<bool> = episode.get_item("success")?.extract()?;
            let init_state: Vec<f64> = episode.get_item("init_state")?.extract()?;
            let source: String = episode.get_item("proprio_source")?.extract()?;
            proprio_read_from.insert(source);
            let shape = images.shape().to_vec();
            let action_dim = actions.shape()[1];
            let result = (|| -> Result<()> {
                let where_ = format!("path {index} of {pickle_text}");
                anyhow::ensure!(
                    action_dim == spec.action_dim,
                    "{where_}: its actions have {action_dim} values, the task `{}` takes {}: is the pickle of another task?",
                    spec.task,
                    spec.action_dim
                );
                let frames_all = images.as_slice().context("images are not contiguous")?;
                let frames = frames_at_size(frames_all, &shape, size, &where_)?;
                let successes: Vec<bool> = flags.as_slice().context("success flags")?.to_vec();
                let success = spec.success_rule.episode_succeeded(&successes);
                if writer.is_none() {
                    writer = Some(DemoWriter::create(out, imported_meta(spec, &pickle_text, action_dim))?);
                }
                let writer = writer.as_mut().unwrap();
                writer
                    .push_episode(&EpisodeData {
                        seed: index as u64,
                        init_state: &init_state,
                        frames: &frames,
                        actions: actions.as_slice().context("actions")?,
                        proprio: proprio.as_slice().context("proprio")?,
                        rewards: rewards.as_slice().context("rewards")?,
                        successes: &successes,
                        success,
                    })
                    .with_context(|| format!("path {index} of {pickle_text}"))?;
                successes_kept += success as usize;
                Ok(())
            })();
            if let Err(e) = result {
                return Ok(Err(e));
            }
        }
        let Some(mut writer) = writer else {
            return Ok(Err(anyhow::anyhow!("{pickle_text} holds no paths")));
        };
        writer.set_expert_quality(import_record(in_pickle, count, successes_kept, proprio_read_from));
        Ok(writer.finish())
    })?;
    imported
}
