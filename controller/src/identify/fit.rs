//! Fitting the recorded experiment (docs/method.md §10.2): the modified plant's `(b0, tau)` by
//! least squares over the early response, a richer low-order model with dead time over the
//! whole response (for the closed-loop check), the measurement noise, the dead time and whether
//! the plant integrates. Deterministic: grids and golden-section refinements, no random start.

use super::model::{FittedModel, ModelKind};
use super::{IdentifyError, Record};
use serde::Serialize;

/// The modified plant fitted over the early response.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModifiedFit {
    /// The fitted `b0` of `b0 / (s (tau s + 1))` (output units per input unit per time unit
    /// squared), solved in closed form for each `tau`. For a self-regulating plant a lower
    /// bound of the `b0` the controller needs (docs/method.md §9.4).
    pub b0: f64,
    /// The fitted lag `tau` (time units), by a logarithmic grid and golden section.
    pub tau: f64,
    /// Last sample (inclusive) of the fit window.
    pub window_end: usize,
    /// Time of that sample from the start of the test (the first input change).
    pub window_end_t: f64,
    /// RMS of the residual over the window.
    pub rms_residual: f64,
    /// How the window was chosen.
    pub window_rule: String,
}

/// One candidate of the richer model with its fit over the whole response.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Candidate {
    /// The best model of its family (FOPDT, SOPDT or IPDT), with its dead time.
    pub model: FittedModel,
    /// RMS of the residual `dy - model response` over the valid samples of the whole record
    /// (output units).
    pub rms_residual: f64,
}

/// Everything the fit found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fit {
    /// Operating point: the output at rest (mean of the samples before the test; the first
    /// finite output without them), output units. The fit is in deviations `y - y0`.
    pub y0: f64,
    /// The record's steady input (input units): the other half of the operating point.
    pub u_ss: f64,
    /// First sample whose input differs from `u_ss` (the start of the test).
    pub test_start: usize,
    /// Largest input deviation of the test.
    pub du_max: f64,
    /// Largest output deviation.
    pub dy_max: f64,
    /// Whether the plant integrates: IPDT fits at least as well as the better self-regulating
    /// family (5 % margin on the squared error), or that family's lag is more than 5 times
    /// the record. Decides the fit window of [`Fit::modified`] and the tuning's `b0` factors.
    pub integrating: bool,
    /// The modified plant `(b0, tau)` fitted over the early response (whole record when
    /// integrating): the controller's model.
    pub modified: ModifiedFit,
    /// The model the tuning is checked against (the best richer candidate).
    pub model: FittedModel,
    /// RMS of the residual of [`Fit::model`] over the whole record (output units).
    pub model_rms_residual: f64,
    /// Every richer candidate, best first.
    pub candidates: Vec<Candidate>,
    /// Dead time of the richer model (time units).
    pub dead_time: f64,
    /// Estimated standard deviation of the measurement noise.
    pub noise_std: f64,
    /// `baseline` (samples at rest before the test) or `residual` (differences of the fit residual).
    pub noise_source: &'static str,
}

/// `(gain, sse)` of `dy ≈ gain · phi` over the samples `mask` selects, `phi` shifted by `d`.
fn gain_fit(phi: &[f64], dy: &[f64], valid: &[bool], end: usize, d: usize) -> (f64, f64) {
    let (mut sff, mut sfy, mut syy) = (0.0, 0.0, 0.0);
    for k in d..=end {
        if !valid[k] {
            continue;
        }
        let f = phi[k - d];
        sff += f * f;
        sfy += f * dy[k];
        syy += dy[k] * dy[k];
    }
    for k in 0..d.min(end + 1) {
        if valid[k] {
            syy += dy[k] * dy[k];
        }
    }
    if sff <= 0.0 {
        return (0.0, syy);
    }
    let g = sfy / sff;
    // The residual summed directly (not `syy - sfy²/sff`, which cancels when the fit is exact).
    let mut sse = 0.0;
    for k in 0..=end {
        if valid[k] {
            let f = if k >= d { phi[k - d] } else { 0.0 };
            let e = dy[k] - g * f;
            sse += e * e;
        }
    }
    (g, sse)
}

