//! `coinbench bench model`: encoder latency, throughput and forward+backward speed in
//! tch against the same models in PyTorch eager.
//!
//! The two sides take turns at each measurement on one machine: PyTorch runs in a
//! child process that stays up for the whole benchmark (`python/tools/ref_bench.py`)
//! and measures whenever asked. Measured as two blocks, one after the other, the
//! machine's drift (±40% here) landed on one side only and flipped ratios from 0.85 to
//! 1.15 between runs; each ratio is now the median of per-round ratios.

use std::path::PathBuf;

use anyhow::{bail, Result};
use coinbench_analysis::compute::{sync, timed};
use coinbench_models::{build_encoder, Encoder, ModelId};
use coinbench_sim::bench::median;
use coinbench_sim::reference::ReferenceProcess;

use crate::malloc::TorchMalloc;
use serde::Serialize;
use serde_json::json;
use tch::nn::OptimizerConfig;
use tch::{nn, Device, Kind, Tensor};

/// Latency (batch 1), throughput (batch 32) and forward+backward speed of
/// vit-b16, vit-b16+coin and vit-b16+vitadapter at 224, in tch and in PyTorch
/// eager measured in the same run; writes results/bench/model.json.
#[derive(clap::Args, Debug)]
pub struct BenchModelArgs {
    /// Fewer rounds (a smoke check of the benchmark itself).
    #[arg(long)]
    pub quick: bool,
    /// Comma-separated model ids.
    #[arg(long, default_value = "vit-b16,vit-b16+coin,vit-b16+vitadapter")]
    pub models: String,
    /// Intra-op threads for both tch and PyTorch (0: libtorch's default).
    #[arg(long, default_value_t = 0)]
    pub threads: i32,
    /// Batch of the forward+backward measurement.
    #[arg(long, default_value_t = 8)]
    pub train_batch: i64,
    /// Rounds per model: in each, tch and PyTorch measure once each, in turn.
    #[arg(long, default_value_t = 5)]
    pub rounds: usize,
    /// Output file (default: RESULTS/bench/model.json, like the other benchmarks).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Skip the PyTorch side (no ratios).
    #[arg(long)]
    pub no_torch: bool,
    /// The C allocator settings of the PyTorch process.
    #[arg(long, value_enum, default_value_t = TorchMalloc::Default)]
    pub torch_malloc: TorchMalloc,
}

/// What one side measures in one round (the protocol with ref_bench.py).
#[derive(Debug, Clone, Copy, Serialize)]
struct Round {
    /// Batch-1 forwards, of which the median is the round's latency.
    latency_runs: usize,
    throughput_batch: i64,
    train_batch: i64,
}

/// One measurement; in each round the two sides take turns at each of them, so that
/// the two figures a ratio compares are taken seconds apart.
#[derive(Debug, Clone, Copy, Serialize)]
#[serde(rename_all = "snake_case")]
enum Measure {
    /// Median batch-1 forward (after one untimed).
    Latency,
    /// One forward of `throughput_batch` images.
    Throughput,
    /// One forward+backward of `train_batch` images.
    Train,
}

const MEASURES: [Measure; 3] = [Measure::Latency, Measure::Throughput, Measure::Train];

/// One round's figures of one side: seconds of each measurement, in `MEASURES` order.
type Times = [f64; 3];

/// The figures printed and written, from one side's median times.
#[derive(Debug, Clone, Copy, Serialize)]
struct Speeds {
    latency_ms: f64,
    throughput_ips: f64,
    train_ips: f64,
}

impl Speeds {
    fn from_median_times(rounds: &[Times], round: &Round) -> Speeds {
        let m = |i: usize| median(rounds.iter().map(|t| t[i]).collect());
        Speeds {
            latency_ms: m(0) * 1000.0,
            throughput_ips: round.throughput_batch as f64 / m(1),
            train_ips: round.train_batch as f64 / m(2),
        }
    }
}

