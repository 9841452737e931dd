//! The comparison controllers (docs/method.md §6): observer poles as designed, OF-MPC offset-free on its
//! exact model and within its limits, PID's expected rate violations reported, and the paper's
//! checks (rejector, stability, CSTR linearisation). Qualitative claims only.
#![allow(clippy::needless_range_loop)]

use madrpc::comparison::linalg::{butterworth_poles, characteristic_polynomial, discretise_poles, polynomial_distance};
use madrpc::comparison::ofmpc::{OfMpc, OfmpcConfig};
use madrpc::comparison::{Ladrc, LadrcConfig};
use madrpc::factory::{loop_setup, tuning};
use madrpc::metrics::{self, Segment};
use madrpc::{ControllerKind, StepPath};
use madrpc_cli::reproduce::checks;
use nalgebra::Complex;
use plant_process::nominal::{linear_model, CstrLinearisation};
use plant_process::plants::cstr::{PAPER_CSTR_A, PAPER_CSTR_B};
use plant_process::PlantSpec;
use shared_types::Scenario;

/// Expand prod (z - r_i) independently of the library (complex arithmetic by hand).
fn expand(roots: &[Complex<f64>]) -> Vec<f64> {
    let mut c = vec![Complex::new(1.0, 0.0)];
    for r in roots {
        let mut n = vec![Complex::new(0.0, 0.0); c.len() + 1];
        for i in 0..c.len() {
            n[i] += c[i];
            n[i + 1] -= c[i] * r;
        }
        c = n;
    }
    c.iter().map(|v| v.re).collect()
}

#[test]
fn ofmpc_observer_error_dynamics_have_the_designed_poles() {
    for name in plant_process::scenarios::builtin_names() {
        let sc = madrpc_cli::loops::builtin(name).unwrap();
        let plant = madrpc_cli::loops::build_plant(&sc).unwrap();
        let cfg = OfmpcConfig::from_table(tuning(&sc, "ofmpc").unwrap()).unwrap();
        let wo = cfg.wo;
        let model = madrpc_cli::loops::ofmpc_model(&sc, &cfg).unwrap();
        let c = OfMpc::new(cfg, model, loop_setup(&sc, plant.output())).unwrap();
        let n = c.model().a.nrows();
        // Poles: the stable roots of (s/wo)^(2m) = (-1)^(m+1), m = n + 1, mapped by exp(s Ts).
        let s_roots = butterworth_poles(n + 1, wo);
        assert_eq!(s_roots.len(), n + 1);
        for s in &s_roots {
            let v = (s / wo).powu(2 * (n as u32 + 1));
            let want = if (n + 2).is_multiple_of(2) { 1.0 } else { -1.0 };
            assert!((v.re - want).abs() < 1e-9 && v.im.abs() < 1e-9 && s.re < 0.0);
        }
        let want = expand(&discretise_poles(&s_roots, sc.ts));
        let got = characteristic_polynomial(&c.observer().error_matrix());
        let dev = polynomial_distance(&got, &want);
        assert!(dev < 1e-7, "{name}: error polynomial off by {dev:e}: {got:?} vs {want:?}");
    }
}

#[test]
fn ladrc_observer_error_dynamics_have_the_triple_pole() {
    for name in plant_process::scenarios::builtin_names() {
        let sc = madrpc_cli::loops::builtin(name).unwrap();
        let Ok(t) = tuning(&sc, "ladrc") else { continue };
        let cfg = LadrcConfig::from_table(t).unwrap();
        let zl = (-cfg.wo * sc.ts).exp();
        let c = Ladrc::new(cfg, loop_setup(&sc, madrpc_cli::loops::build_plant(&sc).unwrap().output())).unwrap();
        let got = characteristic_polynomial(&c.error_matrix());
        let want = expand(&[Complex::new(zl, 0.0); 3]);
        assert!(polynomial_distance(&got, &want) < 1e-12, "{name}: {got:?} vs {want:?}");
    }
}

fn run(sc: &Scenario, kind: ControllerKind) -> (madrpc::trace::Trace, metrics::Metrics) {
    let (trace, _) = madrpc_cli::loops::simulate(sc, kind).unwrap();
    let m = metrics::compute(sc, kind.as_str(), &trace);
    (trace, m)
}

