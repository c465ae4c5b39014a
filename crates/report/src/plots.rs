//! Figures, each written as PNG and SVG: a learning curve per preset, task and row
//! (every seed's evaluation scores against epoch, and their mean with a ±std band;
//! below it each seed's training loss and the learning rates, from the runs' metrics logs),
//! and a bar chart per preset and domain comparing the rows (task scores and the
//! domain score, with error bars and the paper's value as a tick).
//!
//! Every figure follows the same rules, so that it reads at a glance: whole-number
//! axes (epochs, layers) are labelled with whole numbers only ([`integer_ticks`]); every
//! line has its own colour and marker shape, lines are drawn a few pixels apart
//! horizontally ([`dodge_px`]) and a line with another drawn over part of it is drawn
//! wider, so it shows around it ([`line_widths`]); the legend sits in a column right of
//! the charts, never over the data ([`curve_layout`], [`bars_layout`], [`lines_layout`]);
//! the grid is one light line per labelled tick, with no minor mesh ([`light_mesh`]).

use anyhow::{anyhow, Context};
use plotters::chart::{ChartContext, MeshStyle};
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::{CoordTranslate, Shift};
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

/// Tableau's ten colours: distinct from each other on white, none of them pale.
const TABLEAU: [(u8, u8, u8); 10] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
];

/// The i-th colour of the palette every figure uses: Tableau's ten, then the same
/// ten darker, then lighter, then plotters' 99. Seed `k` of a curve (k from 0) has
/// `colour(k + 1)`; bar series `j` has `colour(j)`.
pub fn colour(i: usize) -> RGBAColor {
    let (r, g, b) = TABLEAU[i % TABLEAU.len()];
    let shade = |c: u8, f: f64, towards: f64| (f64::from(c) + (towards - f64::from(c)) * f).round() as u8;
    match i / TABLEAU.len() {
        0 => RGBAColor(r, g, b, 1.0),
        1 => RGBAColor(shade(r, 0.4, 0.0), shade(g, 0.4, 0.0), shade(b, 0.4, 0.0), 1.0),
        2 => RGBAColor(shade(r, 0.45, 255.0), shade(g, 0.45, 255.0), shade(b, 0.45, 255.0), 1.0),
        _ => Palette99::pick(i).to_rgba(),
    }
}

/// The colour of the mean curve and of the policy's learning rate.
const MEAN_COLOUR: RGBAColor = RGBAColor(20, 20, 120, 1.0);
/// The encoder's learning rate.
const ENCODER_COLOUR: RGBAColor = RGBAColor(200, 80, 20, 1.0);
/// The grid: one light line per labelled tick.
const GRID: RGBAColor = RGBAColor(0, 0, 0, 0.12);
const AXIS: RGBAColor = RGBAColor(60, 60, 60, 1.0);

// ---------------------------------------------------------------------------
// Ticks

/// Whole-number ticks from `lo` to `hi` (both included where whole), at most
/// `max_labels` of them (taken as at least 3, so that there are at least 2 where the
/// range spans a whole step), one every 1, 2 or 5 × 10^k: the ticks of an axis whose
/// values are whole numbers (epochs, layers).
pub fn integer_ticks(lo: f64, hi: f64, max_labels: usize) -> Vec<f64> {
    let (lo, hi) = (lo.ceil(), hi.floor());
    if !(lo.is_finite() && hi.is_finite()) || hi < lo {
        return Vec::new();
    }
    let max_labels = max_labels.max(3) as f64;
    let span = hi - lo;
    let mut magnitude = 1.0;
    let step = loop {
        if let Some(step) =
            [1.0, 2.0, 5.0].iter().map(|m| m * magnitude).find(|s| (span / s).floor() + 1.0 <= max_labels)
        {
            break step;
        }
        magnitude *= 10.0;
    };
    let first = (lo / step).ceil() * step;
    (0..).map(|i| first + f64::from(i) * step).take_while(|t| *t <= hi).collect()
}

/// The label of a tick on a whole-number axis: the whole number, never `1.0`.
pub fn integer_label(x: &f64) -> String {
    format!("{}", x.round() as i64)
}

/// The ticks of an epoch axis from 0 to `x_max`, at most `max_labels`.
pub fn epoch_ticks(x_max: f64, max_labels: usize) -> Vec<f64> {
    integer_ticks(0.0, x_max, max_labels)
}

/// A linear f64 axis whose labels and grid lines are at given ticks alone (plotters
/// would pick its own, 2.5 among them, and draw a minor mesh between them).
pub struct TickedAxis {
    inner: RangedCoordf64,
    ticks: Vec<f64>,
}

