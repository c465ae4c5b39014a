//! Downloads one file from an ordered list of sources into a destination: the mirror's
//! copy of each source first (`COINBENCH_MIRROR`), then the sources themselves; a
//! download streams to a partial file beside the destination and is resumed with an HTTP
//! Range request after an interruption; Google Drive's confirmation page is followed; the
//! sha256 a source is pinned to is checked before the file takes the destination's name,
//! and a mismatch leaves nothing behind. Concurrent fetches of one destination (array
//! jobs starting at once) download it once: the others wait on an OS file lock and then
//! find the file. What was fetched is recorded in a lock file ([`record`]).
//!
//! Blocking (ureq), no async runtime: the callers are command-line tools and workers.

mod drive;
mod http;
mod lockfile;

use std::path::{Path, PathBuf};
use std::time::Duration;

pub use coinbench_core::weights_registry::SourceKind;
pub use lockfile::{read_records, record, FileLock, Record};

/// One place a file can be fetched from.
#[derive(Debug, Clone, PartialEq)]
pub struct Source {
    pub url: String,
    pub kind: SourceKind,
    /// The sha256 this source is known to serve: anything else is refused.
    pub sha256: Option<String>,
    /// The size in bytes it is known to serve: anything else is refused.
    pub size: Option<u64>,
}

impl Source {
    pub fn plain(url: &str) -> Source {
        Source { url: url.to_string(), kind: SourceKind::Plain, sha256: None, size: None }
    }
}

/// How a fetch reaches the network.
#[derive(Debug, Clone)]
pub struct FetchOptions {
    /// Tried before the sources: holds each at `<mirror>/<host>/<path>`.
    pub mirror: Option<String>,
    /// How long a connection may take to open.
    pub connect_timeout: Duration,
    /// How long a connection may stay silent (per read) before the source counts as failed.
    pub read_timeout: Duration,
    /// Whether to show a progress bar.
    pub show_progress: bool,
    /// The progress bar's label.
    pub label: String,
}

impl FetchOptions {
    /// `COINBENCH_MIRROR`; `COINBENCH_FETCH_CONNECT_TIMEOUT_S` (default 30) and
    /// `COINBENCH_FETCH_READ_TIMEOUT_S` (default 60); the proxy variables are read by the
    /// HTTP client itself (`HTTPS_PROXY`, `HTTP_PROXY`, `ALL_PROXY`, `NO_PROXY`).
    pub fn from_env(label: &str) -> anyhow::Result<FetchOptions> {
        let secs = |var: &str, default: f64| -> anyhow::Result<Duration> {
            match std::env::var(var) {
                Ok(v) => v
                    .parse::<f64>()
                    .ok()
                    .filter(|s| *s > 0.0)
                    .map(Duration::from_secs_f64)
                    .ok_or_else(|| anyhow::anyhow!("{var}={v} is not a positive number of seconds")),
                Err(_) => Ok(Duration::from_secs_f64(default)),
            }
        };
        Ok(FetchOptions {
            mirror: std::env::var("COINBENCH_MIRROR").ok().filter(|m| !m.trim().is_empty()),
            connect_timeout: secs("COINBENCH_FETCH_CONNECT_TIMEOUT_S", 30.0)?,
            read_timeout: secs("COINBENCH_FETCH_READ_TIMEOUT_S", 60.0)?,
            show_progress: coinbench_core::progress::show_bars(),
            label: label.to_string(),
        })
    }
}

/// A file in place at the destination.
#[derive(Debug, Clone, PartialEq)]
pub struct Fetched {
    pub path: PathBuf,
    /// The URL it came from; `None` when it was already there (another process fetched it).
    pub url: Option<String>,
    pub sha256: String,
    pub size: u64,
    /// Whether the sha256 was checked against a pinned one.
    pub pinned: bool,
}

/// One source tried and what it answered.
#[derive(Debug, Clone, PartialEq)]
pub struct Attempt {
    pub url: String,
    pub answer: String,
}

/// Why no source gave the file.
#[derive(Debug, thiserror::Error)]
pub enum FetchError {
    #[error("{}", describe_attempts(.0))]
    AllFailed(Vec<Attempt>),
    #[error("{0}")]
    Local(String),
}

fn describe_attempts(attempts: &[Attempt]) -> String {
    let mut s = String::from("no source gave the file:");
    for a in attempts {
        s += &format!("\n  {} — {}", a.url, a.answer);
    }
    s
}

/// `<mirror>/<host>/<path and query>` for `url`; `None` for a URL without a host.
pub fn mirror_url(mirror: &str, url: &str) -> Option<String> {
    let rest = url.split_once("://")?.1;
    let (host, path) = rest.split_once('/').unwrap_or((rest, ""));
    let host = host.rsplit('@').next()?.split(':').next()?;
    Some(format!("{}/{host}/{path}", mirror.trim_end_matches('/')))
}

