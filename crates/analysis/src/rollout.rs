//! Attention rollout (Abnar & Zuidema 2020): fuse each block's heads (max, or
//! min as the paper does for DMC), add the identity for the residual path,
//! normalise each row, and multiply through the blocks. The [CLS] row of the
//! product says how much each patch flows into the feature; upsampled to the
//! frame, its top 10% of pixels are kept and overlaid on the frame.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Result};
use coinbench_core::protocol::CROP;
use coinbench_report::plots::save_png;
use plotters::prelude::ViridisRGB;
use serde::Serialize;
use serde_json::json;
use tch::{Kind, Tensor};

use crate::figure::PictureGrid;
use crate::inputs::{for_each_batch, header, write_json, AnalysedModel, Frames};

/// How the heads of a block are fused into one attention matrix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Fusion {
    Max,
    Min,
    Mean,
}

impl Fusion {
    /// The paper's choice: the head with the maximum weight, the minimum for DMC.
    pub fn for_domain(domain: coinbench_core::Domain) -> Fusion {
        if domain == coinbench_core::Domain::Dmc {
            Fusion::Min
        } else {
            Fusion::Max
        }
    }
}

/// B×heads×T×T → B×T×T.
pub fn fuse_heads(attention: &Tensor, fusion: Fusion) -> Tensor {
    match fusion {
        Fusion::Max => attention.amax([1], false),
        Fusion::Min => attention.amin([1], false),
        Fusion::Mean => attention.mean_dim(1, false, attention.kind()),
    }
}

/// The rollout of per-block attentions (each B×heads×T×T, first block first):
/// Π_l norm(fuse(A_l) + I), later blocks on the left. B×T×T, rows sum to 1.
pub fn rollout(attentions: &[Tensor], fusion: Fusion) -> Tensor {
    let first = &attentions[0];
    let (b, _, t, _) = first.size4().unwrap();
    let eye = Tensor::eye(t, (Kind::Double, first.device())).expand([b, t, t], false);
    attentions.iter().fold(eye.copy(), |acc, a| {
        let a = fuse_heads(&a.to_kind(Kind::Double), fusion) + &eye;
        let a = &a / a.sum_dim_intlist(-1, true, Kind::Double);
        a.matmul(&acc)
    })
}

/// The [CLS] row of a rollout over the patches, as B×gh×gw maps scaled to a maximum of 1.
pub fn cls_map(rollout: &Tensor, grid: (i64, i64)) -> Tensor {
    let b = rollout.size()[0];
    let map = rollout.select(1, 0).narrow(1, 1, grid.0 * grid.1).reshape([b, grid.0, grid.1]);
    &map / map.amax([1, 2], true).clamp_min(1e-12)
}

/// Maps (B×h×w) upsampled bilinearly to `size`×`size` with all but the top
/// `keep` fraction of each map's pixels set to 0.
pub fn keep_top(maps: &Tensor, size: i64, keep: f64) -> Tensor {
    let up = maps.unsqueeze(1).upsample_bilinear2d([size, size], false, None, None).squeeze_dim(1);
    let b = up.size()[0];
    let n = size * size;
    let kept = ((keep * n as f64).ceil() as i64).clamp(1, n);
    // Exactly `kept` pixels, by index: a threshold would keep every pixel tied with
    // the last one, and bilinear upsampling makes ties.
    let flat = up.reshape([b, n]);
    let (_, index) = flat.topk(kept, 1, true, false);
    let mask = flat.zeros_like().scatter_value(1, &index, 1.0);
    (flat * mask).reshape([b, size, size])
}

/// A frame (H×W×3 uint8) with a kept map (H×W in [0, 1], 0 = dropped) over it:
/// kept pixels are blended with the viridis colour of their weight, dropped ones dimmed.
pub fn overlay(frame: &[u8], map: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(frame.len());
    for (px, &v) in frame.chunks_exact(3).zip(map) {
        if v > 0.0 {
            let c = ViridisRGB::get_color(v.clamp(0.0, 1.0));
            out.extend([c.0, c.1, c.2].iter().zip(px).map(|(&c, &p)| (0.45 * p as f32 + 0.55 * c as f32) as u8));
        } else {
            out.extend(px.iter().map(|&p| (p as f32 * 0.3) as u8));
        }
    }
    out
}

/// Per frame of `frames`, the model's [CLS] rollout map on the patch grid (N×gh×gw).
pub fn model_maps(model: &AnalysedModel, frames: &Frames, fusion: Fusion) -> Result<Tensor> {
    let mut maps = Vec::new();
    for_each_batch("rollout", model, std::slice::from_ref(frames), |images| {
        let trace = model.trace(images)?;
        maps.push(cls_map(&rollout(&trace.attentions, fusion), trace.grid).to_device(tch::Device::Cpu));
        Ok(())
    })?;
    Ok(Tensor::cat(&maps, 0))
}

/// Writes `rollout_<task>.png` (rows: frames; columns: the frame, then each
/// model's overlay) and `rollout_<task>.json` (the maps) for each task.
pub fn run(
    models: &[AnalysedModel],
    frames: &[Frames],
    fusion: Option<Fusion>,
    keep: f64,
    out: &Path,
) -> Result<Vec<PathBuf>> {
    ensure!(keep > 0.0 && keep <= 1.0, "--keep {keep} is not a fraction in (0, 1]");
    let mut written = Vec::new();
    for f in frames {
        let fusion = fusion.unwrap_or_else(|| Fusion::for_domain(f.domain));
        let (n, h, w, _) = f.pixels.size4().unwrap();
        ensure!(
            h == CROP as i64 && w == CROP as i64,
            "{}: frames are {h}×{w}; rollout draws on the {CROP}×{CROP} frames the encoder sees (demo stores hold those)",
            f.task
        );
        let frame_bytes = (h * w * 3) as usize;
        let pixels = Vec::<u8>::try_from(f.pixels.flatten(0, -1))?;
        let mut per_model = Vec::new();
        let mut kept_maps = Vec::new();
        for m in models {
            let maps = model_maps(m, f, fusion)?;
            let kept = keep_top(&maps.to_kind(Kind::Float), h, keep);
            kept_maps.push(Vec::<f32>::try_from(kept.flatten(0, -1))?);
            let grid = maps.size();
            per_model.push(json!({
                "label": m.label,
                "grid": [grid[1], grid[2]],
                "cls_maps": Vec::<f64>::try_from(maps.flatten(0, -1))?.chunks((grid[1] * grid[2]) as usize).collect::<Vec<_>>(),
            }));
        }
        let mut cells = Vec::new();
        for i in 0..n as usize {
            let frame = &pixels[i * frame_bytes..(i + 1) * frame_bytes];
            cells.push(frame.to_vec());
            for kept in &kept_maps {
                cells.push(overlay(frame, &kept[i * (h * w) as usize..(i + 1) * (h * w) as usize]));
            }
        }
        let mut columns = vec!["frame".to_string()];
        columns.extend(models.iter().map(|m| m.label.clone()));
        let picture = PictureGrid {
            title: format!("Attention rollout, {} ({fusion:?} over heads, top {:.0}% of pixels)", f.task, keep * 100.0),
            columns,
            cells,
            cell: h as u32,
        };
        let mut report = header("rollout", models, std::slice::from_ref(f));
        report.insert("fusion".into(), json!(fusion));
        report.insert("keep_fraction".into(), json!(keep));
        report.insert("results".into(), json!(per_model));
        let stem = out.join(format!("rollout_{}", f.task));
        written.push(write_json(&stem, &report.into())?);
        written.push(save_png(&picture, &stem)?);
    }
    Ok(written)
}
