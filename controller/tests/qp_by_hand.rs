//! The QP data of one MADRPC step built by hand from the formulas of docs/method.md §3 and §5
//! (`p = 4`, `c = 2`, every limit present), with nothing taken from the library but the
//! controller's own output, and compared entry by entry with what `Madrpc::step` assembled:
//! `H`, `q`, every inequality and equality row's coefficients and right-hand side. The step
//! checked is one where the applied input `u_{k-1}` differs from `u0_{k-1} - ur_{k-1}` (a
//! plant that applied something else), so the first rate row's shift `u_{k-1} - u0_{k-1} + ur_k`
//! is not `dur_k`.
#![allow(clippy::needless_range_loop)]

use madrpc::predictive::QpBudget;
use madrpc::{Controller, LoopSetup, Madrpc, MadrpcConfig, StepInput};
use shared_types::Limits;

const TS: f64 = 0.05;
const TAU: f64 = 0.9;
const B0: f64 = 2.8;
const P: usize = 4;
const C: usize = 2;
const GAMMA: f64 = 1.0;
const LAMBDA: f64 = 0.1;
const EPS1: f64 = 1e5;
const EPS2: f64 = 1e3;
const LIM: Limits =
    Limits { u_min: Some(-24.0), u_max: Some(20.0), du_min: Some(-5.0), du_max: Some(4.0), y_min: Some(-50.0), y_max: Some(40.0) };

/// `y` at `i` samples ahead of a unit state basis, and the step response, from `A`, `B` by
/// plain 2x2 arithmetic.
struct HandModel {
    /// `C A^i` for i = 0..=P+2.
    ca: Vec<[f64; 2]>,
    /// `s_i = sum_{j<i} C A^j B` for i = 0..=P+2.
    s: Vec<f64>,
}

fn hand_model() -> HandModel {
    let a = (-TS / TAU).exp();
    let one_minus_a = 1.0 - a; // fine at Ts/tau = 0.056
    let g1 = TAU * TS - TAU * TAU * one_minus_a;
    let g2 = TAU * one_minus_a;
    let am = [[1.0, g2], [0.0, a]];
    let bm = [B0 * g1, B0 * g2];
    let mut ca = vec![[1.0, 0.0]];
    let mut s = vec![0.0];
    for i in 0..P + 2 {
        let r = ca[i];
        // s_{i+1} = s_i + C A^i B
        s.push(s[i] + r[0] * bm[0] + r[1] * bm[1]);
        // C A^{i+1} = (C A^i) A
        ca.push([r[0] * am[0][0] + r[1] * am[1][0], r[0] * am[0][1] + r[1] * am[1][1]]);
    }
    HandModel { ca, s }
}

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() <= 1e-10 * (1.0 + a.abs().max(b.abs())), "{what}: code {a} vs hand {b}");
}

