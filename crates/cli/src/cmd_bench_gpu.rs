//! `coinbench bench gpu` (`make gpu-check`): the checks only a GPU can run, prepared to
//! take under 10 minutes on one, written to `results/bench/gpu.json`:
//!
//! 1. every encoder family's CUDA output against its CPU output, in fp32 with TF32 off
//!    (relative error ≤ 1e-4 passes), and the error with cuDNN's default TF32
//!    convolutions, reported; the weights' constants (γ = 0, zero up-projections and
//!    biases, unit norms) moved off their values first, and each add-on checked to
//!    change the output by far more than the tolerance, so that its kernels are compared;
//! 2. one finetune, twice, and one PEFT training on the GPU (the tiny preset: a few
//!    steps) with an evaluation of 4 envs, the policy on the GPU (`coinbench --device
//!    cuda:N train`): the two finetunes must write the same weights bytes and scores
//!    (`deterministic`, on by default on CUDA); then one paper-preset ViT-B/16 finetune
//!    step at batch 256 on the exact chunked path (`bench chunk --chunks auto`), with its
//!    chunk and peak CUDA memory;
//! 3. `bench model` on the GPU against PyTorch eager on the same GPU (tch's time over PyTorch's),
//!    with CoIn's batch-1 latency overhead over ViT-B beside the paper's RTX-3090
//!    figures (6.04 ms → 8.78 ms, +45%);
//! 4. evaluation env-steps/s with the policy on the GPU at 1, 2, 4, … workers up to the
//!    cores, with the fraction of the bound from the parts.
//!
//! Every step runs on the GPU `--device` chose (cuda:0 by default), children included,
//! and the report names it and its model. TF32 is put back as it was after the parity,
//! and the report says which precision mode was in force and whether the parity
//! certifies it. Without a GPU it says so and exits 0; `--device cpu` is refused; it
//! exits 1 only when a check fails.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result};
use clap::Args;
use coinbench_core::{paths, RenderSettings, TaskSpec};
use coinbench_models::{build_encoder, Addon, ModelId};
use coinbench_train::trainer::device_name;
use serde_json::{json, Value};
use tch::{nn::VarStore, Device, Kind, Tensor};

/// Every encoder family the harness builds, at the paper's sizes.
const PARITY_MODELS: [&str; 10] = [
    "vit-b16",
    "vit-b16@clip-proj",
    "vit-b16+coin",
    "vit-b16+coin-f2",
    "vit-b16+vitadapter",
    "vit-b16+adaptformer64",
    "vit-b16+roboadapter64",
    "vit-l14",
    "vit-l14+coin",
    "resnet50",
];

/// The largest relative error (max |Δ| / max |CPU|) a CUDA fp32 output may have.
const PARITY_TOLERANCE: f64 = 1e-4;

/// The least relative change an add-on must make to its backbone's output, in units of
/// [`PARITY_TOLERANCE`], for the comparison to see the add-on's own CUDA kernels.
const ADDON_EFFECT_OVER_TOLERANCE: f64 = 100.0;

/// The paper's batch-1 latency of ViT-B and ViT-B + CoIn on an RTX 3090 (ms).
const PAPER_LATENCY_MS: (f64, f64) = (6.04, 8.78);

