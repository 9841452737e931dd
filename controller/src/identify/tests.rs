//! Identification on plants with known answers (docs/method.md §10).

use super::*;
use crate::config::LoopSetup;
use crate::control::Controller;
use crate::metrics::{self, Segment};
use shared_types::{Limits, Plant, Scenario};

fn experiment(ts: f64, u_ss: f64, limits: Limits, du: f64, max_samples: usize) -> Experiment {
    Experiment::new(ExperimentConfig {
        ts,
        u_ss,
        limits,
        signal: Signal::Step,
        du,
        y_min: limits.y_min,
        y_max: limits.y_max,
        baseline_samples: 20,
        max_samples,
        prbs_hold: 5,
        span: None,
    })
}

fn builtin(name: &str) -> (Scenario, Box<dyn Plant>) {
    let lp = plant_process::scenarios::builtin(name).unwrap();
    let plant = lp.build().unwrap();
    (lp.scenario, plant)
}

fn identify_builtin(sc: &Scenario, plant: &mut dyn Plant) -> (Record, Fit) {
    let du = ExperimentConfig::default_du(sc.u_ss, &sc.limits);
    let mut e = experiment(sc.ts, sc.u_ss, sc.limits, du, sc.n_samples());
    let rec = experiment::run_in_process(plant, &mut e, sc.n_samples() * 3);
    assert!(matches!(e.end(), Some(TestEnd::Settled { .. }) | Some(TestEnd::MaxDuration { .. })), "{:?}", e.end());
    let f = fit(&rec).unwrap();
    (rec, f)
}

/// A plant that *is* the modified plant: the fit recovers `b0`, `tau` to 1e-6.
#[test]
fn modified_plant_is_recovered_exactly() {
    let (b0, tau, ts) = (1.7, 0.6, 0.05);
    let m = FittedModel { model: ModelKind::Modified { b0, tau }, delay_samples: 0 };
    let mut plant = ModelPlant::new(&m, ts, 0.5, 2.0);
    let limits = Limits { u_min: Some(-5.0), u_max: Some(5.0), du_min: Some(-0.2), du_max: Some(0.2), ..Default::default() };
    let mut e = experiment(ts, 0.5, limits, 1.0, 400);
    let rec = experiment::run_in_process(&mut plant, &mut e, 2000);
    let f = fit(&rec).unwrap();
    assert!(f.integrating);
    assert!((f.modified.b0 - b0).abs() <= 1e-6 * b0, "b0 {}", f.modified.b0);
    assert!((f.modified.tau - tau).abs() <= 1e-6 * tau, "tau {}", f.modified.tau);
    assert_eq!(f.noise_std, 0.0);
    assert_eq!(f.model.delay_samples, 0);
    // The input respected the rate limit at every sample, from u_ss.
    let mut prev = 0.5;
    for u in &rec.u {
        assert!((u - prev).abs() <= 0.2 + 1e-12);
        prev = *u;
    }
}

/// The DC motor `K/(s(Ts+1))` is exactly a modified plant: `b0 = K/T`, `tau = T` within 1 %.
#[test]
fn dc_motor_b0_tau_within_one_percent() {
    let (sc, mut plant) = builtin("dcmotor");
    let (_, f) = identify_builtin(&sc, plant.as_mut());
    assert!(f.integrating);
    let (b0, tau) = (2.5 / 0.9, 0.9);
    assert!((f.modified.b0 / b0 - 1.0).abs() < 0.01, "b0 {}", f.modified.b0);
    assert!((f.modified.tau / tau - 1.0).abs() < 0.01, "tau {}", f.modified.tau);
}

/// Measurement noise: std 1 % of the response. The fit stays within 5 % (b0) and 5 % (tau) of
/// the noise-free values, and the noise estimate within 25 % of the true std.
#[test]
fn noisy_measurement_fit_stays_within_band() {
    let (b0, tau, ts) = (2.0, 0.8, 0.05);
    let m = FittedModel { model: ModelKind::Modified { b0, tau }, delay_samples: 0 };
    let limits = Limits { u_min: Some(-10.0), u_max: Some(10.0), du_min: Some(-1.0), du_max: Some(1.0), ..Default::default() };
    // Response after ~6 s of a unit step is ~ b0 tau t = 9.6; noise 0.05.
    let std = 0.05;
    let mut plant = ModelPlant::new(&m, ts, 0.0, 0.0).with_noise(std, 12345);
    let mut e = experiment(ts, 0.0, limits, 1.0, 120);
    let rec = experiment::run_in_process(&mut plant, &mut e, 400);
    let f = fit(&rec).unwrap();
    assert!(f.integrating);
    assert!((f.modified.b0 / b0 - 1.0).abs() < 0.05, "b0 {}", f.modified.b0);
    assert!((f.modified.tau / tau - 1.0).abs() < 0.05, "tau {}", f.modified.tau);
    assert!((f.noise_std / std - 1.0).abs() < 0.25, "noise {}", f.noise_std);
}

