//! The demo store: expert demonstrations on disk, frames memory-mapped.
//!
//! # On-disk format (schema version 1)
//!
//! A store is one directory holding six files:
//!
//! | file          | content                                                                  |
//! |---------------|--------------------------------------------------------------------------|
//! | `meta.json`   | [`DemoMeta`]: task, frame shape, dimensions, render settings, expert, episodes, checksums |
//! | `frames.u8`   | every frame of every episode, in episode order: `T_total × H × W × 3` bytes, RGB, row-major |
//! | `actions.f32` | `T_total × action_dim` f32, little-endian                                |
//! | `proprio.f32` | `T_total × proprio_dim` f32, little-endian (an empty file when the domain has none) |
//! | `rewards.f32` | `T_total` f32, little-endian                                             |
//! | `success.u8`  | `T_total` bytes, 0 or 1: the simulator's per-step success flag           |
//!
//! Row `t` of every array belongs to the same step: the frame and proprio the expert
//! observed, the action it took on them, the reward and success flag that action earned.
//! Episode `e` covers rows `sum(len_0..len_e) .. + len_e`, its lengths taken from
//! `meta.json`'s `episodes` (with each episode's seed, return, success and the
//! initial physical state the simulator was reset to).
//!
//! `meta.json`'s `files` records each array's byte count and sha256. [`DemoStore::open`]
//! checks every size against the shapes and the hashes of the small arrays (read in a
//! streaming pass, they are a few MB); `frames.u8` (gigabytes) is size-checked and mapped,
//! its hash checked by [`DemoStore::verify`] and by [`inspect`], so opening is fast and
//! corruption is still caught on demand.
//!
//! A store is written into `DIR.partial/` and renamed to `DIR` only when complete
//! ([`DemoWriter::finish`]): an interrupted generation never looks like a store.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use coinbench_core::f32s_from_le;
use memmap2::Mmap;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::{Device, Kind, Tensor};

/// The version of the on-disk layout this code reads and writes.
pub const SCHEMA_VERSION: u32 = 1;

pub const META_FILE: &str = "meta.json";
pub const FRAMES_FILE: &str = "frames.u8";
pub const ACTIONS_FILE: &str = "actions.f32";
pub const PROPRIO_FILE: &str = "proprio.f32";
pub const REWARDS_FILE: &str = "rewards.f32";
pub const SUCCESS_FILE: &str = "success.u8";
/// The stamp of [`DemoStore::verify_once`].
pub const VERIFIED_FILE: &str = ".verified.json";

/// How a run wants its generated demos made: what [`DemoStore::require_generated_like`]
/// compares a store's record with.
#[derive(Clone, Copy, Debug)]
pub struct DemoRecipe<'a> {
    pub episodes: usize,
    /// The horizon the run's episodes are cut at.
    pub horizon: usize,
    pub keep: coinbench_core::DemoKeep,
    pub expert: &'a str,
    /// sha256 of the task's learned expert's weights now (None: a scripted expert).
    pub expert_weights: Option<&'a str>,
    /// The spec's `demo_action_noise`.
    pub action_noise: f64,
}

/// Everything `meta.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DemoMeta {
    pub schema_version: u32,
    /// Task id, e.g. `metaworld-drawer-open`.
    pub task: String,
    pub domain: coinbench_core::Domain,
    /// `[H, W, 3]` of every stored frame (224×224×3 in practice: already centre-cropped).
    pub frame_shape: [usize; 3],
    pub action_dim: usize,
    /// 0 where the domain has no proprio (DMC).
    pub proprio_dim: usize,
    /// Camera and render settings the frames were made with; evaluation must use the same
    /// ([`DemoStore::require_render`]).
    pub render: serde_json::Value,
    pub expert: ExpertInfo,
    pub source: DemoSource,
    /// The episode horizon generated demos were cut at (the preset's cap of the task's);
    /// absent in imported stores.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub horizon: Option<usize>,
    /// Which of the expert's episodes were kept (the spec's `demo_keep`); absent in
    /// imported stores and in stores made before it was recorded, which kept what the
    /// specs then said: successes on success-scored tasks, every episode on the others.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keep: Option<coinbench_core::DemoKeep>,
    /// Std of the noise on the executed actions while the demos were recorded (the spec's
    /// `demo_action_noise`; the stored actions are the expert's clean ones). Absent in
    /// imported stores and in stores made before it was recorded, which had none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_noise: Option<f64>,
    /// The OpenGL implementation that rasterised the frames (Mesa's llvmpipe, or a GPU's
    /// driver): not bit for bit the same frames. Absent in imported stores and in stores
    /// made before it was recorded (llvmpipe, on the machines that made them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub renderer: Option<coinbench_sim::renderer::RendererInfo>,
    /// Filled by the writer, one record per episode in store order.
    #[serde(default)]
    pub episodes: Vec<EpisodeRecord>,
    /// Filled by the writer: byte count and sha256 of each array file.
    #[serde(default)]
    pub files: BTreeMap<String, FileRecord>,
}

