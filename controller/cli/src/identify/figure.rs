//! `identification.png`: the measured response against the fitted models, and the input.

use crate::reproduce::figures::{panels, Line, Panel, LIMIT, PALETTE, REFERENCE};
use madrpc::identify::{Fit, Record};
use shared_types::Scenario;
use std::path::Path;

/// Draw the measured response, the fitted models and the input into `path` (PNG and SVG).
pub fn draw(path: &Path, sc: &Scenario, rec: &Record, fit: &Fit) -> Result<(), Box<dyn std::error::Error>> {
    let ts = rec.ts;
    let t = |k: usize| k as f64 * ts;
    let du: Vec<f64> = rec.u.iter().map(|u| u - rec.u_ss).collect();
    let model = fit.model.response(ts, &du);
    let modified = madrpc::identify::ModelKind::Modified { b0: fit.modified.b0, tau: fit.modified.tau }.response(ts, &du);
    let n = rec.y.len();
    let measured: Vec<(f64, f64)> = (0..n).map(|k| (t(k), rec.y[k])).collect();
    let fitted: Vec<(f64, f64)> = (0..n).map(|k| (t(k), fit.y0 + model[k])).collect();
    // The modified plant is drawn over its window (and a little beyond, where it diverges).
    let end = (fit.modified.window_end + (fit.modified.window_end - fit.test_start) / 2 + 1).min(n);
    let fopi: Vec<(f64, f64)> = (0..end).map(|k| (t(k), fit.y0 + modified[k])).collect();
    let mut top = vec![
        Line::new("measured", REFERENCE, measured),
        Line::new(format!("fitted {} (dead time {:.3})", fit.model.model.name(), fit.dead_time), PALETTE[1], fitted),
        Line::new(format!("modified plant b0 = {:.4}, tau = {:.4} (fit window)", fit.modified.b0, fit.modified.tau), PALETTE[0], fopi),
    ];
    let tw = t(fit.modified.window_end);
    let (lo, hi) = rec.y.iter().filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
    top.push(Line::new("end of the fit window", LIMIT, vec![(tw, lo), (tw, hi)]).thin());
    let input = vec![Line::new("applied input", PALETTE[2], (0..n).map(|k| (t(k), rec.u[k])).collect())];
    panels(
        path,
        &format!("{}: open-loop test and fit", sc.name),
        &[
            Panel::new(format!("t [{}]", sc.time_unit), axis("y", &sc.y_unit), top),
            Panel::new(format!("t [{}]", sc.time_unit), axis("u", &sc.u_unit), input),
        ],
        1000,
        380,
    )?;
    Ok(())
}

/// `y [unit]`, or `y` without a unit.
fn axis(name: &str, unit: &str) -> String {
    if unit.is_empty() {
        name.to_owned()
    } else {
        format!("{name} [{unit}]")
    }
}