/// The GPU check: parity, training steps, tch against PyTorch, CoIn's latency, scaling.
#[derive(Args)]
pub struct GpuArgs {
    /// Output file (default: RESULTS/bench/gpu.json).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl GpuArgs {
    pub fn run(self) -> Result<()> {
        let Some(index) = measured_gpu(coinbench_run::job::device_choice(), coinbench_run::job::default_device())?
        else {
            println!(
                "gpu-check: no CUDA device is visible to libtorch on this machine (`coinbench doctor` says what it \
                 sees); nothing was measured and {} was not written. Run it on a machine with an NVIDIA GPU.",
                self.out_file().display()
            );
            return Ok(());
        };
        let device = Device::Cuda(index);
        let work = paths::results_dir().join("bench").join("gpu-work");
        std::fs::create_dir_all(&work)?;
        eprintln!("gpu-check: encoder parity (CPU against {})", device_name(device));
        // The parity switches TF32 on and off: the mode in force (the runs' own) is put
        // back before anything else is measured, and read back to say what was certified.
        let parity: Vec<Value> =
            with_tf32_restored(|| PARITY_MODELS.iter().map(|m| parity(m, device)).collect::<Result<_>>())?;
        let precision = precision_certified(coinbench_sim::torch_state::torch_tf32()?, &parity);
        eprintln!(
            "gpu-check: a finetune and a PEFT training on {} (tiny preset, 4 evaluation envs)",
            device_name(device)
        );
        // The finetune twice, in two result trees: the same seed must give the same bytes.
        let training = [("finetune", "vit-ti16", "a"), ("finetune", "vit-ti16", "b"), ("peft", "vit-ti16+coin", "a")]
            .iter()
            .map(|(strategy, model, copy)| {
                training_run(&work.join(format!("{strategy}-{copy}")), model, strategy, device)
            })
            .collect::<Result<Vec<_>>>()?;
        let repeat = repeat_check(&training[0], &training[1]);
        eprintln!("gpu-check: one paper-preset ViT-B/16 finetune step at batch 256 on the exact chunked path");
        let chunked = paper_chunked_step(&work, device)?;
        eprintln!("gpu-check: bench model on {} against PyTorch eager on the same GPU", device_name(device));
        let models = bench_model(&work, device)?;
        eprintln!("gpu-check: evaluation scaling with workers, the policy on the GPU");
        let scaling = scaling(device)?;
        let mut failures = failures(&parity, &training, &models, device);
        if repeat["identical"] != true {
            failures.push(format!("the repeated tiny finetune differs: {repeat}"));
        }
        let report = json!({
            "device": device_name(device),
            "gpu": gpu_name(device),
            "precision": precision,
            "parity": {"tolerance": PARITY_TOLERANCE, "models": parity},
            "training": training,
            "repeated_finetune": repeat,
            "paper_chunked_step": chunked,
            "bench_model": models,
            "coin_latency": coin_latency(&models),
            "eval_scaling": scaling,
            "failures": failures,
        });
        let out = self.out_file();
        coinbench_core::write_atomic(&out, serde_json::to_string_pretty(&report)?.as_bytes())?;
        std::fs::remove_dir_all(&work).ok();
        println!("{}", serde_json::to_string_pretty(&report["coin_latency"])?);
        println!("wrote {}", out.display());
        anyhow::ensure!(failures.is_empty(), "gpu-check failed: {}", failures.join("; "));
        Ok(())
    }

    fn out_file(&self) -> PathBuf {
        self.out.clone().unwrap_or_else(|| paths::results_dir().join("bench").join("gpu.json"))
    }
}

/// The CUDA device `bench gpu` measures: the one `--device` chose (`auto`: cuda:0), or
/// None where `auto` found no GPU. A non-CUDA choice is refused: there is nothing to check.
fn measured_gpu(choice: &str, device: Device) -> Result<Option<usize>> {
    match device {
        Device::Cuda(index) => Ok(Some(index)),
        _ if choice == "auto" => Ok(None),
        _ => anyhow::bail!(
            "bench gpu checks a CUDA device, and --device {choice} is not one: leave --device out (cuda:0) or \
             name the GPU to check, e.g. --device cuda:1"
        ),
    }
}

/// The model name of the GPU `device` is (None on the CPU), not of every GPU there is.
pub(crate) fn gpu_name(device: Device) -> Option<String> {
    let Device::Cuda(index) = device else { return None };
    coinbench_sim::python::torch_cuda().ok().and_then(|(_, names)| names.get(index).cloned())
}

/// The arguments that put a child `coinbench` (train, bench model) on `device`.
fn device_args(device: Device) -> [String; 2] {
    ["--device".into(), device_name(device)]
}

/// Runs `f` and puts TF32 back as it was before (matrix products, convolutions), also
/// when `f` fails, so that what follows runs in the mode the runs use.
fn with_tf32_restored<T>(f: impl FnOnce() -> Result<T>) -> Result<T> {
    let (matmul, cudnn) = coinbench_sim::torch_state::torch_tf32()?;
    let result = f();
    coinbench_sim::torch_state::set_torch_tf32(matmul, cudnn)?;
    result
}

