//! `coinbench info`, `convert`, `embed` and `bench model`.

use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};
use coinbench_analysis::compute::{sync, timed};
use coinbench_models::preprocess::crop_normalize;
use coinbench_models::weights::{convert_checkpoint, SourceFormat};
use coinbench_models::{build_encoder, count, load_weights, Encoder, ModelId, Weights};
use serde_json::json;
use tch::{nn, Device, Kind, Tensor};

/// Parameter and MAC counts of a model at 224×224, as one JSON object.
#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// Model id, e.g. vit-b16, vit-b16+coin, vit-l14+coin-f2, resnet50.
    pub model: String,
}

impl InfoArgs {
    pub fn run(self) -> Result<()> {
        let id = ModelId::parse(&self.model)?;
        let c = count(&id);
        let out = json!({
            "model": id.to_string(),
            "params": c.params,
            "trainable_params": c.trainable_params,
            "added_params": c.added_params,
            "macs": c.macs,
            "image_size": 224,
        });
        println!("{out}");
        Ok(())
    }
}

/// Converts an official checkpoint into the harness's safetensors layout.
#[derive(clap::Args, Debug)]
pub struct ConvertArgs {
    /// Source format: clip (TorchScript archive), mvp, vc1 (.pth with a 'model' key), r3m, vip, timm (state dict).
    #[arg(long = "from")]
    pub from: String,
    /// The official checkpoint.
    pub input: PathBuf,
    /// Output .safetensors file.
    pub output: PathBuf,
}

impl ConvertArgs {
    pub fn run(self) -> Result<()> {
        let fmt = SourceFormat::parse(&self.from)?;
        if self.output.extension().and_then(|e| e.to_str()) != Some("safetensors") {
            bail!("the output {} must end in .safetensors", self.output.display());
        }
        let summary = convert_checkpoint(fmt, &self.input, &self.output)?;
        println!("{summary}");
        Ok(())
    }
}

