//! Public demo sets (CortexBench's: one zip per suite, one pickle per task): what each
//! suite's archive holds (`envs/demo_sets/<set>.json`, the only place those facts live),
//! importing a suite from its zip or its unpacked folder into the stores that presets
//! with `demo_set` read, and opening such a store for a run.
//!
//! Each task is imported on its own into `results/demo-sets/<set>/<task>/` through the
//! pickle importer ([`crate::import`]), atomically: a failure (a corrupt pickle, a
//! damaged entry) leaves every store imported before it, and any older store of the
//! task, as they were.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use coinbench_core::{paths, DemoSet, Domain, RenderSettings, TaskSpec};
use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::import::{import_cortexbench, ImportSpec};
use crate::store::{partial_dir_of, DemoSource, DemoStore, SetOrigin};

pub const SET_SCHEMA: &str = "coinbench.demo-set/1";

/// `envs/demo_sets/<set>.json`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoSetFile {
    pub schema: String,
    pub about: String,
    /// Where the facts were read.
    pub source: String,
    /// How the set's frames were rendered, in words.
    pub render: String,
    pub suites: BTreeMap<Domain, SuiteFacts>,
}

/// One suite's archive.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuiteFacts {
    pub url: String,
    /// The zip's file name.
    pub archive: String,
    /// The folder the pickles are in, inside the zip.
    pub folder: String,
    /// Task id → the env name CortexBench calls it by (its pickle is `<env>.pickle`).
    pub pickles: BTreeMap<String, String>,
}

impl DemoSetFile {
    pub fn load(set: DemoSet) -> Result<DemoSetFile> {
        anyhow::ensure!(!set.is_generated(), "the harness's generated demos are no public set to import");
        let path = paths::envs_dir().join("demo_sets").join(format!("{set}.json"));
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let file: DemoSetFile =
            serde_json::from_str(&text).with_context(|| format!("{}: not a demo-set file", path.display()))?;
        anyhow::ensure!(
            file.schema == SET_SCHEMA,
            "{}: schema `{}`, expected `{SET_SCHEMA}`",
            path.display(),
            file.schema
        );
        Ok(file)
    }

    pub fn suite(&self, suite: Domain) -> Result<&SuiteFacts> {
        self.suites.get(&suite).with_context(|| format!("the demo set has no {suite} archive"))
    }
}

/// The render settings CortexBench's frames were made with: 256×256 at the simulators'
/// own quality (the paper preset's). The store records them; a run that renders
/// otherwise is refused ([`DemoStore::require_render`]).
pub fn set_render() -> RenderSettings {
    RenderSettings::full(coinbench_core::protocol::FRAME_SIZE)
}

/// The command that imports `suite` of `set`.
pub fn fetch_command(set: DemoSet, suite: Domain) -> String {
    format!("coinbench demos fetch {set} --suite {suite}")
}

/// How a suite is imported.
#[derive(Debug, Clone, Default)]
pub struct SetImport {
    /// Demos per task: the first N paths of each pickle (None: each task's own count,
    /// CortexBench's `num_demos`).
    pub demos: Option<usize>,
    /// Import again the tasks already imported (the old store stays until the new one is complete).
    pub force: bool,
    /// The zip's sha256 when the caller knows it (the downloader does); else it is computed.
    pub archive_sha256: Option<String>,
    pub show_progress: bool,
}

/// One task of an imported suite.
#[derive(Debug, Clone)]
pub struct ImportedTask {
    pub task: String,
    pub env: String,
    /// The pickle's path inside the archive or folder.
    pub entry: String,
    pub store: PathBuf,
    pub episodes: usize,
    pub frames_sha256: String,
    /// True when the store was there already and was kept as it was.
    pub kept: bool,
}

/// Where a suite's pickles are: a zip, or an unpacked folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SetSource {
    Zip(PathBuf),
    Folder(PathBuf),
}

impl SetSource {
    fn path(&self) -> &Path {
        match self {
            SetSource::Zip(p) | SetSource::Folder(p) => p,
        }
    }
}