/// One model on the tch side, with its inputs.
struct TchModel {
    /// Only clears gradients (lr 0): libtorch's optimisers drop them (set to none), as
    /// PyTorch's side and the trainer do, rather than zeroing and then accumulating into them.
    grads: nn::Optimizer,
    encoder: Box<dyn Encoder>,
    single: Tensor,
    batch: Tensor,
    train_batch: Tensor,
    device: Device,
}

impl TchModel {
    fn new(id: &ModelId, round: &Round, device: Device) -> Result<TchModel> {
        tch::manual_seed(0);
        let (vs, encoder) = coinbench_models::build_on(device, |vs| build_encoder(id, vs.root()))?;
        let grads = nn::Sgd::default().build(&vs, 0.0)?;
        let opts = (Kind::Float, device);
        Ok(TchModel {
            single: Tensor::randn([1, 3, 224, 224], opts),
            batch: Tensor::randn([round.throughput_batch, 3, 224, 224], opts),
            train_batch: Tensor::randn([round.train_batch, 3, 224, 224], opts),
            grads,
            encoder,
            device,
        })
    }

    fn measure(&mut self, round: &Round, what: Measure) -> f64 {
        let device = self.device;
        match what {
            Measure::Train => timed(device, 1, 0, || {
                self.grads.zero_grad();
                self.encoder.forward_t(&self.train_batch, true).square().mean(Kind::Float).backward();
                sync(device);
            }),
            Measure::Latency => coinbench_models::no_grad(|| {
                timed(device, round.latency_runs, 1, || {
                    let _ = self.encoder.forward_t(&self.single, false);
                    sync(device);
                })
            }),
            Measure::Throughput => coinbench_models::no_grad(|| {
                timed(device, 1, 0, || {
                    let _ = self.encoder.forward_t(&self.batch, false);
                    sync(device);
                })
            }),
        }
    }
}

/// The PyTorch side: `ref_bench.py`, answering one JSON line per request.
fn start_torch(threads: i32, device: Device, malloc: TorchMalloc) -> Result<ReferenceProcess> {
    let script = coinbench_core::paths::python_dir().join("tools").join("ref_bench.py");
    ReferenceProcess::start(&script, &torch_args(threads, device), &malloc.child_env())
}

/// `ref_bench.py`'s arguments: the same threads, and the same GPU as tch's side (`cuda:N`,
/// not PyTorch's default cuda:0).
fn torch_args(threads: i32, device: Device) -> [String; 4] {
    ["--threads".into(), threads.max(0).to_string(), "--device".into(), coinbench_train::trainer::device_name(device)]
}

/// One model's speeds on each side and, with PyTorch measured, tch time / PyTorch time
/// as the median of the rounds' ratios (≤ 1: tch is no slower).
fn model_entry(tch_rounds: &[Times], torch_rounds: &[Times], round: &Round) -> serde_json::Value {
    let mut entry = json!({ "tch": Speeds::from_median_times(tch_rounds, round) });
    if !torch_rounds.is_empty() {
        let ratios: Vec<Times> =
            tch_rounds.iter().zip(torch_rounds).map(|(o, t)| [o[0] / t[0], o[1] / t[1], o[2] / t[2]]).collect();
        let r = |i: usize| median(ratios.iter().map(|x| x[i]).collect());
        entry["torch"] = json!(Speeds::from_median_times(torch_rounds, round));
        entry["time_ratio"] = json!({ "latency": r(0), "throughput": r(1), "train": r(2) });
        entry["time_ratio_by_round"] = json!(ratios);
    }
    entry
}

