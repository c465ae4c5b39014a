//! Progress bars for long work (demo generation, epochs, evaluation episodes), and the
//! process's verbosity (`--quiet`, `--verbose`), set once by the command line.

use std::io::{IsTerminal, Write};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

pub use indicatif::ProgressBar;
use indicatif::{MultiProgress, ProgressDrawTarget, ProgressStyle, TermLike};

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
    let template = if to_terminal() {
        "{prefix:>16} [{bar:30}] {pos}/{len} {msg} ({elapsed}<{eta})"
    } else {
        "{prefix} {pos}/{len} {msg} ({elapsed}<{eta})"
    };
    styled(ProgressBar::with_draw_target(Some(len as u64), draw_target()), template, what)
}

/// A bar of `len` bytes (0: not known) labelled `what`, for downloads.
pub fn byte_bar(show: bool, len: u64, what: &str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let template = match (len == 0, to_terminal()) {
        (true, _) => "{prefix:>16} {bytes} {binary_bytes_per_sec} {msg} ({elapsed})",
        (false, true) => "{prefix:>16} [{bar:30}] {bytes}/{total_bytes} {binary_bytes_per_sec} {msg} ({elapsed}<{eta})",
        (false, false) => "{prefix} {bytes}/{total_bytes} {binary_bytes_per_sec} {msg} ({elapsed}<{eta})",
    };
    let bar = if len == 0 { ProgressBar::new_spinner() } else { ProgressBar::new(len) };
    bar.set_draw_target(draw_target());
    styled(bar, template, what)
}

/// Bars drawn together (the trainer's epochs above its batches), on the same target as [`bar`].
pub fn multi() -> MultiProgress {
    MultiProgress::with_draw_target(draw_target())
}

fn styled(bar: ProgressBar, template: &str, what: &str) -> ProgressBar {
    let style =
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(what.to_string());
    bar
}

fn to_terminal() -> bool {
    std::io::stderr().is_terminal()
}

/// How often a bar writes its state as a line when stderr is not a terminal;
/// `COINBENCH_PROGRESS_INTERVAL_S` sets another (0: at every redraw, at most once a second).
const LOG_INTERVAL: Duration = Duration::from_secs(30);

fn log_interval() -> Duration {
    std::env::var("COINBENCH_PROGRESS_INTERVAL_S")
        .ok()
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .map_or(LOG_INTERVAL, Duration::from_secs_f64)
}

/// Where bars draw. On a terminal, stderr as indicatif draws it. Elsewhere (a log file,
/// `tee`, Slurm's output file, a sweep's run log) indicatif would hide the bars, and a
/// ViT-B/16 job on the CPU would say nothing for the twenty minutes its frozen features
/// take: there each bar's state is written as one plain line, at most once per interval.
fn draw_target() -> ProgressDrawTarget {
    if to_terminal() {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::term_like_with_hz(Box::new(LogLines::new(Box::new(std::io::stderr()), log_interval())), 1)
    }
}

/// A [`TermLike`] that turns indicatif's redraws into log lines: the lines of one redraw
/// (several bars of a [`MultiProgress`]) joined with ` | `, and a redraw written only when
/// `interval` has passed since the last line written (or since it was made, so that work
/// shorter than the interval adds no line to the log).
#[derive(Debug)]
pub struct LogLines {
    state: Mutex<LogState>,
    interval: Duration,
}

struct LogState {
    out: Box<dyn Write + Send>,
    pending: String,
    last: Instant,
}

impl std::fmt::Debug for LogState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogState").field("pending", &self.pending).field("last", &self.last).finish()
    }
}

impl LogLines {
    pub fn new(out: Box<dyn Write + Send>, interval: Duration) -> Self {
        LogLines { state: Mutex::new(LogState { out, pending: String::new(), last: Instant::now() }), interval }
    }

    fn state(&self) -> std::sync::MutexGuard<'_, LogState> {
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

impl TermLike for LogLines {
    fn width(&self) -> u16 {
        160
    }

    fn move_cursor_up(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }

    fn move_cursor_down(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }

    fn move_cursor_right(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }

    fn move_cursor_left(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }

    fn write_line(&self, s: &str) -> std::io::Result<()> {
        let mut state = self.state();
        state.pending.push_str(s);
        state.pending.push('\n');
        Ok(())
    }

    fn write_str(&self, s: &str) -> std::io::Result<()> {
        // indicatif ends each bar's line with spaces to the terminal's width, not a newline.
        let ends_a_line = !s.is_empty() && s.chars().all(|c| c == ' ');
        self.state().pending.push_str(if ends_a_line { "\n" } else { s });
        Ok(())
    }

    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }

    fn flush(&self) -> std::io::Result<()> {
        let mut state = self.state();
        let drawn = std::mem::take(&mut state.pending);
        let line = drawn
            .split(['\n', '\r'])
            .map(|l| l.split_whitespace().collect::<Vec<_>>().join(" "))
            .filter(|l| !l.is_empty())
            .collect::<Vec<_>>()
            .join(" | ");
        if line.is_empty() || state.last.elapsed() < self.interval {
            return Ok(());
        }
        state.last = Instant::now();
        // One write, so that no other thread's line lands inside this one.
        state.out.write_all(format!("{line}\n").as_bytes())?;
        state.out.flush()
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;

    /// A writer the test reads back.
    #[derive(Clone, Default)]
    struct Shared(Arc<Mutex<Vec<u8>>>);

    impl Write for Shared {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    fn logged(interval: Duration, work: impl FnOnce(&MultiProgress)) -> String {
        let out = Shared::default();
        let target = ProgressDrawTarget::term_like(Box::new(LogLines::new(Box::new(out.clone()), interval)));
        work(&MultiProgress::with_draw_target(target));
        let written = out.0.lock().unwrap().clone();
        String::from_utf8(written).unwrap()
    }

    fn plain(len: u64, what: &str) -> ProgressBar {
        styled(ProgressBar::new(len), "{prefix} {pos}/{len} {msg}", what)
    }

    #[test]
    fn off_a_terminal_each_redraw_is_one_line_with_the_bars_joined() {
        let text = logged(Duration::ZERO, |bars| {
            let epochs = bars.add(plain(10, "epochs"));
            let batches = bars.add(plain(4, "batches"));
            epochs.set_position(3);
            batches.set_message("loss 0.5000");
            batches.inc(2);
        });
        assert!(text.lines().any(|l| l == "epochs 3/10 | batches 2/4 loss 0.5000"), "{text}");
        assert!(text.lines().all(|l| !l.contains("  ") && !l.contains('\r')), "{text:?}");
    }

    #[test]
    fn nothing_is_written_before_the_interval_has_passed() {
        let text = logged(Duration::from_secs(3600), |bars| {
            let epochs = bars.add(plain(10, "epochs"));
            for _ in 0..10 {
                epochs.inc(1);
            }
        });
        assert_eq!(text, "", "an hour's interval: no line from a bar that lived a moment");
    }
}
