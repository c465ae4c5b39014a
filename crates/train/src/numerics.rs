//! How a run computes in fp32 on its device, chosen explicitly and recorded: TF32 in CUDA
//! matrix products and convolutions (`tf32`, off by default, so that GPU numbers match the
//! CPU's fp32 unless asked), and repeatable CUDA backward passes (`deterministic`, on by
//! default on CUDA). The CPU computes in IEEE fp32 and deterministically whatever the
//! settings say; nothing is set there (and the embedded PyTorch is not started for it).

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use tch::Device;

/// The numerics a run was made with, as its provenance and the frozen-feature cache key
/// record them.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Numerics {
    /// `cpu`, `cuda`, `mps`: features and gradients differ between kinds at fp32 rounding.
    pub device_kind: String,
    /// fp32 matrix products and convolutions: `ieee` or `tf32` (CUDA only).
    pub fp32_precision: String,
    /// CUDA: deterministic algorithms (warn-only), cuDNN deterministic, cuBLAS workspace
    /// fixed. Always true on the CPU.
    pub deterministic: bool,
}

/// The device's kind, without its index: what decides the numbers.
pub fn device_kind(device: Device) -> &'static str {
    match device {
        Device::Cpu => "cpu",
        Device::Cuda(_) => "cuda",
        Device::Mps => "mps",
        Device::Vulkan => "vulkan",
    }
}

impl Numerics {
    /// What `tf32` and `deterministic` (None: their defaults, off and on) mean on `device`.
    pub fn chosen(device: Device, tf32: Option<bool>, deterministic: Option<bool>) -> Numerics {
        let cuda = device.is_cuda();
        Numerics {
            device_kind: device_kind(device).into(),
            fp32_precision: if cuda && tf32 == Some(true) { "tf32" } else { "ieee" }.into(),
            deterministic: !cuda || deterministic.unwrap_or(true),
        }
    }

    /// Sets these numerics in libtorch (CUDA only: the CPU needs nothing) and reads them
    /// back; a setting that did not take is an error. Deterministic mode costs speed on
    /// CUDA (the deterministic scatter and convolution kernels), nothing on the CPU.
    pub fn apply(&self) -> Result<()> {
        if self.device_kind != "cuda" {
            return Ok(());
        }
        let tf32 = self.fp32_precision == "tf32";
        coinbench_sim::torch_state::set_torch_tf32(tf32, tf32).context("setting `tf32`")?;
        if self.deterministic {
            // Before any CUDA matmul of the run; `coinbench` also sets it first thing in `main`,
            // which is the time that counts when other CUDA work came before.
            coinbench_sim::torch_state::require_cublas_workspace();
        }
        coinbench_sim::torch_state::set_torch_deterministic(self.deterministic).context("setting `deterministic`")?;
        let read = coinbench_sim::torch_state::torch_tf32()?;
        anyhow::ensure!(read == (tf32, tf32), "TF32 reads {read:?} after it was set to {tf32}");
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_ieee_and_deterministic_and_the_cpu_ignores_the_settings() {
        let cuda = Numerics::chosen(Device::Cuda(1), None, None);
        assert_eq!(
            (cuda.device_kind.as_str(), cuda.fp32_precision.as_str(), cuda.deterministic),
            ("cuda", "ieee", true)
        );
        let asked = Numerics::chosen(Device::Cuda(0), Some(true), Some(false));
        assert_eq!((asked.fp32_precision.as_str(), asked.deterministic), ("tf32", false));
        let cpu = Numerics::chosen(Device::Cpu, Some(true), Some(false));
        assert_eq!((cpu.device_kind.as_str(), cpu.fp32_precision.as_str(), cpu.deterministic), ("cpu", "ieee", true));
    }

    /// The flags go through PyTorch 2.13's `fp32_precision` API and read back as set (they
    /// are flags of the shared libtorch: settable without a GPU), and deterministic mode too.
    #[test]
    fn tf32_and_deterministic_mode_take_in_the_shared_libtorch() {
        use coinbench_sim::torch_state::*;
        for tf32 in [true, false] {
            set_torch_tf32(tf32, tf32).unwrap();
            assert_eq!(torch_tf32().unwrap(), (tf32, tf32));
        }
        set_torch_deterministic(true).unwrap();
        assert_eq!(torch_deterministic().unwrap(), (true, true));
        set_torch_deterministic(false).unwrap();
        assert_eq!(torch_deterministic().unwrap(), (false, false));
    }
}