fn assert_hard_limits(m: &metrics::Metrics, rate_too: bool) {
    let a = &m.audit;
    assert!(a.u_violation_max <= 1e-9, "{} {}: u violation {}", m.scenario, m.controller, a.u_violation_max);
    if rate_too {
        assert!(a.du_violation_max <= 1e-9, "{} {}: du violation {}", m.scenario, m.controller, a.du_violation_max);
    }
    assert_eq!(a.guard_clamps, 0, "{} {}: guard clamps", m.scenario, m.controller);
    assert_eq!(a.warm_point_uses + a.hold_uses, 0, "{} {}: solver gave no answer", m.scenario, m.controller);
}

/// The last sample of a segment ending at `t_end` (the excluded boundary; the last
/// segment ends at the last sample's time, which it includes).
fn last_sample_of(sc: &Scenario, trace: &madrpc::trace::Trace, t_end: f64) -> usize {
    let (k, n) = (sc.sample_of(t_end), trace.rows.len());
    if k + 1 >= n {
        n - 1
    } else {
        k - 1
    }
}

/// At the last sample of every segment the output sits on the reference.
fn assert_offset_free(sc: &Scenario, trace: &madrpc::trace::Trace, m: &metrics::Metrics, rel: f64) {
    for seg in &m.segments {
        let t_end = match seg {
            Segment::Servo { t_end, .. } | Segment::Regulatory { t_end, .. } => *t_end,
        };
        let row = &trace.rows[last_sample_of(sc, trace, t_end)];
        let scale = match seg {
            Segment::Servo { r_from, r_to, .. } => (r_to - r_from).abs(),
            Segment::Regulatory { .. } => row.r.abs(),
        };
        assert!((row.y - row.r).abs() <= rel * scale.max(1e-12), "{} {}: offset {} at t = {}", sc.name, m.controller, row.y - row.r, row.t);
    }
}

#[test]
fn ofmpc_with_the_exact_model_is_offset_free_also_after_an_input_disturbance() {
    for name in ["dcmotor", "gf", "gr"] {
        let sc = madrpc_cli::loops::builtin(name).unwrap();
        let (trace, m) = run(&sc, ControllerKind::Ofmpc);
        assert_hard_limits(&m, true);
        assert_offset_free(&sc, &trace, &m, 0.01);
        if name != "dcmotor" {
            assert!(m.segments.iter().any(|s| matches!(s, Segment::Regulatory { .. })), "{name}: has a disturbance window");
        }
        // Soft output limit respected (up to a small slack).
        if let Some(ymax) = sc.limits.y_max {
            assert!(trace.rows.iter().all(|r| r.y <= ymax + 1e-3), "{name}: y_max");
        }
        assert!(trace.rows.iter().all(|r| matches!(r.step.path, StepPath::Optimal | StepPath::SlackFallback)));
    }
}

#[test]
fn comparison_controllers_respect_their_limits_on_every_scenario_they_run() {
    for (name, kinds) in madrpc_cli::reproduce::experiments() {
        let sc = madrpc_cli::reproduce::scenario(name, true).unwrap();
        for kind in kinds {
            if kind == ControllerKind::Madrpc {
                continue; // covered by scenarios.rs
            }
            let (trace, m) = run(&sc, kind);
            // The PID has no rate limiter by design (docs/method.md §6): its rate limit is not asserted.
            assert_hard_limits(&m, kind != ControllerKind::Pid);
            let want_path = if kind == ControllerKind::Ofmpc { None } else { Some(StepPath::Law) };
            if let Some(p) = want_path {
                assert!(trace.rows.iter().all(|r| r.step.path == p), "{name} {}", kind.as_str());
                assert!(trace.rows.iter().all(|r| r.step.cost.is_nan() && r.step.u0.is_nan()));
            }
        }
    }
}

#[test]
fn pid_exceeds_the_rate_limit_and_the_audit_reports_it() {
    let sc = madrpc_cli::loops::builtin("dcmotor").unwrap();
    let (trace, m) = run(&sc, ControllerKind::Pid);
    assert!(m.audit.du_violation_max > 1.0, "the paper shows the PID exceeding the rate limit");
    assert!(m.audit.u_violation_max <= 1e-9);
    // It still brings the output to the setpoint by the end of the run.
    let last = trace.rows.last().unwrap();
    assert!((last.y - last.r).abs() < 0.05 * 15.0, "offset {}", last.y - last.r);
}