/// The suite's archive or folder at `path`: the zip itself, an unpacked folder, or a
/// directory holding either (`~/Downloads` with `adroit-expert-v1.0.zip` in it). None
/// when nothing there is of the suite.
pub fn locate(path: &Path, facts: &SuiteFacts) -> Option<SetSource> {
    if path.is_file() {
        return Some(SetSource::Zip(path.to_path_buf()));
    }
    if !path.is_dir() {
        return None;
    }
    let zip = path.join(&facts.archive);
    if zip.is_file() {
        return Some(SetSource::Zip(zip));
    }
    let folder = path.join(&facts.folder);
    if folder.is_dir() {
        return Some(SetSource::Folder(folder));
    }
    let holds_a_pickle = facts.pickles.values().any(|env| path.join(format!("{env}.pickle")).is_file());
    holds_a_pickle.then(|| SetSource::Folder(path.to_path_buf()))
}

/// The entry of `env`'s pickle among `names`: `<folder>/<env>.pickle`, else the one
/// `<env>.pickle` anywhere (the folder inside CortexBench's zips is inferred, not documented).
fn find_entry(names: &[String], folder: &str, env: &str) -> Result<Option<String>> {
    let file = format!("{env}.pickle");
    let preferred = format!("{folder}/{file}");
    if names.contains(&preferred) {
        return Ok(Some(preferred));
    }
    let found: Vec<&String> = names.iter().filter(|n| *n == &file || n.ends_with(&format!("/{file}"))).collect();
    match found.as_slice() {
        [] => Ok(None),
        [one] => Ok(Some(one.to_string())),
        many => bail!("{} entries are named {file} ({:?}): which one is the set's is not clear", many.len(), many),
    }
}

/// The archive opened for reading its pickles.
enum Opened {
    Zip(zip::ZipArchive<std::fs::File>),
    Folder(PathBuf),
}

/// What a truncated or damaged download is answered with.
fn refetch(set: DemoSet, suite: Domain, facts: &SuiteFacts) -> String {
    format!("download it again with `{} --force` (or from {})", fetch_command(set, suite), facts.url)
}

fn open_source(source: &SetSource, set: DemoSet, suite: Domain, facts: &SuiteFacts) -> Result<(Opened, Vec<String>)> {
    match source {
        SetSource::Zip(path) => {
            let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
            let archive = zip::ZipArchive::new(file).map_err(|e| {
                anyhow::anyhow!(
                    "{} is not a complete zip archive ({e}): the download was cut short or damaged; {}",
                    path.display(),
                    refetch(set, suite, facts)
                )
            })?;
            let names = archive.file_names().map(str::to_string).collect();
            Ok((Opened::Zip(archive), names))
        }
        SetSource::Folder(dir) => {
            let mut names = Vec::new();
            for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))?.flatten() {
                names.push(entry.file_name().to_string_lossy().to_string());
            }
            Ok((Opened::Folder(dir.clone()), names))
        }
    }
}

/// A writer that hashes what passes through it.
struct Hashing<W> {
    inner: W,
    hasher: Sha256,
}

impl<W: Write> Write for Hashing<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// The pickle of `entry` as a file: unpacked from the zip into `scratch` (streamed, its
/// CRC checked by the zip reader), or the folder's own file. With its sha256.
fn pickle_file(opened: &mut Opened, entry: &str, scratch: &Path, archive: &Path) -> Result<(PathBuf, String)> {
    match opened {
        Opened::Folder(dir) => {
            let path = dir.join(entry);
            let sha = coinbench_core::sha256_of_file(&path)?;
            Ok((path, sha))
        }
        Opened::Zip(zip) => {
            let mut file = zip.by_name(entry).with_context(|| format!("{}: no entry {entry}", archive.display()))?;
            std::fs::create_dir_all(scratch)?;
            let name = Path::new(entry).file_name().context("an entry has a file name")?;
            let out = scratch.join(name);
            let mut writer =
                Hashing { inner: std::io::BufWriter::new(std::fs::File::create(&out)?), hasher: Sha256::new() };
            let mut buf = vec![0u8; 1 << 20];
            loop {
                let n = file.read(&mut buf).with_context(|| {
                    format!("{}: the entry {entry} is damaged (a bad CRC or a cut-off stream)", archive.display())
                })?;
                if n == 0 {
                    break;
                }
                writer.write_all(&buf[..n]).with_context(|| format!("writing {}", out.display()))?;
            }
            writer.flush()?;
            Ok((out, hex::encode(writer.hasher.finalize())))
        }
    }
}

