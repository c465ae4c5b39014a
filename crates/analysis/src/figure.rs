//! The two kinds of figure the analyses draw, on report's `Figure` trait: a
//! line chart over layers (Fourier, equivariance) and a picture grid (rollout).

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use coinbench_report::plots::{colour, plot_error, Figure};

/// One curve: a label and its (x, y) points.
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// Curves over the layers of a ViT, x = layer (0 the embedded tokens, i block i).
pub struct LayersChart {
    pub title: String,
    pub y_desc: String,
    pub series: Vec<Series>,
}

impl Figure for LayersChart {
    fn size(&self) -> (u32, u32) {
        (860, 520)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        area.fill(&WHITE).map_err(plot_error)?;
        let points = || self.series.iter().flat_map(|s| s.points.iter());
        let x_max = points().map(|p| p.0).fold(1.0, f64::max);
        let (lo, hi) = points().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.1), hi.max(p.1)));
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        let pad = ((hi - lo) * 0.08).max(1e-3);
        let mut chart = ChartBuilder::on(area)
            .caption(&self.title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(-0.3f64..x_max + 0.3, (lo - pad)..(hi + pad))
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .x_desc("layer (0: embedded tokens, i: output of block i)")
            .y_desc(&self.y_desc)
            .x_labels((x_max as usize + 1).min(25))
            .x_label_formatter(&|x| format!("{x:.0}"))
            .draw()
            .map_err(plot_error)?;
        for (i, s) in self.series.iter().enumerate() {
            let c = colour(i);
            chart
                .draw_series(LineSeries::new(s.points.iter().copied(), c.stroke_width(2)))
                .map_err(plot_error)?
                .label(s.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            chart.draw_series(s.points.iter().map(|&p| Circle::new(p, 3, c.filled()))).map_err(plot_error)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(plot_error)?;
        Ok(())
    }
}

/// A grid of equally sized RGB pictures with a title over each column.
pub struct PictureGrid {
    pub title: String,
    pub columns: Vec<String>,
    /// Row-major cells, each `cell × cell × 3` bytes.
    pub cells: Vec<Vec<u8>>,
    pub cell: u32,
}

const GAP: u32 = 6;
const HEADER: u32 = 52;

impl Figure for PictureGrid {
    fn size(&self) -> (u32, u32) {
        let cols = self.columns.len().max(1) as u32;
        let rows = self.cells.len().div_ceil(self.columns.len().max(1)) as u32;
        (cols * (self.cell + GAP) + GAP, HEADER + rows * (self.cell + GAP) + GAP)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        area.fill(&WHITE).map_err(plot_error)?;
        let centred =
            |size| TextStyle::from(("sans-serif", size).into_font()).pos(Pos::new(HPos::Center, VPos::Center));
        let (width, _) = self.size();
        area.draw(&Text::new(self.title.clone(), (width as i32 / 2, 14), centred(16))).map_err(plot_error)?;
        let step = (self.cell + GAP) as i32;
        for (j, name) in self.columns.iter().enumerate() {
            let x = GAP as i32 + j as i32 * step + self.cell as i32 / 2;
            area.draw(&Text::new(name.clone(), (x, HEADER as i32 - 14), centred(13))).map_err(plot_error)?;
        }
        let cols = self.columns.len().max(1);
        for (k, cell) in self.cells.iter().enumerate() {
            let (r, c) = ((k / cols) as i32, (k % cols) as i32);
            let pos = (GAP as i32 + c * step, HEADER as i32 + r * step);
            let picture = BitMapElement::with_owned_buffer(pos, (self.cell, self.cell), cell.clone())
                .ok_or_else(|| anyhow::anyhow!("picture {k} is not {0}×{0}×3", self.cell))?;
            area.draw(&picture).map_err(plot_error)?;
        }
        Ok(())
    }
}