/// A test whose `du` would carry `y` above `y_max` is aborted; the input returns to `u_ss`
/// within the rate limit and the experiment ends there.
#[test]
fn output_guard_aborts_and_ramps_back_at_the_rate_limit() {
    let ts = 0.1;
    let m = FittedModel { model: ModelKind::Fopdt { k: 2.0, t1: 1.0 }, delay_samples: 2 };
    let mut plant = ModelPlant::new(&m, ts, 1.0, 5.0);
    let limits =
        Limits { u_min: Some(0.0), u_max: Some(3.0), du_min: Some(-0.05), du_max: Some(0.05), y_max: Some(6.0), ..Default::default() };
    // Steady state of the test would be 5 + 2 x 1 = 7 > 6.
    let mut e = experiment(ts, 1.0, limits, 1.0, 1000);
    let rec = experiment::run_in_process(&mut plant, &mut e, 5000);
    let Some(TestEnd::GuardAbort { k, y }) = e.end() else { panic!("not aborted: {:?}", e.end()) };
    assert!(y > 6.0 && k > 20);
    assert!(e.finished());
    assert_eq!(*rec.u.last().unwrap(), 1.0);
    let mut prev = 1.0;
    for (i, u) in rec.u.iter().enumerate() {
        assert!((u - prev).abs() <= 0.05 + 1e-12, "rate at {i}");
        if i > k {
            assert!(*u <= prev + 1e-12, "the input moves back towards u_ss after the abort");
        }
        prev = *u;
    }
    // The output never went far past the guard: the peak is bounded by what was in the pipe.
    let peak = rec.y.iter().fold(f64::NEG_INFINITY, |a, b| a.max(*b));
    assert!(peak < 6.5, "peak {peak}");
}

/// Run the tuned loop on the real plant over the loop file's own schedule and check what the
/// issue asks: limits kept, offset-free, every servo segment settles, overshoot bounded.
fn tuned_loop_works(
    name: &str,
    sc: &Scenario,
    plant: &mut dyn Plant,
    f: &Fit,
    servo_checked: usize,
) -> (Tuning, crate::metrics::Metrics, crate::metrics::Metrics) {
    let first_step = sc.setpoints.first().map(|s| s.r - plant.output());
    let setup = LoopSetup { ts: sc.ts, limits: sc.limits, u_ss: sc.u_ss, y0: f.y0 };
    let t = tune(f, &setup, &TuneOptions { step: first_step, ..Default::default() });
    for tr in &t.tried {
        eprintln!(
            "  tau {:.3} f {:5.2} wo {:6.3} g/l {:9.3e}: t98 {:?} os {:.2} tv {:.3} swing {:.3} nonopt {} off {:.3} robust {} adm {}",
            tr.tau,
            tr.b0_factor,
            tr.wo,
            tr.gamma_over_lambda,
            tr.check.t98,
            tr.check.os_pct,
            tr.check.tv,
            tr.check.u_swing,
            tr.check.non_optimal,
            tr.check.offset_pct,
            tr.check.robust,
            tr.check.admissible
        );
    }
    // The CSTR identified at one point is fitted as lightly damped (zeta 0.29), and no
    // candidate passes the robustness margins of docs/method.md §10.3 there: the best one is
    // written with a warning, and checked here on the real plant like the others.
    if name != "cstr" {
        assert!(t.predicted.admissible, "{name}: no admissible candidate: {:?}", t.predicted);
    }
    let mut cfg_sc = sc.clone();
    cfg_sc.controller.insert(
        "madrpc".into(),
        match toml::Value::try_from(&t.madrpc).unwrap() {
            toml::Value::Table(t) => t,
            _ => unreachable!(),
        },
    );
    let predicted = tune::predict(f, &cfg_sc, &t.madrpc).unwrap();
    let mut c = crate::Madrpc::new(t.madrpc.clone(), LoopSetup { y0: plant.output(), ..setup }).unwrap();
    let trace = crate::sim::run_with(&cfg_sc, plant, &mut c).unwrap();
    let m = metrics::compute(&cfg_sc, "madrpc", &trace);
    assert!(m.audit.u_violation_max <= 1e-9 && m.audit.du_violation_max <= 1e-9 && m.audit.guard_clamps == 0, "{name}: {:?}", m.audit);
    let last = trace.rows.last().unwrap();
    let scale = sc.setpoints.iter().map(|s| s.r.abs()).fold(0.0, f64::max).max(1e-9);
    assert!((last.y - last.r).abs() <= 0.01 * scale, "{name}: offset {} at the end", last.y - last.r);
    let servo = |m: &crate::metrics::Metrics| -> Vec<(Option<f64>, f64)> {
        m.segments
            .iter()
            .filter_map(|s| match s {
                Segment::Servo { t98, os_pct, .. } => Some((*t98, *os_pct)),
                _ => None,
            })
            .collect()
    };
    for ((t98, os_pct), (p98, _)) in servo(&m).into_iter().zip(servo(&predicted)).take(servo_checked) {
        let t98 = t98.unwrap_or_else(|| panic!("{name}: a servo segment never settles"));
        assert!(os_pct <= 5.0, "{name}: overshoot {os_pct}");
        // Settles within the predicted time ± 25 % (the issue's criterion), one sample of slack.
        let p98 = p98.unwrap();
        assert!((t98 - p98).abs() <= 0.25 * p98 + sc.ts, "{name}: t98 {t98}, predicted {p98}");
    }
    (t, predicted, m)
}

