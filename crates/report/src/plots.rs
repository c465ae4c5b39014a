//! Figures, each written as PNG and SVG: a learning curve per preset, task and row
//! (every seed's evaluation scores against epoch, and their mean with a ±std band;
//! below it each seed's training loss and the learning rates, from the runs' metrics logs),
//! and a bar chart per preset and domain comparing the rows (task scores and the
//! domain score, with error bars and the paper's value as a tick).

use anyhow::{anyhow, Context};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use coinbench_core::stats::{mean, sample_std};
use coinbench_core::{write_atomic, write_atomic_with, Metric};

use crate::schema::RunResult;
use crate::tables::TableSet;

/// A figure that can be drawn on any plotters backend.
pub trait Figure {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()>;
}

pub fn plot_error<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing failed: {e:?}")
}

/// Writes `stem.png` and `stem.svg`, each complete or not at all.
pub fn save_figure(figure: &impl Figure, stem: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let png = save_png(figure, stem)?;
    let svg = stem.with_extension("svg");
    let mut text = String::new();
    {
        let area = SVGBackend::with_string(&mut text, figure.size()).into_drawing_area();
        figure.draw(&area).with_context(|| format!("drawing {}", svg.display()))?;
        area.present().map_err(plot_error)?;
    }
    write_atomic(&svg, text.as_bytes()).with_context(|| format!("writing {}", svg.display()))?;
    Ok(vec![png, svg])
}

/// Writes `stem.png` alone, complete or not at all (pictures, whose SVG would
/// hold one element per pixel).
pub fn save_png(figure: &impl Figure, stem: &Path) -> anyhow::Result<PathBuf> {
    stem.file_name().ok_or_else(|| anyhow!("{} has no file name", stem.display()))?;
    // The PNG encoder picks its format from the extension, so the temporary
    // name keeps `.png` at the end; it starts with a dot to stay out of listings.
    let png = stem.with_extension("png");
    write_atomic_with(&png, true, |tmp| {
        let area = BitMapBackend::new(tmp, figure.size()).into_drawing_area();
        figure.draw(&area)?;
        area.present().map_err(plot_error)
    })
    .with_context(|| format!("drawing {}", png.display()))?;
    Ok(png)
}

fn y_description(metric: Metric) -> &'static str {
    match metric {
        Metric::Success => "success rate (%)",
        Metric::NormalizedReturn => "normalised return (x100)",
    }
}

/// The i-th colour of the palette every figure uses.
pub fn colour(i: usize) -> RGBAColor {
    Palette99::pick(i).to_rgba()
}

/// One trained epoch of a run's metrics log (`seed<S>.metrics.jsonl`).
#[derive(Clone, Copy, Debug, PartialEq)]
struct EpochMetrics {
    epoch: f64,
    loss: f64,
    policy_lr: f64,
    /// None while the encoder is frozen.
    encoder_lr: Option<f64>,
}

/// The epochs of the metrics log at `path`, in epoch order; none where there is no log
/// (runs made before there were logs) or a line is not an epoch's.
fn read_metrics(path: &Path) -> Vec<EpochMetrics> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut epochs: Vec<EpochMetrics> = text
        .lines()
        .filter_map(|line| {
            let v: serde_json::Value = serde_json::from_str(line).ok()?;
            Some(EpochMetrics {
                epoch: v.get("epoch")?.as_f64()?,
                loss: v.get("mean_loss")?.as_f64()?,
                policy_lr: v.get("policy_lr").and_then(|x| x.as_f64()).unwrap_or(0.0),
                encoder_lr: v.get("encoder_lr").and_then(|x| x.as_f64()),
            })
        })
        .collect();
    epochs.sort_by(|a, b| a.epoch.total_cmp(&b.epoch));
    epochs
}

