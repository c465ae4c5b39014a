//! Relative log amplitude of Fourier-transformed feature maps (as in Park & Kim
//! 2022, "How do vision transformers work?", which ViT-Adapter and the CoIn
//! paper use): for each layer, the patch tokens as a map on the patch grid,
//! its 2-D FFT, the log amplitude averaged over channels and images, read along
//! the diagonal frequency axis from 0 to π, relative to the zero frequency.
//! A higher value at π means the layer keeps more high-frequency detail.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Result};
use coinbench_report::plots::save_figure;
use serde::Serialize;
use serde_json::json;
use tch::{Kind, Tensor};

use crate::equivariance::layer_grids;
use crate::figure::{LayersChart, Series};
use crate::inputs::{for_each_batch, header, stem, write_json, AnalysedModel, Frames};

/// Keeps log() finite where a component is exactly zero.
const EPS: f64 = 1e-6;

/// log |FFT2(maps)| of B×C×h×w maps, summed over images and channels: h×w, f64.
pub fn log_amplitude_sum(maps: &Tensor) -> Tensor {
    let spectrum = maps.to_kind(Kind::Double).fft_fft2(None::<&[i64]>, [-2, -1], "backward");
    (spectrum.abs() + EPS).log().sum_dim_intlist(&[0i64, 1][..], false, Kind::Double)
}

/// The frequencies of [`relative_diagonal`], in units of π: 2k/h for k = 0..=h/2.
pub fn frequencies(h: i64) -> Vec<f64> {
    (0..=h / 2).map(|k| 2.0 * k as f64 / h as f64).collect()
}

/// A mean log-amplitude spectrum (h×h) along its diagonal, frequency (2πk/h,
/// 2πk/h) for k = 0..=h/2 (π at k = h/2 for even h), minus its value at 0.
pub fn relative_diagonal(mean_log_amplitude: &Tensor) -> Vec<f64> {
    let (h, w) = mean_log_amplitude.size2().unwrap();
    assert_eq!(h, w, "the frequency axis needs a square patch grid, got {h}×{w}");
    let values: Vec<f64> = (0..=h / 2).map(|k| mean_log_amplitude.double_value(&[k, k])).collect();
    values.iter().map(|v| v - values[0]).collect()
}

/// One layer's curve.
#[derive(Debug, Clone, Serialize)]
pub struct LayerSpectrum {
    /// 0: the tokens entering block 1; i: the output of block i.
    pub layer: usize,
    /// Along [`frequencies`], relative to frequency 0.
    pub relative_log_amplitude: Vec<f64>,
    /// The last value: at π for an even grid.
    pub high_frequency: f64,
}

/// Every layer's curve for one model, averaged over the images of all `frames`.
pub fn model_spectra(model: &AnalysedModel, frames: &[Frames]) -> Result<(Vec<f64>, Vec<LayerSpectrum>)> {
    let mut sums: Vec<Tensor> = Vec::new();
    let mut count = 0i64;
    let mut grid = (0, 0);
    for_each_batch("fourier", model, frames, |images| {
        let trace = model.trace(images)?;
        grid = trace.grid;
        ensure!(
            grid.0 == grid.1,
            "{}: the patch grid is {}×{}, the frequency axis needs a square one",
            model.label,
            grid.0,
            grid.1
        );
        let layer_sums: Vec<Tensor> = layer_grids(&trace).iter().map(log_amplitude_sum).collect();
        count += images.size()[0] * trace.embedded.size()[2];
        sums = if sums.is_empty() { layer_sums } else { sums.iter().zip(&layer_sums).map(|(a, b)| a + b).collect() };
        Ok(())
    })?;
    let layers = sums
        .iter()
        .enumerate()
        .map(|(layer, sum)| {
            let curve = relative_diagonal(&(sum.to_device(tch::Device::Cpu) / count as f64));
            LayerSpectrum { layer, high_frequency: *curve.last().unwrap(), relative_log_amplitude: curve }
        })
        .collect();
    Ok((frequencies(grid.0), layers))
}

/// Runs the analysis on `models` and writes `fourier_<task>.{json,png,svg}` under `out`.
pub fn run(models: &[AnalysedModel], frames: &[Frames], out: &Path) -> Result<Vec<PathBuf>> {
    let mut report = header("fourier", models, frames);
    let mut entries = Vec::new();
    let mut series = Vec::new();
    let mut axis = Vec::new();
    for m in models {
        let (freqs, layers) = model_spectra(m, frames)?;
        series.push(Series {
            label: m.label.clone(),
            points: layers.iter().map(|l| (l.layer as f64, l.high_frequency)).collect(),
        });
        entries.push(json!({"label": m.label, "layers": layers}));
        axis = freqs;
    }
    report.insert("frequencies_over_pi".into(), json!(axis));
    report.insert("results".into(), json!(entries));
    let stem = stem(out, "fourier", frames);
    let mut written = vec![write_json(&stem, &report.into())?];
    let chart = LayersChart {
        title: format!("Relative log amplitude at frequency π, {}", crate::inputs::tasks_title(frames)),
        y_desc: "Δ log amplitude (π vs 0)".into(),
        series,
    };
    written.extend(save_figure(&chart, &stem)?);
    Ok(written)
}
