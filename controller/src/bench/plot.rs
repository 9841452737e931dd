//! Percentile plot of latency histograms: latency (log scale) against percentile on the usual
//! HdrHistogram axis `1/(1-percentile)` (log scale: 0 %, 90 %, 99 %, 99.9 %, … at equal
//! distances), one panel per scenario, one line per configuration.
//!
//! The plot carries no text: plotters is built without a font backend (no system fonts are
//! assumed). Gridlines are drawn at every decade of latency (0.1, 1, 10, 100 µs, …) and at the
//! percentiles 90, 99, 99.9, 99.99, 99.999 %; the colours are listed by [`COLOURS`] and in the
//! markdown summary.

use super::png;
use hdrhistogram::Histogram;
use plotters::prelude::*;
use std::path::Path;

/// Line colours, by configuration index, with the names used in the summary.
pub const COLOURS: [(RGBColor, &str); 4] = [
    (RGBColor(214, 39, 40), "red"),
    (RGBColor(31, 119, 180), "blue"),
    (RGBColor(44, 160, 44), "green"),
    (RGBColor(148, 103, 189), "purple"),
];

/// One panel: its lines (configuration index into [`COLOURS`], histogram in nanoseconds).
pub struct Panel<'a> {
    pub lines: Vec<(usize, &'a Histogram<u64>)>,
}

fn curve(h: &Histogram<u64>) -> Vec<(f64, f64)> {
    let mut pts = Vec::new();
    for v in h.iter_quantiles(5) {
        let q = v.quantile_iterated_to();
        if q >= 1.0 {
            break;
        }
        let x = (1.0 / (1.0 - q)).log10();
        let us = (h.highest_equivalent(v.value_iterated_to()) as f64 / 1000.0).max(1e-3);
        pts.push((x, us.log10()));
    }
    if !h.is_empty() {
        // The max at the percentile of the last sample.
        let x = (h.len() as f64).log10();
        pts.push((x, (h.max() as f64 / 1000.0).max(1e-3).log10()));
    }
    pts
}

/// Draw the panels (a grid of `cols` columns) into a PNG file.
pub fn write_percentile_plot(path: &Path, panels: &[Panel<'_>], cols: usize) -> Result<(), String> {
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    let (pw, ph) = (400u32, 300u32);
    let (w, h) = (pw * cols as u32, ph * rows as u32);
    let mut buf = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let areas = root.split_evenly((rows, cols));
        // Common axes: x up to the largest count, y over every histogram's range (decades).
        let all: Vec<&Histogram<u64>> = panels.iter().flat_map(|p| p.lines.iter().map(|(_, h)| *h)).filter(|h| !h.is_empty()).collect();
        let x_max = all.iter().map(|h| (h.len() as f64).log10()).fold(1.0f64, f64::max).ceil();
        let y_lo = all.iter().map(|h| (h.min().max(1) as f64 / 1000.0).log10()).fold(f64::INFINITY, f64::min);
        let y_hi = all.iter().map(|h| (h.max().max(1) as f64 / 1000.0).log10()).fold(f64::NEG_INFINITY, f64::max);
        let (y_lo, y_hi) = if y_lo.is_finite() { (y_lo.floor(), y_hi.ceil().max(y_lo.floor() + 1.0)) } else { (-1.0, 1.0) };
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let mut chart = ChartBuilder::on(area).margin(12).build_cartesian_2d(0.0..x_max, y_lo..y_hi).map_err(|e| e.to_string())?;
            let grid = RGBColor(200, 200, 200);
            for d in 0..=(x_max as i32) {
                let x = d as f64;
                chart.draw_series(LineSeries::new([(x, y_lo), (x, y_hi)], grid)).map_err(|e| e.to_string())?;
            }
            for d in (y_lo as i32)..=(y_hi as i32) {
                let y = d as f64;
                let style = if d == 0 { BLACK.stroke_width(1) } else { grid.stroke_width(1) };
                chart.draw_series(LineSeries::new([(0.0, y), (x_max, y)], style)).map_err(|e| e.to_string())?;
            }
            chart
                .draw_series(LineSeries::new([(0.0, y_lo), (x_max, y_lo), (x_max, y_hi), (0.0, y_hi), (0.0, y_lo)], BLACK))
                .map_err(|e| e.to_string())?;
            for (idx, hist) in &panel.lines {
                let colour = COLOURS[*idx % COLOURS.len()].0;
                chart.draw_series(LineSeries::new(curve(hist), colour.stroke_width(2))).map_err(|e| e.to_string())?;
            }
        }
        root.present().map_err(|e| e.to_string())?;
    }
    png::write_rgb(path, w, h, &buf).map_err(|e| e.to_string())
}