/// `(a, b, sse)` of `dy ≈ a phi + b psi` over `0..=end`, both shifted by `d`.
fn gain_fit2(phi: &[f64], psi: &[f64], dy: &[f64], valid: &[bool], end: usize, d: usize) -> (f64, f64, f64) {
    let (mut s11, mut s12, mut s22, mut s1y, mut s2y) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for k in d..=end {
        if valid[k] {
            let (f, g) = (phi[k - d], psi[k - d]);
            s11 += f * f;
            s12 += f * g;
            s22 += g * g;
            s1y += f * dy[k];
            s2y += g * dy[k];
        }
    }
    let det = s11 * s22 - s12 * s12;
    let (a, b) = if det > 1e-12 * s11 * s22 && det > 0.0 {
        ((s1y * s22 - s2y * s12) / det, (s2y * s11 - s1y * s12) / det)
    } else if s11 > 0.0 {
        (s1y / s11, 0.0)
    } else {
        (0.0, 0.0)
    };
    let mut sse = 0.0;
    for k in 0..=end {
        if valid[k] {
            let (f, g) = if k >= d { (phi[k - d], psi[k - d]) } else { (0.0, 0.0) };
            let e = dy[k] - a * f - b * g;
            sse += e * e;
        }
    }
    (a, b, sse)
}

/// Minimise `f` over `log x` in `[lo, hi]`: a grid of `n` points, then golden section around
/// the best one. Returns `(x, f(x))`.
fn minimise_log(f: &mut dyn FnMut(f64) -> f64, lo: f64, hi: f64, n: usize) -> (f64, f64) {
    let (a, b) = (lo.ln(), hi.ln());
    let step = (b - a) / (n - 1) as f64;
    let mut best = (0usize, f64::INFINITY);
    for i in 0..n {
        let v = f((a + step * i as f64).exp());
        if v < best.1 {
            best = (i, v);
        }
    }
    let mut l = a + step * (best.0 as f64 - 1.0).max(0.0);
    let mut h = a + step * ((best.0 + 1).min(n - 1) as f64);
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let mut x1 = h - g * (h - l);
    let mut x2 = l + g * (h - l);
    let (mut f1, mut f2) = (f(x1.exp()), f(x2.exp()));
    for _ in 0..200 {
        if h - l < 1e-13 {
            break;
        }
        if f1 <= f2 {
            h = x2;
            x2 = x1;
            f2 = f1;
            x1 = h - g * (h - l);
            f1 = f(x1.exp());
        } else {
            l = x1;
            x1 = x2;
            f1 = f2;
            x2 = l + g * (h - l);
            f2 = f(x2.exp());
        }
    }
    let x = if f1 <= f2 { x1 } else { x2 };
    let fx = f1.min(f2);
    if fx <= best.1 {
        (x.exp(), fx)
    } else {
        ((a + step * best.0 as f64).exp(), best.1)
    }
}

