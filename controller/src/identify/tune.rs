//! Choosing the MADRPC tuning from a fit (docs/method.md §10.3) and predicting its closed loop
//! (§10.4): start-up rules, a settling target, then a small deterministic search in which every
//! candidate is simulated (ESO + MPC, the loop's limits) against the *richer* fitted model, and a
//! measurement-noise check of the input jitter the chosen observer causes.

use super::fit::Fit;
use super::model::{FittedModel, ModelPlant};
use crate::config::{LoopSetup, MadrpcConfig};
use crate::control::StepPath;
use crate::madrpc::Madrpc;
use crate::metrics::{self, Metrics, Segment};
use serde::Serialize;
use shared_types::{Scenario, SetpointStep};
use std::collections::BTreeMap;

/// What the tuning is asked for.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TuneOptions {
    /// Target closed-loop settling time (2 %); default from the fitted model (§10.3).
    pub settle: Option<f64>,
    /// The setpoint step the candidates are simulated with (default: the largest output
    /// deviation of the test).
    pub step: Option<f64>,
    /// Largest admissible overshoot, % of the step.
    pub os_max_pct: f64,
}

impl Default for TuneOptions {
    fn default() -> Self {
        TuneOptions { settle: None, step: None, os_max_pct: 5.0 }
    }
}

/// The simulated closed loop of one candidate on one setpoint step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Check {
    /// Settling time to 2 % (`None`: never settled in the simulated window).
    pub t98: Option<f64>,
    /// Overshoot beyond the new setpoint, in % of the step (docs/method.md §8); admissible
    /// up to [`TuneOptions::os_max_pct`].
    pub os_pct: f64,
    /// Total variation of the input over the step.
    pub tv: f64,
    /// Largest `|u - u_ss|`.
    pub u_swing: f64,
    /// Steps that did not end on the `optimal` path (slack fallback, warm point, hold).
    pub non_optimal: usize,
    /// Steps whose final guard clamped `u` by more than 1e-9 (a defect signal; must be 0).
    pub guard_clamps: usize,
    /// Largest amount by which the output left the loop's `[y_min, y_max]` (output units; the
    /// output limits are soft): admissible up to 0.1 % of the step.
    pub y_violation_max: f64,
    /// Final offset `|y - r|` at the end of the window, in % of the step.
    pub offset_pct: f64,
    /// Whether the loop also survived the perturbed models ([`perturbations`]).
    pub robust: bool,
    /// Whether the candidate passes every rule of docs/method.md §10.3: it settles, overshoot
    /// within the limit, only optimal QP steps, no guard clamp, the input limits kept, the
    /// output-limit violation and the final offset small, bounded input activity, and (from
    /// [`check`]) robust.
    pub admissible: bool,
}

/// One tried candidate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Tried {
    /// The candidate's `tau` (time units): the early-response fit, or the fitted model's lag.
    pub tau: f64,
    /// The candidate's `b0` divided by the early-response fit's [`super::fit::ModifiedFit::b0`].
    pub b0_factor: f64,
    /// The candidate's observer bandwidth `wo` (rad per time unit), from `(2 pi/Ts)/{10, 6, 20, 40}`.
    pub wo: f64,
    /// The candidate's `gamma/lambda` (`gamma = 1`): `rho (du/dy)^2` with the test's largest
    /// deviations, the only ratio of the two weights that matters (docs/method.md §9.6).
    pub gamma_over_lambda: f64,
    /// Its simulated closed loop on the check step.
    pub check: Check,
}

