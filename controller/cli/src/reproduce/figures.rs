//! PNG figures of `madrpc reproduce`, drawn with plotters' bitmap backend. Text goes through
//! ab_glyph with the DejaVu Sans font shipped in `docs/fonts/` (embedded in the binary), so no
//! fontconfig or system font is needed.

use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

/// Register the embedded font under the family plotters uses by default.
pub fn register_font() {
    REGISTER.call_once(|| {
        for family in ["sans-serif", "serif", "monospace"] {
            let _ = plotters::style::register_font(family, FontStyle::Normal, FONT);
            let _ = plotters::style::register_font(family, FontStyle::Bold, FONT);
        }
    });
}

/// One colour per controller (and a palette for parameter sweeps).
pub fn controller_colour(name: &str) -> RGBColor {
    match name {
        "madrpc" => RGBColor(31, 119, 180),
        "ofmpc" => RGBColor(214, 39, 40),
        "ladrc" => RGBColor(44, 160, 44),
        "pid" => RGBColor(255, 127, 14),
        _ => RGBColor(80, 80, 80),
    }
}

pub const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
];

pub const REFERENCE: RGBColor = RGBColor(0, 0, 0);
pub const LIMIT: RGBColor = RGBColor(110, 110, 110);

/// A polyline with a legend label.
pub struct Line {
    pub label: String,
    pub colour: RGBColor,
    pub width: u32,
    pub points: Vec<(f64, f64)>,
}

impl Line {
    pub fn new(label: impl Into<String>, colour: RGBColor, points: Vec<(f64, f64)>) -> Self {
        Line { label: label.into(), colour, width: 2, points }
    }
    pub fn thin(mut self) -> Self {
        self.width = 1;
        self
    }
    /// A horizontal line over `[t0, t1]`.
    pub fn horizontal(label: impl Into<String>, colour: RGBColor, v: f64, t0: f64, t1: f64) -> Self {
        Line::new(label, colour, vec![(t0, v), (t1, v)])
    }
}

/// One panel: axis labels and its lines.
pub struct Panel {
    pub x_label: String,
    pub y_label: String,
    pub lines: Vec<Line>,
}

type DynError = Box<dyn std::error::Error>;

fn range(lines: &[Line], pick: impl Fn(&(f64, f64)) -> f64) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in lines.iter().flat_map(|l| l.points.iter()) {
        let v = pick(p);
        if v.is_finite() {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { 0.5 * lo.abs().max(1.0) };
    (lo - pad, hi + pad)
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    panel: &Panel,
    caption: Option<&str>,
) -> Result<(), DynError>
where
    DB::ErrorType: 'static,
{
    let (x0, x1) = range(&panel.lines, |p| p.0);
    let (y0, y1) = range(&panel.lines, |p| p.1);
    let mut builder = ChartBuilder::on(area);
    builder.margin(12).x_label_area_size(40).y_label_area_size(70);
    if let Some(c) = caption {
        builder.caption(c, ("sans-serif", 22));
    }
    let mut chart = builder.build_cartesian_2d(x0..x1, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .label_style(("sans-serif", 14))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()?;
    for line in &panel.lines {
        let style = ShapeStyle::from(&line.colour).stroke_width(line.width);
        let series = chart.draw_series(LineSeries::new(line.points.iter().copied().filter(|p| p.1.is_finite()), style))?;
        if !line.label.is_empty() {
            let c = line.colour;
            series.label(line.label.as_str()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(200, 200, 200))
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;
    Ok(())
}

/// A figure of stacked panels (the first with the title), `width x (height per panel)`.
pub fn panels(path: &Path, title: &str, panels: &[Panel], width: u32, height: u32) -> Result<(), DynError> {
    register_font();
    let root = BitMapBackend::new(path, (width, height * panels.len() as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((panels.len(), 1));
    for (i, (area, panel)) in areas.iter().zip(panels).enumerate() {
        draw_panel(area, panel, if i == 0 { Some(title) } else { None })?;
    }
    root.present()?;
    Ok(())
}
