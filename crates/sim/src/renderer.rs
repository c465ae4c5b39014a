//! Which OpenGL implementation renders the frames: Mesa's llvmpipe on a CPU machine,
//! the NVIDIA driver where its EGL library is installed. The frames are the same
//! scene either way, but not bit for bit, and the speed differs by an order of
//! magnitude, so `coinbench doctor` reports it and demo stores record it.

use pyo3::prelude::*;
use serde::{Deserialize, Serialize};

use crate::python::{with_python, PyBridgeError};

#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RendererInfo {
    /// `GL_VENDOR`, e.g. `Mesa/X.org` or `NVIDIA Corporation`.
    pub vendor: String,
    /// `GL_RENDERER`, e.g. `llvmpipe (LLVM 15.0.6, 256 bits)`.
    pub renderer: String,
    /// `GL_VERSION`.
    pub version: String,
    /// `MUJOCO_GL` (`egl` unless the user chose otherwise).
    pub backend: String,
    /// `MUJOCO_EGL_DEVICE_ID`, where set.
    pub egl_device: Option<String>,
}

impl RendererInfo {
    /// The context MuJoCo creates in this process, queried once.
    pub fn current() -> Result<RendererInfo, PyBridgeError> {
        with_python(|py| {
            let info = py.import("coinbench_envs.common")?.call_method0("gl_info")?;
            let json: String = py.import("json")?.call_method1("dumps", (info,))?.extract()?;
            serde_json::from_str(&json).map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))
        })
    }

    /// Mesa's CPU rasteriser (or another software renderer), not a GPU.
    pub fn is_software(&self) -> bool {
        let r = self.renderer.to_lowercase();
        ["llvmpipe", "softpipe", "swrast", "software"].iter().any(|s| r.contains(s))
    }

    /// `llvmpipe (LLVM 15.0.6, 256 bits) (Mesa/X.org, egl)`.
    pub fn describe(&self) -> String {
        format!("{} ({}, {})", self.renderer, self.vendor, self.backend)
    }
}
