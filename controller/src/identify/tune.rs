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
    /// Whether the input activity is bounded: total variation at most 3 x the input swing
    /// (part of [`Check::admissible`] at a single or primary operating point only,
    /// docs/method.md §10.3 item 8).
    pub calm: bool,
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
    /// Its simulated closed loop on the check step at the primary operating point (the one
    /// whose fit gave the largest `b0`).
    pub check: Check,
    /// Whether it was also admissible at every other operating point (the other points are
    /// only simulated for a candidate admissible at the primary one, and stop at the first
    /// failure).
    pub all_points: bool,
}

/// One operating point the tuning must work at: a fit (of a step test, or of one stage of a
/// staircase), the loop set-up at that point (`u_ss`, `y0` the level the stage started from)
/// and the setpoint step it is checked with there (signed, output units).
#[derive(Debug, Clone, Copy)]
pub struct OperatingPoint<'a> {
    /// The fit at this point.
    pub fit: &'a Fit,
    /// The loop at this point: its `Ts`, limits, and the rest `u_ss`, `y0` of the point.
    pub setup: LoopSetup,
    /// The check step at this point (output units, signed).
    pub step: f64,
}

/// The chosen tuning simulated at one operating point.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PointCheck {
    /// The operating point's rest input and output.
    pub u_ss: f64,
    /// The operating point's rest output.
    pub y0: f64,
    /// The check step there.
    pub step: f64,
    /// The early-response `b0` and `tau` fitted there.
    pub fit_b0: f64,
    /// The early-response `tau` fitted there.
    pub fit_tau: f64,
    /// The richer model's lag there.
    pub model_lag: f64,
    /// The chosen tuning's check there (`None`: the simulation failed).
    pub check: Option<Check>,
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
    /// Every candidate simulated by the search, each once, in the order of the candidate grid
    /// (not of the search: the result does not depend on it).
    pub tried: Vec<Tried>,
    /// Index (into the operating points given) of the primary point: the largest fitted `b0`.
    pub primary_point: usize,
    /// The chosen tuning at every operating point.
    pub points: Vec<PointCheck>,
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

/// The predicted servo response of one setpoint segment of a loop file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SegmentPrediction {
    /// The segment's start (time units) and its step `r_to - r_from` (output units).
    pub t_start: f64,
    /// The segment's step.
    pub step: f64,
    /// Predicted settling time to 2 % (`None`: it does not settle within the segment).
    pub t98: Option<f64>,
    /// Predicted overshoot, % of the step.
    pub os_pct: f64,
    /// Index (into the operating points) of the point whose model gave this prediction.
    pub point: usize,
}

/// The servo segments of a loop file's schedule: `(t_start, t_end, r_from, r_to)`, from the
/// initial output `y0` (as docs/method.md §8's metrics: a setpoint equal to the previous one
/// opens no servo segment).
fn servo_segments(scenario: &Scenario, y0: f64) -> Vec<(f64, f64, f64, f64)> {
    let mut out = Vec::new();
    let mut r_prev = y0;
    for (i, s) in scenario.setpoints.iter().enumerate() {
        let t_end = scenario.setpoints.get(i + 1).map_or(scenario.duration, |n| n.t);
        if s.r != r_prev {
            out.push((s.t, t_end, r_prev, s.r));
        }
        r_prev = s.r;
    }
    out
}

