//! Figures of `madrpc reproduce`, `madrpc sim --plot` and `madrpc run --plot`, drawn with
//! plotters, each written twice: PNG (bitmap backend; text through ab_glyph with the DejaVu
//! Sans font shipped in `controller/cli/assets/fonts/`, embedded in the binary, so no
//! fontconfig or system font is needed) and SVG (text as SVG text elements).
//!
//! Print conventions: axis labels carry units (from the loop file's `time_unit`, `y_unit`,
//! `u_unit`); every curve has a line style as well as a colour (solid, dashed, dotted,
//! dash-dot), and the solid curve is drawn first so that a dashed one lying on it stays
//! visible; setpoint and disturbance events are marked by labelled vertical lines; the legend
//! sits beside the plot, outside the data.

use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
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

/// One line style per controller: MADRPC solid (drawn first), the others broken so that they
/// stay visible where they coincide with it.
pub fn controller_dash(name: &str) -> Dash {
    match name {
        "madrpc" => Dash::Solid,
        "ofmpc" => Dash::Dashed,
        "ladrc" => Dash::DashDot,
        "pid" => Dash::Dotted,
        _ => Dash::Solid,
    }
}

/// Drawing order of the controllers: solid first.
pub fn controller_order(name: &str) -> u8 {
    match name {
        "madrpc" => 0,
        "ladrc" => 1,
        "pid" => 2,
        "ofmpc" => 3,
        _ => 4,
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
/// Line styles cycled with [`PALETTE`].
pub const DASHES: [Dash; 4] = [Dash::Solid, Dash::Dashed, Dash::DashDot, Dash::Dotted];

pub const REFERENCE: RGBColor = RGBColor(0, 0, 0);
pub const LIMIT: RGBColor = RGBColor(110, 110, 110);
const EVENT: RGBColor = RGBColor(150, 150, 150);

/// Line style.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dash {
    Solid,
    Dashed,
    Dotted,
    DashDot,
}

impl Dash {
    /// On/off pattern in pixels (empty: solid).
    fn pattern(self) -> &'static [f64] {
        match self {
            Dash::Solid => &[],
            Dash::Dashed => &[9.0, 5.0],
            Dash::Dotted => &[2.0, 4.0],
            Dash::DashDot => &[9.0, 4.0, 2.0, 4.0],
        }
    }
}

/// A polyline with a legend label.
pub struct Line {
    pub label: String,
    pub colour: RGBColor,
    pub width: u32,
    pub dash: Dash,
    pub points: Vec<(f64, f64)>,
}

impl Line {
    pub fn new(label: impl Into<String>, colour: RGBColor, points: Vec<(f64, f64)>) -> Self {
        Line { label: label.into(), colour, width: 2, dash: Dash::Solid, points }
    }
    pub fn thin(mut self) -> Self {
        self.width = 1;
        self
    }
    pub fn dashed(mut self, dash: Dash) -> Self {
        self.dash = dash;
        self
    }
    pub fn width(mut self, w: u32) -> Self {
        self.width = w;
        self
    }
    /// A horizontal line over `[t0, t1]`.
    pub fn horizontal(label: impl Into<String>, colour: RGBColor, v: f64, t0: f64, t1: f64) -> Self {
        Line::new(label, colour, vec![(t0, v), (t1, v)])
    }
}

/// A labelled vertical line (a setpoint step, a disturbance, a marker).
#[derive(Debug, Clone)]
pub struct EventMark {
    pub t: f64,
    pub label: String,
}

/// One panel: axis labels, its lines, event marks, and optionally a fixed x range (a zoom).
pub struct Panel {
    pub x_label: String,
    pub y_label: String,
    pub lines: Vec<Line>,
    pub events: Vec<EventMark>,
    pub x_range: Option<(f64, f64)>,
    /// Title of this panel (zoom panels); the figure's title goes on the first panel.
    pub caption: Option<String>,
    /// Draw the legend beside this panel (default true).
    pub legend: bool,
}

impl Panel {
    pub fn new(x_label: impl Into<String>, y_label: impl Into<String>, lines: Vec<Line>) -> Self {
        Panel { x_label: x_label.into(), y_label: y_label.into(), lines, events: Vec::new(), x_range: None, caption: None, legend: true }
    }
    pub fn with_events(mut self, events: Vec<EventMark>) -> Self {
        self.events = events;
        self
    }
    pub fn zoom(mut self, t0: f64, t1: f64) -> Self {
        self.x_range = Some((t0, t1));
        self
    }
    pub fn without_legend(mut self) -> Self {
        self.legend = false;
        self
    }
    pub fn caption(mut self, c: impl Into<String>) -> Self {
        self.caption = Some(c.into());
        self
    }
}