/// What the parity certifies: the IEEE fp32 mode (TF32 off in matrix products and
/// convolutions, the runs' default) when every encoder's fp32 CUDA output is within
/// tolerance; TF32 is reported beside (`rel_err_tf32_convolutions`) but its error is not
/// within it. Also the mode in force in this process, read back after the parity put it
/// back, and whether that is the certified one.
fn precision_certified((matmul, cudnn): (bool, bool), parity: &[Value]) -> Value {
    let mode = |tf32: bool| if tf32 { "tf32" } else { "ieee" };
    let certified = parity.iter().all(|p| p["pass"] == true);
    json!({
        "certified": if certified { json!("ieee") } else { Value::Null },
        "in_force": {"matmul": mode(matmul), "convolutions": mode(cudnn)},
        "in_force_certified": certified && !matmul && !cudnn,
    })
}

/// The relative difference max |a − b| / max |b|.
fn rel_diff(a: &Tensor, b: &Tensor) -> f64 {
    let scale = b.abs().max().double_value(&[]).max(1e-12);
    (a - b).abs().max().double_value(&[]) / scale
}

/// `model`'s features for two random images on the CPU and on `device`, from the same
/// weights (their constants perturbed): the relative error in fp32 with TF32 off, and
/// with cuDNN's TF32 convolutions; for a model with an add-on, how much the add-on
/// changes the CPU output (the backbone's weights alone give the backbone's output).
fn parity(model: &str, device: Device) -> Result<Value> {
    let id = ModelId::parse(model)?;
    tch::manual_seed(0);
    let cpu_vs = VarStore::new(Device::Cpu);
    let cpu = build_encoder(&id, cpu_vs.root() / "encoder")?;
    coinbench_models::weights::perturb_constants(&cpu_vs);
    let mut gpu_vs = VarStore::new(device);
    let gpu = build_encoder(&id, gpu_vs.root() / "encoder")?;
    gpu_vs.copy(&cpu_vs)?;
    let images = Tensor::randn([2, 3, 224, 224], (Kind::Float, Device::Cpu));
    let want = coinbench_models::no_grad(|| cpu.forward_t(&images, false));
    let addon_effect = if id.addon == Addon::None {
        None
    } else {
        let plain = ModelId { addon: Addon::None, ..id };
        let mut plain_vs = VarStore::new(Device::Cpu);
        let plain = build_encoder(&plain, plain_vs.root() / "encoder")?;
        plain_vs.copy(&cpu_vs)?;
        Some(rel_diff(&want, &coinbench_models::no_grad(|| plain.forward_t(&images, false))))
    };
    let on_gpu = |matmul_tf32: bool, cudnn_tf32: bool| -> Result<f64> {
        coinbench_sim::torch_state::set_torch_tf32(matmul_tf32, cudnn_tf32)?;
        let got = coinbench_models::no_grad(|| gpu.forward_t(&images.to_device(device), false)).to_device(Device::Cpu);
        Ok(rel_diff(&got, &want))
    };
    let fp32 = on_gpu(false, false)?;
    let tf32_convolutions = on_gpu(false, true)?;
    let effect = addon_effect.map_or(String::new(), |e| format!(", the add-on changes the output by {e:.2e}"));
    eprintln!("  {model}: fp32 {fp32:.2e}, TF32 convolutions {tf32_convolutions:.2e}{effect}");
    Ok(json!({"model": model, "rel_err_fp32": fp32, "rel_err_tf32_convolutions": tf32_convolutions,
              "addon_effect": addon_effect, "pass": fp32 <= PARITY_TOLERANCE}))
}

/// A child `coinbench` with its results under `work`.
fn coinbench(work: &Path) -> Result<Command> {
    let mut cmd = Command::new(std::env::current_exe().context("locating the coinbench binary")?);
    cmd.env("COINBENCH_RESULTS", work);
    Ok(cmd)
}

/// A tiny training of `model` under `strategy` on DMC reacher on `device`, evaluated on 4 envs.
fn training_run(work: &Path, model: &str, strategy: &str, device: Device) -> Result<Value> {
    let out = coinbench(work)?
        .args(device_args(device))
        .args(["train", "dmc-reacher-easy", "--preset", "tiny", "--seed", "100", "--force", "--quiet"])
        .args(["--model", model, "--strategy", strategy, "--set", "eval_envs=4", "--set", "eval_episodes=4"])
        .output()?;
    anyhow::ensure!(out.status.success(), "train {model} {strategy}: {}", String::from_utf8_lossy(&out.stderr));
    let result: Value = serde_json::from_slice(&out.stdout).context("train prints its result")?;
    Ok(json!({"model": model, "strategy": strategy,
              "device": result["config"]["provenance"]["device"],
              "best": result["best"], "wall_s": result["wall_s"],
              "checkpoint_sha256": checkpoints_sha256(work)?}))
}

