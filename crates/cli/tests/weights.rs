//! `coinbench weights` and `--weights NAME` against a real HTTP server on 127.0.0.1
//! acting as the mirror (`COINBENCH_MIRROR`). The upstream hosts are reached, if at all,
//! only through `HTTPS_PROXY` pointed at a closed local port: nothing leaves the machine.

use std::path::Path;
use std::process::Command;

use crate::common::{coinbench, ok, refused};
use crate::server::{Route, Server};

const VC1_MIRROR_PATH: &str = "/dl.fbaipublicfiles.com/eai-vc/vc1_vitb.pth";
const VC1_HF_MIRROR_PATH: &str = "/huggingface.co/facebook/vc1-base/resolve/main/pytorch_model.bin";

/// `coinbench` with its cache in `cache`, the mirror at `mirror`, and every host but
/// 127.0.0.1 behind a proxy that refuses.
fn cached(results: &Path, cache: &Path, mirror: &str) -> Command {
    let mut cmd = coinbench(results);
    cmd.env("COINBENCH_CACHE", cache)
        .env("COINBENCH_MIRROR", mirror)
        .env("HTTPS_PROXY", "http://127.0.0.1:1")
        .env("HTTP_PROXY", "http://127.0.0.1:1")
        .env("NO_PROXY", "127.0.0.1")
        .env_remove("ALL_PROXY")
        .env_remove("COINBENCH_OFFLINE");
    cmd
}

fn sha256(path: &Path) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(std::fs::read(path).unwrap()))
}

/// Everything under `dir` but the (empty) OS lock files, as relative paths.
fn listing(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.path().is_dir() {
                stack.push(e.path());
            } else if !e.path().to_string_lossy().ends_with(".lock") {
                out.push(e.path().strip_prefix(dir).unwrap().display().to_string());
            }
        }
    }
    out.sort();
    out
}

/// From `convert_then_embed_a_rendered_frame`, with its MVP-format ViT-Ti checkpoint, the
/// file `coinbench convert` made of it and the features `embed` gave with that file:
/// `weights fetch vc1-vit-b16` from the mirror converts it into the cache with its name,
/// source and sha256 in the metadata and the lock file, and `embed --weights
/// vc1-vit-b16` gives the same features; `weights add` takes it by hand; `verify`
/// notices a changed file.
pub fn fetched_weights_embed_as_converted_ones(tmp: &Path, checkpoint: &Path, images: &[&Path], features: &Path) {
    let server = Server::start();
    server.route(VC1_MIRROR_PATH, Route::File(std::fs::read(checkpoint).unwrap()));
    let cache = tmp.join("cache");
    let run = || cached(tmp, &cache, &server.url());
    let printed = ok(run().args(["weights", "fetch", "vc1-vit-b16"]).output().unwrap(), "weights fetch");
    let sha = sha256(checkpoint);
    assert!(printed.contains(&format!("sha256 {sha} (nothing pinned it")), "{printed}");
    let file = cache.join("weights/vc1-vit-b16.safetensors");
    let meta = coinbench_models::weights::safetensors_metadata(&file).unwrap();
    let source = format!("{}{VC1_MIRROR_PATH}", server.url());
    assert_eq!((meta["name"].as_str(), meta["original_sha256"].as_str()), ("vc1-vit-b16", sha.as_str()), "{meta:?}");
    assert_eq!(meta["source_url"], source);
    let lock: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cache.join("weights/weights.lock.json")).unwrap()).unwrap();
    assert_eq!((&lock["vc1-vit-b16"]["sha256"], &lock["vc1-vit-b16"]["source"]), (&sha.clone().into(), &source.into()));

    // The cached name embeds as the converted file did; the server is not asked again.
    let by_name = tmp.join("by-name.safetensors");
    let mut embed = run();
    embed.args(["embed", "vit-ti16", "--weights", "vc1-vit-b16", "--out"]).arg(&by_name).arg("--image").args(images);
    ok(embed.output().unwrap(), "embed --weights vc1-vit-b16");
    let (a, b) = (&crate::common::tensors(&by_name)["features"], &crate::common::tensors(features)["features"]);
    assert!(a.equal(b), "the fetched weights' features differ from the converted file's");
    assert_eq!(server.count(VC1_MIRROR_PATH), 1, "{:?}", server.seen());

    // By hand: the same checkpoint as MVP's (its own format); then `verify` sees both.
    let printed = ok(run().args(["weights", "add", "mvp-vit-b16"]).arg(checkpoint).output().unwrap(), "weights add");
    assert!(printed.contains(&format!("sha256 {sha}")) && printed.contains("mvp-vit-b16.safetensors"), "{printed}");
    let verified = ok(run().args(["weights", "verify"]).output().unwrap(), "weights verify");
    for name in ["vc1-vit-b16", "mvp-vit-b16"] {
        assert!(verified.contains(&format!("{name}: ok (original matches the recorded sha256")), "{verified}");
    }
    let mut changed = std::fs::read(&file).unwrap();
    *changed.last_mut().unwrap() ^= 1;
    std::fs::write(&file, changed).unwrap();
    let err = refused(run().args(["weights", "verify"]).output().unwrap(), "verify of a changed file");
    assert!(err.contains("do not match what was recorded"), "{err}");
    let listed = ok(run().args(["weights", "list"]).output().unwrap(), "weights list");
    let line = listed.lines().find(|l| l.starts_with("mvp-vit-b16 ")).unwrap();
    assert!(line.contains("in the cache (sha256 recorded, not pinned)"), "{listed}");
    assert!(listed.lines().any(|l| l.starts_with("clip-vit-b16 ") && l.contains("not fetched")), "{listed}");
}

