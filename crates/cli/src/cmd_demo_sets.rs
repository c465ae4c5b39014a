//! `coinbench demos fetch SET`: a public demo set (CortexBench's three zips, one per
//! suite) imported into the stores that presets with `demo_set` train on.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Result};
use clap::Args;
use coinbench_core::{paths, progress, DemoSet, Domain};
use coinbench_demos::demo_set::{import_cortexbench_set, locate, DemoSetFile, ImportedTask, SetImport};
use coinbench_fetch::{fetch, record as record_fetch, FetchOptions, Record, Source};

/// Fetches a public demo set and imports every task of it (CortexBench's: one zip per suite).
#[derive(Args)]
pub struct FetchArgs {
    /// The demo set: cortexbench (the sets CortexBench's numbers, and the paper's, were trained on).
    #[arg(value_name = "SET", value_parser = ["cortexbench"])]
    set: String,
    /// One suite: adroit, metaworld or dmc (default: every suite; with --from, every one found there).
    #[arg(long, value_name = "adroit|metaworld|dmc")]
    suite: Option<String>,
    /// Import files got by hand instead of downloading them: a suite's zip, its unpacked
    /// folder, or a directory holding them (e.g. ~/Downloads with adroit-expert-v1.0.zip).
    #[arg(long, value_name = "PATH")]
    from: Option<PathBuf>,
    /// Demos per task: the first N paths of each pickle, as CortexBench takes them
    /// (default: each task's own count, CortexBench's num_demos).
    #[arg(long, value_name = "N")]
    demos: Option<usize>,
    /// Import again the tasks already imported (each old store stays until its new one is complete).
    #[arg(long)]
    force: bool,
}

impl FetchArgs {
    pub fn run(self) -> Result<()> {
        let set = DemoSet::Cortexbench;
        let file = DemoSetFile::load(set)?;
        let suite = match &self.suite {
            Some(name) => Some(Domain::parse(name).ok_or_else(|| {
                anyhow::anyhow!("--suite {name}: the suites are {}", Domain::ALL.map(|d| d.name()).join(", "))
            })?),
            None => None,
        };
        let Some(from) = &self.from else {
            return self.download_and_import(set, suite, &file);
        };
        let suites = suites_at(from, suite, &file)?;
        let options = SetImport {
            demos: self.demos,
            force: self.force,
            archive_sha256: None,
            show_progress: progress::show_bars(),
        };
        for suite in suites {
            let imported = import_cortexbench_set(from, suite, &options)?;
            print_imported(set, suite, &imported);
        }
        Ok(())
    }
}

/// The suites to import from `from`: the one named, else every one whose zip or folder is
/// there (a lone zip of any name needs `--suite`).
fn suites_at(from: &Path, suite: Option<Domain>, file: &DemoSetFile) -> Result<Vec<Domain>> {
    if let Some(suite) = suite {
        return Ok(vec![suite]);
    }
    let named = |d: &Domain| file.suites[d].archive == from.file_name().unwrap_or_default().to_string_lossy();
    if from.is_file() {
        return match Domain::ALL.into_iter().find(named) {
            Some(suite) => Ok(vec![suite]),
            None => bail!("{}: which suite's zip is it? Name it with --suite adroit|metaworld|dmc", from.display()),
        };
    }
    let found: Vec<Domain> =
        file.suites.iter().filter(|(_, facts)| locate(from, facts).is_some()).map(|(d, _)| *d).collect();
    if found.is_empty() {
        let archives: Vec<&str> = file.suites.values().map(|f| f.archive.as_str()).collect();
        bail!("{}: none of {} (or their unpacked folders) is there", from.display(), archives.join(", "));
    }
    Ok(found)
}

impl FetchArgs {
    /// Each suite's zip downloaded into the cache (mirror first, resumed, one download
    /// under a lock, its sha256 recorded: CortexBench publishes none), then imported.
    fn download_and_import(&self, set: DemoSet, suite: Option<Domain>, file: &DemoSetFile) -> Result<()> {
        if coinbench_core::weights::offline() {
            bail!(
                "{set}'s demo sets are not downloaded while fetching is off (--offline or COINBENCH_OFFLINE=1); \
                 import zips got by hand with `coinbench demos fetch {set} --from DIR`"
            );
        }
        let dir = paths::cache_dir().join("demo-sets").join(set.to_string());
        let lock_file = dir.join("demo-sets.lock.json");
        for (domain, facts) in file.suites.iter().filter(|(d, _)| suite.is_none_or(|s| s == **d)) {
            let opts = FetchOptions::from_env(&format!("{set} {domain}"))?;
            let fetched = fetch(&[Source::plain(&facts.url)], &dir.join(&facts.archive), &opts).map_err(|e| {
                anyhow!(
                    "cannot fetch {set}'s {domain} set: {e}\n  if you have {} from elsewhere: `coinbench demos fetch \
                     {set} --suite {domain} --from FILE`",
                    facts.archive
                )
            })?;
            let source = fetched.url.clone().unwrap_or_else(|| format!("file:{}", fetched.path.display()));
            if fetched.url.is_some() {
                let record = Record {
                    source,
                    sha256: fetched.sha256.clone(),
                    size: fetched.size,
                    pinned: false,
                    fetched_at: coinbench_core::utc_timestamp(),
                    derived: Default::default(),
                };
                record_fetch(&lock_file, &format!("{set}/{domain}"), &record)?;
                println!(
                    "{set} {domain}: {} ({} bytes), sha256 {} (recorded in {})",
                    record.source,
                    record.size,
                    record.sha256,
                    lock_file.display()
                );
            }
            let options = SetImport {
                demos: self.demos,
                force: self.force,
                archive_sha256: Some(fetched.sha256),
                show_progress: progress::show_bars(),
            };
            let imported = import_cortexbench_set(&fetched.path, *domain, &options)?;
            print_imported(set, *domain, &imported);
        }
        Ok(())
    }
}

fn print_imported(set: DemoSet, suite: Domain, imported: &[ImportedTask]) {
    println!("{set} {suite}: {} tasks", imported.len());
    for task in imported {
        let how = if task.kept { "kept" } else { "imported" };
        println!("  {:<32} {:>4} demos {how:<8} {}", task.task, task.episodes, task.store.display());
    }
}