impl TickedAxis {
    pub fn new(range: std::ops::Range<f64>, ticks: Vec<f64>) -> Self {
        TickedAxis { inner: range.into(), ticks }
    }
    /// An epoch axis from 0 to `x_max` (a little past, so the last markers fit), at most `max_labels` ticks.
    pub fn epochs(x_max: f64, max_labels: usize) -> Self {
        TickedAxis::new(0.0..x_max * 1.02, epoch_ticks(x_max, max_labels))
    }
}

impl Ranged for TickedAxis {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;
    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }
    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }
    fn range(&self) -> std::ops::Range<f64> {
        self.inner.range()
    }
}

/// The light mesh every chart draws: one light line per labelled tick, no minor mesh.
pub fn light_mesh<'m, 'a, 'b, X: Ranged, Y: Ranged, DB: DrawingBackend>(
    mesh: &'m mut MeshStyle<'a, 'b, X, Y, DB>,
) -> &'m mut MeshStyle<'a, 'b, X, Y, DB> {
    mesh.max_light_lines(0).bold_line_style(GRID).axis_style(AXIS)
}

// ---------------------------------------------------------------------------
// Layout

/// A rectangle of a figure, in pixels from its top-left corner.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rect {
    pub x: i32,
    pub y: i32,
    pub width: u32,
    pub height: u32,
}

impl Rect {
    pub fn new(x: i32, y: i32, width: u32, height: u32) -> Self {
        Rect { x, y, width, height }
    }
    pub fn right(&self) -> i32 {
        self.x + self.width as i32
    }
    pub fn bottom(&self) -> i32 {
        self.y + self.height as i32
    }
    /// Whether the two share a pixel.
    pub fn overlaps(&self, other: &Rect) -> bool {
        self.x < other.right() && other.x < self.right() && self.y < other.bottom() && other.y < self.bottom()
    }
    /// Whether `other` lies wholly inside.
    pub fn contains(&self, other: &Rect) -> bool {
        other.x >= self.x && other.y >= self.y && other.right() <= self.right() && other.bottom() <= self.bottom()
    }
    /// Whether the pixel (x, y) lies inside.
    pub fn contains_point(&self, x: i32, y: i32) -> bool {
        x >= self.x && x < self.right() && y >= self.y && y < self.bottom()
    }
}

/// Height of a legend's row, and the padding inside its box.
pub const LEGEND_ROW: u32 = 20;
const LEGEND_PAD: u32 = 8;
/// Width of a legend entry's glyph, and the gap after it.
const LEGEND_GLYPH: u32 = 26;
const LEGEND_FONT: u32 = 14;
/// Space between a chart and the legend column right of it.
const LEGEND_GAP: u32 = 10;

/// Width of a legend box for `labels`: the glyph, and the longest label at an upper
/// estimate of the font's average advance (14 px sans: about 6 px a character, 7 allowed).
pub fn legend_width<S: AsRef<str>>(labels: &[S]) -> u32 {
    let chars = labels.iter().map(|l| l.as_ref().chars().count()).max().unwrap_or(0) as u32;
    (2 * LEGEND_PAD + LEGEND_GLYPH + 6 + chars * 7).max(100)
}

/// The box of a legend of `entries` rows at (`x`, `y`), `width` wide.
fn legend_box(x: i32, y: i32, width: u32, entries: usize) -> Rect {
    Rect::new(x, y, width, 2 * LEGEND_PAD + entries as u32 * LEGEND_ROW)
}

/// Where a chart with one legend goes: the chart on the left, its legend in a column right of it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChartLayout {
    pub size: (u32, u32),
    /// The chart: its caption, axes, labels and plotting area, all inside.
    pub chart: Rect,
    pub legend: Rect,
}

/// A chart `chart_size` big with a legend of `labels` in a column right of it, its top
/// at `legend_top` (level with the plotting area's top).
pub fn lines_layout<S: AsRef<str>>(chart_size: (u32, u32), labels: &[S], legend_top: i32) -> ChartLayout {
    let width = legend_width(labels);
    let chart = Rect::new(0, 0, chart_size.0, chart_size.1);
    let legend = legend_box(chart.right() + LEGEND_GAP as i32, legend_top, width, labels.len());
    let size = (legend.right() as u32 + LEGEND_GAP, chart_size.1.max(legend.bottom() as u32 + LEGEND_GAP));
    ChartLayout { size, chart, legend }
}

/// Height of a curve's score panel; the loss and learning-rate panels below it take [`TRAINING_PANEL`].
pub const SCORE_PANEL: u32 = 500;
pub const TRAINING_PANEL: u32 = 300;
const CURVE_WIDTH: u32 = 800;
/// Where the plotting area of a chart with a 20-px caption and a 12-px margin starts.
const PLOT_TOP: i32 = 46;

/// Where a learning curve's panels and legends go.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CurveLayout {
    pub size: (u32, u32),
    pub scores: Rect,
    /// The score panel's legend, right of it.
    pub legend: Rect,
    /// The loss and learning-rate panels below the scores, where there are metrics logs.
    pub loss: Option<Rect>,
    pub rates: Option<Rect>,
    /// The learning-rate panel's legend, right of it.
    pub rates_legend: Option<Rect>,
}