/// The chosen tuning and how it was chosen.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Tuning {
    /// The chosen MADRPC tuning, complete (`tau`, `b0`, `wo`, `p`, `c`, `gamma`, `lambda`,
    /// `eps1`, `eps2`, `max_iter`, default backend): what `madrpc identify` writes to `tuned.toml`.
    pub madrpc: MadrpcConfig,
    /// `b0` divided by the early-response fit.
    pub b0_factor: f64,
    /// Target closed-loop settling time to 2 % (time units): [`TuneOptions::settle`], or by
    /// default `2 (lag + dead time)` of the fitted model, at least `10 Ts`. Sets `p`, `c`, the
    /// lowest `wo` and the simulated window (`4 x` the target).
    pub settle_target: f64,
    /// Whether the target came from `--settle` (`given`) or the default rule (`default`).
    pub settle_source: &'static str,
    /// The setpoint step every candidate is simulated with (output units):
    /// [`TuneOptions::step`], or the test's largest output deviation.
    pub step: f64,
    /// The chosen candidate on the check step against the fitted model.
    pub predicted: Check,
    /// RMS of `u - u_ss` at rest caused by the estimated measurement noise (`None` without noise).
    pub input_jitter: Option<f64>,
    /// The largest admissible [`Tuning::input_jitter`] (input units): 2 % of `u_max - u_min`, or
    /// 10 % of the test amplitude without magnitude limits (`None` without noise).
    pub jitter_limit: Option<f64>,
    /// The rules applied, in words.
    pub rules: Vec<String>,
    /// Every candidate simulated by the search, in the order tried (each once).
    pub tried: Vec<Tried>,
}

fn check_scenario(setup: &LoopSetup, step: f64, duration: f64, cfg: &MadrpcConfig) -> Scenario {
    let mut controller = BTreeMap::new();
    if let Ok(toml::Value::Table(t)) = toml::Value::try_from(cfg) {
        controller.insert("madrpc".to_owned(), t);
    }
    let mut plant = toml::Table::new();
    plant.insert("model".into(), toml::Value::String("external".into()));
    Scenario {
        name: "identify-check".into(),
        description: "closed-loop check of an identified tuning against the fitted model".into(),
        time_unit: "s".into(),
        y_unit: String::new(),
        u_unit: String::new(),
        ts: setup.ts,
        duration,
        u_ss: setup.u_ss,
        plant,
        limits: setup.limits,
        setpoints: vec![SetpointStep { t: 0.0, r: setup.y0 + step }],
        events: Vec::new(),
        controller,
    }
}

/// Simulate `cfg` against the fitted model on a loop file's own schedule (its setpoints and
/// input disturbances; parameter events are ignored by the model). The prediction reported
/// beside a tuning and compared with `madrpc run`.
pub fn predict(fit: &Fit, scenario: &Scenario, cfg: &MadrpcConfig) -> Result<Metrics, crate::sim::SimError> {
    let setup = LoopSetup { ts: scenario.ts, limits: scenario.limits, u_ss: scenario.u_ss, y0: fit.y0 };
    let mut plant = ModelPlant::new(&fit.model, scenario.ts, scenario.u_ss, fit.y0);
    let mut c = Madrpc::new(cfg.clone(), setup)?;
    let trace = crate::sim::run_with(scenario, &mut plant, &mut c)?;
    Ok(metrics::compute(scenario, "madrpc", &trace))
}

/// The perturbations of the fitted model every candidate must also survive (docs/method.md
/// §10.3): gain x 1.3 (the controller's `b0` then is too small, the unsafe side, docs/method.md
/// §9.9), and one more sample of dead time with the lags x 1.1. A lower gain is the safe side
/// and may make the step unreachable within the input limits, so it is not checked. What the fit cannot see (another operating point of a non-linear plant,
/// unmodelled fast dynamics) is covered by these margins.
pub fn perturbations(m: &FittedModel) -> [FittedModel; 2] {
    let d = m.delay_samples;
    [
        FittedModel { model: m.model.scaled(1.3, 1.0), delay_samples: d },
        FittedModel { model: m.model.scaled(1.0, 1.1), delay_samples: d + 1 },
    ]
}

/// Simulate one candidate on a setpoint step of `step` against the fitted model, and against
/// its [`perturbations`]: admissible only if the nominal check passes and every perturbed loop
/// still settles with overshoot <= 3 x the limit and only optimal QP steps.
pub fn check(fit: &Fit, setup: &LoopSetup, cfg: &MadrpcConfig, step: f64, duration: f64, os_max_pct: f64) -> Option<Check> {
    let mut c = check_model(&fit.model, setup, cfg, step, duration, os_max_pct)?;
    if c.admissible {
        for m in perturbations(&fit.model).iter() {
            let p = check_model(m, setup, cfg, step, duration * 1.5, os_max_pct)?;
            if !(p.t98.is_some() && p.os_pct <= 3.0 * os_max_pct && p.non_optimal == 0 && p.offset_pct <= 0.5) {
                c.admissible = false;
                c.robust = false;
                break;
            }
        }
    }
    Some(c)
}

