//! Percentile plot of latency histograms: latency (log scale) against percentile on the usual
//! HdrHistogram axis `1/(1-percentile)` (log scale: 0 %, 90 %, 99 %, 99.9 %, … at equal
//! distances), one panel per scenario, one line per configuration.
//!
//! Text (title, axis labels at the percentiles 90, 99, 99.9 % … and at every decade of latency,
//! legend) goes through ab_glyph with the font shipped in `assets/fonts/`, as in the figures of
//! `madrpc reproduce`; the colours are also listed by [`COLOURS`] and in the markdown summary.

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
    /// Title of the panel.
    pub title: String,
    pub lines: Vec<(usize, &'a Histogram<u64>)>,
    /// Legend entry of each line (same order as `lines`; empty: no legend).
    pub names: Vec<String>,
}

/// `x = log10(1/(1-p))` as a percentile label.
fn percentile_label(x: &f64) -> String {
    let p = 100.0 * (1.0 - 10f64.powf(-x));
    match x.round() as i32 {
        0 => "0%".to_owned(),
        d => format!("{p:.*}%", (d - 2).max(0) as usize),
    }
}

/// `y = log10(µs)` as a latency label.
fn latency_label(y: &f64) -> String {
    let v = 10f64.powf(*y);
    if v >= 1.0 {
        format!("{v:.0}")
    } else {
        format!("{v}")
    }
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
    let cols = cols.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    crate::reproduce::figures::register_font();
    let (pw, ph) = (440u32, 340u32);
    let (w, h) = (pw * cols as u32, ph * rows as u32);
    {
        let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let areas = root.split_evenly((rows, cols));
        // Common axes: x up to the largest count, y over every histogram's range (decades).
        let all: Vec<&Histogram<u64>> = panels.iter().flat_map(|p| p.lines.iter().map(|(_, h)| *h)).filter(|h| !h.is_empty()).collect();
        let x_max = all.iter().map(|h| (h.len() as f64).log10()).fold(1.0f64, f64::max).ceil();
        let y_lo = all.iter().map(|h| (h.min().max(1) as f64 / 1000.0).log10()).fold(f64::INFINITY, f64::min);
        let y_hi = all.iter().map(|h| (h.max().max(1) as f64 / 1000.0).log10()).fold(f64::NEG_INFINITY, f64::max);
        let (y_lo, y_hi) = if y_lo.is_finite() { (y_lo.floor(), y_hi.ceil().max(y_lo.floor() + 1.0)) } else { (-1.0, 1.0) };
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let mut chart = ChartBuilder::on(area)
                .margin(10)
                .caption(&panel.title, ("sans-serif", 15))
                .x_label_area_size(34)
                .y_label_area_size(44)
                .build_cartesian_2d(0.0..x_max, y_lo..y_hi)
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .disable_mesh()
                .x_labels(x_max as usize + 1)
                .y_labels((y_hi - y_lo) as usize + 1)
                .x_label_formatter(&percentile_label)
                .y_label_formatter(&latency_label)
                .x_desc("percentile")
                .y_desc("latency, µs")
                .label_style(("sans-serif", 11))
                .axis_desc_style(("sans-serif", 12))
                .draw()
                .map_err(|e| e.to_string())?;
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
            for (i, (idx, hist)) in panel.lines.iter().enumerate() {
                let colour = COLOURS[*idx % COLOURS.len()].0;
                let series = chart.draw_series(LineSeries::new(curve(hist), colour.stroke_width(2))).map_err(|e| e.to_string())?;
                if let Some(name) = panel.names.get(i) {
                    series.label(name.as_str()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2)));
                }
            }
            if !panel.names.is_empty() {
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::LowerRight)
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .label_font(("sans-serif", 11))
                    .draw()
                    .map_err(|e| e.to_string())?;
            }
        }
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(())
}
