//! Progress bars for long work (demo generation, epochs, evaluation episodes), and the
//! process's verbosity (`--quiet`, `--verbose`), set once by the command line.

use std::sync::atomic::{AtomicU8, Ordering};

pub use indicatif::ProgressBar;
use indicatif::ProgressStyle;

/// How much a command says on stderr besides its errors and warnings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// `--quiet`: no progress bars, no informational lines.
    Quiet = 0,
    /// The default: progress bars and a line per evaluation.
    Normal = 1,
    /// `--verbose`: also a line per trained epoch and per evaluated episode.
    Verbose = 2,
}

/// The process-wide level: one setting the whole command reads, so that a flag given
/// once on the command line reaches the trainer and the evaluator without being passed down.
static LEVEL: AtomicU8 = AtomicU8::new(Level::Normal as u8);

pub fn set_level(level: Level) {
    LEVEL.store(level as u8, Ordering::Relaxed);
}

pub fn level() -> Level {
    match LEVEL.load(Ordering::Relaxed) {
        0 => Level::Quiet,
        1 => Level::Normal,
        _ => Level::Verbose,
    }
}

/// Whether progress bars and informational lines are shown (everything but `--quiet`).
pub fn show_bars() -> bool {
    level() >= Level::Normal
}

/// Whether the per-epoch and per-episode lines are printed (`--verbose`).
pub fn verbose() -> bool {
    level() == Level::Verbose
}

/// A bar of `len` steps labelled `what`, or a hidden one when `show` is false
/// (tests, or output that is not a terminal the user watches).
pub fn bar(show: bool, len: usize, what: &str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len as u64);
    let style = ProgressStyle::with_template("{prefix:>16} [{bar:30}] {pos}/{len} {msg} ({elapsed}<{eta})")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(what.to_string());
    bar
}

/// A bar of `len` bytes (0: not known) labelled `what`, for downloads.
pub fn byte_bar(show: bool, len: u64, what: &str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let template = if len == 0 {
        "{prefix:>16} {bytes} {binary_bytes_per_sec} {msg} ({elapsed})"
    } else {
        "{prefix:>16} [{bar:30}] {bytes}/{total_bytes} {binary_bytes_per_sec} {msg} ({elapsed}<{eta})"
    };
    let bar = if len == 0 { ProgressBar::new_spinner() } else { ProgressBar::new(len) };
    let style =
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(what.to_string());
    bar
}
