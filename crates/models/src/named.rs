//! Named checkpoints in the cache (`--weights vc1-vit-b16`): fetched from the registry's
//! sources (coinbench-fetch), or added from a file got elsewhere, converted with the
//! converter into `$COINBENCH_CACHE/weights/<name>.safetensors` with the name, source and
//! original sha256 in its metadata, and recorded in `weights.lock.json`. [`cached`] is
//! the one function every command that loads weights goes through.
//!
//! Cache layout:
//!   weights/<name>.safetensors          the converted file the models load
//!   weights/originals/<name>/<file>     the upstream file it was converted from
//!   weights/weights.lock.json           per name: source, sha256, size, pinned, converted sha256

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use coinbench_core::weights::{offline, NamedWeights};
use coinbench_core::weights_registry::{Registry, RegistryEntry};
use coinbench_fetch::{fetch, FetchOptions, FileLock, Record, Source};

use crate::convert::{convert_checkpoint_with, SourceFormat};

/// `weights/weights.lock.json`.
pub fn lock_file() -> PathBuf {
    coinbench_core::paths::weights_cache_dir().join("weights.lock.json")
}

fn original_path(name: &str, entry: &RegistryEntry) -> PathBuf {
    coinbench_core::paths::weights_cache_dir().join("originals").join(name).join(&entry.file)
}

/// What putting a name in the cache did.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub name: String,
    pub file: PathBuf,
    /// `None` when the name was already in the cache.
    pub record: Option<Record>,
}

impl Outcome {
    /// One line for the user: where it came from and its sha256, pinned or to pin.
    pub fn describe(&self) -> String {
        match &self.record {
            None => format!("{}: already in the cache ({})", self.name, self.file.display()),
            Some(r) if r.pinned => format!(
                "{}: {} ({} bytes, sha256 {} as pinned) → {}",
                self.name,
                r.source,
                r.size,
                r.sha256,
                self.file.display()
            ),
            Some(r) => format!(
                "{}: {} ({} bytes) → {}\n  sha256 {} (nothing pinned it: recorded in {}; pin it as this source's \
                 \"sha256\" in envs/weights/registry.json)",
                self.name,
                r.source,
                r.size,
                self.file.display(),
                r.sha256,
                lock_file().display()
            ),
        }
    }
}

fn entry_of(name: &str) -> Result<(NamedWeights, &'static RegistryEntry)> {
    let registry = Registry::get()?;
    let named = NamedWeights::lookup(name)?.ok_or_else(|| {
        anyhow!("'{name}' is not in the weights registry; its names: {}", registry.names().join(", "))
    })?;
    Ok((named, registry.entry(name).expect("looked up above")))
}

/// The converted file of `named`: from the cache, else fetched now (unless offline).
pub fn cached(named: &NamedWeights) -> Result<PathBuf> {
    if named.file.is_file() {
        return Ok(named.file.clone());
    }
    if offline() {
        bail!(
            "weights {name} are not in the cache ({}) and fetching is off (--offline or COINBENCH_OFFLINE=1): \
             run `coinbench weights fetch {name}` on a machine that reaches the network (same COINBENCH_CACHE), \
             or `coinbench weights add {name} FILE` with a copy got elsewhere",
            named.file.display(),
            name = named.name
        );
    }
    Ok(fetch_named(&named.name)?.file)
}

/// The registry's sources for `name`; one without a pin takes the sha256 the lock file
/// recorded from it, so that a lab's lock file pins what its first fetch saw.
fn sources_of(name: &str, entry: &RegistryEntry, mirror: Option<&str>) -> Result<Vec<Source>> {
    let recorded = coinbench_fetch::read_records(&lock_file())?.remove(name);
    Ok(entry
        .sources
        .iter()
        .map(|s| {
            let seen_here = recorded.as_ref().filter(|r| {
                r.source == s.url
                    || mirror.and_then(|m| coinbench_fetch::mirror_url(m, &s.url)).as_deref() == Some(&r.source)
            });
            Source {
                url: s.url.clone(),
                kind: s.kind,
                sha256: s.sha256.clone().or_else(|| seen_here.map(|r| r.sha256.clone())),
                size: s.size,
            }
        })
        .collect())
}

