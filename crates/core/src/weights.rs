//! The `--weights` argument: where an encoder's initial weights come from. Parsed
//! here once; the model loader reads the files, result files record its `kind`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};

use crate::paths;
use crate::weights_registry::Registry;

/// Where an encoder's initial weights come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Weights {
    Random,
    Clip(PathBuf),
    Mvp(PathBuf),
    Vc1(PathBuf),
    R3m(PathBuf),
    Vip(PathBuf),
    /// A file in the harness's own layout (from `coinbench convert` or a saved encoder).
    Safetensors(PathBuf),
    /// A checkpoint of the registry (`envs/weights/registry.json`) by name: its converted
    /// file in the cache, fetched on first use.
    Named(NamedWeights),
}

/// A registry name, with what the registry says of it and where its converted file lives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NamedWeights {
    pub name: String,
    /// The format of the upstream file (`clip`, `mvp`, `vc1`, `r3m`, `vip`).
    pub format: &'static str,
    /// The model id the checkpoint fits.
    pub model: String,
    /// `$COINBENCH_CACHE/weights/<name>.safetensors`.
    pub file: PathBuf,
}

impl NamedWeights {
    /// The registry's entry `name`, or `None` where it has none.
    pub fn lookup(name: &str) -> Result<Option<NamedWeights>> {
        let registry = Registry::get()?;
        let Some(entry) = registry.entry(name) else { return Ok(None) };
        let format = ["clip", "mvp", "vc1", "r3m", "vip"]
            .into_iter()
            .find(|f| *f == entry.format)
            .expect("the registry checks each entry's format on load");
        Ok(Some(NamedWeights {
            name: name.to_string(),
            format,
            model: entry.model.clone(),
            file: paths::weights_cache_dir().join(format!("{name}.safetensors")),
        }))
    }
}

/// Whether named weights may be fetched (`--offline` or `COINBENCH_OFFLINE=1` say no).
pub fn offline() -> bool {
    std::env::var("COINBENCH_OFFLINE").is_ok_and(|v| !v.is_empty() && v != "0")
}

impl Weights {
    /// `clip:PATH`, `mvp:PATH`, `vc1:PATH`, `r3m:PATH`, `vip:PATH`,
    /// `PATH.safetensors` (or `safetensors:PATH`); `none`, `random` or "" → random;
    /// a registry name (`vc1-vit-b16`) → its cached file.
    pub fn parse(s: &str) -> Result<Weights> {
        let s = s.trim();
        if s.is_empty() || s.eq_ignore_ascii_case("none") || s.eq_ignore_ascii_case("random") {
            return Ok(Weights::Random);
        }
        if !s.contains([':', '/', '.']) {
            if let Some(named) = NamedWeights::lookup(s)? {
                return Ok(Weights::Named(named));
            }
            bail!(
                "'{s}' is not a name in the weights registry ({}): use one of them, KIND:PATH or PATH.safetensors \
                 (`coinbench weights list` shows the names)",
                Registry::get()?.names().join(", ")
            );
        }
        if let Some((kind, path)) = s.split_once(':') {
            let p = PathBuf::from(path);
            match kind.to_ascii_lowercase().as_str() {
                "clip" => return Ok(Weights::Clip(p)),
                "mvp" => return Ok(Weights::Mvp(p)),
                "vc1" | "vc-1" => return Ok(Weights::Vc1(p)),
                "r3m" => return Ok(Weights::R3m(p)),
                "vip" => return Ok(Weights::Vip(p)),
                "safetensors" => return Ok(Weights::Safetensors(p)),
                _ => {}
            }
        }
        if s.ends_with(".safetensors") {
            return Ok(Weights::Safetensors(PathBuf::from(s)));
        }
        bail!(
            "cannot tell the format of weights '{s}': use clip:PATH, mvp:PATH, vc1:PATH, r3m:PATH, vip:PATH, \
             PATH.safetensors, or none"
        )
    }

    pub fn path(&self) -> Option<&Path> {
        match self {
            Weights::Random => None,
            Weights::Clip(p)
            | Weights::Mvp(p)
            | Weights::Vc1(p)
            | Weights::R3m(p)
            | Weights::Vip(p)
            | Weights::Safetensors(p) => Some(p),
            Weights::Named(n) => Some(&n.file),
        }
    }

    /// The kind a result file records and a table row is named by: `clip`, `mvp`,
    /// `vc1`, `r3m`, `vip`, `safetensors`; `None` for random initialisation. The one
    /// spelling of each, whatever the user typed (`vc-1:PATH` is `vc1`).
    pub fn kind(&self) -> Option<&'static str> {
        Some(match self {
            Weights::Random => return None,
            Weights::Clip(_) => "clip",
            Weights::Mvp(_) => "mvp",
            Weights::Vc1(_) => "vc1",
            Weights::R3m(_) => "r3m",
            Weights::Vip(_) => "vip",
            Weights::Safetensors(_) => "safetensors",
            Weights::Named(n) => n.format,
        })
    }
}

impl std::fmt::Display for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match (self, self.kind(), self.path()) {
            (Weights::Safetensors(_), _, Some(p)) => write!(f, "{}", p.display()),
            (Weights::Named(n), _, _) => write!(f, "{}", n.name),
            (_, Some(kind), Some(p)) => write!(f, "{kind}:{}", p.display()),
            _ => write!(f, "none"),
        }
    }
}
