//! `coinbench doctor` (`make doctor`): what this machine gives the harness, checked one
//! line at a time — library versions, CUDA, the OpenGL implementation MuJoCo renders
//! with, cores and threads, one env per domain (reset, step and render, timed), and the
//! free disk the demo stores need, the public demo sets imported and the named weights in the cache. Each line is OK or
//! names the problem and its fix;
//! the exit status is 1 when any line is a problem.

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use coinbench_core::{paths, RenderSettings, TaskSpec};
use coinbench_demos::store::{DemoMeta, DemoSource};
use coinbench_run::preset::Preset;
use coinbench_sim::renderer::RendererInfo;
use coinbench_sim::TaskEnv;
use serde::Serialize;

/// One task per domain, stepped and rendered once each.
const DOMAIN_TASKS: [&str; 3] = ["adroit-pen", "metaworld-drawer-open", "dmc-walker-walk"];

/// Checks the machine: versions, CUDA, the renderer, threads, one env per domain, disk.
#[derive(Args)]
pub struct DoctorArgs {
    /// Print the checks as JSON instead of one line each.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Check {
    name: String,
    ok: bool,
    /// Not a problem for the default job, but something to act on before a larger one.
    #[serde(skip_serializing_if = "Option::is_none")]
    note: Option<String>,
    detail: String,
    /// What to do about a problem.
    #[serde(skip_serializing_if = "Option::is_none")]
    fix: Option<String>,
}

impl Check {
    fn ok(name: &str, detail: String) -> Check {
        Check { name: name.into(), ok: true, note: None, detail, fix: None }
    }
    fn problem(name: &str, detail: String, fix: impl Into<String>) -> Check {
        Check { name: name.into(), ok: false, note: None, detail, fix: Some(fix.into()) }
    }
    fn with_note(self, note: impl Into<String>) -> Check {
        Check { note: Some(note.into()), ..self }
    }
}

/// Which registry names are in the weights cache, and whether each matched a pin.
fn weights_cache() -> Check {
    use coinbench_models::named::{cache_states, CacheState};
    let name = "weights cache";
    let states = match cache_states() {
        Ok(s) => s,
        Err(e) => return Check::problem(name, format!("{e:#}"), "fix or restore envs/weights/registry.json"),
    };
    let mut present = Vec::new();
    let mut missing = Vec::new();
    for (weights, state) in &states {
        match state {
            CacheState::Missing => missing.push(weights.as_str()),
            CacheState::Present { pinned: true } => present.push(format!("{weights} (pinned sha256)")),
            CacheState::Present { pinned: false } => present.push(format!("{weights} (sha256 recorded)")),
            CacheState::Unrecorded => present.push(format!("{weights} (not in the lock file)")),
        }
    }
    let dir = paths::weights_cache_dir();
    let detail = match present.is_empty() {
        true => format!("none fetched ({})", dir.display()),
        false => format!("{}; not fetched: {} ({})", present.join(", "), missing.join(", "), dir.display()),
    };
    let check = Check::ok(name, detail);
    if present.is_empty() {
        check.with_note("random-init only until `coinbench weights fetch vc1-vit-b16` (docs/weights.md)")
    } else if states.iter().any(|(_, s)| *s == CacheState::Unrecorded) {
        check.with_note("a file not in the lock file: `coinbench weights verify` says which and what to do")
    } else {
        check
    }
}

impl DoctorArgs {
    pub fn run(self) -> Result<()> {
        let mut checks = vec![versions()];
        let cuda = cuda();
        let gpu_present = cuda.ok && tch::Cuda::is_available();
        checks.push(cuda);
        checks.push(renderer(gpu_present));
        checks.push(threads());
        checks.extend(DOMAIN_TASKS.iter().map(|task| domain(task)));
        checks.push(disk());
        checks.push(demo_sets());
        checks.push(weights_cache());
        if self.json {
            println!("{}", serde_json::to_string_pretty(&checks)?);
        } else {
            for c in &checks {
                let status = match (c.ok, &c.note) {
                    (false, _) => "PROBLEM",
                    (true, Some(_)) => "NOTE   ",
                    (true, None) => "OK     ",
                };
                println!("{status} {:<25} {}", c.name, c.detail);
                for (what, text) in [("note", &c.note), ("fix", &c.fix)] {
                    if let Some(text) = text {
                        println!("        {:<25} {what}: {text}", "");
                    }
                }
            }
        }
        let problems = checks.iter().filter(|c| !c.ok).count();
        if problems > 0 {
            eprintln!("{problems} problem(s); see the fixes above");
            std::process::exit(1);
        }
        Ok(())
    }
}