/// The layout of a learning curve whose score legend has `score_labels` and whose
/// learning-rate legend has `rates_labels` (none: no metrics logs, no training panels).
pub fn curve_layout<S: AsRef<str>, T: AsRef<str>>(score_labels: &[S], rates_labels: &[T]) -> CurveLayout {
    let width = legend_width(score_labels).max(legend_width(rates_labels));
    let column = (CURVE_WIDTH + LEGEND_GAP) as i32;
    let scores = Rect::new(0, 0, CURVE_WIDTH, SCORE_PANEL);
    let legend = legend_box(column, PLOT_TOP, width, score_labels.len());
    let size_x = column as u32 + width + LEGEND_GAP;
    if rates_labels.is_empty() {
        return CurveLayout {
            size: (size_x, SCORE_PANEL),
            scores,
            legend,
            loss: None,
            rates: None,
            rates_legend: None,
        };
    }
    let half = CURVE_WIDTH / 2;
    let loss = Rect::new(0, SCORE_PANEL as i32, half, TRAINING_PANEL);
    let rates = Rect::new(half as i32, SCORE_PANEL as i32, CURVE_WIDTH - half, TRAINING_PANEL);
    let rates_legend = legend_box(column, rates.y + PLOT_TOP - 8, width, rates_labels.len());
    CurveLayout {
        size: (size_x, SCORE_PANEL + TRAINING_PANEL),
        scores,
        legend,
        loss: Some(loss),
        rates: Some(rates),
        rates_legend: Some(rates_legend),
    }
}

/// Width of one bar in a bar chart's sizing, and the chart's height.
const BAR_PX: u32 = 26;
const BARS_HEIGHT: u32 = 520;

/// The layout of a bar chart of `categories` groups of `series` bars, its legend of `labels`.
pub fn bars_layout<S: AsRef<str>>(categories: usize, series: usize, labels: &[S]) -> ChartLayout {
    let bars = (categories * series.max(1)) as u32;
    lines_layout(((160 + bars * BAR_PX).clamp(700, 2600), BARS_HEIGHT), labels, PLOT_TOP)
}

/// A sub-area of `area` at `rect`.
pub fn sub_area<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, rect: Rect) -> DrawingArea<DB, Shift> {
    area.clone().shrink((rect.x, rect.y), (rect.width, rect.height))
}

// ---------------------------------------------------------------------------
// Lines, markers and legends

/// The shape of a line's markers; each line of a chart has its own.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Marker {
    Circle,
    Triangle,
    Square,
    Diamond,
    TriangleDown,
    Cross,
}

const MARKERS: [Marker; 6] =
    [Marker::Circle, Marker::Triangle, Marker::Square, Marker::Diamond, Marker::TriangleDown, Marker::Cross];

/// The marker of the k-th line of a chart.
pub fn marker(k: usize) -> Marker {
    MARKERS[k % MARKERS.len()]
}

/// Half the size of a marker, in pixels.
const MARKER_SIZE: i32 = 4;
/// The horizontal distance between the lines of neighbouring seeds, in pixels.
pub const DODGE_PX: i32 = 5;

/// The horizontal offset, in pixels, of the k-th of `n` lines: centred on the data,
/// [`DODGE_PX`] between neighbours, so that two equal lines are drawn side by side.
pub fn dodge_px(k: usize, n: usize) -> i32 {
    (2 * k as i32 - (n.max(1) as i32 - 1)) * DODGE_PX / 2
}

/// The stroke width of each of `lines`, drawn in this order over each other: `base`,
/// and 2 pixels wider than the widest later line that shares one of its segments
/// (the same two points), so that a line under another still shows on both sides.
pub fn line_widths(lines: &[&[(f64, f64)]], base: u32) -> Vec<u32> {
    let segments = |l: &[(f64, f64)]| l.windows(2).map(|w| (w[0], w[1])).collect::<Vec<_>>();
    let mut widths = vec![base; lines.len()];
    for k in (0..lines.len()).rev() {
        let mine = segments(lines[k]);
        for j in k + 1..lines.len() {
            if segments(lines[j]).iter().any(|s| mine.contains(s)) {
                widths[k] = widths[k].max(widths[j] + 2);
            }
        }
    }
    widths
}

/// One line of a chart.
pub struct Line {
    pub points: Vec<(f64, f64)>,
    pub colour: RGBAColor,
    pub width: u32,
    pub marker: Option<Marker>,
    /// Draw a marker on every `step`-th point from `phase` (`(1, 0)`: on every point).
    pub marker_every: (usize, usize),
    /// Horizontal offset in pixels.
    pub dodge: i32,
}