struct CurveFigure {
    title: String,
    metric: Metric,
    /// Per seed: (epoch, score) in epoch order.
    seeds: Vec<(u64, Vec<(f64, f64)>)>,
    /// Per epoch evaluated by any seed: (epoch, mean, sample std where two or more seeds have it).
    mean: Vec<(f64, f64, Option<f64>)>,
    /// Per seed with a metrics log: its trained epochs.
    training: Vec<(u64, Vec<EpochMetrics>)>,
}

impl CurveFigure {
    /// The curve of `runs` (one row's seeds), their metrics logs read from under `runs_dir`.
    fn new(title: String, runs: &[&RunResult], runs_dir: &Path) -> Self {
        let mut seeds: Vec<(u64, Vec<(f64, f64)>)> = runs
            .iter()
            .map(|r| {
                let mut points: Vec<(f64, f64)> = r.evaluations.iter().map(|e| (f64::from(e.epoch), e.score)).collect();
                points.sort_by(|a, b| a.0.total_cmp(&b.0));
                (r.seed, points)
            })
            .collect();
        seeds.sort_by_key(|s| s.0);
        let mut by_epoch: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
        for r in runs {
            for e in &r.evaluations {
                by_epoch.entry(e.epoch).or_default().push(e.score);
            }
        }
        let mean = by_epoch
            .into_iter()
            .filter_map(|(epoch, scores)| Some((f64::from(epoch), mean(&scores)?, sample_std(&scores))))
            .collect();
        let mut training: Vec<(u64, Vec<EpochMetrics>)> = runs
            .iter()
            .map(|r| (r.seed, read_metrics(&coinbench_core::paths::metrics_log_of(&r.path_in(runs_dir)))))
            .filter(|(_, epochs)| !epochs.is_empty())
            .collect();
        training.sort_by_key(|t| t.0);
        CurveFigure { title, metric: runs[0].metric, seeds, mean, training }
    }
}

/// Height of the score panel; the loss and learning-rate panels below it take [`TRAINING_PANEL`].
const SCORE_PANEL: u32 = 500;
const TRAINING_PANEL: u32 = 300;

impl Figure for CurveFigure {
    fn size(&self) -> (u32, u32) {
        (800, if self.training.is_empty() { SCORE_PANEL } else { SCORE_PANEL + TRAINING_PANEL })
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        area.fill(&WHITE).map_err(plot_error)?;
        if self.training.is_empty() {
            return self.draw_scores(area);
        }
        let (scores, training) = area.split_vertically(SCORE_PANEL);
        self.draw_scores(&scores)?;
        let (loss, rates) = training.split_horizontally(400);
        self.draw_loss(&loss)?;
        self.draw_rates(&rates)
    }
}

