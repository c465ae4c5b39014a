//! Parameters, MACs and batch-1 latency of the models given, laid out like the
//! paper's ViT-Adapter comparison table (its appendix: ViT-B/16 at 224×224,
//! MACs by ptflops, latency on one RTX 3090). Counts come from
//! `crate::counts`; latency is the median of warm runs on this machine.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Result;
use coinbench_models::{Addon, Backbone, ModelId};

use crate::counts::count;
use coinbench_report::paper::{compute_table, PaperCompute};
use coinbench_sim::bench::median;
use serde::Serialize;
use serde_json::json;
use tch::{Device, Kind, Tensor};

use crate::inputs::{write_json, AnalysedModel};

/// Median seconds of `runs` calls of `f` after `warmup` calls; `f` ends by waiting for
/// its work on `device` ([`sync`]). Work queued on `device` before is waited for first,
/// so that with no warm-up the first call does not pay for it.
pub fn timed(device: Device, runs: usize, warmup: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..warmup {
        f();
    }
    sync(device);
    median(
        (0..runs.max(1))
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

pub use coinbench_train::timing::sync;

/// What the paper's table calls the add-on.
pub fn component(id: &ModelId) -> &'static str {
    match id.addon {
        Addon::None => "X",
        Addon::Coin | Addon::CoinF2 => "Injector only",
        Addon::CoinPeft => "Injector + bottleneck MLPs",
        Addon::VitAdapter => "Injector & Extractor",
        Addon::AdaptFormer(_) => "Parallel bottleneck adapters",
        Addon::RoboAdapter(_) => "Serial bottleneck adapters",
    }
}

/// The paper's row for the same ViT-B/16 model, where it has one.
fn paper_row(id: &ModelId, table: &[PaperCompute]) -> Option<PaperCompute> {
    if id.backbone != Backbone::VitB16 {
        return None;
    }
    let wanted: fn(&str) -> bool = match id.addon {
        Addon::None => |l| !l.contains('+'),
        Addon::Coin => |l| l.contains("CoIn"),
        Addon::VitAdapter => |l| l.contains("ViT-Adapter"),
        _ => return None,
    };
    table.iter().find(|r| wanted(&r.label)).cloned()
}

#[derive(Debug, Clone, Serialize)]
pub struct ComputeRow {
    pub label: String,
    pub model: String,
    pub component: String,
    pub params: i64,
    pub trainable_params: i64,
    pub added_params: i64,
    pub macs: i64,
    /// Batch 1, 224×224, median of the warm runs.
    pub latency_ms: f64,
    #[serde(skip)]
    pub paper: Option<PaperCompute>,
}

/// How the latency was measured.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Timing {
    pub runs: usize,
    pub warmup: usize,
}

pub fn measure(model: &AnalysedModel, timing: Timing) -> ComputeRow {
    let counts = count(&model.id);
    let x = Tensor::zeros([1, 3, 224, 224], (Kind::Float, model.device));
    let seconds = coinbench_models::no_grad(|| {
        timed(model.device, timing.runs, timing.warmup, || {
            let _ = model.encoder.forward_t(&x, false);
            sync(model.device);
        })
    });
    ComputeRow {
        label: model.label.clone(),
        model: model.id.to_string(),
        component: component(&model.id).to_string(),
        params: counts.params,
        trainable_params: counts.trainable_params,
        added_params: counts.added_params,
        macs: counts.macs,
        latency_ms: seconds * 1e3,
        paper: paper_row(&model.id, &compute_table()),
    }
}

fn device_name(device: Device) -> String {
    match device {
        Device::Cuda(i) => format!("CUDA device {i}"),
        _ => format!("CPU ({} threads)", tch::get_num_threads()),
    }
}

/// The table in the paper's layout, with the paper's values beside ours.
pub fn markdown(rows: &[ComputeRow], timing: Timing, device: Device) -> String {
    let mut s = String::from(
        "| Model | Additional component | # trainable params | MACs | Inference speed | Paper: params / MACs / speed / mean |\n\
         |---|---|---|---|---|---|\n",
    );
    for r in rows {
        let paper = match &r.paper {
            Some(p) => format!("{} / {} / {:.2} ms / {:.1} ({})", p.params, p.macs, p.latency_ms, p.mean, p.label),
            None => "—".into(),
        };
        s += &format!(
            "| {} | {} | {:.1}M | {:.2}G | {:.2} ms | {} |\n",
            r.label,
            r.component,
            r.trainable_params as f64 / 1e6,
            r.macs as f64 / 1e9,
            r.latency_ms,
            paper
        );
    }
    s += &format!(
        "\nImage 224×224, batch 1. Latency: median of {} runs after {} warm-up runs on {}; the paper's on one RTX 3090 \
         (compare ratios, not milliseconds). MACs count what ptflops counts (see crate::counts).\n",
        timing.runs,
        timing.warmup,
        device_name(device)
    );
    s
}

/// Measures every model and writes `compute.md` and `compute.json` under `out`.
pub fn run(models: &[AnalysedModel], timing: Timing, out: &Path) -> Result<Vec<PathBuf>> {
    let rows: Vec<ComputeRow> = models
        .iter()
        .map(|m| {
            let row = measure(m, timing);
            eprintln!(
                "{}: {:.1}M params, {:.2}G MACs, {:.2} ms",
                row.label,
                row.params as f64 / 1e6,
                row.macs as f64 / 1e9,
                row.latency_ms
            );
            row
        })
        .collect();
    let device = models.first().map(|m| m.device).unwrap_or(Device::Cpu);
    let stem = out.join("compute");
    let report = json!({
        "schema": "coinbench.analysis.compute/1",
        "image_size": 224,
        "batch": 1,
        "device": device_name(device),
        "timing": timing,
        "statistic": "median",
        "rows": rows,
        "paper": compute_table().iter().map(|p| json!({"label": p.label, "params": p.params, "macs": p.macs,
                                                         "latency_ms": p.latency_ms, "mean": p.mean})).collect::<Vec<_>>(),
    });
    let table = markdown(&rows, timing, device);
    let md = stem.with_extension("md");
    std::fs::create_dir_all(out)?;
    coinbench_core::write_atomic(&md, table.as_bytes())?;
    print!("{table}");
    Ok(vec![write_json(&stem, &report)?, md])
}