/// Whether two trainings of one seed gave the same checkpoint bytes and scores.
fn repeat_check(a: &Value, b: &Value) -> Value {
    let identical = a["checkpoint_sha256"].is_string()
        && a["checkpoint_sha256"] == b["checkpoint_sha256"]
        && a["best"] == b["best"];
    json!({"identical": identical, "checkpoint_sha256": [a["checkpoint_sha256"], b["checkpoint_sha256"]]})
}

/// One sha256 over every weights file (`.safetensors`: encoder, policy, optimiser) a
/// training wrote under `work`'s checkpoints, sorted by path, so that two trainings
/// compare byte for byte; the JSON beside them holds wall times, which differ.
fn checkpoints_sha256(work: &Path) -> Result<String> {
    let mut files = Vec::new();
    let mut dirs = vec![work.join("checkpoints")];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).with_context(|| format!("reading {}", dir.display()))? {
            let path = entry?.path();
            if path.is_dir() {
                dirs.push(path)
            } else if path.extension().is_some_and(|e| e == "safetensors") {
                files.push(path)
            }
        }
    }
    files.sort();
    let mut listing = String::new();
    for file in &files {
        let sha = coinbench_core::sha256_of_file(file)?;
        listing.push_str(&format!("{sha}  {}\n", file.strip_prefix(work).unwrap_or(file).display()));
    }
    Ok(coinbench_core::files::sha256_hex(listing.as_bytes()))
}

/// `bench chunk` at the paper's batch on ViT-B/16 with the automatic chunk: one step,
/// its chunk, time and peak CUDA memory (the 100 GB step that must fit one GPU).
fn paper_chunked_step(work: &Path, device: Device) -> Result<Value> {
    let out = coinbench(work)?
        .args(device_args(device))
        .args(["bench", "chunk", "--model", "vit-b16", "--batch", "256", "--steps", "1", "--chunks", "auto", "--quiet"])
        .output()?;
    anyhow::ensure!(out.status.success(), "bench chunk: {}", String::from_utf8_lossy(&out.stderr));
    let file = work.join("bench").join("chunk.json");
    Ok(serde_json::from_str(&std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?)?)
}

/// `bench model` (its default models: ViT-B, + CoIn, + ViT-Adapter) on `device`, PyTorch eager on the same GPU.
fn bench_model(work: &Path, device: Device) -> Result<Value> {
    let file = work.join("model.json");
    let out = coinbench(work)?.args(device_args(device)).args(["bench", "model", "--out"]).arg(&file).output()?;
    anyhow::ensure!(out.status.success(), "bench model: {}", String::from_utf8_lossy(&out.stderr));
    Ok(serde_json::from_str(&std::fs::read_to_string(&file)?)?)
}

/// CoIn's batch-1 latency over ViT-B's, tch and PyTorch, beside the paper's.
fn coin_latency(models: &Value) -> Value {
    let latency = |model: &str, side: &str| models["models"][model][side]["latency_ms"].as_f64();
    let overhead = |side: &str| Some(latency("vit-b16+coin", side)? / latency("vit-b16", side)? - 1.0);
    json!({
        "vit_b16_ms": {"tch": latency("vit-b16", "tch"), "torch": latency("vit-b16", "torch"), "paper_rtx3090": PAPER_LATENCY_MS.0},
        "vit_b16_coin_ms": {"tch": latency("vit-b16+coin", "tch"), "torch": latency("vit-b16+coin", "torch"),
                            "paper_rtx3090": PAPER_LATENCY_MS.1},
        "overhead": {"tch": overhead("tch"), "torch": overhead("torch"),
                     "paper_rtx3090": PAPER_LATENCY_MS.1 / PAPER_LATENCY_MS.0 - 1.0},
    })
}

/// Workers 1, 2, 4, … up to the cores (and the cores themselves), on MetaWorld drawer-open.
fn scaling(device: Device) -> Result<Value> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut workers: Vec<usize> =
        std::iter::successors(Some(1usize), |w| Some(w * 2)).take_while(|w| *w <= cores).collect();
    if workers.last() != Some(&cores) {
        workers.push(cores);
    }
    let mut spec = TaskSpec::load("metaworld-drawer-open")?;
    spec.horizon = spec.horizon.min(60);
    let render = RenderSettings::fast(coinbench_core::protocol::FRAME_SIZE);
    let points = coinbench_train::bench::eval_scaling(&spec, &render, "vit-b16", &workers, device)?;
    Ok(json!({"task": spec.id, "model": "vit-b16", "horizon": spec.horizon, "points": points}))
}