/// A task of the suite, checked before anything is imported.
struct Planned {
    spec: TaskSpec,
    env: String,
    entry: String,
    dir: PathBuf,
    demos: usize,
    /// The store there already, kept as it is.
    kept: Option<DemoStore>,
}

/// Every task's pickle found and its demo count settled before any import, so that a
/// wrong archive or count is refused with nothing written.
fn plan(
    names: &[String],
    source: &SetSource,
    set: DemoSet,
    suite: Domain,
    facts: &SuiteFacts,
    options: &SetImport,
) -> Result<Vec<Planned>> {
    let mut planned = Vec::new();
    let mut missing = Vec::new();
    for (task, env) in &facts.pickles {
        let spec = TaskSpec::load(task)?;
        let Some(entry) = find_entry(names, &facts.folder, env).with_context(|| source.path().display().to_string())?
        else {
            missing.push(format!("{env}.pickle ({task})"));
            continue;
        };
        let demos = options.demos.unwrap_or(spec.demos);
        let dir = paths::demo_set_dir(set.name(), task);
        let kept = match DemoStore::open(&dir) {
            Ok(store) if !options.force => {
                anyhow::ensure!(
                    store.num_episodes() == demos,
                    "{task}: {} holds {} demos, {demos} are asked for: pass --force to import it again",
                    dir.display(),
                    store.num_episodes()
                );
                Some(store)
            }
            _ => None,
        };
        planned.push(Planned { spec, env: env.clone(), entry, dir, demos, kept });
    }
    if !missing.is_empty() {
        let shown: Vec<&String> = names.iter().take(8).collect();
        bail!(
            "{} has no {} (looked for {}/<env>.pickle; it holds {shown:?}{}): it is not CortexBench's {suite} set, \
             or an incomplete one; {}. Nothing was imported",
            source.path().display(),
            missing.join(", "),
            facts.folder,
            if names.len() > shown.len() { ", …" } else { "" },
            refetch(set, suite, facts)
        );
    }
    Ok(planned)
}

/// Imports `planned` from `pickle` into its store: into `<dir>.new`, swapped in for the
/// old store only once complete.
fn import_task(planned: &Planned, pickle: &Path, origin: SetOrigin) -> Result<DemoStore> {
    let spec = &planned.spec;
    let import =
        ImportSpec { first: Some(planned.demos), set: Some(origin), ..ImportSpec::for_task(spec, &set_render()) };
    let mut name = planned.dir.file_name().context("a store has a name")?.to_os_string();
    name.push(".new");
    let fresh = planned.dir.with_file_name(name);
    for stale in [&fresh, &partial_dir_of(&fresh)] {
        if stale.exists() {
            std::fs::remove_dir_all(stale).with_context(|| format!("removing the stale {}", stale.display()))?;
        }
    }
    std::fs::create_dir_all(fresh.parent().context("a store has a parent")?)?;
    if let Err(e) = import_cortexbench(pickle, &import, &fresh) {
        let _ = std::fs::remove_dir_all(partial_dir_of(&fresh));
        return Err(e);
    }
    let mut old = planned.dir.clone().into_os_string();
    old.push(".old");
    let old = PathBuf::from(old);
    if planned.dir.exists() {
        std::fs::rename(&planned.dir, &old)?;
    }
    std::fs::rename(&fresh, &planned.dir)?;
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    DemoStore::open(&planned.dir)
}

