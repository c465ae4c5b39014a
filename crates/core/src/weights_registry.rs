//! The registry of named checkpoints, `envs/weights/registry.json`: for each name the model it
//! fits, the format its file is in, and the places it can be fetched from, in the order
//! to try them, with the checksum each is known to serve and where each fact was read.
//! Loaded and checked once; every command that takes `--weights NAME` reads it here.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Context, Result};
use serde::Deserialize;

/// How a source serves its file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SourceKind {
    /// A plain HTTP(S) URL.
    Plain,
    /// A Hugging Face `resolve/` URL: redirects to a CDN, followed.
    Huggingface,
    /// A Google Drive `uc?export=download&id=…` URL: large files answer with a
    /// confirmation page first.
    GoogleDrive,
}

/// One place a checkpoint can be fetched from.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistrySource {
    pub url: String,
    pub kind: SourceKind,
    /// The sha256 this source is known to serve; a download that differs is refused.
    #[serde(default)]
    pub sha256: Option<String>,
    /// The exact size in bytes this source is known to serve.
    #[serde(default)]
    pub size: Option<u64>,
    /// The size as reported upstream ("448 MB"), for the listing.
    #[serde(default)]
    pub approx_size: Option<String>,
    /// Notes on the host: reported dead, quota refusals.
    #[serde(default)]
    pub note: Option<String>,
    /// Where the URL and the checksum were read (repository@commit file lines).
    pub read_from: String,
}

/// One named checkpoint.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistryEntry {
    /// The upstream file's name (kept under it in the cache's `originals/<name>/`).
    pub file: String,
    /// The model id the checkpoint fits (`vit-b16`, `resnet50`, …).
    pub model: String,
    /// The `--weights` kind its file is in (`clip`, `mvp`, `vc1`, `r3m`, `vip`).
    pub format: String,
    pub about: String,
    /// Where its layout (keys kept and dropped) was read.
    pub layout_read_from: String,
    pub sources: Vec<RegistrySource>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RegistryFile {
    #[allow(dead_code)]
    about: String,
    weights: BTreeMap<String, RegistryEntry>,
}

/// The named checkpoints, by name.
#[derive(Debug, Clone)]
pub struct Registry {
    pub path: PathBuf,
    pub entries: BTreeMap<String, RegistryEntry>,
}

/// The formats an entry may name (those of `Weights::parse`'s `KIND:PATH`).
const FORMATS: [&str; 5] = ["clip", "mvp", "vc1", "r3m", "vip"];

impl Registry {
    /// `envs/weights/registry.json` of the checkout, read and checked once per process.
    pub fn get() -> Result<&'static Registry> {
        static REGISTRY: OnceLock<std::result::Result<Registry, String>> = OnceLock::new();
        REGISTRY
            .get_or_init(|| {
                Registry::load(&crate::paths::envs_dir().join("weights").join("registry.json"))
                    .map_err(|e| format!("{e:#}"))
            })
            .as_ref()
            .map_err(|e| anyhow!("{e}"))
    }

    /// Reads and checks a registry file; every problem names the entry and the fix.
    pub fn load(path: &Path) -> Result<Registry> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the weights registry {}", path.display()))?;
        let file: RegistryFile = serde_json::from_str(&text)
            .map_err(|e| anyhow!("the weights registry {} is not valid: {e}", path.display()))?;
        for (name, entry) in &file.weights {
            entry.check(name).with_context(|| format!("the weights registry {}", path.display()))?;
        }
        Ok(Registry { path: path.to_path_buf(), entries: file.weights })
    }

    pub fn entry(&self, name: &str) -> Option<&RegistryEntry> {
        self.entries.get(name)
    }

    pub fn names(&self) -> Vec<&str> {
        self.entries.keys().map(String::as_str).collect()
    }
}

impl RegistryEntry {
    fn check(&self, name: &str) -> Result<()> {
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-') {
            bail!("entry '{name}': a name is lower-case letters, digits and '-'");
        }
        if !FORMATS.contains(&self.format.as_str()) {
            bail!("entry '{name}': format '{}' is not one of {}", self.format, FORMATS.join(", "));
        }
        if self.file.is_empty() || self.file.contains(['/', '\\']) {
            bail!("entry '{name}': file '{}' must be a plain file name", self.file);
        }
        if self.sources.is_empty() {
            bail!("entry '{name}': no sources; give at least one URL to fetch it from");
        }
        for s in &self.sources {
            if !(s.url.starts_with("https://") || s.url.starts_with("http://")) {
                bail!("entry '{name}': source '{}' is not an http(s) URL", s.url);
            }
            if let Some(sha) = &s.sha256 {
                if sha.len() != 64 || !sha.chars().all(|c| c.is_ascii_digit() || ('a'..='f').contains(&c)) {
                    bail!(
                        "entry '{name}': source {} pins sha256 '{sha}', which is not 64 lower-case hex digits",
                        s.url
                    );
                }
            }
            if s.read_from.trim().is_empty() {
                bail!("entry '{name}': source {} does not say where it was read from", s.url);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_committed_registry_loads_and_names_a_model_and_format_for_each_entry() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../envs/weights/registry.json");
        let reg = Registry::load(&path).unwrap();
        for name in ["clip-vit-b16", "mvp-vit-b16", "vc1-vit-b16", "vc1-vit-l16", "r3m-resnet50", "vip-resnet50"] {
            let e = reg.entry(name).unwrap_or_else(|| panic!("{name} missing from the registry"));
            assert!(!e.sources.is_empty(), "{name}");
        }
        assert_eq!(reg.entry("vc1-vit-l16").unwrap().model, "vit-l16");
        assert_eq!(reg.entry("r3m-resnet50").unwrap().format, "r3m");
    }

    #[test]
    fn a_bad_entry_is_refused_with_its_name_and_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("weights.json");
        let write = |body: &str| std::fs::write(&path, format!(r#"{{"about": "x", "weights": {{{body}}}}}"#)).unwrap();
        let source = r#"{"url": "https://h/f.pth", "kind": "plain", "read_from": "r"}"#;
        write(&format!(
            r#""a": {{"file": "f.pth", "model": "vit-b16", "format": "vc2", "about": "", "layout_read_from": "r", "sources": [{source}]}}"#
        ));
        let err = format!("{:#}", Registry::load(&path).unwrap_err());
        assert!(err.contains("entry 'a': format 'vc2'"), "{err}");
        let pinned = r#"{"url": "https://h/f.pth", "kind": "plain", "sha256": "abc", "read_from": "r"}"#;
        write(&format!(
            r#""a": {{"file": "f.pth", "model": "vit-b16", "format": "vc1", "about": "", "layout_read_from": "r", "sources": [{pinned}]}}"#
        ));
        let err = format!("{:#}", Registry::load(&path).unwrap_err());
        assert!(err.contains("pins sha256 'abc'"), "{err}");
        write(&format!(
            r#""a": {{"file": "f.pth", "model": "vit-b16", "format": "vc1", "about": "", "layout_read_from": "r", "sources": [{source}], "extra": 1}}"#
        ));
        let err = format!("{:#}", Registry::load(&path).unwrap_err());
        assert!(err.contains("unknown field `extra`"), "{err}");
    }
}