/// The prediction at several operating points (a staircase, docs/method.md §10.4): each servo
/// segment of the schedule `r_from -> r_to` is simulated — the same step, for the segment's
/// length — against the model of the operating point whose stage is centred nearest the
/// step's middle `(r_from + r_to)/2`, with the step centred on that stage: from `y_c - step/2`
/// under `u_c - step/(2K)` to `y_c + step/2` (`y_c`, `u_c` the stage's middle output and input,
/// `K` its model's gain; an integrating model from the stage's rest). A linearisation at the
/// middle of the step: a non-linear plant's gain and lags change along a step, and the model
/// fitted where the step spends its middle is the one that describes it best (the stage the
/// step starts or ends in over- or under-states the input it needs, and may put it past a
/// limit). With one operating point this is [`predict`]'s segment-by-segment counterpart.
pub fn predict_points(points: &[OperatingPoint], scenario: &Scenario, cfg: &MadrpcConfig) -> Vec<SegmentPrediction> {
    let y0 = points.first().map_or(0.0, |p| p.setup.y0);
    let mid = |p: &OperatingPoint| p.setup.y0 + 0.5 * p.step;
    servo_segments(scenario, y0)
        .into_iter()
        .map(|(t0, t1, from, to)| {
            let centre = 0.5 * (from + to);
            let step = to - from;
            let j = (0..points.len())
                .fold(None, |b: Option<usize>, j| match b {
                    Some(b) if (mid(&points[j]) - centre).abs() >= (mid(&points[b]) - centre).abs() => Some(b),
                    _ => Some(j),
                })
                .unwrap_or(0);
            let p = &points[j];
            let setup = match p.fit.model.model.dc_gain() {
                Some(k) if k != 0.0 && k.is_finite() => {
                    let u_c = p.setup.u_ss + 0.5 * p.fit.du_max.copysign(p.step * k);
                    LoopSetup { u_ss: u_c - 0.5 * step / k, y0: mid(p) - 0.5 * step, ..p.setup }
                }
                _ => p.setup,
            };
            let c = check_model(&p.fit.model, &setup, cfg, step, t1 - t0, f64::INFINITY, 0.0);
            SegmentPrediction { t_start: t0, step, t98: c.and_then(|c| c.t98), os_pct: c.map_or(f64::NAN, |c| c.os_pct), point: j }
        })
        .collect()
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

/// The part of the overshoot bound the measurement noise takes (docs/method.md §10.3 rule 5):
/// the overshoot is measured on the noisy output, whose peak sample can sit `3 sigma` above the
/// plant's, so the noise-free prediction must leave `3 sigma / |step|` (in %) of the bound free.
pub fn noise_margin_pct(noise_std: f64, step: f64) -> f64 {
    if noise_std > 0.0 && step != 0.0 {
        300.0 * noise_std / step.abs()
    } else {
        0.0
    }
}

/// Seed of the noisy nominal check (fixed: the check is deterministic).
const CHECK_NOISE_SEED: u64 = 0x2545_f491_4f6c_dd1d;

/// Simulate one candidate on a setpoint step of `step` against the fitted model, and against
/// its [`perturbations`]: admissible only if the nominal check passes with the overshoot bound
/// less the [`noise_margin_pct`], the same loop with the estimated measurement noise added to
/// the model's output stays on the optimal path without guard clamps, and every perturbed loop
/// still settles with overshoot <= 3 x the limit and only optimal QP steps.
pub fn check(fit: &Fit, setup: &LoopSetup, cfg: &MadrpcConfig, step: f64, duration: f64, os_max_pct: f64) -> Option<Check> {
    check_at(fit, setup, cfg, step, duration, os_max_pct, true)
}

/// [`check`], with the robustness margins of the perturbed models and the bound on input
/// activity, or without them (the other operating points of a staircase, docs/method.md §10.3
/// item 8: the plant's own variation, measured, takes the place of the margins there, and a
/// lightly damped point may take more input activity to damp than the calm rule allows).
pub(crate) fn check_at(
    fit: &Fit,
    setup: &LoopSetup,
    cfg: &MadrpcConfig,
    step: f64,
    duration: f64,
    os_max_pct: f64,
    margins: bool,
) -> Option<Check> {
    let os_nominal = os_max_pct - noise_margin_pct(fit.noise_std, step);
    let mut c = check_model(&fit.model, setup, cfg, step, duration, os_nominal, 0.0)?;
    // The bound on input activity holds at a single or the primary operating point only.
    c.admissible &= c.calm || !margins;
    if c.admissible && fit.noise_std > 0.0 {
        let n = check_model(&fit.model, setup, cfg, step, duration, os_max_pct, fit.noise_std)?;
        if n.non_optimal > 0 || n.guard_clamps > 0 {
            c.admissible = false;
            c.robust = false;
        }
    }
    if c.admissible && margins {
        for m in perturbations(&fit.model).iter() {
            let p = check_model(m, setup, cfg, step, duration * 1.5, os_max_pct, 0.0)?;
            if !(p.t98.is_some() && p.os_pct <= 3.0 * os_max_pct && p.non_optimal == 0 && p.offset_pct <= 0.5) {
                c.admissible = false;
                c.robust = false;
                break;
            }
        }
    }
    Some(c)
}

/// One candidate against one model, with measurement noise of standard deviation `noise_std`
/// on its output (0: none; a fixed seed). Its `admissible` is every rule of docs/method.md
/// §10.3 item 5 on this model but the bound on input activity, which is [`Check::calm`]
/// ([`check`] requires both).
pub fn check_model(
    model: &FittedModel,
    setup: &LoopSetup,
    cfg: &MadrpcConfig,
    step: f64,
    duration: f64,
    os_max_pct: f64,
    noise_std: f64,
) -> Option<Check> {
    let sc = check_scenario(setup, step, duration, cfg);
    let mut plant = ModelPlant::new(model, setup.ts, setup.u_ss, setup.y0);
    if noise_std > 0.0 {
        plant = plant.with_noise(noise_std, CHECK_NOISE_SEED);
    }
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
        calm,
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

/// The ordering of candidates at one point: admissible first; then `max(t98, target)` (meeting
/// the target is enough), then the input's total variation (the calmest of those meeting it);
/// an inadmissible candidate ranks by how badly it fails.
fn score(c: &Check, target: f64) -> (u8, f64, f64) {
    if c.admissible {
        (0, c.t98.unwrap_or(f64::INFINITY).max(target), c.tv)
    } else {
        (1, c.t98.unwrap_or(1e12) + c.os_pct * target, c.tv)
    }
}

/// The score of a candidate over the operating points (lower is better): admissible at every
/// point first, then the fewest points where it is not, then the worst point's [`score`].
/// Compared exactly (`f64::total_cmp`), so the order of candidates is total and the search's
/// result does not depend on the order in which candidates are simulated.
type Key = (u8, usize, f64, f64);

fn key_cmp(a: &Key, b: &Key) -> std::cmp::Ordering {
    a.0.cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.total_cmp(&b.2)).then(a.3.total_cmp(&b.3))
}

/// A position in the candidate grid: indices into the `tau`, `b0`-factor, `wo` and `rho` axes
/// (each sorted ascending).
type Cell = [usize; 4];

/// Indices `0, 3, 6, …` and the last one: the coarse grid of one axis (docs/method.md §10.3).
fn coarse(n: usize) -> Vec<usize> {
    let mut v: Vec<usize> = (0..n).step_by(3).collect();
    if n > 0 && v.last() != Some(&(n - 1)) {
        v.push(n - 1);
    }
    v
}

/// Simulate one candidate at the operating points (docs/method.md §10.3): at the primary one
/// first; only if it is admissible there, at every other one. Returns its [`Key`], the
/// primary check, and whether every point was admissible.
fn evaluate(
    points: &[OperatingPoint],
    primary: usize,
    cfg: &MadrpcConfig,
    duration: f64,
    target: f64,
    os_max: f64,
) -> Option<(Key, Check, bool)> {
    let p = &points[primary];
    let c0 = check(p.fit, &p.setup, cfg, p.step, duration, os_max)?;
    let margins = points.len() == 1;
    let s0 = score(&c0, target);
    if !c0.admissible {
        return Some(((1, points.len(), s0.1, s0.2), c0, false));
    }
    let mut worst = s0;
    let mut failed = 0;
    for (j, q) in points.iter().enumerate() {
        if j == primary {
            continue;
        }
        let s = match check_at(q.fit, &q.setup, cfg, q.step, duration, os_max, margins) {
            Some(c) => score(&c, target),
            None => (2, f64::INFINITY, f64::INFINITY),
        };
        if s.0 != 0 {
            failed += 1;
        }
        if s.0.cmp(&worst.0).then(s.1.total_cmp(&worst.1)).then(s.2.total_cmp(&worst.2)).is_gt() {
            worst = s;
        }
    }
    Some(((u8::from(failed > 0), failed, worst.1, worst.2), c0, failed == 0))
}

/// Choose the tuning from one fit (docs/method.md §10.3): [`tune_points`] at one operating
/// point, the check step [`TuneOptions::step`] or the test's largest output deviation.
pub fn tune(fit: &Fit, setup: &LoopSetup, opts: &TuneOptions) -> Tuning {
    let step = opts.step.unwrap_or(if fit.dy_max > 0.0 { fit.dy_max } else { 1.0 });
    tune_points(&[OperatingPoint { fit, setup: *setup, step }], opts)
}

/// Choose the tuning that works at every operating point (docs/method.md §10.3): `b0` and
/// `tau` from the point whose early-response `b0` is the largest (the safe side of §9.9 at
/// every other point), the settling target from the slowest point, and a deterministic search
/// over a fixed candidate grid (a coarse grid, then steepest descent over the neighbours in
/// the full grid) in which every candidate is simulated at every point.
///
/// # Panics
/// If `points` is empty.
pub fn tune_points(points: &[OperatingPoint], opts: &TuneOptions) -> Tuning {
    assert!(!points.is_empty(), "tune_points needs at least one operating point");
    // A stage shortened at the end of the range moves the input little, so its early window
    // is too short to fit b0 from; such points are checked but do not give b0.
    // An early-response tau below half a sample (its search range starts at Ts/4, docs/method.md
    // §10.2) is no fit of a lag: the samples of the early window cannot resolve it (a fast
    // stage, or one that started from a level still settling), and its b0 is no plant gain.
    let full = points.iter().map(|q| q.fit.du_max).fold(0.0f64, f64::max);
    let tau_floor = 0.5 * points[0].setup.ts;
    let shaped = |j: usize| points[j].fit.du_max >= 0.5 * full && points[j].fit.modified.tau > tau_floor;
    // And a b0 more than twice the median of the others' is an outlier of the same kind (a
    // stage whose early window caught the tail of the one before: on the CSTR, before the
    // stages settled to 0.2 %, one gave 0.155 where the others gave 0.039-0.060).
    let mut b0s: Vec<f64> = (0..points.len()).filter(|&j| shaped(j)).map(|j| points[j].fit.modified.b0).collect();
    b0s.sort_by(f64::total_cmp);
    let median = if b0s.is_empty() { f64::INFINITY } else { 0.5 * (b0s[(b0s.len() - 1) / 2] + b0s[b0s.len() / 2]) };
    let eligible = |j: usize| shaped(j) && points[j].fit.modified.b0 <= 2.0 * median;
    let primary = (0..points.len())
        .filter(|&j| eligible(j))
        .fold(None, |b: Option<usize>, j| match b {
            Some(b) if points[j].fit.modified.b0 <= points[b].fit.modified.b0 => Some(b),
            _ => Some(j),
        })
        .unwrap_or(0);
    let fit = points[primary].fit;
    let setup = points[primary].setup;
    let step = points[primary].step;
    let ts = setup.ts;
    let mut rules = Vec::new();
    if points.len() > 1 {
        rules.push(format!(
            "{} operating points: b0 and tau from point {primary} (the largest early-response b0 among the points whose input moved at least half the largest stage, {:.4e}: errors of b0 on the high side are the safe ones, docs/method.md §9.9), settling target from the slowest point, every candidate simulated at every point",
            points.len(),
            fit.modified.b0
        ));
    }
    let lag = fit.model.model.lag();
    let slowest = points.iter().map(|q| q.fit.model.model.lag() + q.fit.dead_time).fold(0.0f64, f64::max);
    let slowest_lag = points.iter().map(|q| q.fit.model.model.lag()).fold(0.0f64, f64::max);
    let (settle_target, settle_source) = match opts.settle {
        Some(s) => (s, "given"),
        None => ((2.0 * slowest).max(10.0 * ts), "default"),
    };
    if settle_source == "default" {
        rules.push(format!(
            "settling target = 2 x (lag + dead time) of the fitted model (the slowest operating point) = 2 x {slowest:.4} = {settle_target:.4}, at least 10 Ts"
        ));
    }
    // Several operating points: a longer window (6 x the target), since the slowest point
    // decides and must also end offset-free within it.
    let duration = (if points.len() > 1 { 6.0 } else { 4.0 } * settle_target).max(60.0 * ts);
    let p = ((1.2 * settle_target / ts).ceil() as usize).clamp(8, 250);
    let c = ((p as f64 / 5.0).round() as usize).clamp(3, 20).min(p);
    rules.push(format!("p = ceil(1.2 x settling target / Ts) = {p} (within [8, 250]); c = round(p/5) = {c} (within [3, 20])"));
    let fs = 2.0 * std::f64::consts::PI / ts;
    let wo_floor = 12.0 / settle_target;
    let mut wos: Vec<f64> = [40.0, 20.0, 10.0, 6.0].iter().map(|d| fs / d).filter(|w| *w >= wo_floor).collect();
    if wos.is_empty() {
        wos.push(fs / 10.0);
    }
    rules.push(format!("wo from (2 pi/Ts)/{{40, 20, 10, 6}}, kept at or above 3 x the closed-loop bandwidth 4/target = {wo_floor:.4}"));
    let factors: &[f64] =
        if fit.integrating { &[1.0, 1.25, 1.6, 2.5] } else { &[1.0, 1.5, 2.0, 3.0, 4.5, 6.0, 10.0, 16.0, 25.0, 40.0, 64.0] };
    rules.push(if fit.integrating {
        "b0 = the fitted b0 x {1, 1.25, 1.6, 2.5}, tau = the fitted tau (integrating plant: the fit is exact, errors on the high side are the safe ones)".into()
    } else {
        "b0 = the early-response b0 x {1, 1.5, 2, 3, 4.5, 6, 10, 16, 25, 40, 64} (self-regulating: the fit is a lower bound, docs/method.md §9.4); tau = the early-response tau (kept within [2 Ts, 3 x lag]) or the fitted model's lag (several points: or the slowest point's lag)".into()
    });
    // gamma/lambda on a natural scale: (input change per output change)^2 of the test.
    let scale = if fit.dy_max > 0.0 && fit.du_max > 0.0 { (fit.du_max / fit.dy_max).powi(2) } else { 1.0 };
    let rhos: Vec<f64> = (-4..=3).map(|e| 10f64.powi(e)).collect();
    rules.push(format!("gamma = 1, lambda = 1/(rho x (du/dy)^2) with (du/dy)^2 = {scale:.4e} of the test, rho in 1e-4 .. 1e3"));
    rules.push(format!(
        "each candidate simulated (ESO + MPC, the loop's limits) on a setpoint step of {step:.4} against the fitted {} model (and the check step of every other operating point against its own model); admissible: settles, overshoot <= {} % less 3 x the noise std / |step| (and the loop with the noise added stays on the optimal path), only optimal QP steps, no guard clamp, limits kept, total variation <= 3 x the input swing, offset-free, robust to the perturbed models (several points: these two at the primary point only); chosen: the calmest (least total variation) among those meeting the target, else the fastest; at several points the worst point decides",
        fit.model.model.name(),
        opts.os_max_pct
    ));
    let taus: Vec<f64> = if fit.integrating {
        vec![fit.modified.tau]
    } else {
        let t0 = fit.modified.tau.min(3.0 * lag).max(2.0 * ts);
        let mut v = vec![t0, lag];
        // Several operating points: also the slowest point's lag, the slowest dynamics the
        // loop meets (on the CSTR the lightly damped points near the Hopf point).
        if points.len() > 1 {
            v.push(slowest_lag);
        }
        v.sort_by(f64::total_cmp);
        v.dedup_by(|a, b| (*a - *b).abs() <= 1e-9 * b.abs());
        v
    };
    let make = |cell: &Cell, wo: f64| MadrpcConfig {
        tau: taus[cell[0]],
        b0: fit.modified.b0 * factors[cell[1]],
        wo,
        p,
        c,
        gamma: 1.0,
        lambda: 1.0 / (rhos[cell[3]] * scale),
        eps1: 1e5,
        eps2: 1e5,
        max_iter: 200,
        backend: Default::default(),
    };
    let sizes = [taus.len(), factors.len(), wos.len(), rhos.len()];
    rules.push(format!(
        "search: the coarse grid (every third value of each axis and its last: {} candidates), then steepest descent over the neighbours (one step along one axis) in the full grid until no neighbour scores better; scores compared exactly, ties to the lower grid position: deterministic and independent of the order of simulation",
        sizes.iter().map(|n| coarse(*n).len()).product::<usize>()
    ));
    let mut cache: BTreeMap<Cell, Option<(Key, Check, bool)>> = BTreeMap::new();
    let mut eval = |cell: Cell| -> Option<Key> {
        cache
            .entry(cell)
            .or_insert_with(|| evaluate(points, primary, &make(&cell, wos[cell[2]]), duration, settle_target, opts.os_max_pct))
            .as_ref()
            .map(|e| e.0)
    };
    let unset: Key = (3, usize::MAX, f64::INFINITY, f64::INFINITY);
    let better = |a: &(Key, Cell), b: &(Key, Cell)| key_cmp(&a.0, &b.0).then(a.1.cmp(&b.1)).is_lt();
    let mut best: (Key, Cell) = (unset, [0; 4]);
    for &a in &coarse(sizes[0]) {
        for &b in &coarse(sizes[1]) {
            for &w in &coarse(sizes[2]) {
                for &r in &coarse(sizes[3]) {
                    let cell = [a, b, w, r];
                    let k = eval(cell).unwrap_or(unset);
                    if better(&(k, cell), &best) {
                        best = (k, cell);
                    }
                }
            }
        }
    }
    for _ in 0..64 {
        let mut next = best;
        for axis in 0..4 {
            for up in [false, true] {
                let mut cell = best.1;
                if up && cell[axis] + 1 < sizes[axis] {
                    cell[axis] += 1;
                } else if !up && cell[axis] > 0 {
                    cell[axis] -= 1;
                } else {
                    continue;
                }
                let k = eval(cell).unwrap_or(unset);
                if better(&(k, cell), &next) {
                    next = (k, cell);
                }
            }
        }
        if next.1 == best.1 {
            break;
        }
        best = next;
    }
    let best_cell = best.1;
    let mut bw = wos[best_cell[2]];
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
        let mut j = input_jitter(fit, &setup, &make(&best_cell, bw), fit.noise_std);
        let mut tries = 0;
        while j.is_some_and(|v| v > jitter_limit) && tries < 6 && bw / 1.5 >= wo_floor.min(fs / 40.0) {
            let w2 = bw / 1.5;
            let ok = evaluate(points, primary, &make(&best_cell, w2), duration, settle_target, opts.os_max_pct).is_some_and(|e| e.2);
            if !ok && best.0 .0 == 0 {
                break;
            }
            bw = w2;
            j = input_jitter(fit, &setup, &make(&best_cell, bw), fit.noise_std);
            tries += 1;
        }
        rules.push(format!(
            "noise: measurement noise std {:.3e} gives input jitter (RMS of u - u_ss at rest) {:.3e} against the limit {jitter_limit:.3e} (2 % of the input range); wo lowered by 1.5 per try while above it and the candidate stays admissible",
            fit.noise_std,
            j.unwrap_or(f64::NAN)
        ));
        input_jitter_v = j;
    }
    let cfg = make(&best_cell, bw);
    let failed = Check {
        t98: None,
        os_pct: f64::NAN,
        tv: f64::NAN,
        u_swing: f64::NAN,
        non_optimal: 0,
        guard_clamps: 0,
        y_violation_max: f64::NAN,
        offset_pct: f64::NAN,
        calm: false,
        robust: false,
        admissible: false,
    };
    let point_checks: Vec<PointCheck> = points
        .iter()
        .enumerate()
        .map(|(j, q)| PointCheck {
            u_ss: q.setup.u_ss,
            y0: q.setup.y0,
            step: q.step,
            fit_b0: q.fit.modified.b0,
            fit_tau: q.fit.modified.tau,
            model_lag: q.fit.model.model.lag(),
            check: check_at(q.fit, &q.setup, &cfg, q.step, duration, opts.os_max_pct, j == primary),
        })
        .collect();
    let mut predicted = point_checks[primary].check.unwrap_or(failed);
    // Admissible means admissible at every point.
    predicted.admissible = point_checks.iter().all(|q| q.check.is_some_and(|c| c.admissible));
    let tried = cache
        .into_iter()
        .filter_map(|(cell, e)| {
            e.map(|(_, chk, all)| Tried {
                tau: taus[cell[0]],
                b0_factor: factors[cell[1]],
                wo: wos[cell[2]],
                gamma_over_lambda: rhos[cell[3]] * scale,
                check: chk,
                all_points: all,
            })
        })
        .collect();
    Tuning {
        madrpc: cfg,
        b0_factor: factors[best_cell[1]],
        settle_target,
        settle_source,
        step,
        predicted,
        input_jitter: input_jitter_v,
        jitter_limit: jitter_limit_v,
        rules,
        tried,
        primary_point: primary,
        points: point_checks,
    }
}