/// Fit one shape family over `0..=end`, the dead time scanned over `0..=dmax` for each shape.
/// `shape(t1, t2)` builds the unit-gain model. Returns the best fitted model and its SSE.
#[allow(clippy::too_many_arguments)]
fn fit_family(
    two: bool,
    shape: &dyn Fn(f64, f64) -> ModelKind,
    ts: f64,
    du: &[f64],
    dy: &[f64],
    valid: &[bool],
    end: usize,
    dmax: usize,
    t_range: (f64, f64),
) -> (FittedModel, f64) {
    // (gain, zero, delay, sse); the zero only for SOPDT (two linear parameters K, K z).
    let eval = |t1: f64, t2: f64| -> (f64, f64, usize, f64) {
        let mut best = (0.0, 0.0, 0usize, f64::INFINITY);
        if two {
            let (phi, psi) = match shape(1.0, 1.0) {
                // (t1, t2) = (T, zeta T): see the search below.
                ModelKind::Underdamped { .. } => ModelKind::underdamped_bases(t1, t2 / t1, ts, &du[..=end]),
                _ => ModelKind::sopdt_bases(t1, t2, ts, &du[..=end]),
            };
            for d in 0..=dmax {
                let (a, b, sse) = gain_fit2(&phi, &psi, dy, valid, end, d);
                if sse < best.3 {
                    best = (a, if a != 0.0 { b / a } else { 0.0 }, d, sse);
                }
            }
            return best;
        }
        let (phi, _) = shape(t1, t2).unit_response(ts, &du[..=end]);
        for d in 0..=dmax {
            let (g, sse) = gain_fit(&phi, dy, valid, end, d);
            if sse < best.3 {
                best = (g, 0.0, d, sse);
            }
        }
        best
    };
    let (t1, t2) = if two {
        // T2 = r T1, r in (0, 1]: a grid, then alternating golden sections.
        let mut t1 = t_range.0;
        let mut r = 0.5;
        let mut best = f64::INFINITY;
        let rs: Vec<f64> = (0..16).map(|i| 10f64.powf(-2.0 + 2.0 * i as f64 / 15.0)).collect();
        let n = 44;
        let (a, b) = (t_range.0.ln(), t_range.1.ln());
        for i in 0..n {
            let x = (a + (b - a) * i as f64 / (n - 1) as f64).exp();
            for &rr in &rs {
                let v = eval(x, x * rr).3;
                if v < best {
                    best = v;
                    t1 = x;
                    r = rr;
                }
            }
        }
        for _ in 0..10 {
            let rr = r;
            t1 = minimise_log(&mut |x| eval(x, x * rr).3, (t1 / 2.0).max(t_range.0), (t1 * 2.0).min(t_range.1), 9).0;
            let tt = t1;
            r = minimise_log(&mut |x| eval(tt, tt * x).3, (r / 2.0).max(1e-3), (r * 2.0).min(1.0), 9).0;
        }
        (t1, t1 * r)
    } else {
        (minimise_log(&mut |x| eval(x, 0.0).3, t_range.0, t_range.1, 60).0, 0.0)
    };
    let (g, z, d, sse) = eval(t1, t2);
    let model = match shape(t1, t2) {
        ModelKind::Modified { tau, .. } => ModelKind::Modified { b0: g, tau },
        ModelKind::Fopdt { t1, .. } => ModelKind::Fopdt { k: g, t1 },
        ModelKind::Sopdt { t1, t2, .. } => ModelKind::Sopdt { k: g, t1, t2, z },
        ModelKind::Underdamped { t0, zeta, .. } => ModelKind::Underdamped { k: g, t0, zeta, z },
        ModelKind::Ipdt { t1, .. } => ModelKind::Ipdt { k: g, t1 },
    };
    (FittedModel { model, delay_samples: d }, sse)
}