fn versions() -> Check {
    // The packages every run records in its provenance are the ones it needs.
    let packages = coinbench_run::provenance::LIBRARIES;
    let found = coinbench_sim::python::package_versions(&packages);
    let missing: Vec<&str> = packages.iter().copied().filter(|n| !found.contains_key(*n)).collect();
    let listed: Vec<String> = found.iter().map(|(n, v)| format!("{n} {v}")).collect();
    let tch = coinbench_run::provenance::tch_version().map(|v| format!("tch {v}, ")).unwrap_or_default();
    let detail = format!("coinbench {}, {tch}{}", env!("CARGO_PKG_VERSION"), listed.join(", "));
    if missing.is_empty() {
        Check::ok("versions", detail)
    } else {
        Check::problem(
            "versions",
            format!("{detail}; missing: {}", missing.join(", ")),
            format!("run `make setup` in {} (the venv with the pinned packages)", paths::root().display()),
        )
    }
}

/// What libtorch (through tch) and the venv's PyTorch see of CUDA.
fn cuda() -> Check {
    let devices = tch::Cuda::device_count();
    let python = coinbench_sim::python::torch_cuda();
    let (built, names) = match python {
        Ok(found) => found,
        Err(e) => return Check::problem("cuda", format!("PyTorch could not be asked: {e}"), "run `make setup`"),
    };
    let build = built.as_deref().map_or("a CPU-only build".to_string(), |v| format!("built for CUDA {v}"));
    if devices == 0 && names.is_empty() {
        return Check::ok("cuda", format!("no GPU visible (libtorch {build}): training and evaluation run on the CPU"));
    }
    if devices as usize != names.len() {
        return Check::problem(
            "cuda",
            format!("PyTorch sees {} GPU(s) ({}), libtorch through tch sees {devices}", names.len(), names.join(", ")),
            "coinbench links the venv's libtorch: rebuild after `make setup` (`cargo build --release -p coinbench`)",
        );
    }
    let cudnn = if tch::Cuda::cudnn_is_available() { "cuDNN available" } else { "no cuDNN" };
    Check::ok("cuda", format!("{devices} GPU(s): {} ({build}, {cudnn})", names.join(", ")))
}

fn renderer(gpu_present: bool) -> Check {
    match RendererInfo::current() {
        Err(e) => Check::problem(
            "renderer",
            format!("MuJoCo could not create an OpenGL context: {e}"),
            "install the EGL packages (`make egl`: libegl1, libgl1-mesa-dri), or set MUJOCO_GL to a backend \
             this machine has",
        ),
        Ok(info) if gpu_present && info.is_software() => Check::problem(
            "renderer",
            format!("{}: frames are rasterised on the CPU although a GPU is present", info.describe()),
            "install the NVIDIA driver's EGL library (libnvidia-egl / libEGL_nvidia) so that libglvnd picks it, \
             and choose the GPU with MUJOCO_EGL_DEVICE_ID",
        ),
        Ok(info) => {
            let note = if info.is_software() { "CPU rasteriser" } else { "GPU" };
            let device = info.egl_device.as_ref().map(|d| format!(", EGL device {d}")).unwrap_or_default();
            Check::ok("renderer", format!("{} [{note}{device}]", info.describe()))
        }
    }
}

fn threads() -> Check {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let torch = tch::get_num_threads();
    let detail = format!("{cores} cores, libtorch {torch} intra-op threads");
    if torch as usize > cores {
        Check::problem(
            "threads",
            format!("{detail}: more threads than cores slow every kernel down"),
            format!("set OMP_NUM_THREADS={cores} (or lower)"),
        )
    } else {
        Check::ok("threads", detail)
    }
}

/// One env of `task`: made, reset, stepped (each step renders its frame), timed.
fn domain(task: &str) -> Check {
    let name = format!("env {task}");
    let run = || -> Result<String> {
        let spec = TaskSpec::load(task)?;
        let render = RenderSettings::fast(coinbench_core::protocol::FRAME_SIZE);
        let started = Instant::now();
        let mut env = TaskEnv::new(&spec, &render)?;
        env.reset(100)?;
        let setup = started.elapsed().as_secs_f64();
        let action = vec![0.0f32; spec.action_dim];
        let steps = 5;
        let stepping = Instant::now();
        for _ in 0..steps {
            env.step(&action)?;
        }
        let per_step = stepping.elapsed().as_secs_f64() / steps as f64;
        let [h, w, _] = env.frame_shape();
        anyhow::ensure!(env.pixels().iter().any(|&p| p != env.pixels()[0]), "the rendered frame is one flat colour");
        Ok(format!("made and reset in {setup:.1} s; a step with its {w}×{h} render takes {:.0} ms", per_step * 1e3))
    };
    match run() {
        Ok(detail) => Check::ok(&name, detail),
        Err(e) => Check::problem(
            &name,
            format!("{e:#}"),
            "run `make setup` (simulators and EGL), then `coinbench render TASK --out frame.png` to see the frame",
        ),
    }
}