#[test]
fn qp_data_equal_the_hand_built_formulas_for_p4_c2() {
    let cfg = MadrpcConfig {
        tau: TAU,
        b0: B0,
        wo: 20.0,
        p: P,
        c: C,
        gamma: GAMMA,
        lambda: LAMBDA,
        eps1: EPS1,
        eps2: EPS2,
        max_iter: 200,
        backend: Default::default(),
    };
    let mut ctl = Madrpc::new(cfg, LoopSetup { ts: TS, limits: LIM, u_ss: 0.0, y0: 0.0 }).unwrap();
    let budget = QpBudget { max_iter: 200, deadline: None };
    let r = 15.0;
    let out1 = ctl.step(&StepInput { y: Some(0.0), r, u_applied_prev: 0.0, budget });
    // The plant applied 0.7 less than we asked: u_{k-1} != u0_{k-1} - ur_{k-1}.
    let applied = out1.u - 0.7;
    assert!((applied - (out1.u0 - out1.xh[2] / B0)).abs() > 0.5);
    let out2 = ctl.step(&StepInput { y: Some(0.02), r, u_applied_prev: applied, budget });

    // Step k's data: x_k = [xh1, xh2], ur_k = xh3/b0, u0_{k-1} = out1.u0, u_{k-1} = applied.
    let x = [out2.xh[0], out2.xh[1]];
    let ur = out2.xh[2] / B0;
    let u0_prev = out1.u0;
    let m = hand_model();
    let y_free: Vec<f64> = (1..=P + 2).map(|i| m.ca[i][0] * x[0] + m.ca[i][1] * x[1] + m.s[i] * u0_prev).collect();
    // G_{ij} = s_{i-j} for j < i (rows i = 1..P+2, columns j = 0..C-1).
    let g = |i: usize, j: usize| if j < i { m.s[i - j] } else { 0.0 };

    let s = &ctl.nominal_qp().structure;
    let (q, b_in, b_eq) = ctl.last_nominal_vectors();
    let n = C + 2;
    assert_eq!((s.h.nrows(), s.a_ineq.nrows(), s.a_eq.nrows()), (n, 4 * C + 2 * P + 1, 2));

    // H = blockdiag(2 (gamma G'G + lambda I), 2 p eps1, 4 eps2).
    for a in 0..n {
        for b in 0..n {
            let want = if a < C && b < C {
                2.0 * (GAMMA * (1..=P).map(|i| g(i, a) * g(i, b)).sum::<f64>() + if a == b { LAMBDA } else { 0.0 })
            } else if a == b && a == C {
                2.0 * P as f64 * EPS1
            } else if a == b && a == C + 1 {
                4.0 * EPS2
            } else {
                0.0
            };
            close(s.h[(a, b)], want, &format!("H[{a},{b}]"));
        }
    }
    // q = [-2 gamma G'(r - y_free); 0; 0].
    for j in 0..n {
        let want = if j < C { -2.0 * GAMMA * (1..=P).map(|i| g(i, j) * (r - y_free[i - 1])).sum::<f64>() } else { 0.0 };
        close(q[j], want, &format!("q[{j}]"));
    }

    // Inequality rows in the documented order, each (coefficients over [du0_0, du0_1, xi1, xi2], rhs).
    let shift = applied - u0_prev + ur;
    let mut rows: Vec<([f64; 4], f64)> = Vec::new();
    for i in 0..C {
        rows.push(([1.0, if i >= 1 { 1.0 } else { 0.0 }, 0.0, 0.0], 20.0 - u0_prev + ur));
        // L du0 <= u_max - u0 + ur
    }
    for i in 0..C {
        rows.push(([-1.0, if i >= 1 { -1.0 } else { 0.0 }, 0.0, 0.0], 24.0 + u0_prev - ur));
        // -L du0 <= -u_min + u0 - ur
    }
    for i in 0..C {
        let mut a = [0.0; 4];
        a[i] = 1.0;
        rows.push((a, 4.0 + if i == 0 { shift } else { 0.0 })); // du0_i <= du_max (+ shift)
    }
    for i in 0..C {
        let mut a = [0.0; 4];
        a[i] = -1.0;
        rows.push((a, 5.0 - if i == 0 { shift } else { 0.0 })); // -du0_i <= -du_min (- shift)
    }
    for i in 1..=P {
        rows.push(([g(i, 0), g(i, 1), -1.0, 0.0], 40.0 - y_free[i - 1])); // G du0 - xi1 <= y_max - y_free
    }
    for i in 1..=P {
        rows.push(([-g(i, 0), -g(i, 1), -1.0, 0.0], 50.0 + y_free[i - 1])); // -G du0 - xi1 <= -y_min + y_free
    }
    rows.push(([0.0, 0.0, -1.0, 0.0], 0.0)); // -xi1 <= 0
    assert_eq!(rows.len(), s.a_ineq.nrows());
    for (k, (a, b)) in rows.iter().enumerate() {
        for j in 0..n {
            close(s.a_ineq[(k, j)], a[j], &format!("A_ineq[{k},{j}]"));
        }
        close(b_in[k], *b, &format!("b_ineq[{k}]"));
    }
    // The first rate rows are the ones the applied input moves: make sure this step tests that.
    assert!((shift - (ur - out1.xh[2] / B0)).abs() > 0.5, "shift {shift} must differ from dur_k");

    // Equalities: Gt du0 - xi2 = r - yt_free at p+1, p+2.
    for (e, i) in [P + 1, P + 2].into_iter().enumerate() {
        let a = [g(i, 0), g(i, 1), 0.0, -1.0];
        for j in 0..n {
            close(s.a_eq[(e, j)], a[j], &format!("A_eq[{e},{j}]"));
        }
        close(b_eq[e], r - y_free[i - 1], &format!("b_eq[{e}]"));
    }

    // The fallback QP: the same rows, one slack per terminal row, cost eps2 (xi2_1^2 + xi2_2^2).
    let f = &ctl.fallback_qp().structure;
    assert_eq!(f.h.nrows(), C + 3);
    close(f.h[(C + 1, C + 1)], 2.0 * EPS2, "fallback H xi2_1");
    close(f.h[(C + 2, C + 2)], 2.0 * EPS2, "fallback H xi2_2");
    close(f.h[(C + 1, C + 2)], 0.0, "fallback H xi2_1 xi2_2");
    for e in 0..2 {
        for j in 0..C + 3 {
            let want = if j < C {
                g(P + 1 + e, j)
            } else if j == C + 1 + e {
                -1.0
            } else {
                0.0
            };
            close(f.a_eq[(e, j)], want, &format!("fallback A_eq[{e},{j}]"));
        }
    }
}