/// Imports every task of `suite` from `source` (the suite's zip, its unpacked folder, or
/// a directory holding either; see [`locate`]) into `results/demo-sets/cortexbench/<task>/`,
/// with the first `options.demos` paths of each pickle (each task's own count when None).
/// Tasks already imported with that count are kept (`options.force` imports them again).
/// Each store records where it came from (the archive, its sha256, the pickle's entry and sha256).
pub fn import_cortexbench_set(source: &Path, suite: Domain, options: &SetImport) -> Result<Vec<ImportedTask>> {
    import_set(DemoSet::Cortexbench, source, suite, options)
}

/// What every task of one suite's import shares.
struct Importing<'a> {
    set: DemoSet,
    suite: Domain,
    facts: &'a SuiteFacts,
    source: SetSource,
    archive_sha256: Option<String>,
    /// Where a zip's pickle is unpacked while it is imported.
    scratch: PathBuf,
}

impl Importing<'_> {
    /// One task's store: the one there (kept), or imported from its pickle.
    fn task(&self, opened: &mut Opened, task: &Planned) -> Result<ImportedTask> {
        let (store, kept) = match &task.kept {
            Some(store) => (DemoStore::open(store.dir())?, true),
            None => {
                let archive = self.source.path();
                let (pickle, pickle_sha256) = pickle_file(opened, &task.entry, &self.scratch, archive)?;
                let origin = SetOrigin {
                    set: self.set,
                    suite: self.suite,
                    archive: archive.display().to_string(),
                    archive_sha256: self.archive_sha256.clone(),
                    entry: task.entry.clone(),
                    pickle_sha256,
                };
                let store = import_task(task, &pickle, origin).with_context(|| {
                    format!(
                        "importing {} from {} of {}: the pickle is not a CortexBench set's, or damaged; {}",
                        task.spec.id,
                        task.entry,
                        archive.display(),
                        refetch(self.set, self.suite, self.facts)
                    )
                });
                if matches!(self.source, SetSource::Zip(_)) {
                    let _ = std::fs::remove_file(&pickle);
                }
                (store?, false)
            }
        };
        Ok(ImportedTask {
            task: task.spec.id.clone(),
            env: task.env.clone(),
            entry: task.entry.clone(),
            store: store.dir().to_path_buf(),
            episodes: store.num_episodes(),
            frames_sha256: store.frames_sha256().to_string(),
            kept,
        })
    }
}

