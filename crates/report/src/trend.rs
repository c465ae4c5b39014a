//! The trend of one checkpoint over the nights of the history: its score per night
//! with the score's interval as a band, the baseline's score as a dashed line, and a
//! cross on each night it regressed. Drawn by the plots' rules (whole-number night
//! axis, light mesh, the legend right of the chart).

use plotters::coord::Shift;
use plotters::prelude::*;

use coinbench_core::Metric;

use crate::history::NightRecord;
use crate::plots::{
    colour, draw_legend, draw_lines, integer_label, integer_ticks, light_mesh, lines_layout, marker, plot_error,
    sub_area, ChartLayout, Figure, Glyph, LegendEntry, Line, Marker, TickedAxis,
};
use crate::regress::Outcome;

/// The score's colour (the palette's first): what a reader, and the tests, look for.
pub fn score_colour() -> RGBAColor {
    colour(0)
}
const BASELINE_COLOUR: RGBAColor = RGBAColor(60, 60, 60, 1.0);
const REGRESSED_COLOUR: RGBAColor = RGBAColor(214, 39, 40, 1.0);
const PLOT_TOP: i32 = 46;

/// One night of a checkpoint: (night number from 1, score, interval, outcome).
type NightPoint = (f64, f64, (f64, f64), Outcome);

pub struct TrendChart {
    pub title: String,
    pub metric: Metric,
    pub nights: Vec<NightPoint>,
    /// The baseline's score per night (it moves when `--update` records a new one).
    pub baseline: Vec<(f64, f64)>,
}

impl TrendChart {
    /// The trend of `checkpoint` over `history` (nights where it was not scored are gaps).
    pub fn of(history: &[NightRecord], checkpoint: &std::path::Path) -> Option<TrendChart> {
        let mut chart = TrendChart { title: String::new(), metric: Metric::Success, nights: vec![], baseline: vec![] };
        for (i, night) in history.iter().enumerate() {
            let Some(c) = night.checkpoint(checkpoint) else { continue };
            chart.title = format!("{} ({})", checkpoint.display(), c.task);
            chart.metric = c.metric;
            let x = (i + 1) as f64;
            if let (Some(score), Some(interval)) = (c.score, c.score_interval) {
                chart.nights.push((x, score, interval, c.outcome));
            }
            if let Some(b) = c.baseline_score {
                chart.baseline.push((x, b));
            }
        }
        (!chart.nights.is_empty()).then_some(chart)
    }

    fn labels(&self) -> [&'static str; 4] {
        ["score", "interval", "baseline", "regressed"]
    }

    pub fn layout(&self) -> ChartLayout {
        lines_layout((720, 420), &self.labels(), PLOT_TOP)
    }

    fn y_range(&self) -> std::ops::Range<f64> {
        let values = self.nights.iter().flat_map(|n| [n.2 .0, n.2 .1, n.1]).chain(self.baseline.iter().map(|b| b.1));
        let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let pad = ((hi - lo) * 0.08).max(1.0);
        (lo - pad)..(hi + pad)
    }

    fn legend(&self) -> Vec<LegendEntry> {
        let [score, interval, baseline, regressed] = self.labels();
        vec![
            LegendEntry::new(
                score,
                Glyph::Line { colour: score_colour(), width: 2, marker: Some(marker(0)), dashed: false },
            ),
            LegendEntry::new(interval, Glyph::Swatch(score_colour().mix(0.2))),
            LegendEntry::new(baseline, Glyph::Line { colour: BASELINE_COLOUR, width: 2, marker: None, dashed: true }),
            LegendEntry::new(
                regressed,
                Glyph::Line { colour: REGRESSED_COLOUR, width: 2, marker: Some(Marker::Cross), dashed: false },
            ),
        ]
    }
}

impl Figure for TrendChart {
    fn size(&self) -> (u32, u32) {
        self.layout().size
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        area.fill(&WHITE).map_err(plot_error)?;
        let layout = self.layout();
        let last = self.nights.iter().map(|n| n.0).chain(self.baseline.iter().map(|b| b.0)).fold(1.0, f64::max);
        let chart_area = sub_area(area, layout.chart);
        let mut chart = ChartBuilder::on(&chart_area)
            .caption(&self.title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(TickedAxis::new(0.5..last + 0.5, integer_ticks(1.0, last, 15)), self.y_range())
            .map_err(plot_error)?;
        let y_desc = match self.metric {
            Metric::Success => "success rate (%)",
            Metric::NormalizedReturn => "normalised return (x100)",
        };
        light_mesh(&mut chart.configure_mesh())
            .x_desc("night")
            .y_desc(y_desc)
            .x_label_formatter(&integer_label)
            .draw()
            .map_err(plot_error)?;
        // The band: each night's interval, joined night to night (a lone night gets a bar's width).
        let widen = if self.nights.len() == 1 { 0.15 } else { 0.0 };
        let upper = self.nights.iter().flat_map(|n| [(n.0 - widen, n.2 .1), (n.0 + widen, n.2 .1)]);
        let lower = self.nights.iter().rev().flat_map(|n| [(n.0 + widen, n.2 .0), (n.0 - widen, n.2 .0)]);
        let band: Vec<(f64, f64)> = upper.chain(lower).collect();
        chart.draw_series(std::iter::once(Polygon::new(band, score_colour().mix(0.2).filled()))).map_err(plot_error)?;
        let regressed: Vec<(f64, f64)> =
            self.nights.iter().filter(|n| n.3 == Outcome::Regressed).map(|n| (n.0, n.1)).collect();
        let scores = self.nights.iter().map(|n| (n.0, n.1)).collect();
        let line = Line {
            points: scores,
            colour: score_colour(),
            width: 2,
            marker: Some(marker(0)),
            marker_every: (1, 0),
            dodge: 0,
        };
        draw_lines(&mut chart, &[line])?;
        // The baseline dashed over the score, which shows in its gaps where they coincide.
        chart
            .draw_series(DashedLineSeries::new(self.baseline.iter().copied(), 9, 5, BASELINE_COLOUR.stroke_width(2)))
            .map_err(plot_error)?;
        chart
            .draw_series(regressed.into_iter().map(|p| Cross::new(p, 7, REGRESSED_COLOUR.stroke_width(3))))
            .map_err(plot_error)?;
        draw_legend(area, layout.legend, &self.legend())
    }
}
