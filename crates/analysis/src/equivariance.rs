//! Translation equivariance per layer (Bruintjes et al. 2023, as the CoIn paper
//! runs it): shift the input diagonally by k whole patches (T), and correlate
//! each layer's token grid of the shifted input, f₁..ᵢ(T(X)), with the same shift
//! of the unshifted input's grid, T(f₁..ᵢ(X)). A perfectly equivariant layer
//! gives a Pearson correlation of 1.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Result};
use coinbench_core::stats::mean;
use coinbench_models::BlockTrace;
use coinbench_report::plots::save_figure;
use serde::Serialize;
use serde_json::json;
use tch::{Kind, Tensor};

use crate::figure::{LayersChart, Series};
use crate::inputs::{for_each_batch, header, stem, write_json, AnalysedModel, Frames};

/// How the shifted image is made, and which region is compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ShiftMode {
    /// What leaves one side re-enters on the other; whole grids are compared.
    Circular,
    /// The image moves down-right and the uncovered band is 0 (the mean colour
    /// after normalisation); only the region both grids cover is compared.
    Crop,
}

impl ShiftMode {
    pub fn describe(self) -> &'static str {
        match self {
            ShiftMode::Circular => "circular",
            ShiftMode::Crop => "mean-colour filled",
        }
    }
}

/// Images (B×C×H×W) shifted down and right by `pixels`.
pub fn shift_images(images: &Tensor, pixels: i64, mode: ShiftMode) -> Tensor {
    let (_, _, h, w) = images.size4().unwrap();
    match mode {
        ShiftMode::Circular => images.roll([pixels, pixels], [2, 3]),
        ShiftMode::Crop => {
            images.narrow(2, 0, h - pixels).narrow(3, 0, w - pixels).constant_pad_nd([pixels, 0, pixels, 0])
        }
    }
}

/// Per image, the Pearson correlation of f(T(X)) (`of_shifted`) and T(f(X))
/// (`out` shifted by `k` cells), both B×D×g×g, over the region both cover.
pub fn shifted_correlation(of_shifted: &Tensor, out: &Tensor, k: i64, mode: ShiftMode) -> Vec<f64> {
    let (_, _, gh, gw) = out.size4().unwrap();
    let (a, b) = match mode {
        ShiftMode::Circular => (of_shifted.shallow_clone(), out.roll([k, k], [2, 3])),
        ShiftMode::Crop => {
            (of_shifted.narrow(2, k, gh - k).narrow(3, k, gw - k), out.narrow(2, 0, gh - k).narrow(3, 0, gw - k))
        }
    };
    pearson(&a, &b)
}

/// Per image (dimension 0), the Pearson correlation of all other entries.
pub fn pearson(a: &Tensor, b: &Tensor) -> Vec<f64> {
    let centre = |t: &Tensor| {
        let t = t.flatten(1, -1).to_kind(Kind::Double);
        &t - t.mean_dim(1, true, Kind::Double)
    };
    let (a, b) = (centre(a), centre(b));
    let r = (&a * &b).sum_dim_intlist(1, false, Kind::Double)
        / (a.square().sum_dim_intlist(1, false, Kind::Double) * b.square().sum_dim_intlist(1, false, Kind::Double))
            .sqrt();
    Vec::<f64>::try_from(r.to_device(tch::Device::Cpu)).expect("a vector of correlations")
}

/// `[shift][layer][image]` correlations of `layers` (images → one B×D×g×g grid
/// per layer, a patch of the input being one grid cell) for shifts of `shifts`
/// whole patches.
pub fn correlations(
    layers: &dyn Fn(&Tensor) -> Result<Vec<Tensor>>,
    images: &Tensor,
    shifts: &[i64],
    mode: ShiftMode,
) -> Result<Vec<Vec<Vec<f64>>>> {
    let plain = layers(images)?;
    let (h, g) = (images.size()[2], plain[0].size()[2]);
    let patch = h / g;
    shifts
        .iter()
        .map(|&k| {
            ensure!(k >= 1 && k < g, "a shift of {k} patches does not fit a {g}×{g} grid: use 1 to {}", g - 1);
            let shifted = layers(&shift_images(images, k * patch, mode))?;
            Ok(shifted.iter().zip(&plain).map(|(s, p)| shifted_correlation(s, p, k, mode)).collect())
        })
        .collect()
}

/// One model's mean correlation per shift and layer.
#[derive(Debug, Clone, Serialize)]
pub struct ShiftCurve {
    /// In patches, along both axes.
    pub shift: i64,
    /// Layer 0 (embedded tokens) to the last block; mean over images.
    pub correlation: Vec<f64>,
}

/// Every layer's patch tokens as a B×D×gh×gw grid.
pub fn layer_grids(trace: &BlockTrace) -> Vec<Tensor> {
    trace.layers().map(|t| BlockTrace::patch_grid(t, trace.grid)).collect()
}

/// The token grids of every layer of a ViT, for [`correlations`].
pub fn vit_layers(model: &AnalysedModel) -> impl Fn(&Tensor) -> Result<Vec<Tensor>> + '_ {
    move |images| Ok(layer_grids(&model.trace(images)?))
}

pub fn model_curves(
    model: &AnalysedModel,
    frames: &[Frames],
    shifts: &[i64],
    mode: ShiftMode,
) -> Result<Vec<ShiftCurve>> {
    let layers = vit_layers(model);
    // [shift][layer] → every image's correlation.
    let mut all: Vec<Vec<Vec<f64>>> = Vec::new();
    for_each_batch("equivariance", model, frames, |images| {
        let batch = correlations(&layers, images, shifts, mode)?;
        if all.is_empty() {
            all = batch;
        } else {
            for (acc, new) in all.iter_mut().zip(batch) {
                for (a, n) in acc.iter_mut().zip(new) {
                    a.extend(n);
                }
            }
        }
        Ok(())
    })?;
    Ok(shifts
        .iter()
        .zip(all)
        .map(|(&shift, per_layer)| ShiftCurve {
            shift,
            correlation: per_layer.iter().map(|v| mean(v).unwrap_or(f64::NAN)).collect(),
        })
        .collect())
}

/// Runs the analysis and writes `equivariance_<task>.{json,png,svg}` under `out`.
pub fn run(
    models: &[AnalysedModel],
    frames: &[Frames],
    shifts: &[i64],
    mode: ShiftMode,
    out: &Path,
) -> Result<Vec<PathBuf>> {
    let mut report = header("equivariance", models, frames);
    report.insert("shift_mode".into(), json!(mode));
    report.insert("shifts_in_patches".into(), json!(shifts));
    let mut entries = Vec::new();
    let mut series = Vec::new();
    for m in models {
        let curves = model_curves(m, frames, shifts, mode)?;
        for c in &curves {
            series.push(Series {
                label: format!("{}, shift {}", m.label, c.shift),
                points: c.correlation.iter().enumerate().map(|(i, &r)| (i as f64, r)).collect(),
            });
        }
        entries.push(json!({"label": m.label, "shifts": curves}));
    }
    report.insert("results".into(), json!(entries));
    let stem = stem(out, "equivariance", frames);
    let mut written = vec![write_json(&stem, &report.into())?];
    let chart = LayersChart {
        title: format!(
            "Translation equivariance ({} diagonal shifts), {}",
            mode.describe(),
            crate::inputs::tasks_title(frames)
        ),
        y_desc: "Pearson r of f(T(X)) and T(f(X))".into(),
        series,
    };
    written.extend(save_figure(&chart, &stem)?);
    Ok(written)
}