impl CurveFigure {
    fn draw_scores<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        let x_max = self.mean.iter().map(|m| m.0).fold(1.0, f64::max);
        let y_top = self.mean.iter().map(|m| m.1 + m.2.unwrap_or(0.0)).fold(100.0, f64::max);
        let y_max = self.seeds.iter().flat_map(|s| s.1.iter().map(|p| p.1)).fold(y_top, f64::max);
        let mut chart = ChartBuilder::on(area)
            .caption(&self.title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(0f64..x_max, 0f64..y_max * 1.02)
            .map_err(plot_error)?;
        chart.configure_mesh().x_desc("epoch").y_desc(y_description(self.metric)).draw().map_err(plot_error)?;

        let band: Vec<(f64, f64)> = self
            .mean
            .iter()
            .filter_map(|&(x, m, s)| Some((x, m + s?)))
            .chain(self.mean.iter().rev().filter_map(|&(x, m, s)| Some((x, m - s?))))
            .collect();
        let mean_colour = RGBAColor(20, 20, 120, 1.0);
        if band.len() >= 4 {
            chart
                .draw_series(std::iter::once(Polygon::new(band, mean_colour.mix(0.18).filled())))
                .map_err(plot_error)?
                .label("mean ± std")
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], mean_colour.mix(0.18).filled()));
        }
        for (i, (seed, points)) in self.seeds.iter().enumerate() {
            let c = colour(i + 1);
            chart
                .draw_series(LineSeries::new(points.iter().copied(), c.stroke_width(1)))
                .map_err(plot_error)?
                .label(format!("seed {seed}"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 3, c.filled()))).map_err(plot_error)?;
        }
        chart
            .draw_series(LineSeries::new(self.mean.iter().map(|m| (m.0, m.1)), mean_colour.stroke_width(3)))
            .map_err(plot_error)?
            .label("mean")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], mean_colour.stroke_width(3)));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(plot_error)?;
        Ok(())
    }

    /// Each seed's mean training loss per epoch, on a log scale.
    fn draw_loss<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        let losses = || self.training.iter().flat_map(|(_, e)| e.iter().map(|m| m.loss)).filter(|l| *l > 0.0);
        let low = losses().fold(f64::INFINITY, f64::min).min(1.0);
        let high = losses().fold(0.0, f64::max).max(low * 10.0);
        let x_max = self.training.iter().flat_map(|(_, e)| e.iter().map(|m| m.epoch)).fold(1.0, f64::max);
        let mut chart = ChartBuilder::on(area)
            .caption("training loss (MSE)", ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..x_max, (low * 0.8..high * 1.25).log_scale())
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .x_desc("epoch")
            .y_labels(5)
            .light_line_style(WHITE)
            .y_label_formatter(&|y| format!("{y:.0e}"))
            .draw()
            .map_err(plot_error)?;
        for (i, (seed, epochs)) in self.training.iter().enumerate() {
            let c = colour(self.seed_colour(*seed, i));
            let points = epochs.iter().filter(|m| m.loss > 0.0).map(|m| (m.epoch, m.loss));
            chart.draw_series(LineSeries::new(points, c.stroke_width(2))).map_err(plot_error)?;
        }
        Ok(())
    }

    /// The policy's and the encoder's (peak-group) learning rate per epoch, of the first
    /// seed with a log: the schedule is the preset's, the same for every seed.
    fn draw_rates<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        let epochs = &self.training[0].1;
        let rates = || epochs.iter().flat_map(|m| [Some(m.policy_lr), m.encoder_lr]).flatten();
        let high = rates().fold(0.0, f64::max).max(1e-12);
        let x_max = epochs.iter().map(|m| m.epoch).fold(1.0, f64::max);
        let mut chart = ChartBuilder::on(area)
            .caption("learning rate", ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..x_max, 0f64..high * 1.1)
            .map_err(plot_error)?;
        chart.configure_mesh().x_desc("epoch").y_label_formatter(&|y| format!("{y:.0e}")).draw().map_err(plot_error)?;
        let policy = RGBAColor(20, 20, 120, 1.0);
        chart
            .draw_series(LineSeries::new(epochs.iter().map(|m| (m.epoch, m.policy_lr)), policy.stroke_width(2)))
            .map_err(plot_error)?
            .label("policy")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], policy.stroke_width(2)));
        if epochs.iter().any(|m| m.encoder_lr.is_some()) {
            let encoder = RGBAColor(200, 80, 20, 1.0);
            let points = epochs.iter().filter_map(|m| Some((m.epoch, m.encoder_lr?)));
            chart
                .draw_series(LineSeries::new(points, encoder.stroke_width(2)))
                .map_err(plot_error)?
                .label("encoder")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], encoder.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(plot_error)?;
        Ok(())
    }

    /// The palette index of `seed`: the one its score line has.
    fn seed_colour(&self, seed: u64, fallback: usize) -> usize {
        self.seeds.iter().position(|(s, _)| *s == seed).unwrap_or(fallback) + 1
    }
}