/// The operating points of a staircase's stage fits (docs/method.md §10.3): each stage's rest
/// level (`u_from`, its `y0`) and, as its check step, its own output change with its sign but
/// at least half the largest stage's (a shortened last stage is checked on a step of the size
/// of the others, not on a sliver whose final offset is lost in rounding).
///
/// A stage shortened at the end of the range (its input moved less than half the largest
/// stage's) is not an operating point: its record is too short for a model that holds over a
/// step of the others' size (on the CSTR the 0.6 L/min top stage fitted a model no tuning
/// passed, and "no candidate met every rule"); the full stage next to it covers that range.
pub fn operating_points<'a>(stages: &'a [super::fit::StageFit], ts: f64, limits: shared_types::Limits) -> Vec<OperatingPoint<'a>> {
    let largest = stages.iter().map(|s| s.step().abs()).fold(0.0f64, f64::max);
    let full = stages.iter().map(|s| s.fit.du_max).fold(0.0f64, f64::max);
    stages
        .iter()
        .filter(|s| s.fit.du_max >= 0.5 * full)
        .map(|s| OperatingPoint {
            fit: &s.fit,
            setup: LoopSetup { ts, limits, u_ss: s.stage.u_from, y0: s.fit.y0 },
            step: s.step().signum() * s.step().abs().max(0.5 * largest),
        })
        .collect()
}