impl DemoMeta {
    /// A header for a new store; episodes and checksums are added by [`DemoWriter`].
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        task: &str,
        domain: coinbench_core::Domain,
        frame_shape: [usize; 3],
        action_dim: usize,
        proprio_dim: usize,
        render: serde_json::Value,
        expert: ExpertInfo,
        source: DemoSource,
    ) -> Self {
        DemoMeta {
            schema_version: SCHEMA_VERSION,
            task: task.to_string(),
            domain,
            frame_shape,
            action_dim,
            proprio_dim,
            render,
            expert,
            source,
            horizon: None,
            keep: None,
            action_noise: None,
            renderer: None,
            episodes: Vec::new(),
            files: BTreeMap::new(),
        }
    }

    /// A header for a new store of `spec`'s task with `crop`×`crop` frames.
    pub fn for_task(
        spec: &coinbench_core::TaskSpec,
        crop: usize,
        render: serde_json::Value,
        expert: ExpertInfo,
        source: DemoSource,
    ) -> Self {
        DemoMeta::new(&spec.id, spec.domain, [crop, crop, 3], spec.action_dim, spec.proprio.dim, render, expert, source)
    }

    pub fn frame_bytes(&self) -> usize {
        self.frame_shape.iter().product()
    }

    pub fn num_frames(&self) -> usize {
        self.episodes.iter().map(|e| e.len).sum()
    }

    /// What to do about a broken or missing store, in words the user can act on.
    fn remedy(&self, dir: &Path) -> String {
        match &self.source {
            DemoSource::Generated => {
                format!("remove {} and regenerate it with `coinbench demos generate {}`", dir.display(), self.task)
            }
            DemoSource::Imported { set: Some(origin), .. } => {
                format!("remove {} and import it again with `{} --force`", dir.display(), origin.fetch_command())
            }
            DemoSource::Imported { from, set: None } => format!(
                "remove {} and re-import it with `coinbench demos import {} {}`",
                dir.display(),
                self.task,
                from
            ),
        }
    }
}

/// Who made the demos and how good they are (e.g. the scripted expert's success rate
/// over all attempts, of which only successes were kept).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExpertInfo {
    pub name: String,
    pub quality: serde_json::Value,
    /// A learned expert's weights file (sha256): a store made before the expert was
    /// retrained is not silently reused. None for scripted experts and imports.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights_sha256: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum DemoSource {
    /// Made by the harness's own experts through its own renderer.
    Generated,
    /// Read from an external data set; `from` is the file it came from.
    Imported {
        from: String,
        /// The public demo set the pickle is part of (None: a pickle imported on its own,
        /// with `coinbench demos import`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        set: Option<SetOrigin>,
    },
}

/// Where in a public demo set an imported store's pickle came from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SetOrigin {
    pub set: coinbench_core::DemoSet,
    pub suite: coinbench_core::Domain,
    /// The zip (or unpacked folder) the pickle was read from.
    pub archive: String,
    /// The zip's sha256 (None: read from an unpacked folder).
    pub archive_sha256: Option<String>,
    /// The pickle's path inside the archive (`adroit-expert-v1.0/pen-v0.pickle`).
    pub entry: String,
    pub pickle_sha256: String,
}

impl SetOrigin {
    /// The command that imports the set's suite again.
    pub fn fetch_command(&self) -> String {
        format!("coinbench demos fetch {} --suite {}", self.set, self.suite)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The seed the environment was reset with.
    pub seed: u64,
    /// Number of steps (rows) of the episode.
    pub len: usize,
    /// Sum of the episode's rewards.
    pub ret: f64,
    /// Whether the episode counts as a success under the task's metric.
    pub success: bool,
    /// The physical state the episode started from (for replay and checks).
    pub init_state: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileRecord {
    pub bytes: u64,
    pub sha256: String,
}

/// One episode handed to [`DemoWriter::push_episode`]; all arrays have one row per step.
#[derive(Clone, Copy, Debug)]
pub struct EpisodeData<'a> {
    pub seed: u64,
    pub init_state: &'a [f64],
    /// `T × H × W × 3` bytes.
    pub frames: &'a [u8],
    /// `T × action_dim`.
    pub actions: &'a [f32],
    /// `T × proprio_dim` (empty when the domain has none).
    pub proprio: &'a [f32],
    /// `T`.
    pub rewards: &'a [f32],
    /// `T`: the simulator's per-step success flag.
    pub successes: &'a [bool],
    /// The episode's success under the task's metric (the caller knows the rule:
    /// final step for MetaWorld, more than N steps for Adroit).
    pub success: bool,
}

/// An array file being written, hashed as it goes.
struct HashedFile {
    name: &'static str,
    out: BufWriter<File>,
    hasher: Sha256,
    bytes: u64,
}

impl HashedFile {
    fn create(dir: &Path, name: &'static str) -> Result<Self> {
        let path = dir.join(name);
        let file = File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
        Ok(HashedFile { name, out: BufWriter::with_capacity(1 << 20, file), hasher: Sha256::new(), bytes: 0 })
    }