/// An axis label with its unit: `name [unit]`, or `name [-]` when the unit is empty.
pub fn with_unit(name: &str, unit: &str) -> String {
    if unit.is_empty() {
        format!("{name} [-]")
    } else {
        format!("{name} [{unit}]")
    }
}

type DynError = Box<dyn std::error::Error>;

fn padded(lo: f64, hi: f64) -> (f64, f64) {
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { 0.5 * lo.abs().max(1.0) };
    (lo - pad, hi + pad)
}

fn ranges(panel: &Panel) -> ((f64, f64), (f64, f64)) {
    let (mut xlo, mut xhi) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut ylo, mut yhi) = (f64::INFINITY, f64::NEG_INFINITY);
    // A zoom window excludes its right edge (where the next event's jump sits).
    let inside = |x: f64| panel.x_range.is_none_or(|(a, b)| x >= a && x < b);
    for p in panel.lines.iter().flat_map(|l| l.points.iter()) {
        if p.0.is_finite() {
            xlo = xlo.min(p.0);
            xhi = xhi.max(p.0);
        }
        if p.1.is_finite() && inside(p.0) {
            ylo = ylo.min(p.1);
            yhi = yhi.max(p.1);
        }
    }
    let x = match panel.x_range {
        Some(r) => r,
        None if xlo.is_finite() && xhi > xlo => (xlo, xhi),
        None => padded(xlo, xhi),
    };
    (x, padded(ylo, yhi))
}

/// Split a pixel polyline into the "on" pieces of a dash pattern.
fn dash_pieces(px: &[(i32, i32)], pattern: &[f64]) -> Vec<Vec<(i32, i32)>> {
    if pattern.is_empty() || px.len() < 2 {
        return vec![px.to_vec()];
    }
    let mut out = Vec::new();
    let mut cur: Vec<(i32, i32)> = vec![px[0]];
    let (mut idx, mut left, mut on) = (0usize, pattern[0], true);
    for w in px.windows(2) {
        let (a, b) = ((w[0].0 as f64, w[0].1 as f64), (w[1].0 as f64, w[1].1 as f64));
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let mut pos = 0.0;
        while len - pos > left {
            pos += left;
            let f = pos / len;
            let p = ((a.0 + f * (b.0 - a.0)).round() as i32, (a.1 + f * (b.1 - a.1)).round() as i32);
            if on {
                cur.push(p);
                out.push(std::mem::take(&mut cur));
            } else {
                cur = vec![p];
            }
            on = !on;
            idx = (idx + 1) % pattern.len();
            left = pattern[idx];
        }
        left -= len - pos;
        if on {
            cur.push(w[1]);
        }
    }
    if on && cur.len() > 1 {
        out.push(cur);
    }
    out
}

const LEGEND_WIDTH: u32 = 230;

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, panel: &Panel, caption: Option<&str>) -> Result<(), DynError>
where
    DB::ErrorType: 'static,
{
    let (w, _) = area.dim_in_pixel();
    let legend_w = if panel.legend { LEGEND_WIDTH } else { 20 };
    let (plot_area, legend_area) = area.split_horizontally(w.saturating_sub(legend_w));
    let ((x0, x1), (y0, y1)) = ranges(panel);
    let mut builder = ChartBuilder::on(&plot_area);
    builder.margin(12).x_label_area_size(44).y_label_area_size(78);
    let cap = caption.map(str::to_owned).or_else(|| panel.caption.clone());
    if let Some(c) = &cap {
        builder.caption(c, ("sans-serif", if caption.is_some() { 21 } else { 16 }));
    }
    let mut chart = builder.build_cartesian_2d(x0..x1, y0..y1)?;
    chart
        .configure_mesh()
        .x_labels(if panel.x_range.is_some() { 6 } else { 12 })
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 15))
        .light_line_style(WHITE)
        .bold_line_style(RGBColor(225, 225, 225))
        .draw()?;
    // backend_coord is in the root's pixels; drawing on the area wants the area's own.
    let base = plot_area.get_base_pixel();
    let px = |x: f64, y: f64| {
        let p = chart.backend_coord(&(x, y));
        (p.0 - base.0, p.1 - base.1)
    };
    // Event marks: dotted vertical lines with their label at the top.
    for ev in &panel.events {
        if ev.t < x0 || ev.t > x1 {
            continue;
        }
        let top = px(ev.t, y1);
        let bottom = px(ev.t, y0);
        for piece in dash_pieces(&[top, bottom], Dash::Dotted.pattern()) {
            plot_area.draw(&PathElement::new(piece, EVENT.stroke_width(1)))?;
        }
        plot_area.draw(&Text::new(
            ev.label.clone(),
            (top.0 + 4, top.1 + 2),
            ("sans-serif", 12).into_font().color(&RGBColor(90, 90, 90)),
        ))?;
    }
    // Curves, clipped to the x range, in pixel space (so that dashes have a fixed length).
    for line in &panel.lines {
        let style = ShapeStyle::from(&line.colour).stroke_width(line.width);
        let mut run: Vec<(i32, i32)> = Vec::new();
        let flush = |run: &mut Vec<(i32, i32)>| -> Result<(), DynError> {
            for piece in dash_pieces(run, line.dash.pattern()) {
                if piece.len() > 1 {
                    plot_area.draw(&PathElement::new(piece, style))?;
                }
            }
            run.clear();
            Ok(())
        };
        for p in &line.points {
            let right_ok = if panel.x_range.is_some() { p.0 < x1 } else { p.0 <= x1 };
            if p.0.is_finite() && p.1.is_finite() && p.0 >= x0 && right_ok {
                let y = p.1.clamp(y0, y1);
                run.push(px(p.0, y));
            } else {
                flush(&mut run)?;
            }
        }
        flush(&mut run)?;
    }
    // Legend beside the plot.
    let mut y = 24;
    for line in panel.lines.iter().filter(|l| panel.legend && !l.label.is_empty()) {
        let sample = [(8, y), (44, y)];
        for piece in dash_pieces(&sample, line.dash.pattern()) {
            legend_area.draw(&PathElement::new(piece, ShapeStyle::from(&line.colour).stroke_width(line.width.max(2))))?;
        }
        legend_area.draw(&Text::new(line.label.clone(), (52, y - 8), ("sans-serif", 14).into_font()))?;
        y += 22;
    }
    Ok(())
}

