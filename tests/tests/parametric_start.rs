//! The active set's start point from the vectors' parametrisation `theta` (the default) against
//! the previous computation, `X_q q + X_r b_eq` (`Madrpc::without_parametrisation`,
//! `OfMpc::without_parametrisation`), on the closed loops: every MADRPC and OF-MPC trace (OF-MPC
//! keeps the plain start, `SolverSettings::parametric_start`: its traces are equal) of the built-in scenarios and of the constrained sequences of
//! `madrpc bench step` agrees to 5e-12 of each column's size (the terminal predictions to 1e-10,
//! see [`TOL_TERMINAL`]), sample by sample (the paths and
//! iteration counts are equal), and the previous computation still gives the traces that
//! `trace_identity` pinned before the parametric start, bit for bit, so the comparison is
//! against the old traces themselves. (The previous computation also takes the cost offset from
//! the free response's sum; the tracking form of the state that replaced it is compared alone in
//! [`cost_from_the_tracking_form_agrees_with_the_free_response_sum`].)

use madrpc::comparison::ofmpc::{OfMpc, OfmpcConfig};
use madrpc::config::MadrpcConfig;
use madrpc::control::Controller;
use madrpc::factory::{loop_setup, tuning};
use madrpc::trace::{Trace, TraceRow};
use madrpc::{sim, Madrpc};
use plant_process::Scenario;

/// FNV-1a 64 of the MADRPC and OF-MPC `trace.csv` of each built-in scenario as pinned by
/// `trace_identity` before the parametric start (commit 922d2c5).
const BEFORE: &[(&str, &str, u64)] = &[
    ("dcmotor", "madrpc", 0x3e5ca66f8493b522),
    ("dcmotor", "ofmpc", 0x0a14c9e034799e02),
    ("dcmotor-uncertain", "madrpc", 0xeb044c0e5ad19203),
    ("dcmotor-uncertain", "ofmpc", 0x93bff7322705020b),
    ("gf", "madrpc", 0x4249af11f5247b94),
    ("gf", "ofmpc", 0x83f63b82a3b2d431),
    ("gf-uncertain", "madrpc", 0xbe4fd71127c7ad4d),
    ("gf-uncertain", "ofmpc", 0x5729c342b1acfb00),
    ("gf-uncertain-plus", "madrpc", 0x44ab334b11f9fa0f),
    ("gf-uncertain-plus", "ofmpc", 0x8b84082be6f72f1f),
    ("gr", "madrpc", 0x7d0134f71b90fad0),
    ("gr", "ofmpc", 0x0373495e6db709f9),
    ("gr-uncertain", "madrpc", 0xdad0b3040f212668),
    ("gr-uncertain", "ofmpc", 0x6039064f406d037c),
    ("cstr", "madrpc", 0x894cfcd8743930ee),
    ("cstr", "ofmpc", 0xb95f682d73a81cee),
];

/// Agreement asked of every numeric column, relative to the column's largest magnitude.
const TOL: f64 = 5e-12;
/// ... of the terminal predictions `yt = yt_free + Gt du0` (columns 7, 8, reported, not fed
/// back): on `gf` (p = 50, the samples 51, 52 of a slow lag) the products `Gt_ij du0_j` are large
/// beside their sum and carry the rounding of `du0` into `yt` amplified (measured: up to about
/// 1.2e-11 on the `gf` scenarios, below 1e-12 on the others; the cost, a difference of two
/// sums, 1.1e-12 on `cstr`; `gf-ymax` 1.9e-12 over all its columns).
const TOL_TERMINAL: f64 = 1e-10;

fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The closed loop of `sc` with MADRPC or OF-MPC, built as `madrpc sim` builds them, the
/// parametrisation passed to the backend or not.
fn closed_loop(sc: &Scenario, controller: &str, parametric: bool) -> Trace {
    let spec = madrpc_cli::loops::plant_spec(sc).unwrap();
    let mut plant = spec.build(sc.ts, sc.u_ss).unwrap();
    let setup = loop_setup(sc, plant.output());
    let mut ctl: Box<dyn Controller> = if controller == "madrpc" {
        let ctl = Madrpc::new(MadrpcConfig::from_table(tuning(sc, "madrpc").unwrap()).unwrap(), setup).unwrap();
        Box::new(if parametric { ctl } else { ctl.without_parametrisation() })
    } else {
        let cfg = OfmpcConfig::from_table(tuning(sc, "ofmpc").unwrap()).unwrap();
        let model = madrpc_cli::loops::ofmpc_model(sc, &cfg).unwrap();
        let ctl = OfMpc::new(cfg, model, setup).unwrap();
        Box::new(if parametric { ctl } else { ctl.without_parametrisation() })
    };
    sim::run_with(sc, plant.as_mut(), ctl.as_mut()).unwrap()
}

/// The numeric columns of a trace row.
fn columns(row: &TraceRow) -> [f64; 10] {
    let s = &row.step;
    [row.y, s.u, s.u0, s.xh[0], s.xh[1], s.xh[2], s.cost, s.terminal[0], s.terminal[1], s.du0_first]
}