    fn write(&mut self, data: &[u8]) -> Result<()> {
        self.out.write_all(data).with_context(|| format!("cannot write {}", self.name))?;
        self.hasher.update(data);
        self.bytes += data.len() as u64;
        Ok(())
    }

    fn write_f32(&mut self, values: &[f32]) -> Result<()> {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.write(&bytes)
    }

    fn finish(self) -> Result<(String, FileRecord)> {
        let file =
            self.out.into_inner().map_err(|e| e.into_error()).with_context(|| format!("cannot write {}", self.name))?;
        file.sync_all().with_context(|| format!("cannot sync {}", self.name))?;
        let record = FileRecord { bytes: self.bytes, sha256: hex::encode(self.hasher.finalize()) };
        Ok((self.name.to_string(), record))
    }
}

/// Writes a store into `DIR.partial/`; [`DemoWriter::finish`] makes it `DIR`.
pub struct DemoWriter {
    final_dir: PathBuf,
    partial_dir: PathBuf,
    meta: DemoMeta,
    frames: HashedFile,
    actions: HashedFile,
    proprio: HashedFile,
    rewards: HashedFile,
    success: HashedFile,
}

/// `DIR.partial`, beside `DIR`.
pub fn partial_dir_of(dir: &Path) -> PathBuf {
    let mut name = dir.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".partial");
    dir.with_file_name(name)
}

impl DemoWriter {
    /// Starts a store at `dir`. `meta.episodes` and `meta.files` are ignored (the writer
    /// fills them). Refuses if `dir` exists; a stale `dir.partial` from an interrupted
    /// run is discarded.
    pub fn create(dir: &Path, mut meta: DemoMeta) -> Result<Self> {
        if dir.exists() {
            bail!("{} already exists: remove it to write a new demo store there", dir.display());
        }
        if meta.frame_shape[2] != 3 || meta.frame_bytes() == 0 {
            bail!("frame shape {:?} is not H×W×3", meta.frame_shape);
        }
        meta.schema_version = SCHEMA_VERSION;
        meta.episodes.clear();
        meta.files.clear();
        let partial_dir = partial_dir_of(dir);
        if partial_dir.exists() {
            std::fs::remove_dir_all(&partial_dir)
                .with_context(|| format!("cannot remove the stale {}", partial_dir.display()))?;
        }
        std::fs::create_dir_all(&partial_dir).with_context(|| format!("cannot create {}", partial_dir.display()))?;
        Ok(DemoWriter {
            final_dir: dir.to_path_buf(),
            frames: HashedFile::create(&partial_dir, FRAMES_FILE)?,
            actions: HashedFile::create(&partial_dir, ACTIONS_FILE)?,
            proprio: HashedFile::create(&partial_dir, PROPRIO_FILE)?,
            rewards: HashedFile::create(&partial_dir, REWARDS_FILE)?,
            success: HashedFile::create(&partial_dir, SUCCESS_FILE)?,
            partial_dir,
            meta,
        })
    }

    pub fn meta(&self) -> &DemoMeta {
        &self.meta
    }

    /// Records the expert's measured quality (known only once generation is over).
    pub fn set_expert_quality(&mut self, quality: serde_json::Value) {
        self.meta.expert.quality = quality;
    }

    pub fn num_episodes(&self) -> usize {
        self.meta.episodes.len()
    }