fn draw_all<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, title: &str, panels: &[Panel], cols: usize) -> Result<(), DynError>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let rows = panels.len().div_ceil(cols.max(1));
    let areas = root.split_evenly((rows, cols.max(1)));
    for (i, (area, panel)) in areas.iter().zip(panels).enumerate() {
        draw_panel(area, panel, if i == 0 { Some(title) } else { None })?;
    }
    root.present()?;
    Ok(())
}

/// A figure of panels in `cols` columns (the first panel carries the title), each panel
/// `width x height` pixels, written as `<path>.png` and `<path>.svg` (`path` without an
/// extension, or with `.png`). Returns both paths.
pub fn panels_grid(path: &Path, title: &str, panels: &[Panel], cols: usize, width: u32, height: u32) -> Result<Vec<PathBuf>, DynError> {
    register_font();
    let stem = path.with_extension("");
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols) as u32;
    let size = (width * cols as u32, height * rows);
    draw_all(BitMapBackend::new(&png, size).into_drawing_area(), title, panels, cols)?;
    draw_all(SVGBackend::new(&svg, size).into_drawing_area(), title, panels, cols)?;
    Ok(vec![png, svg])
}

/// Stacked panels in one column.
pub fn panels(path: &Path, title: &str, panels: &[Panel], width: u32, height: u32) -> Result<Vec<PathBuf>, DynError> {
    panels_grid(path, title, panels, 1, width, height)
}

/// The schedule's events as marks: setpoint changes (`r → value`) and plant events/markers;
/// events at the same sample share one mark.
pub fn schedule_marks(sc: &shared_types::Scenario) -> Vec<EventMark> {
    use shared_types::PlantEvent;
    let mut marks: Vec<EventMark> = Vec::new();
    let mut push = |t: f64, label: String| {
        if let Some(m) = marks.iter_mut().find(|m| (m.t - t).abs() < 1e-9) {
            m.label = format!("{}, {label}", m.label);
        } else {
            marks.push(EventMark { t, label });
        }
    };
    let mut prev: Option<f64> = None;
    for sp in &sc.setpoints {
        if prev != Some(sp.r) && sp.t > 0.0 {
            push(sp.t, format!("r → {}", madrpc_number(sp.r)));
        }
        prev = Some(sp.r);
    }
    for e in &sc.events {
        let label = match &e.event {
            PlantEvent::InputDisturbance { value } => format!("d = {value:+}"),
            PlantEvent::SetParam { param, value } => format!("{param} = {}", madrpc_number(*value)),
            PlantEvent::ScaleParam { param, factor } => format!("{param} ×{factor}"),
            PlantEvent::Marker { label } => label.clone(),
        };
        push(e.t, label);
    }
    marks.sort_by(|a, b| a.t.total_cmp(&b.t));
    marks
}

fn madrpc_number(v: f64) -> String {
    let s = format!("{v:.4}");
    s.trim_end_matches('0').trim_end_matches('.').to_owned()
}