/// Worst deviation of `a` from `b`, relative to each column's size in `b`: over the columns
/// other than the terminal predictions, and over those; asserts every sample within the
/// tolerances.
fn worst_deviation(name: &str, a: &Trace, b: &Trace) -> [f64; 2] {
    assert_eq!(a.rows.len(), b.rows.len(), "{name}: sample count");
    let mut scale = [0.0f64; 10];
    for row in &b.rows {
        for (s, v) in scale.iter_mut().zip(columns(row)) {
            if v.is_finite() {
                *s = s.max(v.abs());
            }
        }
    }
    let mut worst = [0.0f64; 2];
    for (k, (ra, rb)) in a.rows.iter().zip(&b.rows).enumerate() {
        assert_eq!(ra.step.path, rb.step.path, "{name}: path at sample {k}");
        assert_eq!(ra.step.qp_iterations, rb.step.qp_iterations, "{name}: iterations at sample {k}");
        for (i, ((va, vb), s)) in columns(ra).iter().zip(columns(rb)).zip(scale).enumerate() {
            if va.is_nan() && vb.is_nan() {
                continue;
            }
            let d = (va - vb).abs() / (1.0 + s);
            let tol = if i == 7 || i == 8 { TOL_TERMINAL } else { TOL };
            assert!(d <= tol, "{name}: column {i} at sample {k}: {va} vs {vb} ({d:e} of 1 + {s})");
            if i == 7 || i == 8 {
                worst[1] = worst[1].max(d);
            } else {
                worst[0] = worst[0].max(d);
            }
        }
    }
    worst
}

#[test]
fn parametric_start_traces_agree_with_the_previous_computation() {
    let mut names: Vec<&str> = plant_process::scenarios::builtin_names().to_vec();
    names.extend(madrpc_cli::bench::step::CONSTRAINED.iter().map(|c| c.0));
    let mut moved = 0;
    let mut pinned_seen = 0;
    for (name, controller) in names.iter().flat_map(|n| [(*n, "madrpc"), (*n, "ofmpc")]) {
        let sc = madrpc_cli::bench::step::sequence(name).unwrap();
        if !sc.controller.contains_key(controller) {
            continue;
        }
        let before = closed_loop(&sc, controller, false);
        if let Some(&(_, _, pinned)) = BEFORE.iter().find(|(n, c, _)| *n == name && *c == controller) {
            assert_eq!(fnv1a(before.to_csv().as_bytes()), pinned, "{name}/{controller}: the previous computation is not the pinned one");
            pinned_seen += 1;
        }
        let now = closed_loop(&sc, controller, true);
        let name = format!("{name}/{controller}");
        let name = name.as_str();
        let worst = worst_deviation(name, &now, &before);
        moved += usize::from(now.to_csv() != before.to_csv());
        println!("{name}: worst deviation {:.1e} of a column's size ({:.1e} of the terminal predictions)", worst[0], worst[1]);
    }
    assert_eq!(pinned_seen, BEFORE.len(), "every pinned trace compared");
    assert!(moved > 0, "the parametric start changes the last bits somewhere: else this test compares a computation with itself");
}

/// FNV-1a 64 of the MADRPC `trace.csv` pinned by `trace_identity` before the cost offset was
/// taken from the tracking form of the state (the scenarios without output limits; with them the
/// free response is formed for the output rows and the cost is unchanged).
const BEFORE_TRACKING_FORM: &[(&str, u64)] =
    &[("dcmotor", 0x74758ff58406a05b), ("dcmotor-uncertain", 0xc24ef2995ed3bfc1), ("cstr", 0xddbdcad6f4a44605)];

/// The cost offset from the tracking form (the default) against the free response's sum
/// (`Madrpc::with_cost_from_free_response`, which still gives the traces pinned before the form):
/// on every MADRPC closed loop of the built-in scenarios and the constrained sequences, every
/// column but the cost is equal bit for bit, and the cost agrees to 1e-12 of its column's size.
#[test]
fn cost_from_the_tracking_form_agrees_with_the_free_response_sum() {
    let mut names: Vec<&str> = plant_process::scenarios::builtin_names().to_vec();
    names.extend(madrpc_cli::bench::step::CONSTRAINED.iter().map(|c| c.0));
    let mut moved = 0;
    for name in names {
        let sc = madrpc_cli::bench::step::sequence(name).unwrap();
        let run = |from_form: bool| {
            let spec = madrpc_cli::loops::plant_spec(&sc).unwrap();
            let mut plant = spec.build(sc.ts, sc.u_ss).unwrap();
            let setup = loop_setup(&sc, plant.output());
            let ctl = Madrpc::new(MadrpcConfig::from_table(tuning(&sc, "madrpc").unwrap()).unwrap(), setup).unwrap();
            let mut ctl = if from_form { ctl } else { ctl.with_cost_from_free_response() };
            sim::run_with(&sc, plant.as_mut(), &mut ctl).unwrap()
        };
        let (now, before) = (run(true), run(false));
        if let Some(&(_, pinned)) = BEFORE_TRACKING_FORM.iter().find(|(n, _)| *n == name) {
            assert_eq!(fnv1a(before.to_csv().as_bytes()), pinned, "{name}: the free response's sum is not the pinned computation");
        }
        let scale = before.rows.iter().map(|r| r.step.cost).filter(|c| c.is_finite()).fold(0.0f64, |a, c| a.max(c.abs()));
        let mut worst = 0.0f64;
        for (k, (a, b)) in now.rows.iter().zip(&before.rows).enumerate() {
            let (mut a, mut b) = (*a, *b);
            let (ca, cb) = (a.step.cost, b.step.cost);
            (a.step.cost, b.step.cost) = (0.0, 0.0);
            assert_eq!(format!("{a:?}"), format!("{b:?}"), "{name}: sample {k} differs beyond the cost");
            if ca.is_finite() || cb.is_finite() {
                let d = (ca - cb).abs() / (1.0 + scale);
                assert!(d <= 1e-12, "{name}: cost at sample {k}: {ca} vs {cb} ({d:e} of 1 + {scale})");
                worst = worst.max(d);
            }
        }
        moved += usize::from(now.to_csv() != before.to_csv());
        println!("{name}: cost deviation {worst:.1e} of its column's size");
    }
    assert!(moved > 0, "the form changes the last bits of the cost somewhere: else this test compares a computation with itself");
}