/// Points of a line in pixels relative to its first point, shifted `dodge` pixels right.
fn relative_path<DB, X, Y>(
    chart: &ChartContext<'_, DB, Cartesian2d<X, Y>>,
    points: &[(f64, f64)],
    dodge: i32,
) -> Vec<(i32, i32)>
where
    DB: DrawingBackend,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    let origin = chart.backend_coord(&points[0]);
    points
        .iter()
        .map(|p| {
            let (x, y) = chart.backend_coord(p);
            (x - origin.0 + dodge, y - origin.1)
        })
        .collect()
}

/// Draws a marker at `(dx, dy)` pixels from `at`, with a white edge so that
/// overlapping markers stay apart.
fn draw_marker<DB: DrawingBackend, CT: CoordTranslate>(
    area: &DrawingArea<DB, CT>,
    at: CT::From,
    shape: Marker,
    (dx, dy): (i32, i32),
    colour: RGBAColor,
) -> anyhow::Result<()>
where
    CT::From: Clone,
{
    let s = MARKER_SIZE;
    let fill = colour.filled();
    let edge = WHITE.stroke_width(1);
    let polygon = |points: Vec<(i32, i32)>| {
        let points: Vec<(i32, i32)> = points.into_iter().map(|(x, y)| (x + dx, y + dy)).collect();
        let mut closed = points.clone();
        closed.push(points[0]);
        area.draw(&(EmptyElement::at(at.clone()) + Polygon::new(points, fill) + PathElement::new(closed, edge)))
    };
    match shape {
        Marker::Circle => {
            area.draw(&(EmptyElement::at(at.clone()) + Circle::new((dx, dy), s, fill) + Circle::new((dx, dy), s, edge)))
        }
        Marker::Square => polygon(vec![(-s, -s), (s, -s), (s, s), (-s, s)]),
        Marker::Triangle => polygon(vec![(0, -s - 1), (s + 1, s), (-s - 1, s)]),
        Marker::TriangleDown => polygon(vec![(0, s + 1), (s + 1, -s), (-s - 1, -s)]),
        Marker::Diamond => polygon(vec![(0, -s - 1), (s + 1, 0), (0, s + 1), (-s - 1, 0)]),
        Marker::Cross => {
            let style = colour.stroke_width(2);
            area.draw(
                &(EmptyElement::at(at.clone())
                    + PathElement::new(vec![(dx - s, dy - s), (dx + s, dy + s)], style)
                    + PathElement::new(vec![(dx - s, dy + s), (dx + s, dy - s)], style)),
            )
        }
    }
    .map_err(plot_error)
}

/// Draws `lines` in order, each shifted its dodge, then all their markers over them.
pub fn draw_lines<DB, X, Y>(chart: &mut ChartContext<'_, DB, Cartesian2d<X, Y>>, lines: &[Line]) -> anyhow::Result<()>
where
    DB: DrawingBackend,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    draw_paths(chart, lines)?;
    draw_markers(chart, lines)
}

/// Draws the lines of `lines` alone, each shifted its dodge.
fn draw_paths<DB, X, Y>(chart: &mut ChartContext<'_, DB, Cartesian2d<X, Y>>, lines: &[Line]) -> anyhow::Result<()>
where
    DB: DrawingBackend,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    for line in lines.iter().filter(|l| !l.points.is_empty()) {
        let path = relative_path(chart, &line.points, line.dodge);
        let element = EmptyElement::at(line.points[0]) + PathElement::new(path, line.colour.stroke_width(line.width));
        chart.draw_series(std::iter::once(element)).map_err(plot_error)?;
    }
    Ok(())
}

/// Draws the markers of `lines` alone, each shifted its line's dodge.
fn draw_markers<DB, X, Y>(chart: &mut ChartContext<'_, DB, Cartesian2d<X, Y>>, lines: &[Line]) -> anyhow::Result<()>
where
    DB: DrawingBackend,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    for line in lines {
        let Some(shape) = line.marker else { continue };
        let (step, phase) = (line.marker_every.0.max(1), line.marker_every.1);
        for (_, &p) in line.points.iter().enumerate().filter(|(i, _)| i % step == phase % step) {
            draw_marker(chart.plotting_area(), p, shape, (line.dodge, 0), line.colour)?;
        }
    }
    Ok(())
}

/// What a legend entry shows beside its label.
#[derive(Clone, Copy, Debug)]
pub enum Glyph {
    /// A filled box (bars, bands).
    Swatch(RGBAColor),
    /// A line, dashed or not, with a marker or not.
    Line { colour: RGBAColor, width: u32, marker: Option<Marker>, dashed: bool },
}

pub struct LegendEntry {
    pub label: String,
    pub glyph: Glyph,
}

impl LegendEntry {
    pub fn new(label: impl Into<String>, glyph: Glyph) -> Self {
        LegendEntry { label: label.into(), glyph }
    }
}

