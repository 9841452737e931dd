//! Plant tests: independent computations (fine RK4, transfer-function evaluation, finite
//! differences), never numbers copied from a previous run.

use nalgebra::{DMatrix, DVector};
use plant_process::plants::CstrParams;
use plant_process::plants::{self, linear::StateSpace, Cstr, LinearPlant};
use plant_process::{Plant, PlantError, PlantEvent};

/// Deterministic pseudo-random numbers in [-1, 1] (xorshift64*).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let v = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
        (v >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}

/// Fixed-step RK4 of `x' = A x + B u` over `ts` with `n` steps (independent of the ZOH code).
fn rk4(ss: &StateSpace, x0: &DVector<f64>, u: f64, ts: f64, n: usize) -> DVector<f64> {
    let f = |x: &DVector<f64>| &ss.a * x + &ss.b * u;
    let h = ts / n as f64;
    let mut x = x0.clone();
    for _ in 0..n {
        let k1 = f(&x);
        let k2 = f(&(&x + &k1 * (h / 2.0)));
        let k3 = f(&(&x + &k2 * (h / 2.0)));
        let k4 = f(&(&x + &k3 * h));
        x += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
    }
    x
}

fn check_zoh_against_rk4(plant: &mut LinearPlant, rng: &mut Rng, trials: usize) {
    let n = plant.state().len();
    for _ in 0..trials {
        let x0 = DVector::from_fn(n, |_, _| 3.0 * rng.next());
        let u = 2.0 * rng.next();
        let d = plant.input_disturbance();
        plant.set_state(x0.as_slice());
        plant.advance(u);
        let reference = rk4(plant.continuous(), &x0, u + d, plant.ts(), 4000);
        for (a, b) in plant.state().iter().zip(reference.iter()) {
            assert!((a - b).abs() <= 1e-9 * (1.0 + b.abs()), "{}: ZOH {a} vs RK4 {b}", plant.model());
        }
    }
}

#[test]
fn zoh_equals_fine_rk4_for_every_linear_plant() {
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let mut all = vec![
        plants::dc_motor(2.5, 0.9, 0.05, 0.0).unwrap(),
        plants::dc_motor(2.0, 1.08, 0.05, 0.0).unwrap(),
        plants::gf(1.0, 0.5, 0.1, 0.0).unwrap(),
        plants::gf(1.0, 0.4, 0.1, 0.0).unwrap(),
        plants::gf(1.0, 0.6, 0.1, 0.0).unwrap(),
        plants::gr(1.0, 1.0, 3, 0.1, 0.0).unwrap(),
        plants::gr(1.2, 0.98, 3, 0.1, 0.0).unwrap(),
        plants::gr(1.0, 1.0, 2, 0.1, 0.0).unwrap(),
        plants::gr(0.5, 2.0, 5, 0.3, 0.0).unwrap(),
        LinearPlant::from_transfer_function(&[1.0, 2.0], &[1.0, 3.0, 5.0, 1.0], 0.2, 0.5).unwrap(),
    ];
    for p in &mut all {
        check_zoh_against_rk4(p, &mut rng, 5);
    }
    // With an input disturbance and after a re-discretisation.
    let mut p = plants::gf(1.0, 0.5, 0.1, 0.0).unwrap();
    p.apply(&PlantEvent::InputDisturbance { value: 0.7 }).unwrap();
    check_zoh_against_rk4(&mut p, &mut rng, 3);
    p.apply(&PlantEvent::SetParam { param: "b".into(), value: 0.3 }).unwrap();
    check_zoh_against_rk4(&mut p, &mut rng, 3);
}

fn run_constant(p: &mut dyn Plant, u: f64, n: usize) -> Vec<f64> {
    let mut y = Vec::with_capacity(n + 1);
    for _ in 0..n {
        y.push(p.output());
        p.advance(u);
    }
    y.push(p.output());
    y
}

