//! `coinbench weights list | fetch | add | verify`: the registry's named checkpoints
//! (envs/weights/registry.json) in the cache (docs/weights.md).

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Subcommand;
use coinbench_core::weights_registry::Registry;
use coinbench_models::named::{self, CacheState};

#[derive(Subcommand)]
pub enum WeightsCommand {
    /// The registry's names: the model each fits, its format, whether it is in the cache,
    /// and its sources in the order a fetch tries them.
    List,
    /// Download, verify and convert named checkpoints into the cache (COINBENCH_MIRROR first).
    Fetch {
        /// Registry names (see `coinbench weights list`).
        #[arg(value_name = "NAME", required_unless_present = "all")]
        names: Vec<String>,
        /// Every name in the registry (a name that fails does not stop the others).
        #[arg(long, conflicts_with = "names")]
        all: bool,
    },
    /// Take a checkpoint got elsewhere as NAME: checked against the registry's pins,
    /// copied into the cache and converted as a fetch would.
    Add {
        /// A registry name.
        #[arg(value_name = "NAME")]
        name: String,
        /// The upstream file (e.g. vc1_vitb.pth).
        #[arg(value_name = "FILE")]
        file: PathBuf,
    },
    /// Recheck the cached files against the sha256s in the lock file and the registry.
    Verify,
}

impl WeightsCommand {
    pub fn run(self) -> Result<()> {
        match self {
            WeightsCommand::List => list(),
            WeightsCommand::Fetch { names, all } => {
                let names = if all { Registry::get()?.names().iter().map(|s| s.to_string()).collect() } else { names };
                fetch(&names)
            }
            WeightsCommand::Add { name, file } => {
                println!("{}", named::add(&name, &file)?.describe());
                Ok(())
            }
            WeightsCommand::Verify => {
                let (lines, sound) = named::verify()?;
                for line in &lines {
                    println!("{line}");
                }
                if !sound {
                    bail!("some cached weights do not match what was recorded (see above)");
                }
                Ok(())
            }
        }
    }
}

fn list() -> Result<()> {
    let registry = Registry::get()?;
    let states = named::cache_states()?;
    for (name, state) in states {
        let entry = registry.entry(&name).expect("a registry name");
        let cached = match state {
            CacheState::Missing => "not fetched",
            CacheState::Present { pinned: true } => "in the cache (pinned sha256)",
            CacheState::Present { pinned: false } => "in the cache (sha256 recorded, not pinned)",
            CacheState::Unrecorded => "in the cache (not in the lock file)",
        };
        println!("{name:<14} {:<9} {:<5} {cached:<42} {}", entry.model, entry.format, entry.about);
        for (i, s) in entry.sources.iter().enumerate() {
            let pin = if s.sha256.is_some() { " [sha256 pinned]" } else { "" };
            let note = s.note.as_deref().map(|n| format!(" — {n}")).unwrap_or_default();
            println!("    {}. {}{pin}{note}", i + 1, s.url);
        }
    }
    println!("cache: {}", coinbench_core::paths::weights_cache_dir().display());
    Ok(())
}

fn fetch(names: &[String]) -> Result<()> {
    let mut failed = Vec::new();
    for name in names {
        match named::fetch_named(name) {
            Ok(outcome) => println!("{}", outcome.describe()),
            Err(e) if names.len() > 1 => {
                eprintln!("error: {e:#}");
                failed.push(name.as_str());
            }
            Err(e) => return Err(e),
        }
    }
    if !failed.is_empty() {
        bail!("{} of {} could not be fetched: {}", failed.len(), names.len(), failed.join(", "));
    }
    Ok(())
}