/// Draws a legend box at `rect` of `area` (the whole figure: the box is outside every chart).
pub fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    rect: Rect,
    entries: &[LegendEntry],
) -> anyhow::Result<()> {
    area.draw(&Rectangle::new([(rect.x, rect.y), (rect.right(), rect.bottom())], WHITE.filled()))
        .map_err(plot_error)?;
    area.draw(&Rectangle::new([(rect.x, rect.y), (rect.right(), rect.bottom())], BLACK.mix(0.35).stroke_width(1)))
        .map_err(plot_error)?;
    let label_style = TextStyle::from(("sans-serif", LEGEND_FONT).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
    let x = rect.x + LEGEND_PAD as i32;
    let glyph_end = x + LEGEND_GLYPH as i32 - 4;
    for (i, entry) in entries.iter().enumerate() {
        let y = rect.y + (LEGEND_PAD + i as u32 * LEGEND_ROW + LEGEND_ROW / 2) as i32;
        match entry.glyph {
            Glyph::Swatch(c) => {
                area.draw(&Rectangle::new([(x, y - 6), (glyph_end, y + 6)], c.filled())).map_err(plot_error)?;
            }
            Glyph::Line { colour, width, marker, dashed } => {
                let style = colour.stroke_width(width);
                if dashed {
                    let third = (glyph_end - x) / 3;
                    area.draw(&PathElement::new(vec![(x, y), (x + third, y)], style)).map_err(plot_error)?;
                    area.draw(&PathElement::new(vec![(glyph_end - third, y), (glyph_end, y)], style))
                        .map_err(plot_error)?;
                } else {
                    area.draw(&PathElement::new(vec![(x, y), (glyph_end, y)], style)).map_err(plot_error)?;
                }
                if let Some(shape) = marker {
                    draw_marker(area, ((x + glyph_end) / 2, y), shape, (0, 0), colour)?;
                }
            }
        }
        area.draw(&Text::new(entry.label.clone(), (x + LEGEND_GLYPH as i32 + 6, y), label_style.clone()))
            .map_err(plot_error)?;
    }
    Ok(())
}

/// Curves over a whole-number x (epochs, layers): each series with its own colour and
/// marker, dodged apart, the legend right of the chart. The analyses' layer charts draw this.
pub struct LineChart {
    pub title: String,
    pub x_desc: String,
    pub y_desc: String,
    /// (label, points) per curve.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
    /// Size of the chart alone; the legend column is added right of it.
    pub chart_size: (u32, u32),
}

impl LineChart {
    pub fn layout(&self) -> ChartLayout {
        let labels: Vec<&str> = self.series.iter().map(|s| s.0.as_str()).collect();
        lines_layout(self.chart_size, &labels, PLOT_TOP)
    }
}

impl Figure for LineChart {
    fn size(&self) -> (u32, u32) {
        self.layout().size
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        area.fill(&WHITE).map_err(plot_error)?;
        let layout = self.layout();
        let points = || self.series.iter().flat_map(|s| s.1.iter());
        let x_min = points().map(|p| p.0).fold(0.0, f64::min);
        let x_max = points().map(|p| p.0).fold(1.0, f64::max);
        let (lo, hi) = points().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.1), hi.max(p.1)));
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        let pad = ((hi - lo) * 0.08).max(1e-3);
        let ticks = integer_ticks(x_min, x_max, 25);
        let chart_area = sub_area(area, layout.chart);
        let mut chart = ChartBuilder::on(&chart_area)
            .caption(&self.title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(TickedAxis::new(x_min - 0.3..x_max + 0.3, ticks), (lo - pad)..(hi + pad))
            .map_err(plot_error)?;
        light_mesh(&mut chart.configure_mesh())
            .x_desc(&self.x_desc)
            .y_desc(&self.y_desc)
            .x_label_formatter(&integer_label)
            .draw()
            .map_err(plot_error)?;
        let curves: Vec<&[(f64, f64)]> = self.series.iter().map(|s| s.1.as_slice()).collect();
        let widths = line_widths(&curves, 2);
        let n = self.series.len();
        let lines: Vec<Line> = self
            .series
            .iter()
            .enumerate()
            .map(|(k, s)| Line {
                points: s.1.clone(),
                colour: colour(k),
                width: widths[k],
                marker: Some(marker(k)),
                marker_every: (1, 0),
                dodge: dodge_px(k, n),
            })
            .collect();
        draw_lines(&mut chart, &lines)?;
        let entries: Vec<LegendEntry> = lines
            .iter()
            .zip(&self.series)
            .map(|(l, s)| {
                LegendEntry::new(
                    s.0.clone(),
                    Glyph::Line { colour: l.colour, width: 2, marker: l.marker, dashed: false },
                )
            })
            .collect();
        draw_legend(area, layout.legend, &entries)
    }
}

