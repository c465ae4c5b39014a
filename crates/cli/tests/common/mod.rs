//! What the command-line tests share: the built binary with its results in a directory
//! of the test's own, and the two ways a run may end.
#![allow(dead_code)]

use std::path::Path;
use std::process::{Command, Output};

/// The built `coinbench`, writing under `results` (`COINBENCH_RESULTS`).
pub fn coinbench(results: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_coinbench"));
    cmd.env("COINBENCH_RESULTS", results);
    cmd
}

/// stdout of a run that must succeed.
pub fn ok(out: Output, what: &str) -> String {
    assert!(out.status.success(), "{what} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// stderr of a run that must fail.
pub fn refused(out: Output, what: &str) -> String {
    assert!(!out.status.success(), "{what} should have failed: {}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8(out.stderr).unwrap()
}

/// Visible, countable skips (`SKIPPED <test>: <reason>` on stderr, uncaptured), shared
/// with the `models` tests: one file, included by path.
#[path = "../../../models/tests/support/skip.rs"]
pub mod skip;

/// Pickles in CortexBench's layout, shared with the `demos` importer tests.
#[path = "../../../demos/tests/support/cortexbench_pickles.rs"]
pub mod cortexbench_pickles;

/// The tensors of a safetensors file by name.
pub fn tensors(path: &Path) -> std::collections::HashMap<String, tch::Tensor> {
    tch::Tensor::read_safetensors(path)
        .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
        .into_iter()
        .collect()
}

/// Writes 8-bit RGB `pixels` (rows of `width` × 3 bytes) as a PNG.
pub fn write_png(path: &Path, pixels: &[u8], width: u32, height: u32) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut encoder = png::Encoder::new(file, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.write_header().unwrap().write_image_data(pixels).unwrap();
}