/// Fit the record (docs/method.md §10.2).
pub fn fit(rec: &Record) -> Result<Fit, IdentifyError> {
    rec.validate()?;
    let n = rec.y.len();
    let ts = rec.ts;
    let test_start = rec.u.iter().position(|u| (u - rec.u_ss).abs() > 1e-12).ok_or(IdentifyError::NoExcitation)?;
    let base: Vec<f64> = rec.y[..test_start].iter().copied().filter(|v| v.is_finite()).collect();
    let y0 = if base.is_empty() {
        rec.y.iter().copied().find(|v| v.is_finite()).unwrap_or(0.0)
    } else {
        base.iter().sum::<f64>() / base.len() as f64
    };
    let du: Vec<f64> = rec.u.iter().map(|u| u - rec.u_ss).collect();
    let valid: Vec<bool> = rec.y.iter().map(|v| v.is_finite()).collect();
    let dy: Vec<f64> = rec.y.iter().map(|v| if v.is_finite() { v - y0 } else { 0.0 }).collect();
    let du_max = du.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let dy_max = dy.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(dy_max > 0.0) {
        return Err(IdentifyError::NoResponse);
    }
    let baseline_std = (base.len() >= 5).then(|| {
        let m = y0;
        (base.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / (base.len() - 1) as f64).sqrt()
    });
    let sigma_guess = baseline_std.unwrap_or(0.0);
    // The first clearly significant response bounds the dead time.
    let first = (test_start..n).find(|&k| valid[k] && dy[k].abs() > (5.0 * sigma_guess).max(0.02 * dy_max)).unwrap_or(test_start);
    let dmax = (first - test_start + 1).min(n / 3);
    let end = n - 1;
    let length = (n - test_start) as f64 * ts;
    let t_range = (ts / 4.0, 20.0 * length);

    type Shape<'a> = &'a dyn Fn(f64, f64) -> ModelKind;
    let families: [(&str, bool, Shape); 4] = [
        ("fopdt", false, &|t1, _| ModelKind::Fopdt { k: 1.0, t1 }),
        ("sopdt", true, &|t1, t2| ModelKind::Sopdt { k: 1.0, t1, t2, z: 0.0 }),
        ("ipdt", false, &|t1, _| ModelKind::Ipdt { k: 1.0, t1 }),
        // (t1, t2) = (T, zeta T), zeta = t2/t1 in (0.01, 1]: the ratio search of SOPDT.
        ("underdamped", true, &|t1, t2| ModelKind::Underdamped { k: 1.0, t0: t1, zeta: t2 / t1, z: 0.0 }),
    ];
    let n_valid = valid.iter().filter(|v| **v).count().max(1) as f64;
    let mut cands: Vec<(FittedModel, f64)> =
        families.iter().map(|(_, two, shape)| fit_family(*two, *shape, ts, &du, &dy, &valid, end, dmax, t_range)).collect();
    let rms = |sse: f64| (sse / n_valid).sqrt();
    // Integrating when the integrating model fits at least as well (5 % margin) or the best
    // self-regulating lag is far longer than the record (an integrator in disguise).
    let (fo, so, ip) = (cands[0].1, cands[1].1, cands[2].1);
    let sr_best = if so < 0.9 * fo { 1 } else { 0 };
    // A plant with an oscillatory response: the underdamped family fits 10 % better than the
    // real-pole ones.
    let sr_best = if cands[3].1 < 0.9 * cands[sr_best].1 { 3 } else { sr_best };
    let sr_lag = cands[sr_best].0.model.lag();
    let integrating = ip <= 1.05 * cands[sr_best].1 || sr_lag > 5.0 * length;
    let chosen = if integrating { 2 } else { sr_best };
    let model = cands[chosen].0;
    let model_rms = rms(cands[chosen].1);
    let mut candidates: Vec<Candidate> = cands.drain(..).map(|(m, sse)| Candidate { model: m, rms_residual: rms(sse) }).collect();
    candidates.sort_by(|a, b| a.rms_residual.total_cmp(&b.rms_residual));

    // The modified plant: the whole record for integrating plants (the model is exact there),
    // the early response up to half of the largest deviation for self-regulating ones.
    let (window_end, window_rule) = if integrating {
        (end, "integrating plant: the whole response (the modified plant is exact for K/(s(Ts+1)))".to_owned())
    } else {
        let k50 = (test_start..n).find(|&k| valid[k] && dy[k].abs() >= 0.5 * dy_max).unwrap_or(end);
        (
            k50.max(test_start + 3).min(end),
            "self-regulating plant: from the start of the test to the first sample at 50 % of the largest output deviation".to_owned(),
        )
    };
    let wlen = (window_end + 1 - test_start) as f64 * ts;
    let (mfit, msse) = fit_family(
        false,
        &|tau, _| ModelKind::Modified { b0: 1.0, tau },
        ts,
        &du,
        &dy,
        &valid,
        window_end,
        0,
        (ts / 4.0, 50.0 * wlen.max(length)),
    );
    let ModelKind::Modified { b0, tau } = mfit.model else { unreachable!() };
    let nw = valid[..=window_end].iter().filter(|v| **v).count().max(1) as f64;

    let (noise_std, noise_source) = match baseline_std {
        Some(s) => (s, "baseline"),
        None => {
            let fitted = model.response(ts, &du);
            let res: Vec<f64> = (0..n).filter(|&k| valid[k]).map(|k| dy[k] - fitted[k]).collect();
            let d2: f64 = res.windows(2).map(|w| (w[1] - w[0]).powi(2)).sum::<f64>() / (res.len().max(2) - 1) as f64;
            ((d2 / 2.0).sqrt(), "residual")
        }
    };
    Ok(Fit {
        y0,
        u_ss: rec.u_ss,
        test_start,
        du_max,
        dy_max,
        integrating,
        modified: ModifiedFit {
            b0,
            tau,
            window_end,
            window_end_t: (window_end - test_start) as f64 * ts,
            rms_residual: (msse / nw).sqrt(),
            window_rule,
        },
        model,
        model_rms_residual: model_rms,
        candidates,
        dead_time: model.delay_samples as f64 * ts,
        noise_std,
        noise_source,
    })
}