// ---------------------------------------------------------------------------
// Learning curves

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

    /// The band of mean ± std, where two or more epochs have a std.
    fn band(&self) -> Vec<(f64, f64)> {
        let band: Vec<(f64, f64)> = self
            .mean
            .iter()
            .filter_map(|&(x, m, s)| Some((x, m + s?)))
            .chain(self.mean.iter().rev().filter_map(|&(x, m, s)| Some((x, m - s?))))
            .collect();
        if band.len() >= 4 {
            band
        } else {
            Vec::new()
        }
    }

    fn encoder_rates(&self) -> bool {
        self.training.first().is_some_and(|t| t.1.iter().any(|m| m.encoder_lr.is_some()))
    }

    fn score_entries(&self) -> Vec<LegendEntry> {
        let mut entries: Vec<LegendEntry> = self
            .seeds
            .iter()
            .enumerate()
            .map(|(k, (seed, _))| {
                let glyph = Glyph::Line { colour: colour(k + 1), width: 2, marker: Some(marker(k)), dashed: false };
                LegendEntry::new(format!("seed {seed}"), glyph)
            })
            .collect();
        entries
            .push(LegendEntry::new("mean", Glyph::Line { colour: MEAN_COLOUR, width: 3, marker: None, dashed: true }));
        if !self.band().is_empty() {
            entries.push(LegendEntry::new("mean ± std", Glyph::Swatch(MEAN_COLOUR.mix(0.18))));
        }
        entries
    }

    fn rates_entries(&self) -> Vec<LegendEntry> {
        if self.training.is_empty() {
            return Vec::new();
        }
        let mut entries = vec![LegendEntry::new(
            "policy",
            Glyph::Line { colour: MEAN_COLOUR, width: 2, marker: None, dashed: false },
        )];
        if self.encoder_rates() {
            entries.push(LegendEntry::new(
                "encoder",
                Glyph::Line { colour: ENCODER_COLOUR, width: 2, marker: None, dashed: false },
            ));
        }
        entries
    }

    fn layout(&self) -> CurveLayout {
        let labels = |e: Vec<LegendEntry>| e.into_iter().map(|e| e.label).collect::<Vec<_>>();
        curve_layout(&labels(self.score_entries()), &labels(self.rates_entries()))
    }
}

impl Figure for CurveFigure {
    fn size(&self) -> (u32, u32) {
        self.layout().size
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        area.fill(&WHITE).map_err(plot_error)?;
        let layout = self.layout();
        self.draw_scores(&sub_area(area, layout.scores))?;
        draw_legend(area, layout.legend, &self.score_entries())?;
        if let (Some(loss), Some(rates), Some(rates_legend)) = (layout.loss, layout.rates, layout.rates_legend) {
            self.draw_loss(&sub_area(area, loss))?;
            self.draw_rates(&sub_area(area, rates))?;
            draw_legend(area, rates_legend, &self.rates_entries())?;
        }
        Ok(())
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
            .build_cartesian_2d(TickedAxis::epochs(x_max, 11), 0f64..y_max * 1.03)
            .map_err(plot_error)?;
        light_mesh(&mut chart.configure_mesh())
            .x_desc("epoch")
            .y_desc(y_description(self.metric))
            .x_label_formatter(&integer_label)
            .y_labels(6)
            .y_label_formatter(&|y| format!("{y:.0}"))
            .draw()
            .map_err(plot_error)?;

        let band = self.band();
        if !band.is_empty() {
            chart
                .draw_series(std::iter::once(Polygon::new(band, MEAN_COLOUR.mix(0.18).filled())))
                .map_err(plot_error)?;
        }
        let curves: Vec<&[(f64, f64)]> = self.seeds.iter().map(|s| s.1.as_slice()).collect();
        let widths = line_widths(&curves, 2);
        let n = self.seeds.len();
        let lines: Vec<Line> = self
            .seeds
            .iter()
            .enumerate()
            .map(|(k, (_, points))| Line {
                points: points.clone(),
                colour: colour(k + 1),
                width: widths[k],
                marker: Some(marker(k)),
                marker_every: (1, 0),
                dodge: dodge_px(k, n),
            })
            .collect();
        // The seeds' lines, the mean dashed over them (a seed under it shows in its gaps),
        // then the seeds' markers over both.
        draw_paths(&mut chart, &lines)?;
        chart
            .draw_series(DashedLineSeries::new(self.mean.iter().map(|m| (m.0, m.1)), 9, 5, MEAN_COLOUR.stroke_width(3)))
            .map_err(plot_error)?;
        draw_markers(&mut chart, &lines)
    }