/// Refusals, each named with its way out: a pinned checksum that does not match (the
/// cache unchanged, every source tried listed with its answer, `weights add` offered);
/// `--offline` with the file missing; an unknown name.
#[test]
fn a_mismatched_pin_an_offline_miss_and_an_unknown_name_are_refused_with_the_way_out() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start();
    // Not the bytes Hugging Face's VC-1 file is pinned to; the first source is missing.
    server.route(VC1_HF_MIRROR_PATH, Route::File(b"not VC-1".to_vec()));
    let cache = tmp.path().join("cache");
    std::fs::create_dir_all(cache.join("weights")).unwrap();
    std::fs::write(cache.join("weights/keep.txt"), "a file already there").unwrap();
    let before = listing(&cache);
    let run = || cached(tmp.path(), &cache, &server.url());
    let err = refused(run().args(["weights", "fetch", "vc1-vit-b16"]).output().unwrap(), "a mismatched pin");
    let url = server.url();
    for line in [
        format!("{url}{VC1_MIRROR_PATH} — HTTP 404"),
        format!("{url}{VC1_HF_MIRROR_PATH} — sha256 mismatch: served"),
        "pinned 1321150ee7e45c5c1a8ea2bb6181cce87841f87f94ec69f0a451cfe4a63b77ba: refused".into(),
        "https://dl.fbaipublicfiles.com/eai-vc/vc1_vitb.pth — ".into(),
        "https://huggingface.co/facebook/vc1-base/resolve/main/pytorch_model.bin — ".into(),
        "`coinbench weights add vc1-vit-b16 FILE`".into(),
    ] {
        assert!(err.contains(&line), "missing `{line}`:\n{err}");
    }
    assert_eq!(listing(&cache), before, "a refused fetch left files in the cache");

    let err = refused(
        run()
            .args(["--offline", "embed", "vit-ti16", "--weights", "vc1-vit-l16", "--image", "x.png"])
            .output()
            .unwrap(),
        "offline",
    );
    assert!(
        err.contains("weights vc1-vit-l16 are not in the cache") && err.contains("coinbench weights fetch vc1-vit-l16"),
        "{err}"
    );
    assert_eq!(server.seen().len(), 2, "offline asked the server: {:?}", server.seen());
    let err = refused(run().args(["eval", "adroit-pen", "--weights", "vc1-vit-b61"]).output().unwrap(), "unknown name");
    assert!(
        err.contains("'vc1-vit-b61' is not a name in the weights registry") && err.contains("vc1-vit-b16"),
        "{err}"
    );
}