#[test]
fn rejector_check_error_shrinks_as_wo_grows() {
    for (name, wos, dur) in [("dcmotor", [5.0, 10.0, 20.0], 3.0), ("gf", [2.0, 5.0, 10.0], 10.0)] {
        let c = checks::rejector_check(&madrpc_cli::loops::builtin(name).unwrap(), &wos, dur).unwrap();
        let e: Vec<f64> = c.runs.iter().map(|r| r.error).collect();
        assert!(e.windows(2).all(|w| w[1] < w[0]), "{name}: output errors {e:?}");
        let er: Vec<f64> = c.runs.iter().map(|r| r.rate_error).collect();
        assert!(er.windows(2).all(|w| w[1] < w[0]), "{name}: rate errors {er:?}");
    }
    // On the DC motor (a FOPI plant itself, b0 close to K/T) the fastest observer is close.
    let c = checks::rejector_check(&madrpc_cli::loops::builtin("dcmotor").unwrap(), &[20.0], 3.0).unwrap();
    assert!(c.runs[0].error < 0.01, "{}", c.runs[0].error);
}

/// Fig. 6: in the nominal DC motor transient the terminal predictions sit on the setpoint
/// (once the rate limit lets the terminal equality be met; it is soft, `eps2 = 1e5`, so "on" means
/// within `TERMINAL_BAND` of the step) and the optimal cost is non-increasing. Tolerance on
/// the cost: 1e-9 of the cost at the step — the solver's relative gap is 1e-9, and the cost
/// falls over seven decades, so late samples carry absolute rounding of the early magnitude.
#[test]
fn madrpc_terminal_predictions_sit_on_the_setpoint_and_the_cost_falls() {
    let sc = madrpc_cli::loops::builtin("dcmotor").unwrap();
    let st = checks::stability_check(&sc, &[0, 10, 20]).unwrap();
    let from = st.terminal_settled_from.expect("terminal predictions reach the setpoint");
    assert!(from <= st.t.len() / 10, "settled only from sample {from}");
    assert!(st.cost.iter().all(|c| c.is_finite()));
    assert!(st.max_cost_increase <= 1e-9 * st.cost_at_step, "cost increase {} vs J0 {}", st.max_cost_increase, st.cost_at_step);
    assert!(st.cost.last().unwrap() < &(1e-6 * st.cost_at_step));
    assert_eq!(st.snapshots.len(), 3);
    assert!(st.snapshots.iter().all(|s| s.1.len() == 40 + 2));
}

#[test]
fn cstr_linearisation_agrees_with_the_paper_and_is_selectable() {
    let sc = madrpc_cli::loops::builtin("cstr").unwrap();
    let spec = madrpc_cli::loops::plant_spec(&sc).unwrap();
    let own = linear_model(&spec, CstrLinearisation::Own, sc.ts, sc.u_ss).unwrap();
    let paper = linear_model(&spec, CstrLinearisation::Paper, sc.ts, sc.u_ss).unwrap();
    for i in 0..2 {
        for j in 0..2 {
            let (a, b) = (own.a[(i, j)], PAPER_CSTR_A[i][j]);
            assert_eq!(paper.a[(i, j)], b);
            // Same entries within a few per cent (the paper linearised at its rounded CA0, T0).
            assert!((a / b - 1.0).abs() < 0.03, "A[{i}][{j}]: ours {a} vs paper {b}");
        }
        assert!((own.b[i] / PAPER_CSTR_B[i] - 1.0).abs() < 0.03, "B[{i}]");
    }
    // Positive gain dCA/dq (docs/method.md §7) in both.
    assert!(own.b[0] > 0.0 && PAPER_CSTR_B[0] > 0.0);
    // The paper's model is selectable in the table and the loop runs with it.
    let mut sc2 = madrpc_cli::reproduce::scenario("cstr", true).unwrap();
    sc2.controller.get_mut("ofmpc").unwrap().insert("linearisation".into(), toml::Value::String("paper".into()));
    let (_, m) = run(&sc2, ControllerKind::Ofmpc);
    assert_hard_limits(&m, true);
    assert!(matches!(spec, PlantSpec::Cstr(_)));
}