    /// Each seed's mean training loss per epoch, on a log scale.
    fn draw_loss<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        let losses = || self.training.iter().flat_map(|(_, e)| e.iter().map(|m| m.loss)).filter(|l| *l > 0.0);
        let low = losses().fold(f64::INFINITY, f64::min).min(1.0);
        let high = losses().fold(0.0, f64::max).max(low * 10.0);
        let x_max = self.training.iter().flat_map(|(_, e)| e.iter().map(|m| m.epoch)).fold(1.0, f64::max);
        let mut chart = ChartBuilder::on(area)
            .caption("training loss (MSE), per seed", ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(TickedAxis::epochs(x_max, 6), (low * 0.8..high * 1.25).log_scale())
            .map_err(plot_error)?;
        light_mesh(&mut chart.configure_mesh())
            .x_desc("epoch")
            .x_label_formatter(&integer_label)
            .y_labels(5)
            .y_label_formatter(&|y| format!("{y:.0e}"))
            .draw()
            .map_err(plot_error)?;
        let curves: Vec<Vec<(f64, f64)>> = self
            .training
            .iter()
            .map(|(_, epochs)| epochs.iter().filter(|m| m.loss > 0.0).map(|m| (m.epoch, m.loss)).collect())
            .collect();
        let widths = line_widths(&curves.iter().map(|c| c.as_slice()).collect::<Vec<_>>(), 2);
        let n = self.training.len();
        let lines: Vec<Line> = self
            .training
            .iter()
            .zip(curves)
            .enumerate()
            .map(|(i, ((seed, _), points))| {
                let k = self.seed_index(*seed, i);
                // At most 8 markers a line, each seed's at other epochs than its neighbours'.
                let step = points.len().div_ceil(8).max(1);
                Line {
                    points,
                    colour: colour(k + 1),
                    width: widths[i],
                    marker: Some(marker(k)),
                    marker_every: (step, i * step / n.max(1)),
                    dodge: 0,
                }
            })
            .collect();
        draw_lines(&mut chart, &lines)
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
            .build_cartesian_2d(TickedAxis::epochs(x_max, 6), 0f64..high * 1.1)
            .map_err(plot_error)?;
        light_mesh(&mut chart.configure_mesh())
            .x_desc("epoch")
            .x_label_formatter(&integer_label)
            .y_labels(6)
            .y_label_formatter(&|y| if *y == 0.0 { "0".to_string() } else { format!("{y:.0e}") })
            .draw()
            .map_err(plot_error)?;
        let policy: Vec<(f64, f64)> = epochs.iter().map(|m| (m.epoch, m.policy_lr)).collect();
        let encoder: Vec<(f64, f64)> = epochs.iter().filter_map(|m| Some((m.epoch, m.encoder_lr?))).collect();
        let widths = line_widths(&[&policy, &encoder], 2);
        let line = |points, colour, width| Line { points, colour, width, marker: None, marker_every: (1, 0), dodge: 0 };
        draw_lines(&mut chart, &[line(policy, MEAN_COLOUR, widths[0]), line(encoder, ENCODER_COLOUR, widths[1])])
    }

