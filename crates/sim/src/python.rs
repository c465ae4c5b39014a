//! The embedded interpreter: started once, pointed at the venv and at `python/`.
//!
//! `MUJOCO_GL=egl` must be in the environment before mujoco is first imported
//! (the user's own choice wins), and the venv's site-packages must be on the path:
//! the interpreter linked in is the base one, whose own path would find Debian's
//! or pyenv's packages instead.

use std::sync::OnceLock;

use pyo3::prelude::*;
use pyo3::types::PyTracebackMethods;

use coinbench_core::paths;

/// An error raised by Python code, with its traceback, or a setup problem.
#[derive(Debug, thiserror::Error)]
pub enum PyBridgeError {
    #[error("{0}")]
    Setup(String),
    #[error("Python raised {kind}: {message}\n{traceback}")]
    Raised { kind: String, message: String, traceback: String },
}

/// Turns a Python exception into an error that carries its type, message and traceback.
pub fn describe(py: Python<'_>, err: PyErr) -> PyBridgeError {
    let kind = err.get_type(py).name().map(|n| n.to_string()).unwrap_or_else(|_| "Exception".into());
    let message = err.value(py).to_string();
    let traceback = err.traceback(py).and_then(|tb| tb.format().ok()).unwrap_or_default();
    PyBridgeError::Raised { kind, message, traceback }
}

fn setup_error(what: &str) -> PyBridgeError {
    PyBridgeError::Setup(format!(
        "{what}. The simulator environment is not set up: run `make setup` in {} \
         (it creates .venv with the pinned simulators and torch).",
        paths::root().display()
    ))
}

/// The installation the venv was made from (`home` of its pyvenv.cfg, less `bin`): where
/// the linked libpython's standard library is. Without it the embedded interpreter takes
/// its home from the first `python3` on PATH, which under cron's or systemd's bare PATH
/// is the system's, whose compiled modules (datetime) the venv's numpy cannot use.
fn venv_base_prefix() -> Option<std::path::PathBuf> {
    let cfg = std::fs::read_to_string(paths::venv().join("pyvenv.cfg")).ok()?;
    let home = cfg.lines().find_map(|line| {
        let (key, value) = line.split_once('=')?;
        (key.trim() == "home").then(|| std::path::PathBuf::from(value.trim()))
    })?;
    home.parent().map(std::path::Path::to_path_buf)
}

static READY: OnceLock<Result<(), String>> = OnceLock::new();

fn initialise() -> Result<(), String> {
    if std::env::var_os("MUJOCO_GL").is_none() {
        // SAFETY: called once, before the interpreter (or any other thread of ours) reads the environment.
        unsafe { std::env::set_var("MUJOCO_GL", "egl") };
    }
    if let (None, Some(home)) = (std::env::var_os("PYTHONHOME"), venv_base_prefix()) {
        // SAFETY: as above, before the interpreter or another thread of ours reads the environment.
        unsafe { std::env::set_var("PYTHONHOME", home) };
    }
    let site = paths::site_packages();
    if !site.is_dir() {
        return Err(setup_error(&format!("{} does not exist", site.display())).to_string());
    }
    Python::initialize();
    Python::attach(|py| -> Result<(), String> {
        let code = format!(
            "import site, sys\nsite.addsitedir({site:?})\nsys.path.insert(0, {pydir:?})\n",
            site = site.display().to_string(),
            pydir = paths::python_dir().display().to_string(),
        );
        let code = std::ffi::CString::new(code).map_err(|e| e.to_string())?;
        py.run(&code, None, None).map_err(|e| describe(py, e).to_string())?;
        for module in ["numpy", "mujoco", "coinbench_envs"] {
            if let Err(e) = py.import(module) {
                let detail = describe(py, e);
                return Err(setup_error(&format!("cannot import `{module}` ({detail})")).to_string());
            }
        }
        Ok(())
    })
}

/// Runs `f` with the interpreter attached, starting and configuring it on first use.
pub fn with_python<F, R>(f: F) -> Result<R, PyBridgeError>
where
    F: for<'py> FnOnce(Python<'py>) -> PyResult<R>,
{
    READY.get_or_init(initialise).clone().map_err(PyBridgeError::Setup)?;
    Python::attach(|py| f(py).map_err(|e| describe(py, e)))
}

/// The installed versions of the Python packages `names` (`importlib.metadata`); a
/// package that is not installed, or an interpreter that cannot start, is left out.
pub fn package_versions(names: &[&str]) -> std::collections::BTreeMap<String, String> {
    let versions = with_python(|py| -> PyResult<std::collections::BTreeMap<String, String>> {
        let metadata = py.import("importlib.metadata")?;
        let mut versions = std::collections::BTreeMap::new();
        for name in names {
            if let Ok(version) = metadata.call_method1("version", (name.replace('_', "-"),)) {
                versions.insert(name.to_string(), version.extract()?);
            }
        }
        Ok(versions)
    });
    versions.unwrap_or_default()
}

/// What the venv's PyTorch (whose libtorch coinbench links) sees of CUDA: the CUDA
/// version it was built for (None for a CPU-only build) and each visible GPU's name.
pub fn torch_cuda() -> Result<(Option<String>, Vec<String>), PyBridgeError> {
    with_python(|py| {
        let torch = py.import("torch")?;
        let built: Option<String> = torch.getattr("version")?.getattr("cuda")?.extract()?;
        let cuda = torch.getattr("cuda")?;
        let count: i64 = cuda.call_method0("device_count")?.extract()?;
        let names =
            (0..count).map(|i| cuda.call_method1("get_device_name", (i,))?.extract()).collect::<PyResult<_>>()?;
        Ok((built, names))
    })
}

/// TF32 in CUDA matrix products and in cuDNN's convolutions, through the `fp32_precision`
/// API that PyTorch ≥ 2.9 honours (`"tf32"` or `"ieee"`). The legacy `allow_tf32` setters
/// are deprecated there, and mixing the two APIs makes a later read of the legacy flag
/// raise; PyTorch's defaults are matmul off and convolutions on. Each flag is read back,
/// and one that did not take is an error.
pub fn set_torch_tf32(matmul: bool, cudnn: bool) -> Result<(), PyBridgeError> {
    let name = |tf32: bool| if tf32 { "tf32" } else { "ieee" };
    with_python(|py| {
        let backends = py.import("torch")?.getattr("backends")?;
        let targets = [
            (backends.getattr("cuda")?.getattr("matmul")?, "torch.backends.cuda.matmul", matmul),
            (backends.getattr("cudnn")?.getattr("conv")?, "torch.backends.cudnn.conv", cudnn),
        ];
        for (module, path, tf32) in targets {
            module.setattr("fp32_precision", name(tf32))?;
            let now: String = module.getattr("fp32_precision")?.extract()?;
            if now != name(tf32) {
                return Ok(Err(PyBridgeError::Setup(format!(
                    "{path}.fp32_precision reads `{now}` after it was set to `{}`: this PyTorch does not honour \
                     the setting",
                    name(tf32)
                ))));
            }
        }
        Ok(Ok(()))
    })?
}
