//! libtorch's process-wide settings that tch has no call for, reached through the embedded
//! PyTorch: the venv's PyTorch and coinbench share one libtorch (the same shared libraries,
//! loaded once), so a flag set there is the flag tch's kernels read. Also the CUDA caching
//! allocator's counters, for memory budgets and peaks.

use pyo3::prelude::*;

use crate::python::{with_python, PyBridgeError};

pub use crate::python::set_torch_tf32;

/// Whether TF32 is in force for (CUDA matrix products, cuDNN convolutions), as
/// `fp32_precision` reads. `"none"` (the matmul default: no choice made) reads as off,
/// `"tf32"` as on; the convolutions' `"none"` inherits cuDNN's `"tf32"` default.
pub fn torch_tf32() -> Result<(bool, bool), PyBridgeError> {
    with_python(|py| {
        let backends = py.import("torch")?.getattr("backends")?;
        let matmul: String = backends.getattr("cuda")?.getattr("matmul")?.getattr("fp32_precision")?.extract()?;
        let conv: String = backends.getattr("cudnn")?.getattr("conv")?.getattr("fp32_precision")?.extract()?;
        let cudnn: String = backends.getattr("cudnn")?.getattr("fp32_precision")?.extract()?;
        let conv_tf32 = conv == "tf32" || (conv == "none" && cudnn != "ieee");
        Ok((matmul == "tf32", conv_tf32))
    })
}

/// Repeatable CUDA backward passes: PyTorch's deterministic algorithms in warn-only mode
/// (`grid_sampler_2d`'s backward, used by CoIn and ViT-Adapter, has no deterministic CUDA
/// kernel and would raise otherwise; it warns once instead), and cuDNN deterministic with
/// its benchmark off. `CUBLAS_WORKSPACE_CONFIG` must already be in the environment, since
/// cuBLAS reads it when its first handle is made: [`require_cublas_workspace`].
pub fn set_torch_deterministic(on: bool) -> Result<(), PyBridgeError> {
    with_python(|py| {
        let torch = py.import("torch")?;
        let kwargs = pyo3::types::PyDict::new(py);
        kwargs.set_item("warn_only", true)?;
        torch.call_method("use_deterministic_algorithms", (on,), Some(&kwargs))?;
        let cudnn = torch.getattr("backends")?.getattr("cudnn")?;
        cudnn.setattr("deterministic", on)?;
        if on {
            cudnn.setattr("benchmark", false)?;
        }
        let enabled: bool = torch.call_method0("are_deterministic_algorithms_enabled")?.extract()?;
        let cudnn_now: bool = cudnn.getattr("deterministic")?.extract()?;
        Ok((enabled == on && cudnn_now == on).then_some(()).ok_or_else(|| {
            PyBridgeError::Setup(format!(
                "PyTorch's deterministic mode reads {enabled}/{cudnn_now} after it was set to {on}"
            ))
        }))
    })?
}

/// Whether PyTorch's deterministic algorithms are on (warn-only or not) and cuDNN's
/// deterministic flag, as they read now.
pub fn torch_deterministic() -> Result<(bool, bool), PyBridgeError> {
    with_python(|py| {
        let torch = py.import("torch")?;
        let enabled: bool = torch.call_method0("are_deterministic_algorithms_enabled")?.extract()?;
        let cudnn: bool = torch.getattr("backends")?.getattr("cudnn")?.getattr("deterministic")?.extract()?;
        Ok((enabled, cudnn))
    })
}

/// The cuBLAS workspace setting deterministic matrix products need (PyTorch's
/// reproducibility notes): with it unset, deterministic mode makes CUDA matmuls warn or raise.
pub const CUBLAS_WORKSPACE: &str = ":4096:8";

/// Puts `CUBLAS_WORKSPACE_CONFIG` into this process's environment unless the user set it.
/// The order matters: cuBLAS reads the variable once, when the first handle is created
/// (the first CUDA matmul), so this must run before any CUDA work; a later call cannot
/// change a live handle. Call it while the process is still single-threaded (setting the
/// environment races with threads reading it).
pub fn require_cublas_workspace() -> String {
    match std::env::var("CUBLAS_WORKSPACE_CONFIG") {
        Ok(set) if !set.is_empty() => set,
        _ => {
            std::env::set_var("CUBLAS_WORKSPACE_CONFIG", CUBLAS_WORKSPACE);
            CUBLAS_WORKSPACE.to_string()
        }
    }
}

/// CUDA device `index`'s (free, total) bytes, as the driver reports them
/// (`torch.cuda.mem_get_info`): free excludes what this process's caching allocator holds.
pub fn cuda_memory(index: usize) -> Result<(u64, u64), PyBridgeError> {
    with_python(|py| py.import("torch")?.getattr("cuda")?.call_method1("mem_get_info", (index,))?.extract())
}

/// The CUDA caching allocator's (bytes allocated now, peak since the last reset) on `index`.
pub fn cuda_allocated(index: usize) -> Result<(u64, u64), PyBridgeError> {
    with_python(|py| {
        let cuda = py.import("torch")?.getattr("cuda")?;
        let now: u64 = cuda.call_method1("memory_allocated", (index,))?.extract()?;
        let peak: u64 = cuda.call_method1("max_memory_allocated", (index,))?.extract()?;
        Ok((now, peak))
    })
}

/// The bytes the CUDA caching allocator holds on `index` (allocated or cached for reuse).
pub fn cuda_reserved(index: usize) -> Result<u64, PyBridgeError> {
    with_python(|py| py.import("torch")?.getattr("cuda")?.call_method1("memory_reserved", (index,))?.extract())
}

/// Starts the peak of [`cuda_allocated`] afresh on `index`.
pub fn reset_cuda_peak(index: usize) -> Result<(), PyBridgeError> {
    with_python(|py| {
        py.import("torch")?.getattr("cuda")?.call_method1("reset_peak_memory_stats", (index,))?;
        Ok(())
    })
}