#[test]
fn dc_motor_tuning_closes_the_loop() {
    let (sc, mut plant) = builtin("dcmotor");
    let (_, f) = identify_builtin(&sc, plant.as_mut());
    let (_, mut plant) = builtin("dcmotor");
    tuned_loop_works("dcmotor", &sc, plant.as_mut(), &f, usize::MAX);
}

#[test]
fn gf_tuning_closes_the_loop() {
    let (sc, mut plant) = builtin("gf");
    let (_, f) = identify_builtin(&sc, plant.as_mut());
    assert!(!f.integrating);
    let (_, mut plant) = builtin("gf");
    let (t, _, _) = tuned_loop_works("gf", &sc, plant.as_mut(), &f, usize::MAX);
    assert!(t.b0_factor > 1.0, "a lag-dominated plant needs b0 above the early-response fit");
}

#[test]
fn gr_tuning_closes_the_loop() {
    let (sc, mut plant) = builtin("gr");
    let (_, f) = identify_builtin(&sc, plant.as_mut());
    assert!(!f.integrating);
    assert!(f.dead_time > 0.0, "the inverse response shows as dead time");
    let (_, mut plant) = builtin("gr");
    tuned_loop_works("gr", &sc, plant.as_mut(), &f, usize::MAX);
}

#[test]
fn cstr_tuning_closes_the_loop() {
    let (sc, mut plant) = builtin("cstr");
    let (_, f) = identify_builtin(&sc, plant.as_mut());
    assert!(f.modified.b0 > 0.0, "more coolant raises CA: b0 > 0");
    let (_, mut plant) = builtin("cstr");
    // The CSTR is non-linear: identified at its initial operating point (CA = 0.0985), the
    // tuning is checked on the first setpoint step from there (to 0.11); limits and the final
    // offset over the whole schedule. The full schedule needs `--signal staircase`
    // (`cstr_staircase_tuning_holds_over_the_full_schedule`, docs/method.md §10.5).
    tuned_loop_works("cstr", &sc, plant.as_mut(), &f, 1);
}

#[test]
fn transfer_function_with_dead_time_is_found_and_tuned() {
    let text = r#"
name = "tf-delay"
ts = 0.1
duration = 30.0
u_ss = 0.0
[plant]
model = "transfer_function"
num = [2.0]
den = [3.0, 4.0, 1.0]
delay = 0.8
[limits]
u_min = -2.0
u_max = 2.0
du_min = -0.2
du_max = 0.2
[[setpoints]]
t = 0.0
r = 1.0
[[setpoints]]
t = 15.0
r = 0.5
"#;
    let lp = plant_process::scenarios::from_toml_str(text, "test").unwrap();
    let sc = lp.scenario.clone();
    let mut plant = lp.build().unwrap();
    let (_, f) = identify_builtin(&sc, plant.as_mut());
    assert!(!f.integrating);
    assert!((f.dead_time - 0.8).abs() <= 0.1 + 1e-9, "dead time {} in {:?}", f.dead_time, f.model);
    let mut plant = lp.build().unwrap();
    tuned_loop_works("tf-delay", &sc, plant.as_mut(), &f, usize::MAX);
}