    /// Appends one episode after checking that every array has one row per step.
    pub fn push_episode(&mut self, ep: &EpisodeData) -> Result<()> {
        let steps = ep.rewards.len();
        let index = self.meta.episodes.len();
        let expect = |what: &str, got: usize, want: usize| -> Result<()> {
            if got != want {
                bail!("episode {index}: {what} has {got} values, expected {want} for {steps} steps");
            }
            Ok(())
        };
        if steps == 0 {
            bail!("episode {index} has no steps");
        }
        expect("frames", ep.frames.len(), steps * self.meta.frame_bytes())?;
        expect("actions", ep.actions.len(), steps * self.meta.action_dim)?;
        expect("proprio", ep.proprio.len(), steps * self.meta.proprio_dim)?;
        expect("successes", ep.successes.len(), steps)?;
        self.frames.write(ep.frames)?;
        self.actions.write_f32(ep.actions)?;
        self.proprio.write_f32(ep.proprio)?;
        self.rewards.write_f32(ep.rewards)?;
        let flags: Vec<u8> = ep.successes.iter().map(|&s| s as u8).collect();
        self.success.write(&flags)?;
        self.meta.episodes.push(EpisodeRecord {
            seed: ep.seed,
            len: steps,
            ret: ep.rewards.iter().map(|&r| r as f64).sum(),
            success: ep.success,
            init_state: ep.init_state.to_vec(),
        });
        Ok(())
    }

    /// Writes `meta.json`, syncs everything and renames `DIR.partial` to `DIR`.
    pub fn finish(self) -> Result<DemoStore> {
        if self.meta.episodes.is_empty() {
            bail!("no episodes were written to {}", self.partial_dir.display());
        }
        let mut meta = self.meta;
        for file in [self.frames, self.actions, self.proprio, self.rewards, self.success] {
            let (name, record) = file.finish()?;
            meta.files.insert(name, record);
        }
        let meta_path = self.partial_dir.join(META_FILE);
        let text = serde_json::to_string_pretty(&meta)?;
        let mut file = File::create(&meta_path).with_context(|| format!("cannot create {}", meta_path.display()))?;
        file.write_all(text.as_bytes())?;
        file.sync_all()?;
        std::fs::rename(&self.partial_dir, &self.final_dir)
            .with_context(|| format!("cannot rename {} to {}", self.partial_dir.display(), self.final_dir.display()))?;
        if let Some(parent) = self.final_dir.parent() {
            // Persist the rename itself; failure here only weakens crash safety.
            if let Ok(dir) = File::open(parent) {
                let _ = dir.sync_all();
            }
        }
        DemoStore::open(&self.final_dir)
    }
}

/// An opened store: small arrays in memory, frames memory-mapped for random access
/// (`frame`) and read with `pread` for training batches (`gather_frames`).
pub struct DemoStore {
    dir: PathBuf,
    meta: DemoMeta,
    frames: Mmap,
    frames_file: File,
    actions: Vec<f32>,
    proprio: Vec<f32>,
    rewards: Vec<f32>,
    successes: Vec<bool>,
    /// `episode_starts[e]..episode_starts[e + 1]` are episode `e`'s rows.
    episode_starts: Vec<usize>,
}

impl std::fmt::Debug for DemoStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DemoStore")
            .field("dir", &self.dir)
            .field("task", &self.meta.task)
            .field("episodes", &self.meta.episodes.len())
            .finish()
    }
}

/// Reads a whole small file, hashing it, and checks it against its record.
fn read_checked(dir: &Path, meta: &DemoMeta, name: &str, want_bytes: u64) -> Result<Vec<u8>> {
    let record = check_size(dir, meta, name, want_bytes)?;
    let path = dir.join(name);
    let mut data = Vec::with_capacity(want_bytes as usize);
    File::open(&path)
        .and_then(|mut f| f.read_to_end(&mut data))
        .with_context(|| format!("cannot read {}", path.display()))?;
    let digest = coinbench_core::files::sha256_hex(&data);
    if digest != record.sha256 {
        return Err(corrupt(&path, &digest, &record.sha256, &meta.remedy(dir)));
    }
    Ok(data)
}

/// Checks that `name` exists with the size its shape and its record demand.
fn check_size<'m>(dir: &Path, meta: &'m DemoMeta, name: &str, want_bytes: u64) -> Result<&'m FileRecord> {
    let path = dir.join(name);
    let Some(record) = meta.files.get(name) else {
        bail!("{} has no checksum record for {name}; {}", dir.join(META_FILE).display(), meta.remedy(dir));
    };
    let actual =
        std::fs::metadata(&path).with_context(|| format!("{} is missing; {}", path.display(), meta.remedy(dir)))?.len();
    if record.bytes != want_bytes || actual != want_bytes {
        bail!(
            "{} has {actual} bytes but {} frames of this store need {want_bytes} (recorded: {}): \
             the store is truncated or corrupt; {}",
            path.display(),
            meta.num_frames(),
            record.bytes,
            meta.remedy(dir)
        );
    }
    Ok(record)
}

/// The error for a store file whose bytes do not hash to what the store recorded.
fn corrupt(path: &Path, digest: &str, recorded: &str, remedy: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "{} is corrupt: its sha256 {digest} differs from the {recorded} recorded in {META_FILE}; {remedy}",
        path.display()
    )
}