    /// The index of `seed` among the score lines: its colour is `colour(index + 1)`.
    fn seed_index(&self, seed: u64, fallback: usize) -> usize {
        self.seeds.iter().position(|(s, _)| *s == seed).unwrap_or(fallback)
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

/// The layout of the learning curve of `runs` (one row's seeds), with their metrics logs
/// read from under `runs_dir`: what [`plot_learning_curves`] draws for them.
pub fn learning_curve_layout(runs: &[&RunResult], runs_dir: &Path) -> CurveLayout {
    CurveFigure::new(String::new(), runs, runs_dir).layout()
}

// ---------------------------------------------------------------------------
// Bars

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

const ERROR_BAR: RGBColor = RGBColor(80, 80, 80);
/// The least height a bar is drawn with, in pixels, so that a score of 0 still shows its colour.
const MIN_BAR_PX: i32 = 3;
/// Bars at least this wide (pixels) carry their value above them.
const LABELLED_BAR_PX: i32 = 26;

impl BarsFigure {
    fn has_paper(&self) -> bool {
        self.series.iter().any(|s| s.values.iter().flatten().any(|v| v.paper.is_some()))
    }

    fn entries(&self) -> Vec<LegendEntry> {
        let mut entries: Vec<LegendEntry> = self
            .series
            .iter()
            .enumerate()
            .map(|(j, s)| LegendEntry::new(s.label.clone(), Glyph::Swatch(colour(j))))
            .collect();
        if self.has_paper() {
            entries.push(LegendEntry::new(
                "paper",
                Glyph::Line { colour: BLACK.to_rgba(), width: 3, marker: None, dashed: false },
            ));
        }
        entries.push(LegendEntry::new(
            "± std over seeds",
            Glyph::Line { colour: ERROR_BAR.to_rgba(), width: 1, marker: None, dashed: false },
        ));
        entries
    }

    fn layout(&self) -> ChartLayout {
        let labels: Vec<String> = self.entries().into_iter().map(|e| e.label).collect();
        bars_layout(self.categories.len(), self.series.len(), &labels)
    }

    /// The value axis's top: 100, or above the highest bar, error bar or paper tick.
    fn y_max(&self) -> f64 {
        self.series
            .iter()
            .flat_map(|s| s.values.iter().flatten())
            .map(|v| (v.mean + v.std.unwrap_or(0.0)).max(v.paper.unwrap_or(0.0)))
            .fold(100.0, f64::max)
    }

    /// A black tick across each bar at the paper's value, for bars `width` wide (in categories).
    fn paper_ticks(&self, width: f64) -> Vec<PathElement<(f64, f64)>> {
        self.series
            .iter()
            .enumerate()
            .flat_map(|(j, series)| {
                series.values.iter().enumerate().filter_map(move |(i, v)| {
                    let p = (*v)?.paper?;
                    let x0 = i as f64 + 0.1 + j as f64 * width;
                    Some(PathElement::new(vec![(x0, p), (x0 + width, p)], BLACK.stroke_width(3)))
                })
            })
            .collect()
    }
}

impl Figure for BarsFigure {
    fn size(&self) -> (u32, u32) {
        self.layout().size
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        area.fill(&WHITE).map_err(plot_error)?;
        let layout = self.layout();
        let chart_area = sub_area(area, layout.chart);
        let n = self.categories.len() as f64;
        let y_max = self.y_max();
        let mut chart = ChartBuilder::on(&chart_area)
            .caption(&self.title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(0f64..n, 0f64..y_max * 1.08)
            .map_err(plot_error)?;
        light_mesh(&mut chart.configure_mesh())
            .disable_x_mesh()
            .x_labels(0)
            .y_desc(y_description(self.metric))
            .y_labels(6)
            .y_label_formatter(&|y| format!("{y:.0}"))
            .draw()
            .map_err(plot_error)?;
        // Category names centred under their groups: plotters places numeric ticks
        // where it likes, so the names are drawn at the groups' own pixel positions
        // (the chart's sub-area starts at the figure's corner).
        let name_style = TextStyle::from(("sans-serif", 15).into_font()).pos(Pos::new(HPos::Center, VPos::Top));
        for (i, name) in self.categories.iter().enumerate() {
            let (x, y) = chart.backend_coord(&(i as f64 + 0.5, 0.0));
            area.draw(&Text::new(name.clone(), (x, y + 8), name_style.clone())).map_err(plot_error)?;
        }

        let width = 0.8 / self.series.len().max(1) as f64;
        let bar_px = chart.backend_coord(&(width, 0.0)).0 - chart.backend_coord(&(0.0, 0.0)).0;
        let value_style = TextStyle::from(("sans-serif", 11).into_font()).pos(Pos::new(HPos::Center, VPos::Bottom));
        for (j, series) in self.series.iter().enumerate() {
            let c = colour(j);
            let bars: Vec<_> = series
                .values
                .iter()
                .enumerate()
                .filter_map(|(i, v)| {
                    let v = (*v)?;
                    let x0 = i as f64 + 0.1 + j as f64 * width;
                    // Pixels from the bar's bottom-left corner, at least MIN_BAR_PX tall.
                    let (left, base) = chart.backend_coord(&(x0, 0.0));
                    let (right, top) = chart.backend_coord(&(x0 + width, v.mean));
                    let top = (top - base).min(-MIN_BAR_PX);
                    Some(EmptyElement::at((x0, 0.0)) + Rectangle::new([(0, 0), (right - left - 1, top)], c.filled()))
                })
                .collect();
            chart.draw_series(bars).map_err(plot_error)?;
            let error_bars = series.values.iter().enumerate().filter_map(|(i, v)| {
                let (m, s) = ((*v)?.mean, (*v)?.std?);
                let x = i as f64 + 0.1 + (j as f64 + 0.5) * width;
                Some(PathElement::new(vec![(x, (m - s).max(0.0)), (x, m + s)], ERROR_BAR.stroke_width(1)))
            });
            chart.draw_series(error_bars).map_err(plot_error)?;
            if bar_px >= LABELLED_BAR_PX {
                let values = series.values.iter().enumerate().filter_map(|(i, v)| {
                    let v = (*v)?;
                    let x = i as f64 + 0.1 + (j as f64 + 0.5) * width;
                    let top = (v.mean + v.std.unwrap_or(0.0)).max(v.paper.unwrap_or(0.0));
                    Some(EmptyElement::at((x, top)) + Text::new(format!("{:.1}", v.mean), (0, -3), value_style.clone()))
                });
                chart.draw_series(values).map_err(plot_error)?;
            }
        }
        chart.draw_series(self.paper_ticks(width)).map_err(plot_error)?;
        draw_legend(area, layout.legend, &self.entries())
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