/// Encoder features for PNG images.
///
/// Images are prepared as the policy sees frames: a 224×224 image is used as
/// it is; any other image is resized (bilinear, antialiased) so that its
/// shorter side is 256, then its centre 224×224 is cropped (a 256×256 frame
/// is only cropped).
#[derive(clap::Args, Debug)]
pub struct EmbedArgs {
    /// Model id, e.g. vit-b16+coin.
    pub model: String,
    /// clip:PATH | mvp:PATH | vc1:PATH | r3m:PATH | vip:PATH | PATH.safetensors | none.
    #[arg(long, default_value = "none")]
    pub weights: String,
    /// PNG images.
    #[arg(long = "image", required = true, num_args = 1..)]
    pub images: Vec<PathBuf>,
    /// Write the features (N×D, key `features`) to this safetensors file instead of printing them.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

const CROP: i64 = 224;
const RESIZE: i64 = 256;

/// An RGB PNG as an H×W×3 uint8 tensor.
fn read_png(path: &Path) -> Result<Tensor> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot open image {}", path.display()))?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().with_context(|| format!("{} is not a PNG image", path.display()))?;
    let mut buf = vec![0u8; reader.output_buffer_size().context("PNG too large")?];
    let info = reader.next_frame(&mut buf).with_context(|| format!("cannot decode {}", path.display()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let data = &buf[..info.buffer_size()];
    let rgb: Vec<u8> = match info.color_type {
        png::ColorType::Rgb => data.to_vec(),
        png::ColorType::Rgba => data.chunks(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        png::ColorType::Grayscale => data.iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => data.chunks(2).flat_map(|p| [p[0], p[0], p[0]]).collect(),
        png::ColorType::Indexed => bail!("{}: indexed PNG was not expanded", path.display()),
    };
    Ok(Tensor::from_slice(&rgb).reshape([h as i64, w as i64, 3]))
}

/// H×W×3 uint8 → 224×224×3 uint8, as documented on [`EmbedArgs`].
fn frame_for_policy(img: &Tensor) -> Tensor {
    let (h, w, _) = img.size3().unwrap();
    if (h, w) == (CROP, CROP) || (h.min(w) == RESIZE) {
        return img.shallow_clone();
    }
    let scale = RESIZE as f64 / h.min(w) as f64;
    let (nh, nw) = (((h as f64) * scale).round() as i64, ((w as f64) * scale).round() as i64);
    let x = img.permute([2, 0, 1]).unsqueeze(0).to_kind(Kind::Float);
    let y = x.internal_upsample_bilinear2d_aa([nh, nw], false, None, None);
    y.round().clamp(0.0, 255.0).to_kind(Kind::Uint8).squeeze_dim(0).permute([1, 2, 0])
}

impl EmbedArgs {
    pub fn run(self) -> Result<()> {
        let weights = Weights::parse(&self.weights)?;
        let id = ModelId::parse(&self.model)?.with_weights(&weights);
        let mut vs = nn::VarStore::new(Device::cuda_if_available());
        let enc = build_encoder(&id, vs.root() / "encoder")?;
        load_weights(&mut vs, &id, &weights)?;
        let mut frames = Vec::new();
        for p in &self.images {
            let f = frame_for_policy(&read_png(p)?);
            // Frames of one batch must share a size; non-square images keep their aspect, so crop here.
            frames.push(crop_normalize(&f.unsqueeze(0), CROP, &enc.normalization()));
        }
        let x = Tensor::cat(&frames, 0).to_device(vs.device());
        let feats = tch::no_grad(|| enc.forward_t(&x, false)).to_device(Device::Cpu).contiguous();
        match &self.out {
            Some(out) => {
                Tensor::write_safetensors(&[("features", &feats)], out)
                    .with_context(|| format!("cannot write {}", out.display()))?;
                eprintln!("wrote {} features of {} to {}", feats.size()[0], feats.size()[1], out.display());
            }
            None => {
                for (i, p) in self.images.iter().enumerate() {
                    let v = Vec::<f32>::try_from(feats.get(i as i64))?;
                    println!("{}", json!({ "image": p.display().to_string(), "model": id.to_string(), "feature": v }));
                }
            }
        }
        Ok(())
    }
}

/// Latency (batch 1), throughput (batch 32) and forward+backward speed of
/// vit-b16, vit-b16+coin and vit-b16+vitadapter at 224, in tch and in PyTorch
/// eager measured in the same run; writes results/bench/model.json.
#[derive(clap::Args, Debug)]
pub struct BenchModelArgs {
    /// Fewer repetitions (a smoke check of the benchmark itself).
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
    /// Output file [default: RESULTS/bench/model.json, like the other benchmarks].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Skip the PyTorch side (no ratios).
    #[arg(long)]
    pub no_torch: bool,
}

struct Plan {
    latency_runs: usize,
    throughput_runs: usize,
    train_runs: usize,
    throughput_batch: i64,
}

fn bench_tch(id: &ModelId, plan: &Plan, train_batch: i64, device: Device) -> Result<serde_json::Value> {
    tch::manual_seed(0);
    let vs = nn::VarStore::new(device);
    let enc: Box<dyn Encoder> = build_encoder(id, vs.root())?;
    let opts = (Kind::Float, device);
    let x1 = Tensor::randn([1, 3, 224, 224], opts);
    let latency = tch::no_grad(|| {
        timed(plan.latency_runs, 2, || {
            let _ = enc.forward_t(&x1, false);
            sync(device);
        })
    });
    let xb = Tensor::randn([plan.throughput_batch, 3, 224, 224], opts);
    let batch_time = tch::no_grad(|| {
        timed(plan.throughput_runs, 1, || {
            let _ = enc.forward_t(&xb, false);
            sync(device);
        })
    });
    let xt = Tensor::randn([train_batch, 3, 224, 224], opts);
    let train_time = timed(plan.train_runs, 1, || {
        for v in vs.trainable_variables() {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        enc.forward_t(&xt, true).square().mean(Kind::Float).backward();
        sync(device);
    });
    Ok(json!({
        "latency_ms": latency * 1000.0,
        "throughput_ips": plan.throughput_batch as f64 / batch_time,
        "train_ips": train_batch as f64 / train_time,
    }))
}

fn bench_torch(models: &[ModelId], plan: &Plan, args: &BenchModelArgs, device: Device) -> Result<serde_json::Value> {
    let script = coinbench_sim::paths::python_dir().join("tools").join("ref_bench.py");
    let ids: Vec<String> = models.iter().map(|m| m.to_string()).collect();
    let out = Command::new(coinbench_sim::paths::venv_python())
        .arg(&script)
        .args(["--models", &ids.join(",")])
        .args(["--threads", &args.threads.max(0).to_string()])
        .args(["--latency-runs", &plan.latency_runs.to_string()])
        .args(["--throughput-runs", &plan.throughput_runs.to_string()])
        .args(["--train-runs", &plan.train_runs.to_string()])
        .args(["--throughput-batch", &plan.throughput_batch.to_string()])
        .args(["--train-batch", &args.train_batch.to_string()])
        .args(["--device", if device.is_cuda() { "cuda" } else { "cpu" }])
        .output()
        .with_context(|| format!("cannot run {}", script.display()))?;
    if !out.status.success() {
        bail!("{} failed:\n{}", script.display(), String::from_utf8_lossy(&out.stderr));
    }
    Ok(serde_json::from_slice(&out.stdout).context("ref_bench.py printed no JSON")?)
}

impl BenchModelArgs {
    pub fn run(self) -> Result<()> {
        let plan = if self.quick {
            Plan { latency_runs: 3, throughput_runs: 1, train_runs: 1, throughput_batch: 32 }
        } else {
            Plan { latency_runs: 15, throughput_runs: 3, train_runs: 3, throughput_batch: 32 }
        };
        if self.threads > 0 {
            tch::set_num_threads(self.threads);
        }
        let device = Device::cuda_if_available();
        let models: Vec<ModelId> = self.models.split(',').map(ModelId::parse).collect::<Result<_>>()?;
        for m in &models {
            if m.flavour != coinbench_models::Flavour::Timm || !m.is_vit() {
                bail!("bench model compares timm-layout ViTs with PyTorch; {m} is not one");
            }
        }
        // PyTorch first, then tch, both in this process's lifetime on the same idle machine.
        let torch = if self.no_torch { serde_json::Value::Null } else { bench_torch(&models, &plan, &self, device)? };
        let mut results = serde_json::Map::new();
        for m in &models {
            let r = bench_tch(m, &plan, self.train_batch, device)?;
            let mut entry = json!({ "tch": r });
            if let Some(t) = torch.get(m.to_string()) {
                let f = |k: &str| (r[k].as_f64().unwrap(), t[k].as_f64().unwrap());
                let (lr, lt) = f("latency_ms");
                let (br, bt) = f("throughput_ips");
                let (tr, tt) = f("train_ips");
                // All ratios in time: tch time / PyTorch time (≤ 1.0 means tch is no slower).
                entry["torch"] = t.clone();
                entry["time_ratio"] =
                    json!({ "latency": lr / lt, "throughput": bt / br, "train": tt / tr });
            }
            println!("{m}: {}", serde_json::to_string(&entry)?);
            results.insert(m.to_string(), entry);
        }
        let plain = results.get("vit-b16").and_then(|v| v["tch"]["latency_ms"].as_f64());
        let coin = results.get("vit-b16+coin").and_then(|v| v["tch"]["latency_ms"].as_f64());
        let report = json!({
            "device": if device.is_cuda() { "cuda" } else { "cpu" },
            "threads": tch::get_num_threads(),
            "quick": self.quick,
            "image_size": 224,
            "throughput_batch": plan.throughput_batch,
            "train_batch": self.train_batch,
            "statistic": "median",
            "runs": { "latency": plan.latency_runs, "throughput": plan.throughput_runs, "train": plan.train_runs },
            "torch": torch.get("_torch").cloned().unwrap_or(serde_json::Value::Null),
            "models": results,
            "coin_latency_overhead": match (plain, coin) { (Some(p), Some(c)) => json!(c / p - 1.0), _ => serde_json::Value::Null },
        });
        let out = self.out.clone().unwrap_or_else(|| coinbench_sim::paths::results_dir().join("bench").join("model.json"));
        coinbench_report::schema::write_atomic(&out, serde_json::to_string_pretty(&report)?.as_bytes())?;
        println!("{}", serde_json::to_string_pretty(&report)?);
        eprintln!("wrote {}", out.display());
        Ok(())
    }
}