/// The closed-loop figure of one scenario: reference, outputs and output limits on top, the
/// applied inputs and input limits below, one curve per run (`(controller, trace)`), events
/// marked; written to `<path>.png` and `<path>.svg`. A scenario with more than three events
/// (the CSTR) also gets `<path>-zoom.{png,svg}`: one output panel per event window.
pub fn closed_loop_figure(
    path: &Path,
    sc: &shared_types::Scenario,
    runs: &[(&str, &madrpc::trace::Trace)],
) -> Result<Vec<PathBuf>, DynError> {
    let mut runs: Vec<(&str, &madrpc::trace::Trace)> = runs.to_vec();
    runs.sort_by_key(|r| controller_order(r.0));
    let (t0, t1) = (0.0, sc.duration);
    let Some(first) = runs.first() else { return Ok(Vec::new()) };
    let mut top = vec![Line::new("reference r", REFERENCE, first.1.rows.iter().map(|r| (r.t, r.r)).collect()).thin()];
    let mut bottom = Vec::new();
    let l = &sc.limits;
    for (v, label) in [(l.y_max, "y limits"), (l.y_min, "")] {
        if let Some(v) = v {
            top.push(Line::horizontal(label, LIMIT, v, t0, t1).thin().dashed(Dash::Dashed));
        }
    }
    for (v, label) in [(l.u_max, "u limits"), (l.u_min, "")] {
        if let Some(v) = v {
            bottom.push(Line::horizontal(label, LIMIT, v, t0, t1).thin().dashed(Dash::Dashed));
        }
    }
    for (name, tr) in &runs {
        let (c, d) = (controller_colour(name), controller_dash(name));
        top.push(Line::new(*name, c, tr.rows.iter().map(|x| (x.t, x.y)).collect()).dashed(d));
        bottom.push(Line::new(*name, c, tr.rows.iter().map(|x| (x.t, x.step.u)).collect()).dashed(d));
    }
    let marks = schedule_marks(sc);
    let tu = with_unit("t", &sc.time_unit);
    let title = if sc.description.is_empty() { sc.name.clone() } else { format!("{}: {}", sc.name, sc.description) };
    let mut written = panels(
        path,
        &title,
        &[
            Panel::new(tu.clone(), with_unit("y", &sc.y_unit), top).with_events(marks.clone()),
            Panel::new(tu.clone(), with_unit("u", &sc.u_unit), bottom).with_events(marks.clone()),
        ],
        1200,
        380,
    )?;
    if marks.len() > 3 {
        let zoom: Vec<Panel> =
            marks
                .iter()
                .enumerate()
                .map(|(i, m)| {
                    let next = marks.get(i + 1).map_or(sc.duration, |n| n.t);
                    // Up to (not including) the sample of the next event.
                    let (a, b) = (m.t - 0.01 * sc.duration, m.t + (next - m.t - sc.ts).min(0.1 * sc.duration));
                    let mut lines = vec![Line::new("reference r", REFERENCE, first.1.rows.iter().map(|r| (r.t, r.r)).collect()).thin()];
                    for (name, tr) in &runs {
                        lines.push(
                            Line::new(*name, controller_colour(name), tr.rows.iter().map(|x| (x.t, x.y)).collect())
                                .dashed(controller_dash(name)),
                        );
                    }
                    let p = Panel::new(tu.clone(), with_unit("y", &sc.y_unit), lines)
                        .with_events(vec![m.clone()])
                        .zoom(a, b)
                        .caption(format!("at {} {}: {}", madrpc_number(m.t), sc.time_unit, m.label));
                    if i == 0 {
                        p
                    } else {
                        p.without_legend()
                    }
                })
                .collect();
        let stem = path.with_extension("");
        let zpath = PathBuf::from(format!("{}-zoom", stem.display()));
        written.extend(panels_grid(&zpath, &format!("{}: transients (zoom)", sc.name), &zoom, 3, 560, 300)?);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dashes_alternate_on_and_off_along_the_path() {
        let pieces = dash_pieces(&[(0, 0), (100, 0)], &[10.0, 5.0]);
        // 100 px with a 15 px period: 7 pieces of 10 px (the last one from 90 to 100).
        assert_eq!(pieces.len(), 7, "{pieces:?}");
        assert_eq!(pieces[0], vec![(0, 0), (10, 0)]);
        assert_eq!(pieces[1], vec![(15, 0), (25, 0)]);
        assert_eq!(dash_pieces(&[(0, 0), (5, 5)], &[]), vec![vec![(0, 0), (5, 5)]]);
    }

    #[test]
    fn units_go_into_the_axis_labels() {
        assert_eq!(with_unit("y", "mol/L"), "y [mol/L]");
        assert_eq!(with_unit("u", ""), "u [-]");
    }
}