fn import_set(set: DemoSet, source: &Path, suite: Domain, options: &SetImport) -> Result<Vec<ImportedTask>> {
    let file = DemoSetFile::load(set)?;
    let facts = file.suite(suite)?;
    let source = &std::path::absolute(source).unwrap_or_else(|_| source.to_path_buf());
    let source = locate(source, facts).with_context(|| {
        format!(
            "{}: neither {}, its unpacked folder {}/, nor {suite} pickles are there",
            source.display(),
            facts.archive,
            facts.folder
        )
    })?;
    let (mut opened, names) = open_source(&source, set, suite, facts)?;
    let planned = plan(&names, &source, set, suite, facts, options)?;
    let archive_sha256 = match (&source, &options.archive_sha256) {
        (SetSource::Zip(_), Some(known)) => Some(known.clone()),
        (SetSource::Zip(path), None) => Some(coinbench_core::sha256_of_file(path)?),
        (SetSource::Folder(_), _) => None,
    };
    let scratch = paths::demo_set_dir(set.name(), &format!(".unpack-{}", std::process::id()));
    let importing = Importing { set, suite, facts, source, archive_sha256, scratch };
    let bar = coinbench_core::progress::bar(options.show_progress, planned.len(), &format!("{set} {suite}"));
    let mut imported = Vec::new();
    let mut result = Ok(());
    for task in &planned {
        bar.set_message(task.spec.id.clone());
        let started = Instant::now();
        let done = match importing.task(&mut opened, task) {
            Ok(done) => done,
            Err(e) => {
                result = Err(e);
                break;
            }
        };
        if options.show_progress {
            let how = match done.kept {
                true => "already imported, kept (--force imports it again)".to_string(),
                false => format!("imported from {} in {:.1} s", task.entry, started.elapsed().as_secs_f64()),
            };
            bar.suspend(|| eprintln!("{}: {} demos {how}", done.task, done.episodes));
        }
        imported.push(done);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let _ = std::fs::remove_dir_all(&importing.scratch);
    result.map(|()| imported)
}

/// The store of `spec`'s task in `set`, checked against the run: imported, of the task,
/// holding the `demos` the preset asks for, with the task's proprio, rendered as the run
/// evaluates (`render` is the run's [`RenderSettings::describe`]). `preset` names the
/// preset in errors.
pub fn open_set_store(
    set: DemoSet,
    spec: &TaskSpec,
    render: &serde_json::Value,
    demos: usize,
    preset: &str,
) -> Result<DemoStore> {
    let dir = paths::demo_set_dir(set.name(), &spec.id);
    let fetch = fetch_command(set, spec.domain);
    if !dir.join(crate::store::META_FILE).is_file() {
        bail!(
            "the preset `{preset}` trains on {}'s demo set (`demo_set: {set}`), and {}'s is not imported \
             ({} not found): get it with `{fetch}`",
            set.display_name(),
            spec.id,
            dir.display()
        );
    }
    let store = DemoStore::open(&dir)?;
    store.verify_once()?;
    let meta = store.meta();
    anyhow::ensure!(
        meta.task == spec.id && matches!(&meta.source, DemoSource::Imported { set: Some(o), .. } if o.set == set),
        "{} is not {}'s set of `{}` (it holds `{}`, {:?}): remove it and import it with `{fetch}`",
        dir.display(),
        set.display_name(),
        spec.id,
        meta.task,
        meta.source
    );
    anyhow::ensure!(
        store.num_episodes() == demos,
        "{}'s set of {} was imported with its first {} paths, the preset `{preset}` asks for {demos} demos: \
         import {demos} with `{fetch} --demos {demos} --force`, or run with the count it was imported with \
         (`demos` unset: each task's own, CortexBench's num_demos)",
        set.display_name(),
        spec.id,
        store.num_episodes()
    );
    anyhow::ensure!(
        store.proprio_dim() == spec.proprio.dim,
        "{}: its demos carry {} proprio values, the task `{}` takes {}: import it again with `{fetch} --force`",
        dir.display(),
        store.proprio_dim(),
        spec.id,
        spec.proprio.dim
    );
    store.require_render(render)?;
    Ok(store)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every task is in exactly one suite's archive, under the task's own suite.
    #[test]
    fn every_task_has_its_pickle_in_its_suites_archive() {
        let file = DemoSetFile::load(DemoSet::Cortexbench).unwrap();
        let tasks = coinbench_core::all_tasks().unwrap();
        for spec in &tasks {
            let holders: Vec<Domain> =
                file.suites.iter().filter(|(_, s)| s.pickles.contains_key(&spec.id)).map(|(d, _)| *d).collect();
            assert_eq!(holders, [spec.domain], "{}", spec.id);
        }
        let listed: usize = file.suites.values().map(|s| s.pickles.len()).sum();
        assert_eq!(listed, tasks.len(), "no pickle of a task that does not exist");
        assert_eq!(file.suite(Domain::Adroit).unwrap().pickles["adroit-relocate"], "relocate-v0");
    }

    #[test]
    fn a_pickle_is_found_in_the_sets_folder_or_alone_and_two_of_one_name_are_refused() {
        let names = |list: &[&str]| list.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let found = find_entry(&names(&["x/pen-v0.pickle", "adroit/pen-v0.pickle"]), "adroit", "pen-v0").unwrap();
        assert_eq!(found.as_deref(), Some("adroit/pen-v0.pickle"), "the set's folder first");
        let found = find_entry(&names(&["pen-v0.pickle", "readme.txt"]), "adroit", "pen-v0").unwrap();
        assert_eq!(found.as_deref(), Some("pen-v0.pickle"));
        assert_eq!(find_entry(&names(&["pen-v0.pickle.bak"]), "adroit", "pen-v0").unwrap(), None);
        let err = find_entry(&names(&["a/pen-v0.pickle", "b/pen-v0.pickle"]), "adroit", "pen-v0").unwrap_err();
        assert!(err.to_string().contains("2 entries are named pen-v0.pickle"), "{err}");
    }
}
