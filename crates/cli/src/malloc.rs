//! How this process's C allocator treats the large blocks libtorch frees.
//!
//! glibc serves every block above its mmap threshold (at most 32 MB, raised as blocks
//! are freed) with a fresh `mmap` and unmaps it on free, and trims the heap top once
//! more than twice that is free. A ViT-B forward+backward allocates and frees hundreds
//! of MB of activations every step, so each step touches fresh pages: measured here,
//! 268k page faults per `bench model` round of vit-b16, against 10k with the settings
//! below, and 5% more forward+backward images/s for vit-ti16 (three runs each way).
//! Keeping freed blocks in the heap is the effect PyTorch's CPU tuning guides get from
//! jemalloc or tcmalloc. The cost: the process keeps its peak heap until it exits, and
//! `bench perf`'s training peak RSS rose by 0.05 GB (pieces of 8) to 0.3 GB (whole batches).
//!
//! `COINBENCH_SYSTEM_MALLOC=1` leaves glibc's defaults.

/// Blocks below this come from the heap and are reused when freed (mallopt's limit
/// is an `int`; 1 GiB covers every activation of the models here).
const MMAP_THRESHOLD: i32 = 1 << 30;
/// Free memory at the heap top is returned to the system only above this.
const TRIM_THRESHOLD: i32 = i32::MAX;

/// The same settings as glibc environment variables, for a child process that
/// should allocate the way this one does (`bench model --torch-malloc harness`).
const ENV: [(&str, i32); 2] = [("MALLOC_MMAP_THRESHOLD_", MMAP_THRESHOLD), ("MALLOC_TRIM_THRESHOLD_", TRIM_THRESHOLD)];

/// How a benchmark's PyTorch process sets up its glibc allocator.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum TorchMalloc {
    /// glibc's defaults: PyTorch eager as a user runs it.
    Default,
    /// The harness's own settings: a like-for-like comparison of the two sides' kernels
    /// and graphs, without the allocator's page faults.
    Harness,
}

impl TorchMalloc {
    /// The child's environment: the settings set, or any inherited ones removed.
    pub fn child_env(self) -> Vec<(&'static str, Option<String>)> {
        ENV.iter().map(|&(key, value)| (key, (self == TorchMalloc::Harness).then(|| value.to_string()))).collect()
    }

    /// The name the command line takes, so that a figure can be rerun as recorded.
    pub fn name(self) -> String {
        clap::ValueEnum::to_possible_value(&self).map(|v| v.get_name().to_string()).unwrap_or_default()
    }
}

/// This process's settings, as a benchmark records them.
pub fn this_process() -> &'static str {
    if harness_settings() {
        "harness"
    } else {
        "default"
    }
}

/// Whether this process uses the settings (unless `COINBENCH_SYSTEM_MALLOC` says otherwise).
pub fn harness_settings() -> bool {
    std::env::var_os("COINBENCH_SYSTEM_MALLOC").is_none_or(|v| v == "0")
}

pub fn keep_freed_memory() {
    if !harness_settings() {
        return;
    }
    // SAFETY: mallopt only sets allocator parameters; called before any thread starts.
    let ok = unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    };
    if !ok {
        eprintln!(
            "warning: mallopt refused the allocator settings; freed tensors will be returned to the system (slower)"
        );
    }
}
