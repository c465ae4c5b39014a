//! The OS file lock that makes concurrent fetches of one file download it once, and the
//! lock file (`*.lock.json`) that records what was fetched: from where, its sha256 and
//! size, so that a lab can pin what it saw and `verify` can recheck the cache.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

/// An exclusive lock on a file, held until dropped (flock: released by the OS when the
/// process dies, so a killed array task never leaves the others waiting).
pub struct FileLock {
    _file: std::fs::File,
}

impl FileLock {
    /// Waits for the lock on `path` (created if missing).
    pub fn acquire(path: &Path) -> std::io::Result<FileLock> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        let file = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(path)?;
        file.lock()?;
        Ok(FileLock { _file: file })
    }
}

/// What one fetch put in the cache.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// The URL the bytes came from (or `file:` + path for a file added by hand).
    pub source: String,
    pub sha256: String,
    pub size: u64,
    /// Whether the sha256 matched one the registry pins (otherwise it is what was seen).
    pub pinned: bool,
    pub fetched_at: String,
    /// What the caller made of it (e.g. the converted file and its sha256).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub derived: BTreeMap<String, String>,
}

/// The records of a lock file, by key; none where the file does not exist.
pub fn read_records(lock_file: &Path) -> Result<BTreeMap<String, Record>> {
    match std::fs::read_to_string(lock_file) {
        Ok(text) => serde_json::from_str(&text).with_context(|| {
            format!("{} is not a lock file of fetched files; move it away and fetch again", lock_file.display())
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(BTreeMap::new()),
        Err(e) => Err(e).with_context(|| format!("cannot read {}", lock_file.display())),
    }
}

/// Sets `key`'s record in `lock_file`: read, changed and written atomically under the
/// lock file's own OS lock, so that fetches of different names at once lose no record.
pub fn record(lock_file: &Path, key: &str, entry: &Record) -> Result<()> {
    let guard_path = crate::lock_path(lock_file);
    let _guard = FileLock::acquire(&guard_path).with_context(|| format!("cannot lock {}", guard_path.display()))?;
    let mut records = read_records(lock_file)?;
    records.insert(key.to_string(), entry.clone());
    let text = serde_json::to_string_pretty(&records)? + "\n";
    coinbench_core::write_atomic(lock_file, text.as_bytes())
        .with_context(|| format!("cannot write {}", lock_file.display()))
}