#[test]
fn dc_gains_equal_k() {
    for (k, b) in [(1.0, 0.5), (2.5, 0.4), (-0.7, 0.6)] {
        let mut p = plants::gf(k, b, 0.1, 0.0).unwrap();
        let y = run_constant(&mut p, 1.0, 1000);
        assert!((y[1000] - k).abs() < 1e-9, "G_F gain {} vs K {k}", y[1000]);
        // Steady state under u_ss: output K u_ss and it stays there.
        let mut p = plants::gf(k, b, 0.1, 0.8).unwrap();
        let y = run_constant(&mut p, 0.8, 20);
        assert!(y.iter().all(|v| (v - 0.8 * k).abs() < 1e-12), "{y:?}");
    }
    for order in [2, 3, 4] {
        let mut p = plants::gr(1.0, 1.0, order, 0.1, 0.0).unwrap();
        let y = run_constant(&mut p, 1.0, 1000);
        assert!((y[1000] - 1.0).abs() < 1e-9);
        let mut p = plants::gr(1.2, 0.98, order, 0.1, -0.3).unwrap();
        let y = run_constant(&mut p, -0.3, 20);
        assert!(y.iter().all(|v| (v + 0.3).abs() < 1e-12));
    }
}

#[test]
fn dc_motor_integrates_at_slope_k_u() {
    let (k, t, ts) = (2.5, 0.9, 0.05);
    let mut p = plants::dc_motor(k, t, ts, 0.0).unwrap();
    assert_eq!(p.state(), &[0.0, 0.0]);
    let u = 1.7;
    let y = run_constant(&mut p, u, 600); // 30 s: the lag's transient is e^{-33}
    let slope = (y[600] - y[599]) / ts;
    assert!((slope - k * u).abs() < 1e-9, "slope {slope}");
    // Ramp offset of K/(s(Ts+1)) under a step: y(t) = K u (t - T (1 - e^{-t/T})).
    let t_end = 600.0 * ts;
    let exact = k * u * (t_end - t * (1.0 - (-t_end / t).exp()));
    assert!((y[600] - exact).abs() < 1e-9 * exact.abs());
}

#[test]
fn integrating_plant_refuses_nonzero_u_ss() {
    let err = plants::dc_motor(2.5, 0.9, 0.05, 1.0).unwrap_err();
    assert!(matches!(err, PlantError::NoSteadyState { model: "dc_motor", .. }), "{err}");
    assert!(err.to_string().contains("integrating"), "{err}");
}

/// `C (sI - A)^{-1} B` at a real `s`.
fn tf_at(ss: &StateSpace, s: f64) -> f64 {
    let n = ss.order();
    let m = DMatrix::identity(n, n) * s - &ss.a;
    let z = m.lu().solve(&ss.b).unwrap();
    ss.c.dot(&z)
}

#[test]
fn gr_has_rhp_zero_and_honours_order() {
    for (b, t, order) in [(1.0, 1.0, 3u32), (1.2, 0.98, 3), (1.0, 1.0, 2), (0.8, 1.5, 6)] {
        let p = plants::gr(b, t, order, 0.1, 0.0).unwrap();
        let ss = p.continuous();
        assert_eq!(ss.order(), order as usize);
        assert_eq!(p.state().len(), order as usize);
        assert!(tf_at(ss, 1.0 / b).abs() < 1e-12, "zero at +1/b");
        for s in [0.0, 0.37, 2.5] {
            let exact = (1.0 - b * s) / (t * s + 1.0).powi(order as i32);
            assert!((tf_at(ss, s) - exact).abs() < 1e-12, "G_R({s})");
        }
    }
    let mut p = plants::gr(1.0, 1.0, 3, 0.1, 0.0).unwrap();
    let y = run_constant(&mut p, 1.0, 100);
    let min = y.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(min < -1e-3, "non-minimum phase: initial undershoot, min {min}");
    assert!(y[1] < 0.0);
    assert!(plants::gr(1.0, 1.0, 1, 0.1, 0.0).is_err());
    assert!(plants::gr(1.0, 1.0, 100, 0.1, 0.0).is_err());
}