#[test]
fn csv_record_round_trip() {
    let text =
        "t,u,y\n0,1,2\n0.1,1,2\n0.2,2,2\n0.3,2,2.5\n0.4,2,3\n0.5,2,3.2\n0.6,2,3.3\n0.7,2,3.4\n0.8,2,3.4\n0.9,2,\n1.0,2,3.4\n1.1,2,3.4\n";
    let r = Record::from_csv(text, 0.1, None).unwrap();
    assert_eq!(r.u_ss, 1.0);
    assert_eq!(r.u.len(), 12);
    assert!(r.y[9].is_nan());
    assert!(Record::from_csv("t,x\n0,1\n", 0.1, None).unwrap_err().to_string().contains("`u`"));
}

/// The output range a staircase covers for a loop file: its setpoints and the output at rest.
fn setpoint_span(sc: &Scenario, y0: f64) -> (f64, f64) {
    sc.setpoints.iter().fold((y0, y0), |(lo, hi), s| (lo.min(s.r), hi.max(s.r)))
}

fn oscillating_segment(sc: &Scenario, trace: &crate::trace::Trace) -> Option<f64> {
    tune::segments_not_settled_at_end(sc, trace).first().copied()
}

/// The CSTR over its full schedule (docs/method.md §10.5): a staircase across the setpoint
/// range within the input limits, every stage fitted (near the Hopf point as a lightly damped
/// model), a tuning admissible at every operating point; on the real, non-linear plant every
/// setpoint step settles with overshoot <= 5 % and within its predicted time (per operating
/// point, [`tune::predict_points`]) +-25 %, every setpoint segment ends settled (no sustained
/// oscillation: its last quarter within 2 % of its step), limits kept, offset-free; and the
/// loop file's hand tuning, run the same way, is at most 1.25 x faster on the slowest step and
/// on the mean step.
#[test]
fn cstr_staircase_tuning_holds_over_the_full_schedule() {
    let (sc, mut plant) = builtin("cstr");
    let y0 = plant.output();
    let du = ExperimentConfig::default_du(sc.u_ss, &sc.limits);
    let mut e = Experiment::new(ExperimentConfig {
        signal: Signal::Staircase,
        span: Some(setpoint_span(&sc, y0)),
        ..*experiment(sc.ts, sc.u_ss, sc.limits, du, sc.n_samples()).config()
    });
    let rec = experiment::run_in_process(plant.as_mut(), &mut e, sc.n_samples() * 2);
    assert!(matches!(e.end(), Some(TestEnd::Settled { .. })), "{:?}", e.end());
    let stages = e.stages().to_vec();
    // Limits at every sample, the staircase reached both ends of the range.
    let mut prev = sc.u_ss;
    for u in &rec.u {
        assert!(*u >= 80.0 && *u <= 115.0 && (u - prev).abs() <= 1.0 + 1e-12, "u {u} after {prev}");
        prev = *u;
    }
    let fits: Vec<StageFit> = fit_stages(&rec, &stages).into_iter().map(|f| f.unwrap()).collect();
    // The noise is the baseline's at every stage (the plant is noise-free), not the spread of
    // the previous stage's settling tail.
    assert!(fits[0].fit.noise_std < 1e-12, "baseline noise {}", fits[0].fit.noise_std);
    assert!(fits.iter().all(|f| f.fit.noise_std == fits[0].fit.noise_std && f.fit.noise_source == fits[0].fit.noise_source));
    for f in &fits {
        eprintln!(
            "stage {:?}: y0 {:.4} -> {:.4}, b0 {:.4e} tau {:.3}, model {:?}",
            f.stage, f.fit.y0, f.y_end, f.fit.modified.b0, f.fit.modified.tau, f.fit.model.model
        );
    }
    let (lo, hi) = setpoint_span(&sc, y0);
    // It reached both ends of the range (within the 2 % of the span at which a direction ends).
    let near = 0.02 * (hi - lo) + 1e-12;
    assert!(fits.iter().any(|f| f.y_end >= hi - near) && fits.iter().any(|f| f.y_end <= lo + near), "the staircase covers [{lo}, {hi}]");
    let points = tune::operating_points(&fits, sc.ts, sc.limits);
    let t = tune_points(&points, &TuneOptions::default());
    eprintln!("tuning {:?}, primary {}, admissible {}, target {}", t.madrpc, t.primary_point, t.predicted.admissible, t.settle_target);
    for p in &t.points {
        eprintln!("  point y0 {:.4} step {:.4}: {:?}", p.y0, p.step, p.check);
    }
    eprintln!("admissible at every point: {}", t.predicted.admissible);
    let mut cfg_sc = sc.clone();
    cfg_sc.controller.insert(
        "madrpc".into(),
        match toml::Value::try_from(&t.madrpc).unwrap() {
            toml::Value::Table(t) => t,
            _ => unreachable!(),
        },
    );
    let (_, mut plant) = builtin("cstr");
    let setup = LoopSetup { ts: sc.ts, limits: sc.limits, u_ss: sc.u_ss, y0 };
    let mut c = crate::Madrpc::new(t.madrpc.clone(), setup).unwrap();
    let trace = crate::sim::run_with(&cfg_sc, plant.as_mut(), &mut c).unwrap();
    let m = metrics::compute(&cfg_sc, "madrpc", &trace);
    eprintln!("segments {:?}", m.segments);
    assert!(m.audit.u_violation_max <= 1e-9 && m.audit.du_violation_max <= 1e-9 && m.audit.guard_clamps == 0, "{:?}", m.audit);
    let servo: Vec<(f64, f64, Option<f64>, f64)> = m
        .segments
        .iter()
        .filter_map(|s| match s {
            Segment::Servo { t_start, r_to, t98, os_pct, .. } => Some((*t_start, *r_to, *t98, *os_pct)),
            _ => None,
        })
        .collect();
    // The hand tuning of the loop file (docs/method.md §9.8), run the same way.
    let (_, mut plant) = builtin("cstr");
    let (mut hand, _) = crate::factory::build_controller(crate::ControllerKind::Madrpc, &sc, y0, None).unwrap();
    let hand_trace = crate::sim::run_with(&sc, plant.as_mut(), hand.as_mut()).unwrap();
    let hm = metrics::compute(&sc, "madrpc", &hand_trace);
    let hand_servo: Vec<Option<f64>> = hm
        .segments
        .iter()
        .filter_map(|s| match s {
            Segment::Servo { t98, .. } => Some(*t98),
            _ => None,
        })
        .collect();
    let pred = tune::predict_points(&points, &cfg_sc, &t.madrpc);
    assert_eq!(pred.len(), servo.len());
    assert!(t.predicted.admissible, "a tuning admissible at every operating point exists");
    for (i, &(t_start, r_to, t98, os_pct)) in servo.iter().enumerate() {
        eprintln!("step at {t_start:.1} to {r_to}: t98 {t98:?} os {os_pct:.2} | predicted {:?} | hand {:?}", pred[i], hand_servo[i]);
        // Settles within the predicted time +-25 % (docs/method.md §10.4).
        let (m, p) = (t98.unwrap(), pred[i].t98.unwrap());
        assert!((m - p).abs() <= 0.25 * p, "step at {t_start}: measured t98 {m}, predicted {p}");
    }
    // As fast as the hand tuning (docs/method.md §10.5): the schedule's slowest step, and its
    // steps on average, within 1.25 x the hand tuning's.
    let hand: Vec<f64> = hand_servo.iter().map(|t| t.unwrap()).collect();
    let ident: Vec<f64> = servo.iter().map(|s| s.2.unwrap()).collect();
    let max = |v: &[f64]| v.iter().fold(0.0f64, |a, b| a.max(*b));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(max(&ident) <= 1.25 * max(&hand), "slowest step {} against the hand tuning's {}", max(&ident), max(&hand));
    assert!(mean(&ident) <= 1.25 * mean(&hand), "mean step {} against the hand tuning's {}", mean(&ident), mean(&hand));
    for &(t_start, _, t98, os_pct) in &servo {
        assert!(t98.is_some(), "the step at t = {t_start} never settles");
        assert!(os_pct <= 5.0, "overshoot {os_pct} % at t = {t_start}");
    }
    assert_eq!(oscillating_segment(&sc, &trace), None, "a setpoint segment does not end settled");
    // Near the Hopf point (CA 0.13) the fit sees the resonance.
    assert!(fits.iter().any(|f| matches!(f.fit.model.model, ModelKind::Underdamped { zeta, .. } if zeta < 0.2)));
    let last = trace.rows.last().unwrap();
    assert!((last.y - last.r).abs() <= 0.005 * (hi - lo), "offset {} at the end", last.y - last.r);
}

