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