#[test]
fn gf_transfer_function() {
    let p = plants::gf(1.3, 0.5, 0.1, 0.0).unwrap();
    for s in [0.0, 0.4, 3.0] {
        let b: f64 = 0.5;
        let exact = 1.3 / ((s + 1.0) * (b * s + 1.0) * (b * b * s + 1.0) * (b.powi(3) * s + 1.0));
        assert!((tf_at(p.continuous(), s) - exact).abs() < 1e-12);
    }
}

#[test]
fn transfer_function_realisation() {
    let ss = StateSpace::from_transfer_function(&[2.0, 1.0], &[2.0, 3.0, 4.0]).unwrap();
    for s in [0.0, 0.5, 2.0] {
        let exact = (2.0 * s + 1.0) / (2.0 * s * s + 3.0 * s + 4.0);
        assert!((tf_at(&ss, s) - exact).abs() < 1e-14);
    }
    assert!(StateSpace::from_transfer_function(&[1.0, 0.0, 0.0], &[1.0, 1.0]).is_err());
    assert!(StateSpace::from_transfer_function(&[1.0], &[0.0, 1.0]).is_err());
}

#[test]
fn input_disturbance_and_param_change_act_at_the_right_sample() {
    // G_F at rest; disturbance +1 scheduled at sample 150: y_k = 0 up to k = 150, then moves.
    let mut p = plants::gf(1.0, 0.5, 0.1, 0.0).unwrap();
    let mut y = Vec::new();
    for k in 0..200 {
        if k == 150 {
            p.apply(&PlantEvent::InputDisturbance { value: 1.0 }).unwrap();
        }
        y.push(p.output());
        p.advance(0.0);
    }
    assert!(y[..=150].iter().all(|&v| v == 0.0));
    assert!(y[151] > 0.0);
    assert_eq!(p.input_disturbance(), 1.0);

    // Gain scaled at sample 10 in steady state under u = 1.
    let mut p = plants::gf(1.0, 0.5, 0.1, 1.0).unwrap();
    let mut y = Vec::new();
    for k in 0..40 {
        if k == 10 {
            p.apply(&PlantEvent::ScaleParam { param: "k".into(), factor: 2.0 }).unwrap();
        }
        y.push(p.output());
        p.advance(1.0);
    }
    assert_eq!(p.param("k"), Some(2.0));
    assert!(y[..=10].iter().all(|&v| (v - 1.0).abs() < 1e-12));
    assert!(y[11] > 1.0 + 1e-9);

    // CSTR: coolant temperature step at sample 5 moves T after sample 5 only.
    let mut c = Cstr::new(CstrParams::default(), 0.083, 103.0).unwrap();
    let mut t = Vec::new();
    for k in 0..10 {
        if k == 5 {
            c.apply(&PlantEvent::SetParam { param: "tc".into(), value: 352.0 }).unwrap();
        }
        t.push(c.state()[1]);
        c.advance(103.0);
    }
    assert!(t[..=5].iter().all(|&v| (v - t[0]).abs() < 1e-8), "{t:?}");
    assert!(t[6] > t[5] + 1e-6);
    assert_eq!(c.param("tc"), Some(352.0));
}

#[test]
fn unknown_and_invalid_params_are_refused() {
    let mut p = plants::gf(1.0, 0.5, 0.1, 0.0).unwrap();
    let err = p.apply(&PlantEvent::SetParam { param: "tau".into(), value: 1.0 }).unwrap_err();
    match &err {
        PlantError::UnknownParam { model, param, known } => {
            assert_eq!((*model, param.as_str(), known.as_str()), ("gf", "tau", "k, b"));
        }
        e => panic!("{e}"),
    }
    assert!(err.to_string().contains("tau") && err.to_string().contains("k, b"));
    let err = p.apply(&PlantEvent::SetParam { param: "b".into(), value: -1.0 }).unwrap_err();
    assert!(matches!(err, PlantError::InvalidParam { ref param, .. } if param == "b"), "{err}");
    assert_eq!(p.param("b"), Some(0.5), "a refused change leaves the plant unchanged");
    let err = p.apply(&PlantEvent::ScaleParam { param: "b".into(), factor: f64::NAN }).unwrap_err();
    assert!(matches!(err, PlantError::InvalidParam { .. }));
    assert!(p.apply(&PlantEvent::InputDisturbance { value: f64::INFINITY }).is_err());

    let mut m = plants::dc_motor(2.5, 0.9, 0.05, 0.0).unwrap();
    assert!(m.apply(&PlantEvent::SetParam { param: "t".into(), value: 0.0 }).is_err());
    assert!(m.apply(&PlantEvent::SetParam { param: "t".into(), value: 1.08 }).is_ok());

    let mut c = Cstr::new(CstrParams::default(), 0.083, 103.0).unwrap();
    let err = c.apply(&PlantEvent::ScaleParam { param: "ca".into(), factor: 1.0 }).unwrap_err();
    assert!(err.to_string().contains("`ca`") && err.to_string().contains("e_over_r"), "{err}");
    assert!(c.apply(&PlantEvent::SetParam { param: "v".into(), value: -1.0 }).is_err());
    assert_eq!(c.param("v"), Some(100.0));
}