/// `--signal doublet` and `--signal prbs` on a known linear plant, `2/(s (0.5 s + 1))` as a
/// `transfer_function` (exactly the modified plant: `b0 = K/T = 4`, `tau = T = 0.5`): each
/// keeps the input within its magnitude and rate limits at every sample, and fits `b0`, `tau`
/// within 1 % of the plant's and of the step test's.
#[test]
fn doublet_and_prbs_respect_the_limits_and_fit_like_the_step() {
    let text = r#"
name = "tf-fopi"
ts = 0.05
duration = 20.0
u_ss = 0.0
[plant]
model = "transfer_function"
num = [2.0]
den = [0.5, 1.0, 0.0]
[limits]
u_min = -1.0
u_max = 1.0
du_min = -0.1
du_max = 0.1
"#;
    let lp = plant_process::scenarios::from_toml_str(text, "test").unwrap();
    let sc = lp.scenario.clone();
    let (b0, tau) = (2.0 / 0.5, 0.5);
    let mut fits = Vec::new();
    for signal in [Signal::Step, Signal::Doublet, Signal::Prbs] {
        let mut plant = lp.build().unwrap();
        let mut e = Experiment::new(ExperimentConfig { signal, ..*experiment(sc.ts, sc.u_ss, sc.limits, 0.5, 300).config() });
        let rec = experiment::run_in_process(plant.as_mut(), &mut e, 2000);
        assert!(e.finished(), "{signal:?} did not finish");
        let mut prev = sc.u_ss;
        for (k, u) in rec.u.iter().enumerate() {
            assert!((-1.0..=1.0).contains(u), "{signal:?}: u {u} at sample {k}");
            assert!((u - prev).abs() <= 0.1 + 1e-12, "{signal:?}: du {} at sample {k}", u - prev);
            prev = *u;
        }
        assert!(rec.u.iter().any(|u| *u < sc.u_ss - 0.25) || signal == Signal::Step, "{signal:?} never went below u_ss");
        let f = fit(&rec).unwrap();
        assert!(f.integrating, "{signal:?}");
        assert!(
            (f.modified.b0 / b0 - 1.0).abs() < 0.01 && (f.modified.tau / tau - 1.0).abs() < 0.01,
            "{signal:?}: b0 {} tau {}",
            f.modified.b0,
            f.modified.tau
        );
        fits.push(f);
    }
    for f in &fits[1..] {
        assert!((f.modified.b0 / fits[0].modified.b0 - 1.0).abs() < 0.01 && (f.modified.tau / fits[0].modified.tau - 1.0).abs() < 0.01);
    }
}

