//! Every built-in scenario runs end to end in the in-process simulation, and the closed loop
//! shows what the paper claims qualitatively (docs/method.md §7): hard limits hold exactly, tracking is
//! offset-free at the end of every segment, no overshoot where none is wanted, and the rate
//! limit is active where the paper shows it active.

use madrpc::metrics::{self, Segment};
use madrpc::{ControllerKind, StepPath};
use shared_types::Scenario;

fn run(name: &str) -> (Scenario, madrpc::trace::Trace, metrics::Metrics) {
    let s = madrpc_cli::loops::builtin(name).unwrap();
    let (trace, _) = madrpc_cli::loops::simulate(&s, ControllerKind::Madrpc).unwrap();
    let m = metrics::compute(&s, "madrpc", &trace);
    (s, trace, m)
}

fn assert_hard_limits(m: &metrics::Metrics) {
    let a = &m.audit;
    assert!(a.u_violation_max <= 1e-9, "{}: u violation {}", m.scenario, a.u_violation_max);
    assert!(a.du_violation_max <= 1e-9, "{}: du violation {}", m.scenario, a.du_violation_max);
    assert_eq!(a.guard_clamps, 0, "{}: the guard had to clamp", m.scenario);
    assert_eq!(a.warm_point_uses + a.hold_uses, 0, "{}: the solver failed to answer", m.scenario);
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

/// Offset-free: at the last sample of every segment the output sits on the reference, to a
/// small fraction of the step (servo) or of the reference (regulatory windows), in the
/// scenario's own units (the CSTR's steps are 0.01–0.03 mol/L).
fn assert_offset_free(s: &Scenario, trace: &madrpc::trace::Trace, m: &metrics::Metrics, rel: f64) {
    for seg in &m.segments {
        let t_end = match seg {
            Segment::Servo { t_end, .. } | Segment::Regulatory { t_end, .. } => *t_end,
        };
        let k = last_sample_of(s, trace, t_end);
        let row = &trace.rows[k];
        let scale = match seg {
            Segment::Servo { r_from, r_to, .. } => (r_to - r_from).abs(),
            Segment::Regulatory { .. } => row.r.abs(),
        }
        .max(1e-12);
        assert!((row.y - row.r).abs() <= rel * scale, "{}: offset {} at t = {} ({seg:?})", s.name, row.y - row.r, row.t);
    }
}

#[test]
fn dcmotor_tracks_without_overshoot_and_reaches_the_rate_limit() {
    let (s, trace, m) = run("dcmotor");
    assert_hard_limits(&m);
    assert_offset_free(&s, &trace, &m, 0.01);
    for seg in &m.segments {
        if let Segment::Servo { os_pct, t98, .. } = seg {
            assert!(*os_pct < 3.0, "overshoot {os_pct} %");
            assert!(t98.is_some());
        }
    }
    let du_max = s.limits.du_max.unwrap();
    let mut prev = s.u_ss;
    let at_rate = trace.rows.iter().filter(|r| {
        let hit = (r.step.u - prev).abs() >= du_max - 1e-6;
        prev = r.step.u;
        hit
    });
    assert!(at_rate.count() > 0, "the rate limit is never active");
    assert!(trace.rows.iter().all(|r| r.step.path == StepPath::Optimal));
}

#[test]
fn dcmotor_uncertain_still_tracks_within_limits() {
    let (s, trace, m) = run("dcmotor-uncertain");
    assert_hard_limits(&m);
    assert_offset_free(&s, &trace, &m, 0.02);
}

#[test]
fn gf_rejects_the_input_disturbance_without_offset() {
    for name in ["gf", "gf-uncertain", "gf-uncertain-plus"] {
        let (s, trace, m) = run(name);
        assert_hard_limits(&m);
        assert_offset_free(&s, &trace, &m, 0.02);
        assert!(m.segments.iter().any(|g| matches!(g, Segment::Regulatory { .. })), "{name}");
    }
}

#[test]
fn gr_non_minimum_phase_tracks_and_rejects() {
    for name in ["gr", "gr-uncertain"] {
        let (s, trace, m) = run(name);
        assert_hard_limits(&m);
        assert_offset_free(&s, &trace, &m, 0.02);
        // Non-minimum phase: an undershoot must be visible in the servo segment.
        let us = m.segments.iter().find_map(|g| if let Segment::Servo { us, .. } = g { Some(*us) } else { None }).unwrap();
        assert!(us > 0.0, "{name}: no undershoot");
        // The output limit (soft) holds in the servo segment.
        assert!(trace.rows.iter().all(|r| r.y <= s.limits.y_max.unwrap() + 1e-3), "{name}: y_max");
    }
}

#[test]
fn cstr_follows_the_setpoint_sequence_without_overshoot() {
    let (s, trace, m) = run("cstr");
    assert_hard_limits(&m);
    assert_offset_free(&s, &trace, &m, 0.02);
    let servo: Vec<_> = m.segments.iter().filter(|g| matches!(g, Segment::Servo { .. })).collect();
    assert_eq!(servo.len(), 7, "{servo:?}");
    for seg in servo {
        if let Segment::Servo { os_pct, .. } = seg {
            assert!(*os_pct < 0.1, "overshoot {os_pct} % in {seg:?}");
        }
    }
}

#[test]
fn sim_is_deterministic() {
    let (_, a, _) = run("gf");
    let (_, b, _) = run("gf");
    assert_eq!(a, b);
}