/// Fetches `name` (once, however many processes ask at the same time), converts it and
/// records it. When every source fails, the error lists each and names `weights add`.
pub fn fetch_named(name: &str) -> Result<Outcome> {
    let (named, entry) = entry_of(name)?;
    let _lock = FileLock::acquire(&coinbench_fetch::lock_path(&named.file))
        .with_context(|| format!("cannot lock {}", named.file.display()))?;
    if named.file.is_file() {
        return Ok(Outcome { name: name.into(), file: named.file, record: None });
    }
    let opts = FetchOptions::from_env(name)?;
    let sources = sources_of(name, entry, opts.mirror.as_deref())?;
    let original = original_path(name, entry);
    let fetched = fetch(&sources, &original, &opts).map_err(|e| {
        anyhow!(
            "cannot fetch weights {name}: {e}\n  if you have the file ({}) from elsewhere: `coinbench weights add {name} FILE`",
            entry.file
        )
    })?;
    // Already there: a download an earlier fetch made but did not get to convert.
    let (source, pinned) = match &fetched.url {
        Some(url) => (url.clone(), fetched.pinned),
        None => (format!("file:{}", fetched.path.display()), false),
    };
    let record = Record {
        source,
        sha256: fetched.sha256,
        size: fetched.size,
        pinned,
        fetched_at: coinbench_core::utc_timestamp(),
        derived: Default::default(),
    };
    convert_and_record(&named, &original, record)
}

/// Takes `file` (got by hand) as `name`: checked against the pins, copied into the
/// cache, converted and recorded as a fetch would.
pub fn add(name: &str, file: &Path) -> Result<Outcome> {
    let (named, entry) = entry_of(name)?;
    if !file.is_file() {
        bail!("{} does not exist", file.display());
    }
    let _lock = FileLock::acquire(&coinbench_fetch::lock_path(&named.file))
        .with_context(|| format!("cannot lock {}", named.file.display()))?;
    let sha256 = coinbench_core::sha256_of_file(file)?;
    let pins: Vec<&str> = entry.sources.iter().filter_map(|s| s.sha256.as_deref()).collect();
    let pinned = pins.contains(&sha256.as_str());
    if !pinned && !pins.is_empty() && pins.len() == entry.sources.len() {
        bail!(
            "{} has sha256 {sha256}, which is none of the files {name} is pinned to ({}): not added",
            file.display(),
            pins.join(", ")
        );
    }
    let original = original_path(name, entry);
    std::fs::create_dir_all(original.parent().expect("has a parent"))?;
    coinbench_core::write_atomic_with(&original, false, |tmp| std::fs::copy(file, tmp).map(|_| ()))
        .with_context(|| format!("cannot copy {} into the cache", file.display()))?;
    let size = std::fs::metadata(&original)?.len();
    let source = format!("file:{}", file.canonicalize().unwrap_or_else(|_| file.to_path_buf()).display());
    let record = Record {
        source,
        sha256,
        size,
        pinned,
        fetched_at: coinbench_core::utc_timestamp(),
        derived: Default::default(),
    };
    let _ = std::fs::remove_file(&named.file);
    convert_and_record(&named, &original, record)
}

fn convert_and_record(named: &NamedWeights, original: &Path, mut record: Record) -> Result<Outcome> {
    let format = SourceFormat::parse(named.format)?;
    let meta = [
        ("name", named.name.as_str()),
        ("source_url", record.source.as_str()),
        ("original_sha256", record.sha256.as_str()),
    ];
    convert_checkpoint_with(format, original, &named.file, &meta).with_context(|| {
        format!(
            "{} was downloaded ({}) but is not a {} checkpoint the converter reads; it is kept at {}",
            named.name,
            record.source,
            named.format,
            original.display()
        )
    })?;
    record.derived.insert("converted".into(), named.file.display().to_string());
    record.derived.insert("converted_sha256".into(), coinbench_core::sha256_of_file(&named.file)?);
    coinbench_fetch::record(&lock_file(), &named.name, &record)?;
    Ok(Outcome { name: named.name.clone(), file: named.file.clone(), record: Some(record) })
}

/// One name's state in the cache.
#[derive(Debug, Clone, PartialEq)]
pub enum CacheState {
    Missing,
    /// In the cache and recorded; `pinned`: its sha256 matched a registry pin.
    Present {
        pinned: bool,
    },
    /// In the cache but not in the lock file (converted elsewhere, or the lock file lost).
    Unrecorded,
}

/// Every registry name's state, cheaply (no hashing): for `doctor` and `weights list`.
pub fn cache_states() -> Result<Vec<(String, CacheState)>> {
    let records = coinbench_fetch::read_records(&lock_file())?;
    let registry = Registry::get()?;
    let mut out = Vec::new();
    for name in registry.names() {
        let named = NamedWeights::lookup(name)?.expect("a registry name");
        let state = match (named.file.is_file(), records.get(name)) {
            (false, _) => CacheState::Missing,
            (true, Some(r)) => CacheState::Present { pinned: r.pinned },
            (true, None) => CacheState::Unrecorded,
        };
        out.push((name.to_string(), state));
    }
    Ok(out)
}