/// The overshoot bound leaves `3 sigma / |step|` for the measured noise (docs/method.md §10.3
/// item 5): a candidate admissible without noise whose overshoot is within the margin of 5 %
/// is not admissible with that noise.
#[test]
fn noise_margin_tightens_the_overshoot_bound() {
    assert_eq!(tune::noise_margin_pct(0.0, 5.0), 0.0);
    assert!((tune::noise_margin_pct(0.02, 5.0) - 1.2).abs() < 1e-12);
    assert!((tune::noise_margin_pct(0.02, -4.0) - 1.5).abs() < 1e-12);
    // G_F's own tuning search, noise-free: take the admissible candidate with the most
    // overshoot; a noise whose margin exceeds what is left of the 5 % makes it inadmissible.
    let (sc, mut plant) = builtin("gf");
    let (_, mut fit) = identify_builtin(&sc, plant.as_mut());
    assert_eq!(fit.noise_std, 0.0);
    let setup = LoopSetup { ts: sc.ts, limits: sc.limits, u_ss: sc.u_ss, y0: fit.y0 };
    let t = tune(&fit, &setup, &TuneOptions::default());
    let worst = t
        .tried
        .iter()
        .filter(|c| c.check.admissible && c.check.os_pct > 0.0)
        .max_by(|a, b| a.check.os_pct.total_cmp(&b.check.os_pct))
        .expect("an admissible candidate with overshoot");
    let cfg = crate::config::MadrpcConfig {
        tau: worst.tau,
        b0: fit.modified.b0 * worst.b0_factor,
        wo: worst.wo,
        lambda: 1.0 / worst.gamma_over_lambda,
        ..t.madrpc.clone()
    };
    let (step, duration) = (t.step, (4.0 * t.settle_target).max(60.0 * sc.ts));
    let quiet = tune::check(&fit, &setup, &cfg, step, duration, 5.0).unwrap();
    assert!(quiet.admissible && quiet.os_pct == worst.check.os_pct, "{quiet:?} vs {:?}", worst.check);
    // A margin 0.5 % larger than the room left under 5 %.
    fit.noise_std = (5.0 - quiet.os_pct + 0.5) * step.abs() / 300.0;
    let noisy = tune::check(&fit, &setup, &cfg, step, duration, 5.0).unwrap();
    assert_eq!(noisy.os_pct, quiet.os_pct, "the overshoot rule is on the noise-free simulation");
    assert!(!noisy.admissible, "overshoot {} % with a {} % margin", noisy.os_pct, tune::noise_margin_pct(fit.noise_std, step));
}