#[test]
fn cstr_steady_state_satisfies_the_ode() {
    let p = CstrParams::default();
    let ss = plants::cstr::steady_state(&p, 103.0).unwrap();
    let r = p.rhs(&ss.x, 103.0);
    // Residual relative to the size of the terms of each equation.
    assert!(r[0].abs() < 1e-12 && r[1].abs() < 1e-9, "residual {r:?}");
    assert!((ss.x[0] - 0.0985).abs() < 5e-4, "CA = {}", ss.x[0]);
    assert!((ss.x[1] - 438.9).abs() < 0.1, "T = {}", ss.x[1]);
    // Independent check of the Jacobian by central differences.
    let (j, jq) = p.jacobian(&ss.x, 103.0);
    let hs = [1e-7, 1e-4];
    for col in 0..2 {
        let mut xp = ss.x;
        let mut xm = ss.x;
        xp[col] += hs[col];
        xm[col] -= hs[col];
        let (fp, fm) = (p.rhs(&xp, 103.0), p.rhs(&xm, 103.0));
        for row in 0..2 {
            let fd = (fp[row] - fm[row]) / (2.0 * hs[col]);
            assert!((fd - j[row][col]).abs() < 1e-5 * (1.0 + fd.abs()), "J[{row}][{col}] {} vs {fd}", j[row][col]);
        }
    }
    let (fp, fm) = (p.rhs(&ss.x, 103.0 + 1e-4), p.rhs(&ss.x, 103.0 - 1e-4));
    assert!(((fp[1] - fm[1]) / 2e-4 - jq[1]).abs() < 1e-6 * (1.0 + jq[1].abs()));
    println!(
        "CSTR steady state at q = 103: CA = {:.10}, T = {:.10}, eigenvalues {:?}, stable: {}",
        ss.x[0], ss.x[1], ss.eigenvalues, ss.stable
    );
    // The other two steady states exist as docs/method.md §7 says (near CA 0.48 and 0.96).
    let mid = plants::cstr::steady_state_from(&p, 103.0, [0.48, 400.0]).unwrap();
    let low = plants::cstr::steady_state_from(&p, 103.0, [0.96, 355.0]).unwrap();
    assert!((mid.x[0] - 0.48).abs() < 0.03 && (low.x[0] - 0.96).abs() < 0.03, "{mid:?} {low:?}");
    assert!(!mid.stable, "the middle steady state is a saddle");
    // The plant starts there and stays there.
    let mut c = Cstr::new(p, 0.083, 103.0).unwrap();
    let y = run_constant(&mut c, 103.0, 50);
    assert!(y.iter().all(|v| (v - ss.x[0]).abs() < 1e-10), "{:?}", &y[..5]);
}

fn cstr_run(rtol: f64, atol: f64) -> Vec<[f64; 2]> {
    let p = CstrParams { rtol, atol, ..CstrParams::default() };
    let mut c = Cstr::new(p, 0.083, 103.0).unwrap();
    let mut rng = Rng(42);
    let mut out = Vec::new();
    for k in 0..100 {
        if k == 40 {
            c.apply(&PlantEvent::ScaleParam { param: "caf".into(), factor: 0.98 }).unwrap();
        }
        out.push([c.state()[0], c.state()[1]]);
        c.advance(103.0 + 8.0 * rng.next());
    }
    out.push([c.state()[0], c.state()[1]]);
    out
}