/// One learning curve per preset, task and row, at
/// `out/<preset>/curves/<task>/<row-slug>.{png,svg}`, with the runs' metrics logs read
/// from beside their result files under `runs_dir`. Returns the files written.
pub fn plot_learning_curves(runs: &[RunResult], runs_dir: &Path, out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut groups: BTreeMap<(String, String, String), Vec<&RunResult>> = BTreeMap::new();
    for r in runs {
        groups.entry((r.preset.clone(), r.task.clone(), r.row_key().slug())).or_default().push(r);
    }
    let mut written = Vec::new();
    for ((preset, task, slug), group) in groups {
        let title = format!("{task}: {} (preset {preset})", group[0].row_label());
        let figure = CurveFigure::new(title, &group, runs_dir);
        let stem = out.join(&preset).join("curves").join(&task).join(&slug);
        written.extend(save_figure(&figure, &stem)?);
    }
    Ok(written)
}

/// One bar: our mean and std, and the paper's mean where it has one.
#[derive(Clone, Copy)]
struct BarValue {
    mean: f64,
    std: Option<f64>,
    paper: Option<f64>,
}

struct BarSeries {
    label: String,
    /// Per category; `None` where the row has no result.
    values: Vec<Option<BarValue>>,
}

struct BarsFigure {
    title: String,
    metric: Metric,
    categories: Vec<String>,
    series: Vec<BarSeries>,
}

const LEGEND_WIDTH: u32 = 300;
const ERROR_BAR: RGBColor = RGBColor(80, 80, 80);

impl Figure for BarsFigure {
    fn size(&self) -> (u32, u32) {
        let bars = (self.categories.len() * self.series.len().max(1)) as u32;
        ((160 + bars * 26).clamp(700, 2600) + LEGEND_WIDTH, 520)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        area.fill(&WHITE).map_err(plot_error)?;
        let n = self.categories.len() as f64;
        let y_max = self
            .series
            .iter()
            .flat_map(|s| s.values.iter().flatten())
            .map(|v| (v.mean + v.std.unwrap_or(0.0)).max(v.paper.unwrap_or(0.0)))
            .fold(100.0, f64::max);
        let mut chart = ChartBuilder::on(area)
            .caption(&self.title, ("sans-serif", 20))
            .margin(12)
            .margin_right(LEGEND_WIDTH as i32)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(0f64..n, 0f64..y_max * 1.05)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .y_desc(y_description(self.metric))
            .draw()
            .map_err(plot_error)?;
        // Category names centred under their groups: plotters places numeric ticks
        // where it likes, so the names are drawn at the groups' own pixel positions.
        let name_style = TextStyle::from(("sans-serif", 15).into_font()).pos(Pos::new(HPos::Center, VPos::Top));
        for (i, name) in self.categories.iter().enumerate() {
            let (x, y) = chart.backend_coord(&(i as f64 + 0.5, 0.0));
            area.draw(&Text::new(name.clone(), (x, y + 8), name_style.clone())).map_err(plot_error)?;
        }

        let width = 0.8 / self.series.len().max(1) as f64;
        for (j, series) in self.series.iter().enumerate() {
            let c = colour(j);
            let bars: Vec<(f64, f64, f64)> = series
                .values
                .iter()
                .enumerate()
                .filter_map(|(i, v)| {
                    let x0 = i as f64 + 0.1 + j as f64 * width;
                    v.map(|v| (x0, x0 + width, v.mean))
                })
                .collect();
            chart
                .draw_series(bars.iter().map(|&(x0, x1, m)| Rectangle::new([(x0, 0.0), (x1, m)], c.filled())))
                .map_err(plot_error)?;
            let error_bars = series.values.iter().enumerate().filter_map(|(i, v)| {
                let (m, s) = ((*v)?.mean, (*v)?.std?);
                let x = i as f64 + 0.1 + (j as f64 + 0.5) * width;
                Some(PathElement::new(vec![(x, (m - s).max(0.0)), (x, m + s)], ERROR_BAR.stroke_width(1)))
            });
            chart.draw_series(error_bars).map_err(plot_error)?;
        }
        let paper_ticks: Vec<PathElement<(f64, f64)>> = self
            .series
            .iter()
            .enumerate()
            .flat_map(|(j, series)| {
                series.values.iter().enumerate().filter_map(move |(i, v)| {
                    let p = (*v)?.paper?;
                    let x0 = i as f64 + 0.1 + j as f64 * width;
                    Some(PathElement::new(vec![(x0, p), (x0 + width, p)], BLACK.stroke_width(3)))
                })
            })
            .collect();
        let has_paper = !paper_ticks.is_empty();
        chart.draw_series(paper_ticks).map_err(plot_error)?;
        self.draw_legend(area, has_paper)
    }
}