/// One stage of a staircase fitted on its own (docs/method.md §10.2): an operating point.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageFit {
    /// The stage (its samples, the levels it moved between).
    pub stage: super::experiment::Stage,
    /// Where its response ended: the mean of its last 5 finite outputs (output units).
    pub y_end: f64,
    /// The fit of the stage as a step test from the level it started at: `y0` is the output
    /// at rest there (the end of the previous stage), `u_ss` the previous level.
    pub fit: Fit,
}

impl StageFit {
    /// The stage's output change `y_end - y0` (signed): the check step at this point.
    pub fn step(&self) -> f64 {
        self.y_end - self.fit.y0
    }
}

/// Fit every stage of a staircase as a step test of its own: the stage's samples, preceded by
/// up to 20 samples at the level it started from (the end of the previous stage, or the
/// baseline), in deviations from that level. A stage whose record cannot be fitted is an error
/// in its place. The measurement noise is the sensor's, the same at every level: every stage
/// takes the first stage's estimate (its rest samples are the experiment's baseline at `u_ss`;
/// a later stage's rest is the tail of the stage before, still settling, whose spread is drift
/// and model mismatch rather than noise).
pub fn fit_stages(rec: &Record, stages: &[super::experiment::Stage]) -> Vec<Result<StageFit, IdentifyError>> {
    let mut fits = fit_stages_each(rec, stages);
    let first = fits.first().and_then(|f| f.as_ref().ok()).map(|f| (f.fit.noise_std, f.fit.noise_source));
    if let Some((std, source)) = first {
        for f in fits.iter_mut().skip(1).flatten() {
            f.fit.noise_std = std;
            f.fit.noise_source = source;
        }
    }
    fits
}

fn fit_stages_each(rec: &Record, stages: &[super::experiment::Stage]) -> Vec<Result<StageFit, IdentifyError>> {
    stages
        .iter()
        .map(|st| {
            let (start, end) = (st.start.min(rec.u.len()), st.end.min(rec.u.len()));
            if end <= start {
                return Err(IdentifyError::Record(format!("stage from sample {} to {}: empty", st.start, st.end)));
            }
            let mut a = start.saturating_sub(20);
            // Only samples held at the starting level count as rest.
            if let Some(j) = (a..start).rev().find(|&j| (rec.u[j] - st.u_from).abs() > 1e-12) {
                a = j + 1;
            }
            let sub = Record { ts: rec.ts, u_ss: st.u_from, u: rec.u[a..end].to_vec(), y: rec.y[a..end].to_vec() };
            let f = fit(&sub)?;
            let tail = &rec.y[end.saturating_sub(5).max(start)..end];
            let (s, c) = tail.iter().filter(|v| v.is_finite()).fold((0.0, 0usize), |(s, c), v| (s + v, c + 1));
            let y_end = if c > 0 { s / c as f64 } else { f.y0 + f.dy_max };
            Ok(StageFit { stage: *st, y_end, fit: f })
        })
        .collect()
}