#[test]
fn cstr_results_do_not_depend_on_the_tolerance() {
    let a = cstr_run(1e-10, 1e-12);
    let b = cstr_run(1e-12, 1e-14);
    let mut max = [0.0f64; 2];
    for (x, y) in a.iter().zip(&b) {
        max[0] = max[0].max((x[0] - y[0]).abs());
        max[1] = max[1].max((x[1] - y[1]).abs());
    }
    assert!(max[0] < 1e-8 && max[1] < 1e-8 * 440.0, "max difference {max:?}");
    // The trajectory moved (the test is not vacuous).
    assert!((a[100][0] - a[0][0]).abs() > 1e-4);
}

#[test]
fn cstr_gain_dca_dq_is_positive() {
    let p = CstrParams::default();
    let s0 = plants::cstr::steady_state(&p, 103.0).unwrap();
    let s1 = plants::cstr::steady_state(&p, 104.0).unwrap();
    assert!(s1.x[0] > s0.x[0] && s1.x[1] < s0.x[1]);
    // Dynamically too: a small coolant increase raises CA.
    let mut c = Cstr::new(p, 0.083, 103.0).unwrap();
    let y = run_constant(&mut c, 104.0, 60);
    assert!(y[60] > y[0] + 1e-5, "{:?}", &y[..10]);
    // The first move already has the right sign.
    assert!(y[1] > y[0]);
}

#[test]
#[allow(clippy::needless_range_loop)] // parallel indexing of state, Ad and Bd reads best
fn cstr_linearisation_matches_small_step_simulation() {
    let p = CstrParams::default();
    let ss = plants::cstr::steady_state(&p, 103.0).unwrap();
    let (ad, bd) = plants::cstr::linearise_zoh(&p, &ss.x, 103.0, 0.083).unwrap();
    println!("CSTR ZOH linearisation at q = 103, Ts = 0.083: Ad = {ad:?}, Bd = {bd:?}");
    // One sample of the non-linear plant under a small input step, against Bd * dq.
    let dq = 1e-3;
    let mut c = Cstr::new(p, 0.083, 103.0).unwrap();
    c.advance(103.0 + dq);
    for i in 0..2 {
        let dx = c.state()[i] - ss.x[i];
        assert!((dx - bd[i] * dq).abs() < 1e-3 * (bd[i] * dq).abs(), "Bd[{i}]: {dx} vs {}", bd[i] * dq);
    }
    // And a small state offset, against Ad.
    for col in 0..2 {
        let mut x = ss.x;
        let h = [1e-5, 1e-2][col];
        x[col] += h;
        c.set_state(x);
        c.advance(103.0);
        for row in 0..2 {
            let dx = c.state()[row] - ss.x[row];
            assert!((dx - ad[row][col] * h).abs() < 1e-3 * (ad[row][col] * h).abs() + 1e-9 * h.max(1.0), "Ad[{row}][{col}]");
        }
    }
}

#[test]
fn every_builtin_scenario_runs_open_loop_with_its_events() {
    use plant_process::scenarios;
    for name in scenarios::builtin_names() {
        let sc = scenarios::builtin(name).unwrap();
        let mut plant = sc.build().unwrap();
        let y0 = plant.output();
        let schedule = sc.event_schedule();
        let mut next = 0;
        let n = sc.n_samples();
        for k in 0..n {
            while next < schedule.len() && schedule[next].0 == k {
                plant.apply(&schedule[next].1).unwrap();
                next += 1;
            }
            assert!(plant.output().is_finite(), "{name} at sample {k}");
            if k + 1 < n {
                plant.advance(sc.u_ss);
            }
        }
        assert_eq!(next, schedule.len(), "{name}: every event applied");
        if sc.events.is_empty() {
            assert!((plant.output() - y0).abs() < 1e-9, "{name}: stays in steady state");
        }
    }
}
