//! Which device a sweep's runs train on. The launcher (the local pool, or Slurm's
//! `--gres`) places each run on GPUs by `CUDA_VISIBLE_DEVICES`; the run itself then
//! trains on `cuda:0` of that view, or on the CPU when it got no GPU. It never takes
//! `--device auto`, which is cuda:0 of the whole machine wherever one is visible.

use anyhow::{bail, Result};

/// The parent's `--device` as a sweep reads it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SweepDevice {
    /// `auto`: runs that get GPUs train on them, the others on the CPU.
    Auto,
    /// `cpu`: every run on the CPU; no GPUs are asked for.
    Cpu,
    /// `cuda` / `cuda:0`: every run must get GPUs; the launch fails if it cannot.
    Cuda,
}

impl SweepDevice {
    /// Reads `--device` (`auto`, `cpu`, `cuda`, `cuda:N`). A sweep chooses its runs'
    /// GPUs itself, so `cuda:N` for N > 0 is refused with how to choose them instead.
    pub fn parse(choice: &str) -> Result<Self> {
        match choice {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "cuda" | "cuda:0" => Ok(Self::Cuda),
            other if other.starts_with("cuda:") => bail!(
                "--device {other}: a sweep places its runs on GPUs itself (CUDA_VISIBLE_DEVICES per run, or \
                 Slurm's --gres), each run on cuda:0 of what it gets; to let the local launcher use only some \
                 GPUs, set CUDA_VISIBLE_DEVICES (e.g. `CUDA_VISIBLE_DEVICES={} coinbench sweep …`) and pass \
                 --device cuda or auto",
                &other["cuda:".len()..]
            ),
            other => bail!("--device {other}: a sweep takes auto, cpu or cuda"),
        }
    }

    /// Whether runs are given the GPUs their `resources` ask for.
    pub fn wants_gpus(self) -> bool {
        self != Self::Cpu
    }

    /// The `--device` of a run's `coinbench train`, given whether its launcher gave it
    /// GPUs; `what` says why it got none, for the error when `cuda` was asked for.
    pub fn run_device(self, gets_gpus: bool, what: &str) -> Result<&'static str> {
        match (self, gets_gpus) {
            (Self::Cpu, _) | (Self::Auto, false) => Ok("cpu"),
            (_, true) => Ok("cuda:0"),
            (Self::Cuda, false) => bail!(
                "--device cuda, but {what}: give the sweep file's `resources.gpus` a count of at least 1 \
                 (and run where GPUs are visible), or pass --device cpu or auto"
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_without_gpus_trains_on_the_cpu_and_one_with_gpus_on_cuda0_of_its_view() {
        let auto = SweepDevice::parse("auto").unwrap();
        assert_eq!(auto.run_device(false, "").unwrap(), "cpu", "never auto: auto is cuda:0 of the machine");
        assert_eq!(auto.run_device(true, "").unwrap(), "cuda:0");
        let cpu = SweepDevice::parse("cpu").unwrap();
        assert!(!cpu.wants_gpus());
        assert_eq!(cpu.run_device(true, "").unwrap(), "cpu", "the parent's cpu wins");
        for choice in ["cuda", "cuda:0"] {
            let cuda = SweepDevice::parse(choice).unwrap();
            assert!(cuda.wants_gpus());
            assert_eq!(cuda.run_device(true, "").unwrap(), "cuda:0");
            let err = cuda.run_device(false, "the runs ask for 0 GPUs").unwrap_err().to_string();
            assert!(err.contains("the runs ask for 0 GPUs") && err.contains("resources.gpus"), "{err}");
        }
        let err = SweepDevice::parse("cuda:3").unwrap_err().to_string();
        assert!(err.contains("CUDA_VISIBLE_DEVICES=3 coinbench sweep"), "{err}");
        assert!(SweepDevice::parse("tpu").is_err());
    }
}