/// The bytes of the demo stores of all 12 tasks under `preset`.
fn demo_store_bytes(preset: &Preset) -> u64 {
    // Stores hold the 224×224 crop the policy sees, not the whole render.
    let crop = coinbench_core::protocol::CROP as u64;
    let frame = crop * crop * 3;
    let tasks = coinbench_core::all_tasks().unwrap_or_default();
    let bytes = |spec: &TaskSpec| -> Option<u64> {
        let as_run = preset.for_task(spec).ok()?; // per-task settings (relocate's horizon in smoke)
        Some(as_run.demos_for(spec) as u64 * as_run.task(spec).horizon as u64 * frame)
    };
    tasks.iter().filter_map(bytes).sum()
}

/// Free space where the demo stores go: a problem when the default (smoke) job's stores
/// do not fit, a note when the paper preset's do not.
fn disk() -> Check {
    let results = paths::results_dir();
    let existing = results.ancestors().find(|p| p.exists()).unwrap_or(std::path::Path::new("/"));
    let Some(free) = free_bytes(existing) else {
        return Check::problem("disk", format!("cannot read the free space of {}", existing.display()), "-");
    };
    let (smoke, paper) = (demo_store_bytes(&Preset::smoke()), demo_store_bytes(&Preset::paper()));
    let gb = |b: u64| b as f64 / 1e9;
    let detail = format!(
        "{:.1} GB free under {}; the 12 tasks' demo stores take {:.1} GB (smoke), {:.1} GB (paper)",
        gb(free),
        existing.display(),
        gb(smoke),
        gb(paper)
    );
    let larger_disk = "point COINBENCH_RESULTS at a larger disk (or free space there)";
    if free < smoke {
        Check::problem("disk", detail, larger_disk)
    } else if free < paper {
        Check::ok("disk", detail).with_note(format!("not enough for the paper preset's stores: {larger_disk}"))
    } else {
        Check::ok("disk", detail)
    }
}

/// The public demo sets imported (`coinbench demos fetch cortexbench`): per suite, the
/// tasks whose store is there and the archives (name, sha256) they were imported from, as
/// each store's header records it.
fn demo_sets() -> Check {
    use coinbench_demos::demo_set::{fetch_command, DemoSetFile};
    let set = coinbench_core::DemoSet::Cortexbench;
    let file = match DemoSetFile::load(set) {
        Ok(file) => file,
        Err(e) => return Check::problem("demo sets", format!("{e:#}"), "restore envs/demo_sets/ from the checkout"),
    };
    let mut imported = Vec::new();
    let mut incomplete = Vec::new();
    for (suite, facts) in &file.suites {
        // archive (name, sha256) → its tasks here.
        let mut archives: std::collections::BTreeMap<String, usize> = Default::default();
        for task in facts.pickles.keys() {
            let meta = paths::demo_set_dir(set.name(), task).join(coinbench_demos::store::META_FILE);
            let Some(meta) = std::fs::read(&meta).ok().and_then(|b| serde_json::from_slice::<DemoMeta>(&b).ok()) else {
                continue;
            };
            if let DemoSource::Imported { set: Some(origin), .. } = meta.source {
                let name =
                    std::path::Path::new(&origin.archive).file_name().unwrap_or_default().to_string_lossy().to_string();
                let sha = origin.archive_sha256.map_or("unpacked".into(), |s| format!("sha256 {s}"));
                *archives.entry(format!("{name}, {sha}")).or_default() += 1;
            }
        }
        let present: usize = archives.values().sum();
        if present == 0 {
            continue;
        }
        let from: Vec<String> = archives.into_iter().map(|(archive, n)| format!("{n} from {archive}")).collect();
        imported.push(format!("{suite} {present}/{} tasks ({})", facts.pickles.len(), from.join("; ")));
        if present < facts.pickles.len() {
            incomplete.push(fetch_command(set, *suite));
        }
    }
    if imported.is_empty() {
        let detail = format!(
            "CortexBench's sets: none imported under {} (presets train on the harness's own demos unless \
             `demo_set` is `cortexbench`)",
            paths::results_dir().join("demo-sets").display()
        );
        return Check::ok("demo sets", detail);
    }
    let check = Check::ok("demo sets", format!("CortexBench's: {}", imported.join("; ")));
    match incomplete.is_empty() {
        true => check,
        false => check.with_note(format!("some tasks are missing: {}", incomplete.join(", "))),
    }
}

fn free_bytes(path: &std::path::Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c_path = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    let mut stat: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c_path` is a NUL-terminated path and `stat` a writable statvfs.
    let rc = unsafe { libc::statvfs(c_path.as_ptr(), &mut stat) };
    (rc == 0).then(|| stat.f_bavail as u64 * stat.f_frsize as u64)
}