/// Rechecks each cached name: the converted file against the sha256 recorded when it
/// was made, the original (where kept) against the recorded one and the registry's pin.
/// Returns one line per name and whether all that are present are sound.
pub fn verify() -> Result<(Vec<String>, bool)> {
    let records = coinbench_fetch::read_records(&lock_file())?;
    let registry = Registry::get()?;
    let mut lines = Vec::new();
    let mut sound = true;
    for name in registry.names() {
        let (named, entry) = entry_of(name)?;
        let Some(record) = records.get(name) else {
            lines.push(match named.file.is_file() {
                true => {
                    sound = false;
                    format!(
                        "{name}: {} is not in the lock file; run `coinbench weights fetch {name}` after removing it",
                        named.file.display()
                    )
                }
                false => format!("{name}: not fetched"),
            });
            continue;
        };
        let mut problems = Vec::new();
        match (named.file.is_file(), record.derived.get("converted_sha256")) {
            (false, _) => problems.push(format!("{} is missing", named.file.display())),
            (true, Some(want)) if *want != coinbench_core::sha256_of_file(&named.file)? => {
                problems.push(format!("{} changed since it was converted", named.file.display()))
            }
            _ => {}
        }
        let original = original_path(name, entry);
        let original_state = if original.is_file() {
            let sha = coinbench_core::sha256_of_file(&original)?;
            let pins: Vec<&str> = entry.sources.iter().filter_map(|s| s.sha256.as_deref()).collect();
            if sha != record.sha256 {
                problems.push(format!(
                    "{} has sha256 {sha}, the lock file records {}",
                    original.display(),
                    record.sha256
                ));
            } else if record.pinned && !pins.contains(&sha.as_str()) {
                problems.push(format!("{} matches no sha256 the registry pins", original.display()));
            }
            if record.pinned {
                "original matches its pin"
            } else {
                "original matches the recorded sha256 (not pinned)"
            }
        } else {
            "original removed"
        };
        if problems.is_empty() {
            lines.push(format!("{name}: ok ({original_state}; converted file as recorded)"));
        } else {
            sound = false;
            lines.push(format!(
                "{name}: {}; remove {} and run `coinbench weights fetch {name}`",
                problems.join("; "),
                named.file.display()
            ));
        }
    }
    Ok((lines, sound))
}

/// The model a run builds when `--model` is not given: `default` (the preset's), unless
/// the weights are a registry name for another backbone, whose model it then is
/// (`--weights r3m-resnet50` means resnet50; `vc1-vit-b16` keeps a preset's `vit-b16+coin`).
pub fn model_following(default: &str, weights: &coinbench_core::Weights) -> String {
    let coinbench_core::Weights::Named(named) = weights else { return default.to_string() };
    match (crate::ModelId::parse(default), crate::ModelId::parse(&named.model)) {
        (Ok(d), Ok(w)) if d.backbone == w.backbone => default.to_string(),
        _ => named.model.clone(),
    }
}

/// The registry name to suggest for a random-init `model`: a VC-1 checkpoint of its
/// backbone where there is one, else another name of it, else `vc1-vit-b16`.
pub fn suggested_for(model: &str) -> String {
    let (Ok(registry), Ok(id)) = (Registry::get(), crate::ModelId::parse(model)) else { return "vc1-vit-b16".into() };
    let fits = |e: &RegistryEntry| crate::ModelId::parse(&e.model).is_ok_and(|m| m.backbone == id.backbone);
    let mut names: Vec<(&String, &RegistryEntry)> = registry.entries.iter().filter(|(_, e)| fits(e)).collect();
    names.sort_by_key(|(_, e)| e.format != "vc1");
    names.first().map_or_else(|| "vc1-vit-b16".into(), |(n, _)| n.to_string())
}

/// The note a score from a random-init encoder is printed with: what it proves, and the
/// commands that give the real number.
pub fn random_init_note(task: &str, model: &str) -> String {
    let name = suggested_for(model);
    format!(
        "the encoder is random-init (--weights none): this score proves the path, not the encoder; the real number: \
         coinbench weights fetch {name} && make eval TASK={task} WEIGHTS={name}"
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use coinbench_core::Weights;

    #[test]
    fn the_model_follows_named_weights_of_another_backbone_and_a_random_score_names_its_checkpoint() {
        let r3m = Weights::parse("r3m-resnet50").unwrap();
        assert_eq!(model_following("vit-b16", &r3m), "resnet50");
        let vc1 = Weights::parse("vc1-vit-b16").unwrap();
        assert_eq!(model_following("vit-b16+coin", &vc1), "vit-b16+coin");
        assert_eq!(model_following("vit-ti16", &vc1), "vit-b16");
        assert_eq!(model_following("vit-ti16", &Weights::parse("vc1:/x.pth").unwrap()), "vit-ti16");
        assert_eq!(suggested_for("resnet50"), "r3m-resnet50");
        assert_eq!(suggested_for("vit-l16+coin"), "vc1-vit-l16");
        assert_eq!(suggested_for("vit-b16"), "vc1-vit-b16");
        assert!(random_init_note("adroit-pen", "resnet50")
            .ends_with("coinbench weights fetch r3m-resnet50 && make eval TASK=adroit-pen WEIGHTS=r3m-resnet50"));
    }
}