impl DemoStore {
    /// Opens and checks a store: schema, sizes of all files, hashes of the small arrays.
    pub fn open(dir: &Path) -> Result<Self> {
        let is_partial = dir.file_name().map(|n| n.to_string_lossy().ends_with(".partial")).unwrap_or(false);
        if is_partial {
            bail!(
                "{} is an unfinished demo store (its generation or import was interrupted): \
                 remove it and generate or import the demos again",
                dir.display()
            );
        }
        let meta_path = dir.join(META_FILE);
        if !meta_path.is_file() {
            let partial = partial_dir_of(dir);
            if partial.exists() {
                bail!(
                    "no complete demo store at {}: {} is left from an interrupted generation or \
                     import; run `coinbench demos generate` (or `demos import`) for this task again",
                    dir.display(),
                    partial.display()
                );
            }
            bail!(
                "no demo store at {} ({} not found): make the demos first with \
                 `coinbench demos generate TASK` or `coinbench demos import TASK PICKLE`",
                dir.display(),
                META_FILE
            );
        }
        let text =
            std::fs::read_to_string(&meta_path).with_context(|| format!("cannot read {}", meta_path.display()))?;
        let meta: DemoMeta = serde_json::from_str(&text).with_context(|| {
            format!(
                "{} is not a valid demo store header (corrupt or from another program); \
                 remove {} and generate or import the demos again",
                meta_path.display(),
                dir.display()
            )
        })?;
        if meta.schema_version != SCHEMA_VERSION {
            bail!(
                "{} has schema version {}, this build reads version {SCHEMA_VERSION}; {}",
                meta_path.display(),
                meta.schema_version,
                meta.remedy(dir)
            );
        }
        if meta.episodes.is_empty() {
            bail!("{} records no episodes; {}", meta_path.display(), meta.remedy(dir));
        }
        let rows = meta.num_frames() as u64;
        check_size(dir, &meta, FRAMES_FILE, rows * meta.frame_bytes() as u64)?;
        let actions = f32s_from_le(&read_checked(dir, &meta, ACTIONS_FILE, rows * 4 * meta.action_dim as u64)?);
        let proprio = f32s_from_le(&read_checked(dir, &meta, PROPRIO_FILE, rows * 4 * meta.proprio_dim as u64)?);
        let rewards = f32s_from_le(&read_checked(dir, &meta, REWARDS_FILE, rows * 4)?);
        let successes = read_checked(dir, &meta, SUCCESS_FILE, rows)?.into_iter().map(|b| b != 0).collect();
        let frames_path = dir.join(FRAMES_FILE);
        let frames_file = File::open(&frames_path).with_context(|| format!("cannot open {}", frames_path.display()))?;
        // SAFETY: the store is read-only once finished; nothing in this program writes to it
        // while it is mapped (a writer only ever writes into a fresh `.partial` directory).
        let frames = unsafe { Mmap::map(&frames_file) }
            .with_context(|| format!("cannot memory-map {}", frames_path.display()))?;
        let mut episode_starts = Vec::with_capacity(meta.episodes.len() + 1);
        let mut start = 0;
        episode_starts.push(0);
        for ep in &meta.episodes {
            start += ep.len;
            episode_starts.push(start);
        }
        Ok(DemoStore {
            dir: dir.to_path_buf(),
            meta,
            frames,
            frames_file,
            actions,
            proprio,
            rewards,
            successes,
            episode_starts,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn meta(&self) -> &DemoMeta {
        &self.meta
    }

    pub fn num_episodes(&self) -> usize {
        self.meta.episodes.len()
    }

    /// Total number of steps (= frames) over all episodes.
    pub fn num_frames(&self) -> usize {
        *self.episode_starts.last().unwrap()
    }

    pub fn frame_shape(&self) -> [usize; 3] {
        self.meta.frame_shape
    }

    pub fn frame_bytes(&self) -> usize {
        self.meta.frame_bytes()
    }

    pub fn action_dim(&self) -> usize {
        self.meta.action_dim
    }

    pub fn proprio_dim(&self) -> usize {
        self.meta.proprio_dim
    }

    /// The H×W×3 bytes of frame `global_index` (a view into the mapped file).
    pub fn frame(&self, global_index: usize) -> &[u8] {
        let n = self.frame_bytes();
        &self.frames[global_index * n..(global_index + 1) * n]
    }

    /// The global rows of episode `ep`.
    pub fn episode_range(&self, ep: usize) -> Range<usize> {
        self.episode_starts[ep]..self.episode_starts[ep + 1]
    }

    /// The episode that row `global_index` belongs to.
    pub fn episode_of(&self, global_index: usize) -> usize {
        assert!(global_index < self.num_frames(), "row {global_index} out of range");
        // The last start not greater than the index.
        self.episode_starts.partition_point(|&s| s <= global_index) - 1
    }

    /// First row of the episode holding `global_index`.
    pub fn episode_start_of(&self, global_index: usize) -> usize {
        self.episode_starts[self.episode_of(global_index)]
    }

    /// All actions, `num_frames × action_dim`, row-major.
    pub fn actions(&self) -> &[f32] {
        &self.actions
    }

    pub fn action(&self, global_index: usize) -> &[f32] {
        let a = self.meta.action_dim;
        &self.actions[global_index * a..(global_index + 1) * a]
    }

    /// Proprio of row `global_index` (empty when the domain has none).
    pub fn proprio(&self, global_index: usize) -> &[f32] {
        let p = self.meta.proprio_dim;
        &self.proprio[global_index * p..(global_index + 1) * p]
    }

    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    pub fn successes(&self) -> &[bool] {
        &self.successes
    }

    /// sha256 of `frames.u8` as recorded (the store's identity for caches).
    /// The frames' sha256 as `meta.json` records it; [`DemoStore::verify_once`] checks it
    /// against the bytes.
    pub fn frames_sha256(&self) -> &str {
        &self.meta.files[FRAMES_FILE].sha256
    }

    /// [`DemoStore::verify`], once for each state of the files: a stamp beside them
    /// (`VERIFIED_FILE`) records the size and modification time of every file that last
    /// verified, and a store whose files still have them is not hashed again. Training
    /// calls it, so a store corrupted after it was written is refused, not trained on.
    pub fn verify_once(&self) -> Result<()> {
        let now = self.file_states()?;
        let stamp = self.dir.join(VERIFIED_FILE);
        let recorded: Option<BTreeMap<String, (u64, u128)>> =
            std::fs::read(&stamp).ok().and_then(|bytes| serde_json::from_slice(&bytes).ok());
        if recorded.as_ref() == Some(&now) {
            return Ok(());
        }
        self.verify()?;
        // A store on a read-only disk is verified at every run instead.
        let _ = coinbench_core::write_atomic(&stamp, &serde_json::to_vec(&now)?);
        Ok(())
    }

    /// Byte count and modification time (ns since the epoch) of every array file.
    fn file_states(&self) -> Result<BTreeMap<String, (u64, u128)>> {
        let mut states = BTreeMap::new();
        for name in self.meta.files.keys() {
            let path = self.dir.join(name);
            let meta = std::fs::metadata(&path).with_context(|| format!("reading {}", path.display()))?;
            let mtime = meta.modified()?.duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
            states.insert(name.clone(), (meta.len(), mtime));
        }
        Ok(states)
    }

    /// Re-hashes every file on disk (frames included) against `meta.json`.
    pub fn verify(&self) -> Result<()> {
        for (name, record) in &self.meta.files {
            let path = self.dir.join(name);
            let digest = if name == FRAMES_FILE {
                // The mapping is what training reads, so hash exactly that.
                let mut hasher = Sha256::new();
                for piece in self.frames.chunks(8 << 20) {
                    hasher.update(piece);
                }
                hex::encode(hasher.finalize())
            } else {
                coinbench_core::sha256_of_file(&path)?
            };
            if digest != record.sha256 {
                return Err(corrupt(&path, &digest, &record.sha256, &self.meta.remedy(&self.dir)));
            }
        }
        Ok(())
    }

    /// Checks that a generated store is the one a run asks for: as many episodes, the
    /// same horizon, expert and action noise. A store left by another preset or an older
    /// spec is named, never silently reused. An imported store (its expert and horizon are
    /// CortexBench's) must hold at least the episodes the run asks for.
    pub fn require_generated_like(&self, wanted: &DemoRecipe, preset: &str) -> Result<()> {
        if let DemoSource::Imported { from, .. } = &self.meta.source {
            anyhow::ensure!(
                self.num_episodes() >= wanted.episodes,
                "the demo store {} holds {} episodes imported from {from}, the preset `{preset}` asks for {}: \
                 import a pickle with at least {} paths, or run a preset with `demos` of {} or fewer",
                self.dir.display(),
                self.num_episodes(),
                wanted.episodes,
                wanted.episodes,
                self.num_episodes()
            );
            return Ok(());
        }
        let DemoRecipe { episodes, horizon, keep, expert, expert_weights, action_noise } = *wanted;
        let mut differences = Vec::new();
        if self.num_episodes() != episodes {
            differences.push(format!("it holds {} demos, the run wants {episodes}", self.num_episodes()));
        }
        if self.meta.horizon != Some(horizon) {
            let had = self.meta.horizon.map_or("an unrecorded horizon".to_string(), |h| format!("horizon {h}"));
            differences.push(format!("it was cut at {had}, the run uses horizon {horizon}"));
        }
        if self.meta.keep.is_some_and(|had| had != keep) {
            differences
                .push(format!("it kept {:?} episodes, the task's spec keeps {keep:?} ones", self.meta.keep.unwrap()));
        }
        let noise_had = self.meta.action_noise.unwrap_or(0.0);
        if noise_had != action_noise {
            differences.push(format!(
                "its demos were recorded with action noise {noise_had}, the task's spec says {action_noise}"
            ));
        }
        if self.meta.expert.name != expert {
            differences.push(format!("its expert is `{}`, the task's is `{expert}`", self.meta.expert.name));
        } else if let Some(now) = expert_weights.filter(|&now| self.meta.expert.weights_sha256.as_deref() != Some(now))
        {
            let had =
                self.meta.expert.weights_sha256.as_deref().map_or("unrecorded".to_string(), |h| format!("sha256 {h}"));
            differences.push(format!(
                "its expert's weights ({had}) are not the task's expert's now (sha256 {now}): the expert was retrained"
            ));
        }
        if differences.is_empty() {
            return Ok(());
        }
        bail!(
            "the demo store {} does not match this run: {}. Regenerate it with `coinbench demos generate {} \
             --preset {preset} --force` (the old store is kept until the new one is complete)",
            self.dir.display(),
            differences.join("; "),
            self.meta.task
        )
    }

    /// Refuses render settings that differ from the ones the demos were made with
    /// (`render` is [`coinbench_core::RenderSettings::describe`]: quality, camera and
    /// orientation), naming each differing key and the command that regenerates the store.
    pub fn require_render(&self, render: &serde_json::Value) -> Result<()> {
        let differences: Vec<String> = coinbench_core::settings_diff::differences(&self.meta.render, render)
            .into_iter()
            .map(|d| format!("`{}` (demos: {}, now: {})", d.key, d.had, d.now))
            .collect();
        if differences.is_empty() {
            return Ok(());
        }
        let remedy = match &self.meta.source {
            DemoSource::Imported { set: Some(origin), .. } => format!(
                "{}'s frames were rendered by its own renderer: evaluate with the render settings its set \
                 records (the paper preset's), or train on the harness's own demos (leave `demo_set` unset)",
                origin.set.display_name()
            ),
            _ => format!(
                "regenerate the demos under the current settings (`coinbench demos generate {} --preset <the \
                 run's preset> --force`; the old store is kept until the new one is complete) or evaluate with \
                 the preset the demos were made with",
                self.meta.task
            ),
        };
        bail!(
            "the render settings differ from those the demos in {} were made with: {}. \
             Frames seen in evaluation must match the demos': {remedy}",
            self.dir.display(),
            differences.join("; "),
        )
    }
}

/// Frames `indices` of the store as one `N×H×W×3` uint8 tensor on `device`: copied in
/// parallel from the mapping straight into the tensor's buffer, never converted to float.
pub fn gather_frames(store: &DemoStore, indices: &[usize], device: Device) -> Tensor {
    let [h, w, c] = store.frame_shape();
    let frame_bytes = store.frame_bytes();
    let staging = Tensor::empty([indices.len() as i64, h as i64, w as i64, c as i64], (Kind::Uint8, Device::Cpu));
    if !indices.is_empty() {
        // SAFETY: `staging` is a fresh contiguous CPU uint8 tensor of exactly
        // indices.len() * frame_bytes bytes, owned here and not aliased while we fill it.
        let buffer =
            unsafe { std::slice::from_raw_parts_mut(staging.data_ptr() as *mut u8, indices.len() * frame_bytes) };
        // `pread`, not the mapping: mapped pages a process has touched count as its
        // resident memory, so an epoch over the mapping would grow the trainer's RSS to
        // the size of the store. Read pages stay in the page cache, which the kernel reclaims.
        use std::os::unix::fs::FileExt;
        buffer.par_chunks_mut(frame_bytes).zip(indices.par_iter()).for_each(|(dst, &i)| {
            assert!(i < store.num_frames(), "frame {i} of a store with {} frames", store.num_frames());
            store
                .frames_file
                .read_exact_at(dst, (i * frame_bytes) as u64)
                .unwrap_or_else(|e| panic!("reading frame {i} of {}: {e}", store.dir.display()));
        });
    }
    if device == Device::Cpu {
        staging
    } else {
        staging.to_device(device)
    }
}

fn human_bytes(bytes: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KB", "MB", "GB", "TB"];
    let mut value = bytes as f64;
    let mut unit = 0;
    while value >= 1000.0 && unit + 1 < UNITS.len() {
        value /= 1000.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{bytes} B")
    } else {
        format!("{value:.1} {}", UNITS[unit])
    }
}

/// A human-readable summary of a store, including a full checksum verification.
pub fn inspect(store: &DemoStore) -> String {
    let meta = store.meta();
    let episodes = &meta.episodes;
    let n = episodes.len() as f64;
    let successes = episodes.iter().filter(|e| e.success).count();
    let mean_len = episodes.iter().map(|e| e.len as f64).sum::<f64>() / n;
    let mean_ret = episodes.iter().map(|e| e.ret).sum::<f64>() / n;
    let (min_len, max_len) = episodes.iter().fold((usize::MAX, 0), |(lo, hi), e| (lo.min(e.len), hi.max(e.len)));
    let source = match &meta.source {
        DemoSource::Generated => "generated by the harness's expert".to_string(),
        DemoSource::Imported { from, set: None } => {
            format!("imported from {from} (frames from CortexBench's renderer)")
        }
        DemoSource::Imported { from, set: Some(origin) } => format!(
            "{}'s {} set: {from}, archive sha256 {} (frames from its renderer)",
            origin.set.display_name(),
            origin.suite,
            origin.archive_sha256.as_deref().unwrap_or("- (an unpacked folder)")
        ),
    };
    let mut out = String::new();
    let mut line = |s: String| {
        out.push_str(&s);
        out.push('\n');
    };
    line(format!("demo store   {}", store.dir().display()));
    line(format!("task         {} ({})", meta.task, meta.domain));
    line(format!("source       {source}"));
    line(format!("expert       {}  quality: {}", meta.expert.name, meta.expert.quality));
    if let Some(noise) = meta.action_noise.filter(|&n| n > 0.0) {
        line(format!("recorded     under action noise std {noise} (DART: the clean actions are stored)"));
    }
    line(format!(
        "episodes     {}  ({} successful, {:.1}%)  length mean {:.1} (min {}, max {})  return mean {:.2}",
        episodes.len(),
        successes,
        100.0 * successes as f64 / n,
        mean_len,
        min_len,
        max_len,
        mean_ret
    ));
    let [h, w, c] = meta.frame_shape;
    line(format!("frames       {} of {h}×{w}×{c} uint8", store.num_frames()));
    line(format!("action dim   {}   proprio dim {}", meta.action_dim, meta.proprio_dim));
    match meta.source {
        DemoSource::Generated => line(format!("render       {}", meta.render)),
        // The frames were rendered elsewhere: these are the settings it was imported for.
        DemoSource::Imported { .. } => line(format!("render       CortexBench's; evaluated with {}", meta.render)),
    }
    for (name, record) in &meta.files {
        line(format!("file         {name:<12} {:>10}  sha256 {}", human_bytes(record.bytes), record.sha256));
    }
    match store.verify() {
        Ok(()) => line("checksums    ok".to_string()),
        Err(e) => line(format!("checksums    FAILED: {e:#}")),
    }
    let seeds: Vec<String> = episodes.iter().take(8).map(|e| e.seed.to_string()).collect();
    let more = if episodes.len() > 8 { ", …" } else { "" };
    line(format!("seeds        {}{more}", seeds.join(", ")));
    out
}

/// What [`inspect`] shows, as one JSON object for `demos inspect --json`: the store's
/// header (task, source, expert, render, files), whether its checksums hold, and every
/// episode's seed, length, return and success (not its initial state).
pub fn inspect_json(store: &DemoStore) -> serde_json::Value {
    let meta = store.meta();
    let episodes: Vec<serde_json::Value> = meta
        .episodes
        .iter()
        .map(|e| serde_json::json!({ "seed": e.seed, "steps": e.len, "return": e.ret, "success": e.success }))
        .collect();
    let checksums = match store.verify() {
        Ok(()) => "ok".to_string(),
        Err(e) => format!("FAILED: {e:#}"),
    };
    serde_json::json!({
        "dir": store.dir(),
        "task": meta.task,
        "domain": meta.domain,
        "source": meta.source,
        "expert": meta.expert,
        "action_noise": meta.action_noise,
        "horizon": meta.horizon,
        "keep": meta.keep,
        "frames": store.num_frames(),
        "frame_shape": meta.frame_shape,
        "action_dim": meta.action_dim,
        "proprio_dim": meta.proprio_dim,
        "render": meta.render,
        "files": meta.files,
        "checksums": checksums,
        "num_episodes": episodes.len(),
        "successes": meta.episodes.iter().filter(|e| e.success).count(),
        "episodes": episodes,
    })
}