/// What failed: an encoder out of tolerance, an add-on too weak to be compared, a training
/// or `bench model` not on the GPU measured, tch slower than PyTorch.
fn failures(parity: &[Value], training: &[Value], models: &Value, device: Device) -> Vec<String> {
    let mut failed: Vec<String> = parity
        .iter()
        .filter(|p| p["pass"] != true)
        .map(|p| {
            format!("{} differs on CUDA by {:.2e} (fp32)", p["model"], p["rel_err_fp32"].as_f64().unwrap_or(f64::NAN))
        })
        .collect();
    for p in parity {
        if let Some(effect) =
            p["addon_effect"].as_f64().filter(|e| e.is_nan() || *e <= ADDON_EFFECT_OVER_TOLERANCE * PARITY_TOLERANCE)
        {
            failed.push(format!(
                "{}: the add-on changes the output by {effect:.2e} only, too little for the comparison to see its \
                 CUDA kernels",
                p["model"]
            ));
        }
    }
    // The provenance writes the device as tch's Debug form, `Cuda(1)`.
    for t in training {
        if t["device"].as_str() != Some(format!("{device:?}").as_str()) {
            failed.push(format!("the {} training ran on {}, not {device:?}", t["strategy"], t["device"]));
        }
    }
    if models["device"].as_str() != Some(device_name(device).as_str()) {
        failed.push(format!("bench model ran on {}, not {}", models["device"], device_name(device)));
    }
    if let Some(rows) = models["models"].as_object() {
        for (model, row) in rows {
            if let Some(ratio) = row["time_ratio"]["latency"].as_f64().filter(|r| *r > 1.0) {
                failed.push(format!("{model}: tch's batch-1 latency is {ratio:.2}× PyTorch's on CUDA"));
            }
        }
    }
    failed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gpu_chosen_is_the_one_measured_by_every_step_and_a_cpu_choice_is_refused() {
        assert_eq!(measured_gpu("cuda:1", Device::Cuda(1)).unwrap(), Some(1));
        assert_eq!(measured_gpu("auto", Device::Cuda(0)).unwrap(), Some(0));
        assert_eq!(measured_gpu("auto", Device::Cpu).unwrap(), None, "auto without a GPU: nothing to check, exit 0");
        let err = measured_gpu("cpu", Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("--device cpu is not one") && err.contains("--device cuda:1"), "{err}");
        assert_eq!(device_args(Device::Cuda(3)), ["--device", "cuda:3"], "children: train and bench model");
    }

    #[test]
    fn the_parity_puts_tf32_back_as_it_found_it_and_says_what_it_certified() {
        use coinbench_sim::torch_state::{set_torch_tf32, torch_tf32};
        let before = torch_tf32().unwrap();
        for state in [(true, false), (false, true)] {
            set_torch_tf32(state.0, state.1).unwrap();
            with_tf32_restored(|| Ok(set_torch_tf32(!state.0, !state.1)?)).unwrap();
            assert_eq!(torch_tf32().unwrap(), state, "after a parity that switched TF32");
            let failed = with_tf32_restored(|| -> Result<()> {
                set_torch_tf32(false, false)?;
                anyhow::bail!("a parity model failed")
            });
            assert!(failed.is_err());
            assert_eq!(torch_tf32().unwrap(), state, "after a parity that failed");
        }
        set_torch_tf32(before.0, before.1).unwrap();
        let passed = [json!({"pass": true})];
        let ieee = precision_certified((false, false), &passed);
        assert_eq!((&ieee["certified"], &ieee["in_force_certified"]), (&json!("ieee"), &json!(true)));
        let failed = precision_certified((false, false), &[json!({"pass": true}), json!({"pass": false})]);
        assert_eq!((&failed["certified"], &failed["in_force_certified"]), (&Value::Null, &json!(false)));
        let tf32 = precision_certified((false, true), &passed);
        assert_eq!(tf32["in_force"]["convolutions"], "tf32");
        assert_eq!((&tf32["certified"], &tf32["in_force_certified"]), (&json!("ieee"), &json!(false)));
    }
}
