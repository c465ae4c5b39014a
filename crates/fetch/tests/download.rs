use std::path::Path;
use std::time::Duration;

use coinbench_fetch::{fetch, FetchError, FetchOptions, Source, SourceKind};

use crate::server::{Proxy, Route, Server};

fn opts(mirror: Option<String>) -> FetchOptions {
    FetchOptions {
        mirror,
        connect_timeout: Duration::from_secs(5),
        read_timeout: Duration::from_secs(5),
        show_progress: false,
        label: "test".into(),
    }
}

/// Bytes that differ from place to place, so that a resume from the wrong offset shows.
fn payload(n: usize) -> Vec<u8> {
    (0..n).map(|i| (i * 7 + i / 251) as u8).collect()
}

fn sha(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(bytes))
}

/// Every entry under `dir` but lock files, as relative paths.
fn listing(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let name = e.path().strip_prefix(dir).unwrap().display().to_string();
            if e.path().is_dir() {
                stack.push(e.path());
            }
            if !name.ends_with(".lock") {
                out.push(name);
            }
        }
    }
    out.sort();
    out
}

fn lock() -> std::sync::MutexGuard<'static, ()> {
    crate::NET.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn a_dropped_connection_is_resumed_with_range_and_a_server_ignoring_range_restarts() {
    let _net = lock();
    let server = Server::start();
    let body = payload(300_000);
    server.route("/eai-vc/vc1_vitb.pth", Route::DropsAfter(body.clone(), 120_000));
    let tmp = tempfile::tempdir().unwrap();
    let dest = tmp.path().join("vc1_vitb.pth");
    let source = Source::plain(&format!("{}/eai-vc/vc1_vitb.pth", server.url()));
    let err = fetch(std::slice::from_ref(&source), &dest, &opts(None)).unwrap_err().to_string();
    assert!(err.contains("vc1_vitb.pth —") && err.contains("connection lost after 120000 bytes"), "{err}");
    assert!(!dest.exists(), "a half download took the file's name");

    let got = fetch(std::slice::from_ref(&source), &dest, &opts(None)).unwrap();
    assert_eq!(got.sha256, sha(&body));
    assert_eq!(std::fs::read(&dest).unwrap(), body);
    let seen = server.seen();
    assert_eq!(seen.len(), 2, "{seen:?}");
    assert_eq!((seen[0].range.as_deref(), seen[1].range.as_deref()), (None, Some("bytes=120000-")), "{seen:?}");
    assert_eq!(listing(tmp.path()), ["vc1_vitb.pth"], "the partial file was left");

    // A server that answers a resume with the whole file (200): written from the start.
    server.route("/other.pth", Route::DropsAfter(body.clone(), 50_000));
    let dest = tmp.path().join("other.pth");
    let source = Source::plain(&format!("{}/other.pth", server.url()));
    assert!(fetch(std::slice::from_ref(&source), &dest, &opts(None)).is_err());
    server.route("/other.pth", Route::IgnoresRange(body.clone()));
    let got = fetch(&[source], &dest, &opts(None)).unwrap();
    assert_eq!(server.seen().last().unwrap().range.as_deref(), Some("bytes=50000-"));
    assert_eq!((got.sha256, got.size), (sha(&body), body.len() as u64));
}

#[test]
fn a_pinned_checksum_that_does_not_match_is_refused_and_leaves_the_cache_as_it_was() {
    let _net = lock();
    let server = Server::start();
    server.route("/f.pth", Route::File(payload(10_000)));
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("already.safetensors"), b"x").unwrap();
    let before = listing(tmp.path());
    let dest = tmp.path().join("originals").join("f.pth");
    let pinned = Source { sha256: Some(sha(b"other bytes")), ..Source::plain(&format!("{}/f.pth", server.url())) };
    let err = fetch(&[pinned], &dest, &opts(None)).unwrap_err().to_string();
    assert!(
        err.contains(&format!("sha256 mismatch: served {}, pinned {}", sha(&payload(10_000)), sha(b"other bytes"))),
        "{err}"
    );
    let after: Vec<String> = listing(tmp.path()).into_iter().filter(|p| p != "originals").collect();
    assert_eq!(after, before, "a refused download left something");
}

#[test]
fn the_mirror_is_tried_first_a_404_falls_through_and_every_failure_is_named() {
    let _net = lock();
    let server = Server::start();
    let silent = Server::start();
    silent.route("/slow.pth", Route::Silent);
    let body = payload(5_000);
    // The mirror holds the second source's file at <mirror>/<host>/<path>.
    server.route("/mirror/127.0.0.1/b/second.pth", Route::File(body.clone()));
    let tmp = tempfile::tempdir().unwrap();
    let sources = [Source::plain("http://127.0.0.1:1/a/first.pth"), Source::plain("http://127.0.0.1:1/b/second.pth")];
    let got = fetch(&sources, &tmp.path().join("w.pth"), &opts(Some(format!("{}/mirror", server.url())))).unwrap();
    assert_eq!(got.url.as_deref(), Some(format!("{}/mirror/127.0.0.1/b/second.pth", server.url()).as_str()));
    assert_eq!(got.sha256, sha(&body));
    assert_eq!(server.count("/mirror/127.0.0.1/a/first.pth"), 1, "the first source's mirror copy was not tried first");

    // Nothing anywhere: each source with its answer (404, refused connection, a silent server).
    let sources = [
        Source::plain(&format!("{}/missing.pth", server.url())),
        Source::plain("http://127.0.0.1:1/refused.pth"),
        Source::plain(&format!("{}/slow.pth", silent.url())),
    ];
    let quick = FetchOptions { read_timeout: Duration::from_millis(400), ..opts(None) };
    let started = std::time::Instant::now();
    let err = fetch(&sources, &tmp.path().join("none.pth"), &quick).unwrap_err();
    assert!(started.elapsed() < Duration::from_secs(5), "a silent server was waited on for {:?}", started.elapsed());
    let FetchError::AllFailed(attempts) = &err else { panic!("{err}") };
    let answers: Vec<&str> = attempts.iter().map(|a| a.answer.as_str()).collect();
    assert_eq!(answers[0], "HTTP 404", "{err}");
    assert!(answers[1].to_lowercase().contains("refused"), "{err}");
    assert!(answers[2].contains("timed out"), "{err}");
}