/// No sustained oscillation or drift, measured (docs/method.md §10.4): the start times of the
/// setpoint segments of `scenario` (from one setpoint change to the next, input disturbances
/// and parameter events included) during whose last quarter — the last quarter of the time
/// since the segment's last change, its setpoint or a later event — the output leaves the
/// band of 2 % of the segment's step around its setpoint. Empty when every segment ends
/// settled. The first step is from the initial output.
pub fn segments_not_settled_at_end(scenario: &Scenario, trace: &crate::trace::Trace) -> Vec<f64> {
    let mut out = Vec::new();
    // The first step is from the initial output (a setpoint at t = 0 is already the first
    // row's `r`, and a zero step would leave no band at all).
    let mut r_prev = trace.rows.first().map(|r| r.y).unwrap_or(0.0);
    for (i, s) in scenario.setpoints.iter().enumerate() {
        let t_end = scenario.setpoints.get(i + 1).map_or(scenario.duration, |n| n.t);
        let band = 0.02 * (s.r - r_prev).abs().max(1e-12);
        r_prev = s.r;
        let last_change = scenario.events.iter().map(|e| e.t).filter(|t| *t >= s.t && *t < t_end).fold(s.t, f64::max);
        let t_from = t_end - 0.25 * (t_end - last_change);
        if trace.rows.iter().filter(|r| r.t >= t_from && r.t < t_end).any(|r| (r.y - s.r).abs() > band) {
            out.push(s.t);
        }
    }
    out
}
