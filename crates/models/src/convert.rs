//! The official checkpoint formats and their converter, `python/tools/checkpoints.py`
//! (official checkpoint → the harness's safetensors layout), run as a subprocess.

use std::path::Path;
use std::process::Command;

use anyhow::{bail, Context, Result};

/// The official checkpoint formats the converter reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceFormat {
    Clip,
    Mvp,
    Vc1,
    R3m,
    Vip,
    Timm,
}

impl SourceFormat {
    pub fn name(self) -> &'static str {
        match self {
            SourceFormat::Clip => "clip",
            SourceFormat::Mvp => "mvp",
            SourceFormat::Vc1 => "vc1",
            SourceFormat::R3m => "r3m",
            SourceFormat::Vip => "vip",
            SourceFormat::Timm => "timm",
        }
    }
    pub fn parse(s: &str) -> Result<SourceFormat> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "clip" => SourceFormat::Clip,
            "mvp" => SourceFormat::Mvp,
            "vc1" | "vc-1" => SourceFormat::Vc1,
            "r3m" => SourceFormat::R3m,
            "vip" => SourceFormat::Vip,
            "timm" | "mae" => SourceFormat::Timm,
            other => bail!("unknown checkpoint format '{other}'; use clip, mvp, vc1, r3m, vip or timm"),
        })
    }
    pub(crate) fn is_resnet(self) -> bool {
        matches!(self, SourceFormat::R3m | SourceFormat::Vip)
    }
}

/// Runs `python/tools/checkpoints.py convert` (official checkpoint → harness safetensors).
pub fn convert_checkpoint(format: SourceFormat, input: &Path, output: &Path) -> Result<String> {
    convert_checkpoint_with(format, input, output, &[])
}

/// [`convert_checkpoint`] with `(key, value)` pairs added to the file's metadata.
pub fn convert_checkpoint_with(
    format: SourceFormat,
    input: &Path,
    output: &Path,
    metadata: &[(&str, &str)],
) -> Result<String> {
    if !input.is_file() {
        bail!("checkpoint {} does not exist", input.display());
    }
    // The checkout and the venv are resolved in one place, the simulator bridge's paths.
    let script = coinbench_core::paths::python_dir().join("tools").join("checkpoints.py");
    let python = coinbench_core::paths::venv_python();
    let out = Command::new(&python)
        .arg(&script)
        .args(["convert", "--from", format.name()])
        .arg(input)
        .arg(output)
        .args(metadata.iter().flat_map(|(k, v)| ["--meta".to_string(), format!("{k}={v}")]))
        .output()
        .with_context(|| {
            format!("cannot run the checkpoint converter {} with {}", script.display(), python.display())
        })?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let msg = err
            .lines()
            .rev()
            .find(|l| l.starts_with("error:"))
            .map(str::to_string)
            .unwrap_or_else(|| err.trim().to_string());
        bail!(
            "converting {} checkpoint {} failed: {}",
            format.name(),
            input.display(),
            msg.trim_start_matches("error: ")
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
}