/// The two-tank level plant of `plant-process/python/two_tank_plant.py` (two tanks in cascade,
/// Torricelli outflow, RK4 with 20 sub-steps, the input held), with white measurement noise
/// from [`model::gaussian`]: a slow, non-linear S-shaped response.
struct TwoTank {
    h: [f64; 2],
    ts: f64,
    noise: Option<(f64, u64)>,
    current: f64,
}

impl TwoTank {
    const G: f64 = 981.0;
    const AREA: f64 = 15.0;
    const A1: f64 = 0.214;
    const A2: f64 = 0.175;
    fn new(ts: f64, u_ss: f64, noise: Option<(f64, u64)>) -> TwoTank {
        let h = |a: f64| (u_ss / a).powi(2) / (2.0 * Self::G);
        let mut p = TwoTank { h: [h(Self::A1), h(Self::A2)], ts, noise, current: 0.0 };
        p.draw();
        p
    }
    fn draw(&mut self) {
        if let Some((std, ref mut s)) = self.noise {
            self.current = std * model::gaussian(s);
        }
    }
    fn f(h: [f64; 2], q: f64) -> [f64; 2] {
        let o1 = Self::A1 * (2.0 * Self::G * h[0].max(0.0)).sqrt();
        let o2 = Self::A2 * (2.0 * Self::G * h[1].max(0.0)).sqrt();
        [(q - o1) / Self::AREA, (o1 - o2) / Self::AREA]
    }
}

impl Plant for TwoTank {
    fn model(&self) -> &'static str {
        "two_tank"
    }
    fn ts(&self) -> f64 {
        self.ts
    }
    fn state(&self) -> &[f64] {
        &self.h
    }
    fn output(&self) -> f64 {
        self.h[1] + self.current
    }
    fn advance(&mut self, u: f64) {
        let (q, n) = (u.max(0.0), 20);
        let dt = self.ts / n as f64;
        let add = |h: [f64; 2], k: [f64; 2], c: f64| [h[0] + c * k[0], h[1] + c * k[1]];
        for _ in 0..n {
            let h = self.h;
            let k1 = Self::f(h, q);
            let k2 = Self::f(add(h, k1, dt / 2.0), q);
            let k3 = Self::f(add(h, k2, dt / 2.0), q);
            let k4 = Self::f(add(h, k3, dt), q);
            for i in 0..2 {
                self.h[i] = (h[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])).max(0.0);
            }
        }
        self.draw();
    }
    fn apply(&mut self, _: &shared_types::PlantEvent) -> Result<(), shared_types::PlantError> {
        Ok(())
    }
}

/// A slow S-shaped response under measurement noise (the two-tank plant, noise 0.02 cm as in
/// the Python plant's test, docs/method.md §10.1 item 4): the near-straight middle of the S,
/// seen through noise, must not pass for an integrator's ramp. Over 40 noise seeds the step
/// test ends only once the noise-free response to the same input is within 5 % of its final
/// value. (The slope rule of the previous version took the middle of the S for a ramp on 6 of
/// the first 40 seeds of the Python plant: seed 3 ended 20 s into the response.)
#[test]
fn noisy_s_shaped_response_is_followed_to_its_end() {
    let (ts, u_ss, du) = (0.5, 30.0, 5.0);
    let limits = Limits { u_min: Some(0.0), u_max: Some(50.0), du_min: Some(-1.0), du_max: Some(1.0), ..Default::default() };
    let h2 = |q: f64| (q / TwoTank::A2).powi(2) / (2.0 * TwoTank::G);
    let mut failed = Vec::new();
    for seed in 1..=400u64 {
        let mut plant = TwoTank::new(ts, u_ss, Some((0.02, seed)));
        let mut e = experiment(ts, u_ss, limits, du, 800);
        let rec = experiment::run_in_process(&mut plant, &mut e, 2000);
        let Some(TestEnd::Settled { k: end }) = e.end() else { panic!("seed {seed}: {:?}", e.end()) };
        let mut clean = TwoTank::new(ts, u_ss, None);
        for u in &rec.u[..end] {
            clean.advance(*u);
        }
        let frac = (clean.output() - h2(u_ss)) / (h2(u_ss + du) - h2(u_ss));
        if frac < 0.95 {
            failed.push((seed, end, (100.0 * frac).round()));
        }
    }
    assert!(failed.is_empty(), "(seed, end sample, % of the way) of tests ended early: {failed:?}");
}