#[test]
fn google_drive_s_confirmation_page_is_followed_by_its_link_or_its_form() {
    let _net = lock();
    let server = Server::start();
    let body = payload(8_000);
    let url = server.url();
    server.route(
        "/uc?export=download&id=ABC",
        Route::Page(
            r#"<p>can't scan</p><a href="/uc?export=download&amp;confirm=t&amp;id=ABC">Download anyway</a>"#.into(),
        ),
    );
    server.route("/uc?export=download&confirm=t&id=ABC", Route::Attachment(body.clone()));
    server.route(
        "/uc?export=download&id=FORM",
        Route::Page(format!(
            r#"<form id="download-form" action="{url}/download" method="get"><input type="hidden" name="id" value="FORM">
            <input type="hidden" name="export" value="download"><input type="hidden" name="confirm" value="t">
            <input type="hidden" name="uuid" value="9f"></form>"#
        )),
    );
    server.route("/download?id=FORM&export=download&confirm=t&uuid=9f", Route::Attachment(body.clone()));
    let tmp = tempfile::tempdir().unwrap();
    for id in ["ABC", "FORM"] {
        let source =
            Source { kind: SourceKind::GoogleDrive, ..Source::plain(&format!("{url}/uc?export=download&id={id}")) };
        let got = fetch(&[source], &tmp.path().join(format!("{id}.pt")), &opts(None)).unwrap();
        assert_eq!(got.sha256, sha(&body), "{id}");
    }
    // Redirects (Hugging Face's resolve/ → its CDN) are followed.
    server.route("/resolve/main/pytorch_model.bin", Route::Redirect(format!("{url}/cdn/blob")));
    server.route("/cdn/blob", Route::File(body.clone()));
    let got = fetch(
        &[Source::plain(&format!("{url}/resolve/main/pytorch_model.bin"))],
        &tmp.path().join("hf.bin"),
        &opts(None),
    );
    assert_eq!(got.unwrap().sha256, sha(&body));
}

#[test]
fn two_fetches_at_once_download_once_and_the_other_uses_the_file() {
    let _net = lock();
    let server = Server::start();
    let body = payload(200_000);
    server.route("/big.pth", Route::Slow(body.clone()));
    let tmp = tempfile::tempdir().unwrap();
    let dest = tmp.path().join("big.pth");
    let source = Source::plain(&format!("{}/big.pth", server.url()));
    let results: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> =
            (0..3).map(|_| s.spawn(|| fetch(std::slice::from_ref(&source), &dest, &opts(None)))).collect();
        handles.into_iter().map(|h| h.join().unwrap().unwrap()).collect()
    });
    assert_eq!(server.count("/big.pth"), 1, "three fetches at once downloaded {} times", server.count("/big.pth"));
    assert!(results.iter().all(|r| r.sha256 == sha(&body)));
    assert_eq!(results.iter().filter(|r| r.url.is_some()).count(), 1, "{results:?}");
}

#[test]
fn the_proxy_variables_route_the_download_through_the_proxy_and_no_proxy_bypasses_it() {
    let _net = lock();
    let server = Server::start();
    let proxy = Proxy::start();
    server.route("/p.pth", Route::File(payload(4_000)));
    let tmp = tempfile::tempdir().unwrap();
    let source = Source::plain(&format!("{}/p.pth", server.url()));
    // SAFETY: the tests take turns (NET), so no other thread reads the environment now.
    unsafe {
        std::env::set_var("HTTP_PROXY", format!("http://127.0.0.1:{}", proxy.port));
        std::env::remove_var("NO_PROXY");
    }
    let through = fetch(std::slice::from_ref(&source), &tmp.path().join("a.pth"), &opts(None));
    unsafe { std::env::set_var("NO_PROXY", "127.0.0.1") };
    let direct = fetch(std::slice::from_ref(&source), &tmp.path().join("b.pth"), &opts(None));
    unsafe {
        std::env::remove_var("HTTP_PROXY");
        std::env::remove_var("NO_PROXY");
    }
    assert_eq!(through.unwrap().sha256, sha(&payload(4_000)));
    assert_eq!(direct.unwrap().sha256, sha(&payload(4_000)));
    assert_eq!(proxy.tunnels(), [format!("127.0.0.1:{}", server.port)], "only the first fetch goes through the proxy");
    assert_eq!(server.count("/p.pth"), 2);
}