impl BenchModelArgs {
    pub fn run(self) -> Result<()> {
        let rounds = if self.quick { 1 } else { self.rounds.max(1) };
        let round =
            Round { latency_runs: if self.quick { 2 } else { 3 }, throughput_batch: 32, train_batch: self.train_batch };
        if self.threads > 0 {
            tch::set_num_threads(self.threads);
        }
        let device = coinbench_run::job::default_device();
        let models: Vec<ModelId> = self.models.split(',').map(ModelId::parse).collect::<Result<_>>()?;
        for m in &models {
            if m.flavour != coinbench_models::Flavour::Timm || !m.is_vit() {
                bail!("bench model compares timm-layout ViTs with PyTorch; {m} is not one");
            }
        }
        let mut torch = if self.no_torch { None } else { Some(start_torch(self.threads, device, self.torch_malloc)?) };
        let mut results = serde_json::Map::new();
        for m in &models {
            let mut model = TchModel::new(m, &round, device)?;
            // A warm-up round on each side (allocator, lazy inits), then measured rounds.
            // The sides take turns at each measurement, the first alternating from one
            // measurement to the next, so that a drift favours neither side.
            let mut torch_measure = |what: Measure| {
                let request = json!({ "model": m.to_string(), "round": round, "measure": what });
                torch.as_mut().map(|t| t.seconds(&request)).transpose()
            };
            for what in MEASURES {
                model.measure(&round, what);
                torch_measure(what)?;
            }
            let (mut tch_rounds, mut torch_rounds) = (Vec::<Times>::new(), Vec::<Times>::new());
            for r in 0..rounds {
                let (mut ours, mut theirs) = ([0.0; 3], [0.0; 3]);
                for (i, what) in MEASURES.into_iter().enumerate() {
                    let ours_first = (r + i) % 2 == 0;
                    let early = if ours_first { None } else { torch_measure(what)? };
                    ours[i] = model.measure(&round, what);
                    if let Some(t) = if ours_first { torch_measure(what)? } else { early } {
                        theirs[i] = t;
                    }
                }
                tch_rounds.push(ours);
                if !self.no_torch {
                    torch_rounds.push(theirs);
                }
            }
            let entry = model_entry(&tch_rounds, &torch_rounds, &round);
            println!("{m}: {}", serde_json::to_string(&entry)?);
            results.insert(m.to_string(), entry);
        }
        let plain = results.get("vit-b16").and_then(|v| v["tch"]["latency_ms"].as_f64());
        let coin = results.get("vit-b16+coin").and_then(|v| v["tch"]["latency_ms"].as_f64());
        let report = json!({
            "device": coinbench_train::trainer::device_name(device),
            "gpu": crate::cmd_bench_gpu::gpu_name(device),
            "threads": tch::get_num_threads(),
            "quick": self.quick,
            "image_size": 224,
            "throughput_batch": round.throughput_batch,
            "train_batch": self.train_batch,
            "statistic": "median over rounds; ratios: median of per-round ratios",
            "rounds": rounds,
            "latency_runs_per_round": round.latency_runs,
            "torch": torch.as_ref().map_or(serde_json::Value::Null, |t| t.about.clone()),
            // Which glibc allocator settings each side ran with (see malloc.rs).
            "malloc": {
                "tch": crate::malloc::this_process(),
                "torch": self.torch_malloc.name(),
            },
            "models": results,
            "coin_latency_overhead": match (plain, coin) { (Some(p), Some(c)) => json!(c / p - 1.0), _ => serde_json::Value::Null },
        });
        let out = self.out.clone().unwrap_or_else(|| coinbench_core::paths::bench_file("model"));
        coinbench_core::write_atomic(&out, serde_json::to_string_pretty(&report)?.as_bytes())?;
        println!("{}", serde_json::to_string_pretty(&report)?);
        eprintln!("wrote {}", out.display());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn pytorch_runs_on_the_gpu_tch_runs_on() {
        assert_eq!(super::torch_args(2, tch::Device::Cuda(1)), ["--threads", "2", "--device", "cuda:1"]);
        assert_eq!(super::torch_args(-1, tch::Device::Cpu), ["--threads", "0", "--device", "cpu"]);
    }
}