/// The URLs a fetch tries, in order: each source's mirror copy, then each source.
pub fn candidates(sources: &[Source], mirror: Option<&str>) -> Vec<Source> {
    let mirrored = mirror
        .into_iter()
        .flat_map(|m| sources.iter().filter_map(move |s| Some(Source { url: mirror_url(m, &s.url)?, ..s.clone() })));
    mirrored.chain(sources.iter().cloned()).collect()
}

/// The hidden lock file beside `dest` that serialises fetches of it.
pub fn lock_path(dest: &Path) -> PathBuf {
    hidden_sibling(dest, "lock")
}

fn hidden_sibling(dest: &Path, suffix: &str) -> PathBuf {
    let name = dest.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dest.with_file_name(format!(".{name}.{suffix}"))
}

/// Fetches `dest` from the first of `sources` (after their mirror copies) that gives a
/// file of the pinned checksum. Already there (another process fetched it while this one
/// waited on the lock): returns it, hashed. Each failure is kept and reported.
pub fn fetch(sources: &[Source], dest: &Path, opts: &FetchOptions) -> Result<Fetched, FetchError> {
    let local = |what: &str, e: &dyn std::fmt::Display| FetchError::Local(format!("{what}: {e}"));
    let dir = dest.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| local(&format!("cannot create {}", dir.display()), &e))?;
    let _lock = FileLock::acquire(&lock_path(dest)).map_err(|e| local("cannot lock", &e))?;
    if dest.is_file() {
        let sha256 = coinbench_core::sha256_of_file(dest).map_err(|e| local("cannot hash", &e))?;
        let size = std::fs::metadata(dest).map(|m| m.len()).unwrap_or(0);
        return Ok(Fetched { path: dest.to_path_buf(), url: None, sha256, size, pinned: false });
    }
    let mut attempts = Vec::new();
    for source in candidates(sources, opts.mirror.as_deref()) {
        match attempt(&source, dest, opts) {
            Ok(fetched) => {
                let _ = std::fs::remove_file(http::partial_path(dest));
                return Ok(fetched);
            }
            Err(answer) => attempts.push(Attempt { url: source.url.clone(), answer }),
        }
    }
    Err(FetchError::AllFailed(attempts))
}

/// One source: download (resuming), check, move into place.
fn attempt(source: &Source, dest: &Path, opts: &FetchOptions) -> Result<Fetched, String> {
    let partial = http::download(source, dest, opts)?;
    let refuse = |why: String| {
        let _ = std::fs::remove_file(&partial);
        let _ = std::fs::remove_file(http::partial_url_path(dest));
        Err(why)
    };
    let size = std::fs::metadata(&partial).map_err(|e| e.to_string())?.len();
    if let Some(want) = source.size.filter(|w| *w != size) {
        return refuse(format!("served {size} bytes, the source is known to serve {want}: refused"));
    }
    let sha256 = coinbench_core::sha256_of_file(&partial).map_err(|e| format!("{e:#}"))?;
    if let Some(want) = source.sha256.as_deref().filter(|w| *w != sha256) {
        return refuse(format!("sha256 mismatch: served {sha256}, pinned {want}: refused"));
    }
    std::fs::rename(&partial, dest).map_err(|e| format!("cannot move the download to {}: {e}", dest.display()))?;
    Ok(Fetched {
        path: dest.to_path_buf(),
        url: Some(source.url.clone()),
        sha256,
        size,
        pinned: source.sha256.is_some(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mirror_holds_each_file_at_its_host_and_path() {
        let m = "http://127.0.0.1:8/m/";
        assert_eq!(
            mirror_url(m, "https://dl.fbaipublicfiles.com/eai-vc/vc1_vitb.pth").unwrap(),
            "http://127.0.0.1:8/m/dl.fbaipublicfiles.com/eai-vc/vc1_vitb.pth"
        );
        assert_eq!(
            mirror_url(m, "https://drive.google.com/uc?export=download&id=X").unwrap(),
            "http://127.0.0.1:8/m/drive.google.com/uc?export=download&id=X"
        );
        assert_eq!(mirror_url(m, "http://u@host:99/a").unwrap(), "http://127.0.0.1:8/m/host/a");
        let order: Vec<String> = candidates(&[Source::plain("https://a/x"), Source::plain("https://b/y")], Some(m))
            .into_iter()
            .map(|s| s.url)
            .collect();
        assert_eq!(order, ["http://127.0.0.1:8/m/a/x", "http://127.0.0.1:8/m/b/y", "https://a/x", "https://b/y"]);
    }
}