/// One candidate against one model.
pub fn check_model(model: &FittedModel, setup: &LoopSetup, cfg: &MadrpcConfig, step: f64, duration: f64, os_max_pct: f64) -> Option<Check> {
    let sc = check_scenario(setup, step, duration, cfg);
    let mut plant = ModelPlant::new(model, setup.ts, setup.u_ss, setup.y0);
    let mut c = Madrpc::new(cfg.clone(), *setup).ok()?;
    let trace = crate::sim::run_with(&sc, &mut plant, &mut c).ok()?;
    let m = metrics::compute(&sc, "madrpc", &trace);
    let (t98, os_pct, tv) = match m.segments.first() {
        Some(Segment::Servo { t98, os_pct, tv, .. }) => (*t98, *os_pct, *tv),
        _ => return None,
    };
    let u_swing = trace.rows.iter().fold(0.0f64, |a, r| a.max((r.step.u - setup.u_ss).abs()));
    let non_optimal = trace.rows.iter().filter(|r| r.step.path != StepPath::Optimal).count();
    let last = trace.rows.last()?;
    let offset_pct = 100.0 * (last.y - last.r).abs() / step.abs();
    // Bounded input activity: at most one and a half full swings of the input.
    let calm = tv <= 3.0 * u_swing + 1e-12;
    let y_ok = m.audit.y_violation_max <= 1e-3 * step.abs();
    let admissible = t98.is_some()
        && os_pct <= os_max_pct
        && non_optimal == 0
        && m.audit.guard_clamps == 0
        && m.audit.u_violation_max <= 1e-9
        && m.audit.du_violation_max <= 1e-9
        && y_ok
        && calm
        && offset_pct <= 0.5;
    Some(Check {
        t98,
        os_pct,
        tv,
        u_swing,
        non_optimal,
        guard_clamps: m.audit.guard_clamps,
        y_violation_max: m.audit.y_violation_max,
        offset_pct,
        admissible,
        robust: true,
    })
}

/// RMS of `u - u_ss` at rest with measurement noise of `std` on the fitted model.
pub fn input_jitter(fit: &Fit, setup: &LoopSetup, cfg: &MadrpcConfig, std: f64) -> Option<f64> {
    let n = 400usize;
    let sc = check_scenario(setup, 0.0, (n - 1) as f64 * setup.ts, cfg);
    let sc = Scenario { setpoints: Vec::new(), ..sc };
    let mut plant = ModelPlant::new(&fit.model, setup.ts, setup.u_ss, setup.y0).with_noise(std, 0x9e37_79b9_7f4a_7c15);
    let mut c = Madrpc::new(cfg.clone(), *setup).ok()?;
    let trace = crate::sim::run_with(&sc, &mut plant, &mut c).ok()?;
    let tail = &trace.rows[n / 4..];
    Some((tail.iter().map(|r| (r.step.u - setup.u_ss).powi(2)).sum::<f64>() / tail.len() as f64).sqrt())
}

/// The ordering of candidates: admissible first; then `max(t98, target)` (meeting the target
/// is enough), then the input's total variation (the calmest of those meeting it); an
/// inadmissible candidate ranks by how badly it fails.
fn score(c: &Check, target: f64) -> (u8, f64, f64) {
    if c.admissible {
        (0, c.t98.unwrap_or(f64::INFINITY).max(target), c.tv)
    } else {
        (1, c.t98.unwrap_or(1e12) + c.os_pct * target, c.tv)
    }
}

fn better(a: &(u8, f64, f64), b: &(u8, f64, f64)) -> bool {
    a.0 < b.0 || (a.0 == b.0 && (a.1 < b.1 * (1.0 - 1e-9) || ((a.1 - b.1).abs() <= 1e-9 * b.1.abs() && a.2 < b.2)))
}