#[test]
fn ofmpc_refuses_bad_fields_by_name() {
    let sc = madrpc_cli::loops::builtin("gf").unwrap();
    let base = tuning(&sc, "ofmpc").unwrap().clone();
    for (field, value) in [("wo", toml::Value::Float(-1.0)), ("c", toml::Value::Integer(2)), ("eps1", toml::Value::Float(0.0))] {
        let mut t = base.clone();
        t.insert(field.into(), value);
        let mut s2 = sc.clone();
        s2.controller.insert("ofmpc".into(), t);
        let err = madrpc_cli::loops::build_controller(ControllerKind::Ofmpc, &s2, 0.0).err().expect("refused");
        assert_eq!(err.field, format!("controller.ofmpc.{field}"), "{err}");
    }
}

/// Every observer variant of OF-MPC (docs/method.md §6) places the poles it is designed for:
/// the error matrix (`Aa - L Ca Aa` current, `Aa - L Ca` prediction) has the characteristic
/// polynomial of the mapped pole pattern, computed here independently.
#[test]
fn ofmpc_observer_variants_have_their_designed_poles() {
    let sc = madrpc_cli::loops::builtin("gr").unwrap();
    for (keys, tustin, repeated) in [
        (vec![("observer", "prediction")], false, false),
        (vec![("disturbance", "output")], false, false),
        (vec![("pole_map", "tustin")], true, false),
        (vec![("poles", "repeated")], false, true),
    ] {
        let mut t = tuning(&sc, "ofmpc").unwrap().clone();
        for (k, v) in &keys {
            t.insert((*k).into(), toml::Value::String((*v).into()));
        }
        let cfg = OfmpcConfig::from_table(&t).unwrap();
        let wo = cfg.wo;
        let model = madrpc_cli::loops::ofmpc_model(&sc, &cfg).unwrap();
        let c = OfMpc::new(cfg, model, loop_setup(&sc, 0.0)).unwrap();
        let n = c.model().a.nrows();
        let s: Vec<Complex<f64>> = if repeated { vec![Complex::new(-wo, 0.0); n + 1] } else { butterworth_poles(n + 1, wo) };
        let z: Vec<Complex<f64>> = s
            .iter()
            .map(|s| {
                if tustin {
                    (Complex::new(1.0, 0.0) + s * (sc.ts / 2.0)) / (Complex::new(1.0, 0.0) - s * (sc.ts / 2.0))
                } else {
                    (s * sc.ts).exp()
                }
            })
            .collect();
        let got = characteristic_polynomial(&c.observer().error_matrix());
        let dev = polynomial_distance(&got, &expand(&z));
        assert!(dev < 1e-7, "{keys:?}: error polynomial off by {dev:e}");
    }
}

/// For one output, an observer with the same error poles gives the same input–output
/// predictor whether the disturbance enters at the input or the output: the two OF-MPC loops
/// are the same up to rounding (docs/method.md §6).
#[test]
fn ofmpc_input_and_output_disturbance_models_give_the_same_loop() {
    for name in ["gf", "gr-uncertain"] {
        let sc = madrpc_cli::loops::builtin(name).unwrap();
        let mut out = sc.clone();
        out.controller.get_mut("ofmpc").unwrap().insert("disturbance".into(), toml::Value::String("output".into()));
        let (a, _) = run(&sc, ControllerKind::Ofmpc);
        let (b, _) = run(&out, ControllerKind::Ofmpc);
        let worst = a.rows.iter().zip(&b.rows).map(|(x, y)| (x.step.u - y.step.u).abs().max((x.y - y.y).abs())).fold(0.0, f64::max);
        assert!(worst < 1e-6, "{name}: input vs output disturbance differ by {worst:e}");
        // ... while a different observer (prediction form) does change the loop.
        let mut pred = sc.clone();
        pred.controller.get_mut("ofmpc").unwrap().insert("observer".into(), toml::Value::String("prediction".into()));
        let (c, _) = run(&pred, ControllerKind::Ofmpc);
        let diff = a.rows.iter().zip(&c.rows).map(|(x, y)| (x.step.u - y.step.u).abs()).fold(0.0, f64::max);
        assert!(diff > 1e-3, "{name}: the prediction observer should change the loop");
    }
}
