//! libtorch errors as errors: tch's infallible calls panic on any C++ exception (an
//! allocation that fails, a CUDA error), with the C++ trace on stderr. The hot paths
//! (a training step, a batch of features, an evaluation step) run inside [`libtorch`],
//! which turns such a panic into an error naming the work and, for an allocation, the
//! setting that lowers the memory. Other panics (bugs) go on as panics.

use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};

use anyhow::{bail, Result};

thread_local! {
    /// Whether this thread is inside [`libtorch`]: its panics are reported as errors,
    /// so the panic hook stays quiet for them.
    static GUARDED: Cell<bool> = const { Cell::new(false) };
}

fn install_quiet_hook() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !GUARDED.with(Cell::get) {
                default(info);
            }
        }));
    });
}

/// The panic's message (tch's `TchError::Torch` for a libtorch failure).
fn message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_default()
}

/// Runs `f`; a libtorch failure inside becomes an error about `what`, and an allocation
/// failure's error ends with `lower_memory` (the setting to lower, and its value now).
pub fn libtorch<T>(what: &str, lower_memory: &str, f: impl FnOnce() -> T) -> Result<T> {
    install_quiet_hook();
    let was = GUARDED.with(|g| g.replace(true));
    let outcome = catch_unwind(AssertUnwindSafe(f));
    GUARDED.with(|g| g.set(was));
    match outcome {
        Ok(value) => Ok(value),
        Err(payload) => {
            let text = message(payload.as_ref());
            if !text.contains("Torch(") && !text.contains("TchError") {
                std::panic::resume_unwind(payload);
            }
            let first = text.lines().find(|l| !l.trim().is_empty()).unwrap_or("").trim();
            let lower = text.to_lowercase();
            if ["out of memory", "can't allocate memory", "not enough memory"].iter().any(|m| lower.contains(m)) {
                bail!("{what}: libtorch ran out of memory ({first}): {lower_memory}");
            }
            bail!("{what}: libtorch failed: {first}")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind, Tensor};

    #[test]
    fn a_failed_allocation_is_an_error_naming_what_to_lower() {
        // 2^60 floats: libtorch's allocator refuses it, as it does a batch that does not fit.
        let err = libtorch("training step of epoch 1", "lower `batch_size` (256)", || {
            Tensor::zeros([1i64 << 60], (Kind::Float, Device::Cpu))
        })
        .unwrap_err()
        .to_string();
        assert!(err.contains("training step of epoch 1: libtorch ran out of memory"), "{err}");
        assert!(err.ends_with("lower `batch_size` (256)"), "{err}");
        // Other libtorch errors are named too; the guard leaves the thread as it was.
        let err = libtorch("a step", "-", || Tensor::zeros([2], (Kind::Float, Device::Cpu)).view([3])).unwrap_err();
        assert!(err.to_string().starts_with("a step: libtorch failed"), "{err}");
        assert_eq!(libtorch("a sum", "-", || 2 + 2).unwrap(), 4);
    }

    #[test]
    fn a_bug_stays_a_panic() {
        let outcome = std::panic::catch_unwind(|| libtorch("x", "-", || panic!("index out of range")));
        assert!(outcome.is_err());
    }
}