impl BarsFigure {
    /// The legend sits in the margin right of the plot; plotters' own series labels
    /// are clipped there, so it is drawn on the whole area.
    fn draw_legend<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>, has_paper: bool) -> anyhow::Result<()> {
        let (area_width, _) = area.dim_in_pixel();
        let x = area_width as i32 - LEGEND_WIDTH as i32 + 16;
        let label_style = TextStyle::from(("sans-serif", 14).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
        let mut y = 60;
        for (j, series) in self.series.iter().enumerate() {
            area.draw(&Rectangle::new([(x, y - 6), (x + 16, y + 6)], colour(j).filled())).map_err(plot_error)?;
            area.draw(&Text::new(series.label.clone(), (x + 24, y), label_style.clone())).map_err(plot_error)?;
            y += 22;
        }
        if has_paper {
            area.draw(&PathElement::new(vec![(x, y), (x + 16, y)], BLACK.stroke_width(3))).map_err(plot_error)?;
            area.draw(&Text::new("paper", (x + 24, y), label_style.clone())).map_err(plot_error)?;
            y += 22;
        }
        area.draw(&PathElement::new(vec![(x, y), (x + 16, y)], ERROR_BAR.stroke_width(1))).map_err(plot_error)?;
        area.draw(&Text::new("± std over seeds", (x + 24, y), label_style)).map_err(plot_error)?;
        Ok(())
    }
}

/// One bar chart per domain of `set`, at `out/<preset>/bars/<domain>.{png,svg}`:
/// every row's task scores and domain score. Returns the files written.
pub fn plot_domain_bars(set: &TableSet, out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    for (d, domain) in set.domains.iter().enumerate() {
        let rows: Vec<_> = set.rows.iter().filter(|r| r.domains[d].is_some()).collect();
        if rows.is_empty() {
            continue;
        }
        let mut categories: Vec<String> = domain.tasks.iter().map(|&t| set.tasks[t].title.clone()).collect();
        categories.push(format!("{} score", domain.title));
        let series = rows
            .iter()
            .map(|row| {
                let paper = row.paper.as_ref();
                let mut values: Vec<_> = domain
                    .tasks
                    .iter()
                    .map(|&t| {
                        let cell = row.tasks[t].as_ref()?;
                        let p = paper.and_then(|p| p.tasks.get(&set.tasks[t].id)).map(|v| v.mean);
                        Some(BarValue { mean: cell.value.mean, std: cell.value.std, paper: p })
                    })
                    .collect();
                values.push(row.domains[d].as_ref().map(|cell| {
                    let p = paper.and_then(|p| p.domains.get(domain.id.name())).map(|v| v.mean);
                    BarValue { mean: cell.value.mean, std: cell.value.std, paper: p }
                }));
                BarSeries { label: row.label.clone(), values }
            })
            .collect();
        let metric = set.tasks[domain.tasks[0]].metric;
        let figure =
            BarsFigure { title: format!("{} (preset {})", domain.title, set.preset), metric, categories, series };
        written.extend(save_figure(&figure, &out.join(&set.preset).join("bars").join(domain.id.name()))?);
    }
    Ok(written)
}
