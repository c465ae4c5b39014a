//! The one way a model reaches a device, and gradient-free work that survives a panic.
//!
//! A model's initial values are drawn on the CPU, whatever device it trains on: libtorch's
//! initialisers draw from the generator of the device they run on, and the CUDA generator
//! gives other numbers than the CPU's for the same seed (and, for large tensors, other
//! numbers again on another GPU model, its kernels sizing their grid from the SM count).
//! [`build_on`] builds the model in a CPU store, lets the caller load weights into it, and
//! only then moves it, so that seed 100 is one run on every device.

use anyhow::Result;
use tch::nn::VarStore;
use tch::Device;

/// Builds a model in a fresh CPU [`VarStore`] with `build` (its random initialisation
/// and any weights loaded into the store), then moves the store to `device`. Module
/// handles stay valid across the move (`VarStore::set_device` swaps each variable's data
/// in place), and so do the parameter roles, which are read after it.
pub fn build_on<T>(device: Device, build: impl FnOnce(&mut VarStore) -> Result<T>) -> Result<(VarStore, T)> {
    let mut vs = VarStore::new(Device::Cpu);
    let model = build(&mut vs)?;
    if device != Device::Cpu {
        vs.set_device(device);
    }
    Ok((vs, model))
}

/// Runs `f` with gradient tracking off, and turns it back to what it was when `f` returns
/// *or panics*. `tch::no_grad` restores it only on a normal return: a libtorch failure
/// inside (a CUDA out-of-memory that the training guard turns into an error) would leave
/// the thread without gradients, and a retry in the same process would train on nothing.
pub fn no_grad<T>(f: impl FnOnce() -> T) -> T {
    let _restore = tch::no_grad_guard();
    f()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Kind, Tensor};

    /// Whether autograd records a graph on this thread now.
    fn recording() -> bool {
        let x = Tensor::ones([2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        (&x * 2).requires_grad()
    }

    #[test]
    fn a_panic_inside_no_grad_leaves_gradients_on() {
        assert!(recording());
        let outcome = std::panic::catch_unwind(|| {
            no_grad(|| {
                assert!(!recording(), "no_grad records no graph");
                // A libtorch failure, as an allocation that does not fit would be.
                Tensor::zeros([2], (Kind::Float, Device::Cpu)).view([3])
            })
        });
        assert!(outcome.is_err(), "the shape error panics");
        assert!(recording(), "grad mode was left off by the panic");
    }

    /// Every model store outside tests starts on the CPU: a `VarStore::new` on another
    /// device anywhere in the workspace's sources (tests aside) would draw its initial
    /// values from that device's generator. `bench gpu` makes one for parity, filled by
    /// `VarStore::copy` from a CPU-built model, so nothing is drawn on it.
    #[test]
    fn models_reach_devices_only_through_build_on() {
        let crates = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut offenders = Vec::new();
        let mut dirs = vec![crates];
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).unwrap().flatten() {
                let path = entry.path();
                let name = path.file_name().unwrap().to_string_lossy().to_string();
                if path.is_dir() && name != "tests" && name != "target" {
                    dirs.push(path);
                } else if name.ends_with(".rs") && name != "cmd_bench_gpu.rs" {
                    let text = std::fs::read_to_string(&path).unwrap();
                    // Unit tests sit at the end of a file, after `#[cfg(test)]`.
                    let code = text.split("#[cfg(test)]").next().unwrap();
                    for (i, line) in code.lines().enumerate() {
                        let Some(at) = line.find("VarStore::new(") else { continue };
                        let arg = &line[at + "VarStore::new(".len()..];
                        if !arg.starts_with("Device::Cpu)") && !arg.starts_with("tch::Device::Cpu)") {
                            offenders.push(format!("{}:{}: {}", path.display(), i + 1, line.trim()));
                        }
                    }
                }
            }
        }
        assert!(
            offenders.is_empty(),
            "model stores made on a device other than the CPU (use build_on): {offenders:#?}"
        );
    }
}