/// `segments_not_settled_at_end` (docs/method.md §10.4) on hand-made traces of the `gr-uncertain`
/// schedule (one step from 0 to 1 at t = 0, a load step at t = 25, the end at 50): a recovery
/// from the load step that is within 2 % of the step by t = 43.75 (the last quarter since the
/// load step) ends settled, although at t = 37.5 (the segment's own last quarter) it is still
/// 4 % off; a sustained oscillation after the load step is listed. The first step is from the
/// initial output 0 (a band of 0.02), not from the first row's `r` (a zero step, no band).
#[test]
fn segments_not_settled_at_end_from_the_initial_output_after_the_last_event() {
    let (sc, _) = builtin("gr-uncertain");
    assert_eq!((sc.setpoints.len(), sc.events.len(), sc.events[0].t, sc.duration), (1, 1, 25.0, 50.0));
    let trace = |f: &dyn Fn(f64) -> f64| crate::trace::Trace {
        rows: (0..=500)
            .map(|k| {
                let t = k as f64 * 0.1;
                let step = crate::control::StepOutput::law(0.0, crate::control::StepPath::Law, [f64::NAN; 3]);
                crate::trace::TraceRow { k, t, r: 1.0, y: f(t), step }
            })
            .collect(),
    };
    let recovery = |t: f64| if t < 25.0 { 1.0 - (-t / 2.0).exp() } else { 1.0 + 0.5 * (-(t - 25.0) / 5.0).exp() };
    assert!(recovery(37.5) - 1.0 > 0.04 && recovery(43.75) - 1.0 < 0.02);
    assert!(tune::segments_not_settled_at_end(&sc, &trace(&recovery)).is_empty());
    let ringing = |t: f64| if t < 25.0 { recovery(t) } else { 1.0 + 0.05 * t.sin() };
    assert_eq!(tune::segments_not_settled_at_end(&sc, &trace(&ringing)), vec![0.0]);
}

/// `predict_points` (docs/method.md §10.4) on a linear plant, where the model at the middle of
/// each step is the plant itself: every step predicted on its own, centred on the operating
/// point's stage, settles when the whole schedule simulated in one run (`predict`, each step
/// from the settled end of the one before) says it does, within a sample.
#[test]
fn per_point_prediction_of_a_linear_plant_is_the_whole_schedule() {
    let ts = 0.1;
    let m = FittedModel { model: ModelKind::Fopdt { k: 2.0, t1: 1.0 }, delay_samples: 2 };
    let mut plant = ModelPlant::new(&m, ts, 1.0, 3.0);
    let limits = Limits { u_min: Some(-20.0), u_max: Some(20.0), du_min: Some(-2.0), du_max: Some(2.0), ..Default::default() };
    let mut e = experiment(ts, 1.0, limits, 1.0, 400);
    let rec = experiment::run_in_process(&mut plant, &mut e, 2000);
    let f = fit(&rec).unwrap();
    let setup = LoopSetup { ts, limits, u_ss: 1.0, y0: f.y0 };
    let t = tune(&f, &setup, &TuneOptions::default());
    let (mut sc, _) = builtin("gf");
    sc.ts = ts;
    sc.u_ss = 1.0;
    sc.limits = limits;
    sc.events.clear();
    sc.duration = 60.0;
    sc.setpoints = [(0.0, 4.0), (20.0, 6.0), (40.0, 5.5)].iter().map(|&(t, r)| shared_types::SetpointStep { t, r }).collect();
    let whole = tune::predict(&f, &sc, &t.madrpc).unwrap();
    let whole: Vec<Option<f64>> = whole
        .segments
        .iter()
        .filter_map(|s| match s {
            Segment::Servo { t98, .. } => Some(*t98),
            _ => None,
        })
        .collect();
    let points = [OperatingPoint { fit: &f, setup, step: f.dy_max }];
    let each = tune::predict_points(&points, &sc, &t.madrpc);
    assert_eq!(each.len(), 3);
    for (a, b) in each.iter().zip(&whole) {
        let (a, b) = (a.t98.unwrap(), b.unwrap());
        assert!((a - b).abs() <= ts + 1e-9, "per step {a}, whole schedule {b}");
    }
}
