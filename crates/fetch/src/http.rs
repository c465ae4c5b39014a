//! One source's download into the partial file beside the destination: resumed with a
//! Range request where an earlier try from the same URL left bytes, restarted where the
//! server ignores the Range (200 instead of 206), redirects followed, Google Drive's
//! confirmation page followed, a silent connection timed out.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use ureq::http::Response;
use ureq::{Body, ResponseExt};

use crate::{drive, hidden_sibling, FetchOptions, Source, SourceKind};

/// `.<name>.partial` beside the destination: the bytes received so far.
pub(crate) fn partial_path(dest: &Path) -> PathBuf {
    hidden_sibling(dest, "partial")
}

/// `.<name>.partial-url`: the URL the partial bytes came from; a partial from another
/// URL (the mirror's copy, another host) is not resumed, since its bytes may differ.
pub(crate) fn partial_url_path(dest: &Path) -> PathBuf {
    hidden_sibling(dest, "partial-url")
}

// ring's provider is deprecated only for lacking post-quantum key exchange, which the
// checkpoint hosts do not need; aws-lc-rs, which has it, costs minutes of C build.
#[allow(deprecated)]
fn agent(opts: &FetchOptions) -> ureq::Agent {
    ureq::Agent::config_builder()
        .timeout_connect(Some(opts.connect_timeout))
        .timeout_recv_response(Some(opts.read_timeout))
        .timeout_per_read(Some(opts.read_timeout))
        .http_status_as_error(false)
        .max_redirects(10)
        // ALL_PROXY, HTTPS_PROXY, HTTP_PROXY (either case), with NO_PROXY's exceptions.
        .proxy(ureq::Proxy::try_from_env())
        .user_agent("coinbench")
        .tls_config(
            ureq::tls::TlsConfig::builder()
                .unversioned_rustls_crypto_provider(std::sync::Arc::new(rustls::crypto::ring::default_provider()))
                .build(),
        )
        .build()
        .into()
}

/// What went wrong, in words for the list of sources tried.
fn describe(err: &ureq::Error, opts: &FetchOptions) -> String {
    match err {
        ureq::Error::Timeout(what) => format!(
            "timed out ({what}; connect timeout {:.0?}, read timeout {:.0?})",
            opts.connect_timeout, opts.read_timeout
        ),
        ureq::Error::Io(e) if e.kind() == std::io::ErrorKind::TimedOut => {
            format!("timed out: silent for {:.0?}", opts.read_timeout)
        }
        other => other.to_string(),
    }
}

/// Downloads `source` into the partial file and returns its path; an `Err` is what the
/// source answered. The partial file is kept after a dropped connection, to resume.
pub(crate) fn download(source: &Source, dest: &Path, opts: &FetchOptions) -> Result<PathBuf, String> {
    let outcome = download_into(source, dest, opts);
    let partial = partial_path(dest);
    // Nothing received: nothing to resume, so nothing is left behind.
    if outcome.is_err() && std::fs::metadata(&partial).map_or(true, |m| m.len() == 0) {
        let _ = std::fs::remove_file(&partial);
        let _ = std::fs::remove_file(partial_url_path(dest));
    }
    outcome
}

fn download_into(source: &Source, dest: &Path, opts: &FetchOptions) -> Result<PathBuf, String> {
    let partial = partial_path(dest);
    let url_file = partial_url_path(dest);
    let same_url = std::fs::read_to_string(&url_file).is_ok_and(|u| u == source.url);
    let mut have = if same_url { std::fs::metadata(&partial).map_or(0, |m| m.len()) } else { 0 };
    if have == 0 {
        let _ = std::fs::remove_file(&partial);
    }
    std::fs::write(&url_file, &source.url).map_err(|e| format!("cannot write {}: {e}", url_file.display()))?;
    let agent = agent(opts);
    let mut url = source.url.clone();
    // Two hops at most: Drive's confirmation page, and a resume the server refused.
    for _ in 0..4 {
        let mut request = agent.get(&url);
        if have > 0 {
            request = request.header("Range", format!("bytes={have}-"));
        }
        let response = request.call().map_err(|e| describe(&e, opts))?;
        let header = |name: &str| response.headers().get(name).and_then(|v| v.to_str().ok()).map(str::to_string);
        if source.kind == SourceKind::GoogleDrive
            && drive::is_confirmation_page(header("content-type").as_deref(), header("content-disposition").as_deref())
        {
            let page_url = response.get_uri().to_string();
            let page =
                response.into_body().with_config().limit(4 << 20).read_to_string().map_err(|e| describe(&e, opts))?;
            url = drive::confirm_url(&page, &page_url)
                .ok_or("Google Drive answered a page without a download link (a quota refusal?)")?;
            continue;
        }
        match response.status().as_u16() {
            206 if content_range_start(header("content-range").as_deref()) == Some(have) => {}
            // The server ignored the Range (or answered another one): start again.
            200 | 206 => have = 0,
            416 if have > 0 => {
                have = 0;
                let _ = std::fs::remove_file(&partial);
                continue;
            }
            status => return Err(format!("HTTP {status}")),
        }
        stream(response, &partial, have, opts)?;
        let _ = std::fs::remove_file(&url_file);
        return Ok(partial);
    }
    Err("too many confirmation pages or refused resumes".into())
}

/// `bytes START-END/TOTAL` → START.
fn content_range_start(value: Option<&str>) -> Option<u64> {
    value?.trim().strip_prefix("bytes")?.trim().split('-').next()?.trim().parse().ok()
}

/// Writes the body after the `have` bytes already in `partial`.
fn stream(response: Response<Body>, partial: &Path, have: u64, opts: &FetchOptions) -> Result<(), String> {
    let announced = response.body().content_length();
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(have > 0)
        .truncate(have == 0)
        .open(partial)
        .map_err(|e| format!("cannot write {}: {e}", partial.display()))?;
    let bar = coinbench_core::progress::byte_bar(opts.show_progress, announced.map_or(0, |n| n + have), &opts.label);
    bar.set_position(have);
    let mut reader = response.into_body().into_reader();
    let mut buf = vec![0u8; 1 << 16];
    let mut received = 0u64;
    let outcome: Result<(), String> = loop {
        let n = match reader.read(&mut buf) {
            Ok(0) => break Ok(()),
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                break Err(format!("timed out: silent for {:.0?}", opts.read_timeout))
            }
            Err(e) => break Err(e.to_string()),
        };
        if let Err(e) = file.write_all(&buf[..n]) {
            bar.finish_and_clear();
            return Err(format!("cannot write {}: {e}", partial.display()));
        }
        received += n as u64;
        bar.inc(n as u64);
    };
    let _ = file.sync_all();
    bar.finish_and_clear();
    let outcome = match (outcome, announced) {
        (Ok(()), Some(n)) if received != n => Err(format!("the body ended after {received} of {n} bytes")),
        (o, _) => o,
    };
    outcome.map_err(|e| format!("{e} (connection lost after {} bytes; fetching again resumes)", have + received))
}