/// Choose the tuning (docs/method.md §10.3).
pub fn tune(fit: &Fit, setup: &LoopSetup, opts: &TuneOptions) -> Tuning {
    let ts = setup.ts;
    let mut rules = Vec::new();
    let lag = fit.model.model.lag();
    let (settle_target, settle_source) = match opts.settle {
        Some(s) => (s, "given"),
        None => ((2.0 * (lag + fit.dead_time)).max(10.0 * ts), "default"),
    };
    if settle_source == "default" {
        rules.push(format!(
            "settling target = 2 x (lag {lag:.4} + dead time {:.4}) of the fitted {} model = {settle_target:.4}",
            fit.dead_time,
            fit.model.model.name()
        ));
    }
    let step = opts.step.unwrap_or(if fit.dy_max > 0.0 { fit.dy_max } else { 1.0 }) * 1.0;
    let duration = (4.0 * settle_target).max(60.0 * ts);
    let p = ((1.2 * settle_target / ts).ceil() as usize).clamp(8, 250);
    let c = ((p as f64 / 5.0).round() as usize).clamp(3, 20).min(p);
    rules.push(format!("p = ceil(1.2 x settling target / Ts) = {p} (within [8, 250]); c = round(p/5) = {c} (within [3, 20])"));
    let fs = 2.0 * std::f64::consts::PI / ts;
    let wo_floor = 12.0 / settle_target;
    let mut wos: Vec<f64> = [10.0, 6.0, 20.0, 40.0].iter().map(|d| fs / d).filter(|w| *w >= wo_floor).collect();
    if wos.is_empty() {
        wos.push(fs / 10.0);
    }
    rules.push(format!("wo from (2 pi/Ts)/{{10, 6, 20, 40}}, kept at or above 3 x the closed-loop bandwidth 4/target = {wo_floor:.4}"));
    let factors: &[f64] =
        if fit.integrating { &[1.0, 1.25, 1.6, 2.5] } else { &[3.0, 1.5, 2.0, 4.5, 6.0, 10.0, 16.0, 25.0, 40.0, 64.0, 1.0] };
    rules.push(if fit.integrating {
        "b0 = the fitted b0 x {1, 1.25, 1.6, 2.5}, tau = the fitted tau (integrating plant: the fit is exact, errors on the high side are the safe ones)".into()
    } else {
        "b0 = the early-response b0 x {1, 1.5, 2, 3, 4.5, 6, 10, 16, 25, 40, 64} (self-regulating: the fit is a lower bound, docs/method.md §9.4); tau = the early-response tau (kept within [2 Ts, 3 x lag]) or the fitted model's lag".into()
    });
    // gamma/lambda on a natural scale: (input change per output change)^2 of the test.
    let scale = if fit.dy_max > 0.0 && fit.du_max > 0.0 { (fit.du_max / fit.dy_max).powi(2) } else { 1.0 };
    let rhos: Vec<f64> = (-4..=3).map(|e| 10f64.powi(e)).collect();
    rules.push(format!("gamma = 1, lambda = 1/(rho x (du/dy)^2) with (du/dy)^2 = {scale:.4e} of the test, rho in 1e-4 .. 1e3"));
    rules.push(format!(
        "each candidate simulated (ESO + MPC, the loop's limits) on a setpoint step of {step:.4} against the fitted {} model; admissible: settles, overshoot <= {} %, only optimal QP steps, no guard clamp, limits kept, total variation <= 3 x the input swing, offset-free; chosen: the calmest (least total variation) among those meeting the target, else the fastest",
        fit.model.model.name(),
        opts.os_max_pct
    ));

    let taus: Vec<f64> = if fit.integrating {
        vec![fit.modified.tau]
    } else {
        let t0 = fit.modified.tau.min(3.0 * lag).max(2.0 * ts);
        if (lag - t0).abs() > 1e-9 * lag {
            vec![t0, lag]
        } else {
            vec![t0]
        }
    };
    let tau_sel = std::cell::Cell::new(taus[0]);
    let make = |factor: f64, wo: f64, rho: f64| MadrpcConfig {
        tau: tau_sel.get(),
        b0: fit.modified.b0 * factor,
        wo,
        p,
        c,
        gamma: 1.0,
        lambda: 1.0 / (rho * scale),
        eps1: 1e5,
        eps2: 1e5,
        max_iter: 200,
        backend: Default::default(),
    };
    let mut tried: Vec<Tried> = Vec::new();
    let eval = |factor: f64, wo: f64, rho: f64, tried: &mut Vec<Tried>| -> Option<(u8, f64, f64)> {
        if let Some(t) =
            tried.iter().find(|t| t.b0_factor == factor && t.wo == wo && t.gamma_over_lambda == rho * scale && t.tau == tau_sel.get())
        {
            return Some(score(&t.check, settle_target));
        }
        let chk = check(fit, setup, &make(factor, wo, rho), step, duration, opts.os_max_pct)?;
        tried.push(Tried { tau: tau_sel.get(), b0_factor: factor, wo, gamma_over_lambda: rho * scale, check: chk });
        Some(score(&chk, settle_target))
    };
    let mut best = (factors[0], wos[0], 10.0);
    let mut best_score = (2u8, f64::INFINITY, f64::INFINITY);
    let consider = |f: f64, w: f64, r: f64, best: &mut (f64, f64, f64), bs: &mut (u8, f64, f64), tried: &mut Vec<Tried>| {
        if let Some(s) = eval(f, w, r, tried) {
            if better(&s, bs) {
                *bs = s;
                *best = (f, w, r);
            }
        }
    };
    // Coordinate search: rho, b0 factor, wo, rho again.
    for &r in &rhos {
        consider(best.0, best.1, r, &mut best, &mut best_score, &mut tried);
    }
    for &f in factors {
        consider(f, best.1, best.2, &mut best, &mut best_score, &mut tried);
    }
    for &w in &wos {
        consider(best.0, w, best.2, &mut best, &mut best_score, &mut tried);
    }
    if taus.len() > 1 {
        let mut best_tau = tau_sel.get();
        for &t in &taus[1..] {
            tau_sel.set(t);
            let before = best_score;
            for &f in factors {
                consider(f, best.1, best.2, &mut best, &mut best_score, &mut tried);
            }
            if better(&best_score, &before) {
                best_tau = t;
            }
        }
        tau_sel.set(best_tau);
    }
    for &r in &rhos {
        consider(best.0, best.1, r, &mut best, &mut best_score, &mut tried);
    }
    let (bf, mut bw, br) = best;
    // Measurement noise: lower wo until the input jitter at rest is within 2 % of the input
    // range (10 % of the test amplitude without magnitude limits), as long as the candidate
    // stays admissible.
    let l = &setup.limits;
    let jitter_limit = match (l.u_min, l.u_max) {
        (Some(a), Some(b)) => 0.02 * (b - a),
        _ => 0.1 * fit.du_max.max(1e-12),
    };
    let mut input_jitter_v = None;
    let mut jitter_limit_v = None;
    if fit.noise_std > 0.0 {
        jitter_limit_v = Some(jitter_limit);
        let mut j = input_jitter(fit, setup, &make(bf, bw, br), fit.noise_std);
        let mut tries = 0;
        while j.is_some_and(|v| v > jitter_limit) && tries < 6 && bw / 1.5 >= wo_floor.min(fs / 40.0) {
            let w2 = bw / 1.5;
            let ok = check(fit, setup, &make(bf, w2, br), step, duration, opts.os_max_pct).is_some_and(|c| c.admissible);
            if !ok && best_score.0 == 0 {
                break;
            }
            bw = w2;
            j = input_jitter(fit, setup, &make(bf, bw, br), fit.noise_std);
            tries += 1;
        }
        rules.push(format!(
            "noise: measurement noise std {:.3e} gives input jitter (RMS of u - u_ss at rest) {:.3e} against the limit {jitter_limit:.3e} (2 % of the input range); wo lowered by 1.5 per try while above it and the candidate stays admissible",
            fit.noise_std,
            j.unwrap_or(f64::NAN)
        ));
        input_jitter_v = j;
    }
    let cfg = make(bf, bw, br);
    let predicted = check(fit, setup, &cfg, step, duration, opts.os_max_pct).unwrap_or(Check {
        t98: None,
        os_pct: f64::NAN,
        tv: f64::NAN,
        u_swing: f64::NAN,
        non_optimal: 0,
        guard_clamps: 0,
        y_violation_max: f64::NAN,
        offset_pct: f64::NAN,
        robust: false,
        admissible: false,
    });
    Tuning {
        madrpc: cfg,
        b0_factor: bf,
        settle_target,
        settle_source,
        step,
        predicted,
        input_jitter: input_jitter_v,
        jitter_limit: jitter_limit_v,
        rules,
        tried,
    }
}
