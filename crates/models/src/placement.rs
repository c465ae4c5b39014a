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
}
