//! Tests of the dense Goldfarb–Idnani backend: KKT conditions on every solve, agreement with
//! Clarabel (an interior-point solver, independent code), degenerate / infeasible cases,
//! budgets, warm start.

#![allow(clippy::needless_range_loop)] // index loops read like the maths here

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, ZeroConeT};
use madrpc::predictive::active_set::{ActiveSetSettings, DenseActiveSet};
use madrpc::predictive::backend::{QpBackend, QpBudget, QpReport, QpStatus, QpStructure};
use nalgebra::{DMatrix, DVector};
use proptest::prelude::*;
use std::time::{Duration, Instant};

// ---------------------------------------------------------------------------------------------
// Problem data
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct Problem {
    s: QpStructure,
    q: Vec<f64>,
    b_ineq: Vec<f64>,
    b_eq: Vec<f64>,
}

/// SplitMix64: small deterministic generator for test data.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-1, 1).
    fn sym(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

fn big() -> QpBudget {
    QpBudget { max_iter: 100_000, deadline: None }
}

fn random_spd(rng: &mut Rng, n: usize, spread: f64) -> DMatrix<f64> {
    let m = DMatrix::from_fn(n, n, |_, _| rng.sym());
    let mut h = &m * m.transpose() + DMatrix::identity(n, n) * 0.05;
    // Optional bad scaling: D H D with D spanning `spread` decades.
    if spread > 0.0 {
        let d: Vec<f64> = (0..n).map(|_| 10f64.powf(spread * rng.sym())).collect();
        for i in 0..n {
            for j in 0..n {
                h[(i, j)] *= d[i] * d[j];
            }
        }
    }
    (&h + h.transpose()) * 0.5
}

/// Random feasible problem: a random point `z0` satisfies every row (some of them tightly).
/// With `degenerate`, duplicate / scaled / redundant inequality rows and dependent (consistent)
/// equality rows are mixed in.
fn random_problem(seed: u64, n: usize, mi: usize, me: usize, degenerate: bool) -> Problem {
    let mut rng = Rng(seed);
    let h = random_spd(&mut rng, n, if seed.is_multiple_of(3) { 1.5 } else { 0.0 });
    let z0: Vec<f64> = (0..n).map(|_| rng.sym()).collect();
    let z0v = DVector::from_vec(z0.clone());
    let mut a = DMatrix::from_fn(mi, n, |_, _| rng.sym());
    let mut b = vec![0.0; mi];
    for i in 0..mi {
        let tight = rng.unit() < 0.3;
        let slack = if tight { 0.0 } else { rng.unit() };
        b[i] = (a.row(i) * &z0v)[0] + slack;
    }
    let me = me.min(n.saturating_sub(1));
    let mut aeq = DMatrix::from_fn(me, n, |_, _| rng.sym());
    if degenerate && mi >= 2 {
        for i in 0..mi {
            let roll = rng.unit();
            if roll < 0.15 {
                // exact duplicate of an earlier row
                let j = rng.below(i.max(1));
                if j != i {
                    let rj = a.row(j).clone_owned();
                    a.set_row(i, &rj);
                    b[i] = b[j];
                }
            } else if roll < 0.25 {
                // positively scaled duplicate
                let j = rng.below(i.max(1));
                if j != i {
                    let sc = 10f64.powf(3.0 * rng.sym());
                    let rj = a.row(j).clone_owned() * sc;
                    a.set_row(i, &rj);
                    b[i] = b[j] * sc;
                }
            } else if roll < 0.35 && i >= 2 {
                // redundant nonnegative combination (active at z0 if both parents are)
                let j = rng.below(i);
                let k = rng.below(i);
                let (al, be) = (rng.unit(), rng.unit());
                let row = a.row(j).clone_owned() * al + a.row(k).clone_owned() * be;
                a.set_row(i, &row);
                b[i] = al * b[j] + be * b[k];
            }
        }
        if me >= 2 {
            // last equality = combination of the others (consistent).
            let mut row = aeq.row(0).clone_owned() * 0.0;
            for e in 0..me - 1 {
                row += aeq.row(e).clone_owned() * rng.sym();
            }
            aeq.set_row(me - 1, &row);
        }
    }
    let b_eq: Vec<f64> = (0..me).map(|e| (aeq.row(e) * &z0v)[0]).collect();
    // q such that the unconstrained optimum is well outside the feasible region.
    let q: Vec<f64> = (0..n).map(|_| 5.0 * rng.sym()).collect();
    Problem { s: QpStructure { h, a_ineq: a, a_eq: aeq }, q, b_ineq: b, b_eq }
}

/// Step response of 1/(s(s+1)) sampled at 0.1: y(t) = t - 1 + e^{-t}.
fn step_coeffs(c: usize) -> Vec<f64> {
    (1..=c)
        .map(|k| {
            let t = 0.1 * k as f64;
            t - 1.0 + (-t).exp()
        })
        .collect()
}

/// Structure shaped like the MADRPC QP: `z = [du (c); xi1; xi2]`.
fn mpc_structure(c: usize, gamma: f64, lambda: f64, p: f64) -> (QpStructure, DMatrix<f64>) {
    let g = step_coeffs(c);
    let gm = DMatrix::from_fn(c, c, |i, j| if j <= i { g[i - j] } else { 0.0 });
    let n = c + 2;
    let mut h = DMatrix::zeros(n, n);
    let hd = (gm.transpose() * &gm * gamma + DMatrix::identity(c, c) * lambda) * 2.0;
    h.view_mut((0, 0), (c, c)).copy_from(&hd);
    h[(c, c)] = 2.0 * p * 1e5;
    h[(c + 1, c + 1)] = 4.0 * 1e5;
    let mi = 6 * c + 1;
    let mut a = DMatrix::zeros(mi, n);
    let mut r = 0;
    for sign in [1.0, -1.0] {
        for i in 0..c {
            for j in 0..=i {
                a[(r, j)] = sign; // ±L du
            }
            r += 1;
        }
    }
    for sign in [1.0, -1.0] {
        for i in 0..c {
            a[(r, i)] = sign; // box on du_i
            r += 1;
        }
    }
    for sign in [1.0, -1.0] {
        for i in 0..c {
            for j in 0..c {
                a[(r, j)] = sign * gm[(i, j)]; // ±G du - xi1
            }
            a[(r, c)] = -1.0;
            r += 1;
        }
    }
    a[(r, c)] = -1.0; // -xi1 <= 0
    r += 1;
    assert_eq!(r, mi);
    let mut aeq = DMatrix::zeros(2, n);
    for (e, row) in [c - 2, c - 1].into_iter().enumerate() {
        for j in 0..c {
            aeq[(e, j)] = gm[(row, j)];
        }
        aeq[(e, c + 1)] = -1.0;
    }
    (QpStructure { h, a_ineq: a, a_eq: aeq }, gm)
}

/// Per-step MPC vectors: free response `f`, reference `w`, previous input `u_prev`.
#[allow(clippy::too_many_arguments)]
fn mpc_vectors(
    c: usize,
    gm: &DMatrix<f64>,
    gamma: f64,
    f: &[f64],
    w: f64,
    u_prev: f64,
    (umin, umax, dumax): (f64, f64, f64),
    (ymin, ymax): (f64, f64),
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let n = c + 2;
    let e = DVector::from_fn(c, |i, _| f[i] - w);
    let qd = gm.transpose() * e * (2.0 * gamma);
    let mut q = vec![0.0; n];
    q[..c].copy_from_slice(qd.as_slice());
    let mut b = Vec::with_capacity(6 * c + 1);
    b.extend((0..c).map(|_| umax - u_prev));
    b.extend((0..c).map(|_| -(umin - u_prev)));
    b.extend((0..c).map(|_| dumax));
    b.extend((0..c).map(|_| dumax));
    b.extend((0..c).map(|i| ymax - f[i]));
    b.extend((0..c).map(|i| -(ymin - f[i])));
    b.push(0.0);
    // Both terminal rows share xi2, so their right-hand sides must differ only by what du can
    // produce; equal targets keep du = 0, xi2 = f_end - w feasible.
    let beq = vec![w - f[c - 1], w - f[c - 1]];
    (q, b, beq)
}

fn mpc_problem(c: usize, seed: u64) -> Problem {
    let mut rng = Rng(seed);
    let (gamma, lambda, p) = (1.0 + rng.unit(), 0.01 + rng.unit(), 1.0 + 9.0 * rng.unit());
    let (s, gm) = mpc_structure(c, gamma, lambda, p);
    let y0 = 2.0 * rng.sym();
    let v0 = rng.sym();
    let f: Vec<f64> = (0..c).map(|i| y0 + v0 * 0.1 * (i + 1) as f64).collect();
    let w = 3.0 * rng.sym();
    let u_prev = 0.8 * rng.sym();
    let (q, b, beq) = mpc_vectors(c, &gm, gamma, &f, w, u_prev, (-1.0, 1.0, 0.2 + 0.3 * rng.unit()), (-1.5, 1.5));
    Problem { s, q, b_ineq: b, b_eq: beq }
}

// ---------------------------------------------------------------------------------------------
// Independent checks
// ---------------------------------------------------------------------------------------------

fn inf_norm(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}

/// Full KKT check of a solution with the solver's multipliers.
fn check_kkt(p: &Problem, solver: &DenseActiveSet, z: &[f64]) -> Result<(), String> {
    let n = p.s.n();
    let zv = DVector::from_column_slice(z);
    let lam = solver.multipliers_ineq();
    let nu = solver.multipliers_eq();
    if lam.len() != p.s.m_ineq() || nu.len() != p.s.m_eq() {
        return Err("multiplier lengths".into());
    }
    let zscale = 1.0 + inf_norm(z);
    // primal feasibility + complementarity
    let az = &p.s.a_ineq * &zv;
    for i in 0..p.s.m_ineq() {
        let an = p.s.a_ineq.row(i).norm();
        let tol = 1e-7 * (an * zscale + p.b_ineq[i].abs());
        let viol = az[i] - p.b_ineq[i];
        if viol > tol {
            return Err(format!("row {i} violated by {viol:e} (tol {tol:e})"));
        }
        if lam[i] < 0.0 {
            return Err(format!("lambda[{i}] = {} < 0", lam[i]));
        }
        // complementary slackness, scaled by the multiplier's contribution
        let gap = lam[i] * (p.b_ineq[i] - az[i]);
        if gap.abs() > 1e-7 * (1.0 + lam[i] * an) * zscale {
            return Err(format!("complementarity row {i}: {gap:e}"));
        }
        if lam[i] > 0.0 && !solver.active_set().contains(&i) {
            return Err(format!("lambda[{i}] > 0 but row not in active set"));
        }
    }
    let aeqz = &p.s.a_eq * &zv;
    for e in 0..p.s.m_eq() {
        let an = p.s.a_eq.row(e).norm();
        let tol = 1e-7 * (an * zscale + p.b_eq[e].abs());
        if (aeqz[e] - p.b_eq[e]).abs() > tol {
            return Err(format!("equality {e} residual {:e}", aeqz[e] - p.b_eq[e]));
        }
    }
    // stationarity, per component relative to the magnitude of the terms summed there
    let lamv = DVector::from_column_slice(lam);
    let nuv = DVector::from_column_slice(nu);
    let res = &p.s.h * &zv + DVector::from_column_slice(&p.q) + p.s.a_ineq.transpose() * &lamv + p.s.a_eq.transpose() * &nuv;
    let abs = |m: &DMatrix<f64>| m.map(f64::abs);
    let mag = abs(&p.s.h) * zv.map(f64::abs)
        + DVector::from_iterator(n, p.q.iter().map(|v| v.abs()))
        + abs(&p.s.a_ineq).transpose() * lamv.map(f64::abs)
        + abs(&p.s.a_eq).transpose() * nuv.map(f64::abs);
    for i in 0..n {
        if res[i].abs() > 1e-8 * (1.0 + mag[i]) {
            return Err(format!("stationarity residual [{i}] = {:e} (term magnitude {:e})", res[i], mag[i]));
        }
    }
    Ok(())
}

fn objective(p: &Problem, z: &[f64]) -> f64 {
    let zv = DVector::from_column_slice(z);
    0.5 * (zv.transpose() * &p.s.h * &zv)[0] + (DVector::from_column_slice(&p.q).dot(&zv))
}

/// Solve with Clarabel. `None` when Clarabel does not report `Solved`.
/// Clarabel's answer: status, primal `z`, and the bound on how far its objective may be from the
/// true optimum given its own accuracy (see [`clarabel_objective_bound`]).
fn clarabel_solve(p: &Problem) -> Option<(SolverStatus, Vec<f64>, f64)> {
    let n = p.s.n();
    let (mi, me) = (p.s.m_ineq(), p.s.m_eq());
    let mut pu = p.s.h.clone();
    for i in 0..n {
        for j in 0..i {
            pu[(i, j)] = 0.0;
        }
    }
    let rows_p: Vec<Vec<f64>> = (0..n).map(|i| (0..n).map(|j| pu[(i, j)]).collect()).collect();
    let pcsc = CscMatrix::from(&rows_p);
    let mut rows_a: Vec<Vec<f64>> = Vec::with_capacity(me + mi);
    for e in 0..me {
        rows_a.push(p.s.a_eq.row(e).iter().copied().collect());
    }
    for i in 0..mi {
        rows_a.push(p.s.a_ineq.row(i).iter().copied().collect());
    }
    let acsc = if rows_a.is_empty() { CscMatrix::zeros((0, n)) } else { CscMatrix::from(&rows_a) };
    let mut b = p.b_eq.clone();
    b.extend_from_slice(&p.b_ineq);
    let mut cones = Vec::new();
    if me > 0 {
        cones.push(ZeroConeT(me));
    }
    if mi > 0 {
        cones.push(NonnegativeConeT(mi));
    }
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .tol_gap_abs(1e-10)
        .tol_gap_rel(1e-10)
        .tol_feas(1e-10)
        .max_iter(200)
        .build()
        .unwrap();
    let mut solver = DefaultSolver::new(&pcsc, &p.q, &acsc, &b, &cones, settings).ok()?;
    solver.solve();
    let bound = clarabel_objective_bound(p, &solver.solution.x, &solver.solution.z, 1e-10, 1e-10);
    Some((solver.solution.status, solver.solution.x.clone(), bound))
}

/// How far the objective of an interior-point answer may lie from the optimum, from the
/// solver's documented termination rule: a duality gap within `gap_abs + gap_rel |f|`, and a
/// primal point that may violate rows by the residual it reports; each violation moves the
/// objective by at most its multiplier times the violation (first-order Lagrangian bound). The
/// sum is the bound, with a factor 10 for the second-order terms and round-off. `y` is
/// clarabel's dual vector in its row order (equalities first).
fn clarabel_objective_bound(p: &Problem, zc: &[f64], y: &[f64], gap_abs: f64, gap_rel: f64) -> f64 {
    let me = p.s.m_eq();
    let mut weighted_violation = 0.0;
    for e in 0..me {
        let r: f64 = p.s.a_eq.row(e).iter().zip(zc).map(|(a, z)| a * z).sum::<f64>() - p.b_eq[e];
        weighted_violation += y[e].abs() * r.abs();
    }
    for i in 0..p.s.m_ineq() {
        let r: f64 = p.s.a_ineq.row(i).iter().zip(zc).map(|(a, z)| a * z).sum::<f64>() - p.b_ineq[i];
        weighted_violation += y[me + i].abs() * r.max(0.0);
    }
    let f = objective(p, zc);
    10.0 * (gap_abs + gap_rel * f.abs() + weighted_violation) + 1e-12 * (1.0 + f.abs())
}

fn solve(solver: &mut DenseActiveSet, p: &Problem) -> (QpReport, Vec<f64>) {
    let mut z = vec![f64::NAN; p.s.n()];
    let rep = solver.solve(&p.q, &p.b_ineq, &p.b_eq, None, big(), &mut z);
    (rep, z)
}

/// Solve, check status, KKT, the reported objective and (optionally) Clarabel agreement.
#[derive(Debug, Clone, Copy)]
struct Compare {
    /// max |z - z_clarabel| / (1 + |z_clarabel|)
    z_tol: f64,
    /// max |f - f_clarabel| / (1 + |f|)
    f_tol: f64,
    /// fail when Clarabel does not report `Solved`
    require_solved: bool,
}

/// Well-conditioned random problems: Clarabel at 1e-10 tolerances pins z to ~1e-8.
const STRICT: Option<Compare> = Some(Compare { z_tol: 1e-6, f_tol: 1e-8, require_solved: true });

/// MPC-shaped problems: H has condition ~1e7 (slack weights 1e5 next to du curvature ~1e-2),
/// so the objective is flat along some du directions and Clarabel's z (which violates the
/// equalities by ~1e-11) is only good to ~1e-4 there; the KKT check stays exact.
/// Clarabel's equality residual, weighted by the slack weights, moves its objective by ~1e-9
/// relative (seed 4213111347198677571, c = 20), hence `f_tol` 1e-8.
const LOOSE: Option<Compare> = Some(Compare { z_tol: 2e-3, f_tol: 1e-8, require_solved: false });

fn solve_and_verify(p: &Problem, settings: ActiveSetSettings, compare: Option<Compare>) -> Result<(), String> {
    let mut solver = DenseActiveSet::new(&p.s, settings).map_err(|e| e.to_string())?;
    let (rep, z) = solve(&mut solver, p);
    if !rep.status.has_solution() {
        return Err(format!("status {:?} after {} iterations", rep.status, rep.iterations));
    }
    check_kkt(p, &solver, &z)?;
    let f = objective(p, &z);
    if (f - rep.objective).abs() > 1e-9 * (1.0 + f.abs()) {
        return Err(format!("objective {} vs recomputed {}", rep.objective, f));
    }
    if let Some(cmp) = compare {
        match clarabel_solve(p) {
            Some((SolverStatus::Solved, zc, f_bound)) => {
                let diff = z.iter().zip(&zc).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
                let scale = 1.0 + inf_norm(&zc);
                let fc = objective(p, &zc);
                // The objectives may differ by clarabel's own accuracy (its bound), or by the
                // fixed relative tolerance of the comparison, whichever is larger.
                let f_allowed = f_bound.max(cmp.f_tol * (1.0 + f.abs()));
                // A z difference only counts when our objective is not the better one: on
                // ill-conditioned random problems clarabel's z is off by ~1e-6 along flat
                // directions while its objective is the higher (seeds 1915, 3472, 3742).
                let z_off = diff > cmp.z_tol * scale && f > fc - 1e-12 * (1.0 + f.abs());
                if z_off || (f - fc).abs() > f_allowed {
                    return Err(format!(
                        "differs from clarabel: |dz| = {diff:e}, f {f} vs {fc} (|df| = {:e}, clarabel's bound {f_bound:e})",
                        (f - fc).abs()
                    ));
                }
            }
            Some((st, _, _)) if !cmp.require_solved => {
                eprintln!("note: clarabel status {st:?}; only KKT checked");
            }
            other => return Err(format!("clarabel did not solve a feasible problem: {:?}", other.map(|o| o.0))),
        }
    }
    // Solving the same data again (now warm) must give the same point.
    let (rep2, z2) = solve(&mut solver, p);
    if !rep2.status.has_solution() {
        return Err(format!("warm re-solve status {:?}", rep2.status));
    }
    let d = z.iter().zip(&z2).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    if d > 1e-8 * (1.0 + inf_norm(&z)) {
        return Err(format!("warm re-solve moved by {d:e}"));
    }
    check_kkt(p, &solver, &z2)?;
    Ok(())
}

fn structure(h: &[&[f64]], a: &[&[f64]], aeq: &[&[f64]], n: usize) -> QpStructure {
    let mk = |rows: &[&[f64]]| DMatrix::from_fn(rows.len(), n, |i, j| rows[i][j]);
    QpStructure { h: mk(h), a_ineq: mk(a), a_eq: mk(aeq) }
}

// ---------------------------------------------------------------------------------------------
// Hand-made cases
// ---------------------------------------------------------------------------------------------

#[test]
fn unconstrained_and_simple_box() {
    let s = structure(&[&[2.0, 0.0], &[0.0, 4.0]], &[], &[], 2);
    let p = Problem { s, q: vec![-2.0, -4.0], b_ineq: vec![], b_eq: vec![] };
    let mut solver = DenseActiveSet::new(&p.s, ActiveSetSettings::default()).unwrap();
    assert_eq!(solver.name(), "active_set");
    let (rep, z) = solve(&mut solver, &p);
    assert!(rep.status.has_solution(), "{:?}", rep.status);
    assert_eq!(rep.iterations, 0);
    assert!((z[0] - 1.0).abs() < 1e-14 && (z[1] - 1.0).abs() < 1e-14);
    assert!((rep.objective + 3.0).abs() < 1e-12);

    // z <= 0.5 on both: solution (0.5, 0.5), multipliers 1 and 2.
    let s = structure(&[&[2.0, 0.0], &[0.0, 4.0]], &[&[1.0, 0.0], &[0.0, 1.0]], &[], 2);
    let p = Problem { s, q: vec![-2.0, -4.0], b_ineq: vec![0.5, 0.5], b_eq: vec![] };
    let mut solver = DenseActiveSet::new(&p.s, ActiveSetSettings::default()).unwrap();
    let (rep, z) = solve(&mut solver, &p);
    assert!(rep.status.has_solution(), "{:?}", rep.status);
    assert!((z[0] - 0.5).abs() < 1e-14 && (z[1] - 0.5).abs() < 1e-14);
    let lam = solver.multipliers_ineq();
    assert!((lam[0] - 1.0).abs() < 1e-12 && (lam[1] - 2.0).abs() < 1e-12);
    let mut act = solver.active_set().to_vec();
    act.sort();
    assert_eq!(act, vec![0, 1]);
    check_kkt(&p, &solver, &z).unwrap();
}

#[test]
fn infeasible_bounds() {
    // z1 <= -1 and -z1 <= -1  (z1 >= 1)
    let s = structure(&[&[1.0, 0.0], &[0.0, 1.0]], &[&[1.0, 0.0], &[-1.0, 0.0]], &[], 2);
    let mut solver = DenseActiveSet::new(&s, ActiveSetSettings::default()).unwrap();
    let mut z = [0.0; 2];
    for q in [[0.0, 0.0], [5.0, 1.0], [-5.0, 0.0]] {
        let rep = solver.solve(&q, &[-1.0, -1.0], &[], None, big(), &mut z);
        assert_eq!(rep.status, QpStatus::Infeasible, "q = {q:?}");
    }
    // Feasible again with other b.
    let rep = solver.solve(&[0.0, 0.0], &[1.0, -0.5], &[], None, big(), &mut z);
    assert!(rep.status.has_solution(), "{:?}", rep.status);
    assert!((z[0] - 0.5).abs() < 1e-12);
}

#[test]
fn infeasible_combination() {
    // z1 + z2 <= -1, z1 >= 0, z2 >= 0: infeasible only jointly.
    let s = structure(&[&[1.0, 0.0], &[0.0, 1.0]], &[&[1.0, 1.0], &[-1.0, 0.0], &[0.0, -1.0]], &[], 2);
    let mut solver = DenseActiveSet::new(&s, ActiveSetSettings::default()).unwrap();
    let mut z = [0.0; 2];
    let rep = solver.solve(&[1.0, -3.0], &[-1.0, 0.0, 0.0], &[], None, big(), &mut z);
    assert_eq!(rep.status, QpStatus::Infeasible);
}

#[test]
fn equalities_dependent_consistent_and_inconsistent() {
    let h: &[&[f64]] = &[&[1.0, 0.0, 0.0], &[0.0, 1.0, 0.0], &[0.0, 0.0, 1.0]];
    let aeq: &[&[f64]] = &[&[1.0, 1.0, 0.0], &[2.0, 2.0, 0.0], &[0.0, 1.0, 1.0]];
    let s = structure(h, &[], aeq, 3);
    let mut solver = DenseActiveSet::new(&s, ActiveSetSettings::default()).unwrap();
    let mut z = [0.0; 3];
    let rep = solver.solve(&[0.0; 3], &[], &[1.0, 3.0, 0.0], None, big(), &mut z);
    assert_eq!(rep.status, QpStatus::Infeasible);
    let p = Problem { s: s.clone(), q: vec![0.3, -0.2, 0.1], b_ineq: vec![], b_eq: vec![1.0, 2.0, 0.5] };
    solve_and_verify(&p, ActiveSetSettings::default(), STRICT).unwrap();
    // Equality inconsistent with an inequality: z1 = 2, z1 <= 1.
    let s = structure(&[&[1.0, 0.0], &[0.0, 1.0]], &[&[1.0, 0.0]], &[&[1.0, 0.0]], 2);
    let mut solver = DenseActiveSet::new(&s, ActiveSetSettings::default()).unwrap();
    let mut z = [0.0; 2];
    let rep = solver.solve(&[0.0; 2], &[1.0], &[2.0], None, big(), &mut z);
    assert_eq!(rep.status, QpStatus::Infeasible);
}

#[test]
fn equality_dependent_on_active_inequalities() {
    // z1 = 1 as an equality, z1 <= 1 and (duplicate) 2 z1 <= 2 as inequalities, q pushes z1
    // up; also z1 + z2 <= 1.5 and an equality-like pair of inequalities on z2.
    let h: &[&[f64]] = &[&[2.0, 0.5], &[0.5, 1.0]];
    let a: &[&[f64]] = &[&[1.0, 0.0], &[2.0, 0.0], &[1.0, 1.0], &[0.0, 1.0], &[0.0, -1.0]];
    let aeq: &[&[f64]] = &[&[1.0, 0.0], &[1.0, 1.0]];
    let p = Problem { s: structure(h, a, aeq, 2), q: vec![-10.0, -10.0], b_ineq: vec![1.0, 2.0, 1.5, 0.5, -0.5], b_eq: vec![1.0, 1.5] };
    solve_and_verify(&p, ActiveSetSettings::default(), STRICT).unwrap();
}

#[test]
fn many_constraints_active_at_one_point() {
    // 40 distinct hyperplanes all through the point (0.3, -0.2, 0.1) bounding a cone; the
    // objective pulls into the cone's apex.
    let mut rng = Rng(7);
    let n = 3;
    let apex = DVector::from_vec(vec![0.3, -0.2, 0.1]);
    let mut rows = Vec::new();
    for _ in 0..40 {
        // normals with positive first component: cone {a'(z-apex) <= 0}
        let r: Vec<f64> = vec![1.0 + rng.unit(), 0.3 * rng.sym(), 0.3 * rng.sym()];
        rows.push(r);
    }
    let a = DMatrix::from_fn(40, n, |i, j| rows[i][j]);
    let b: Vec<f64> = (0..40).map(|i| (a.row(i) * &apex)[0]).collect();
    let p = Problem {
        s: QpStructure { h: DMatrix::identity(n, n), a_ineq: a, a_eq: DMatrix::zeros(0, n) },
        q: vec![-10.0, 0.2, -0.1],
        b_ineq: b,
        b_eq: vec![],
    };
    solve_and_verify(&p, ActiveSetSettings::default(), STRICT).unwrap();
}

#[test]
fn duplicate_rows_and_zero_rows_and_infinite_bounds() {
    let h: &[&[f64]] = &[&[1.0, 0.0], &[0.0, 1.0]];
    let a: &[&[f64]] = &[&[1.0, 1.0], &[1.0, 1.0], &[1e6, 1e6], &[1e-6, 1e-6], &[0.0, 0.0], &[1.0, 0.0], &[-1.0, 0.0]];
    let p = Problem {
        s: structure(h, a, &[], 2),
        q: vec![-3.0, -2.0],
        b_ineq: vec![1.0, 1.0, 1e6, 1e-6, 0.0, f64::INFINITY, 5.0],
        b_eq: vec![],
    };
    solve_and_verify(&p, ActiveSetSettings::default(), STRICT).unwrap_or_else(|e| {
        // Clarabel cannot take +inf rows; redo the KKT part alone.
        if e.contains("clarabel") {
            solve_and_verify(&p, ActiveSetSettings::default(), None).unwrap();
        } else {
            panic!("{e}");
        }
    });
    // zero row with negative bound: 0 <= -1 is infeasible
    let mut solver = DenseActiveSet::new(&p.s, ActiveSetSettings::default()).unwrap();
    let mut b = p.b_ineq.clone();
    b[4] = -1.0;
    let mut z = [0.0; 2];
    let rep = solver.solve(&p.q, &b, &[], None, big(), &mut z);
    assert_eq!(rep.status, QpStatus::Infeasible);
}

#[test]
fn iteration_and_time_limits() {
    let p = mpc_problem(20, 3);
    let mut solver = DenseActiveSet::new(&p.s, ActiveSetSettings::default()).unwrap();
    let (full, _) = solve(&mut solver, &p);
    assert!(full.status.has_solution(), "{:?}", full.status);
    assert!(full.iterations > 3, "test problem too easy: {}", full.iterations);
    for limit in [0u32, 1, 2, full.iterations / 2] {
        let mut cold = DenseActiveSet::new(&p.s, ActiveSetSettings::default()).unwrap();
        let mut z = vec![0.0; p.s.n()];
        let budget = QpBudget { max_iter: limit, deadline: None };
        let rep = cold.solve(&p.q, &p.b_ineq, &p.b_eq, None, budget, &mut z);
        assert_eq!(rep.status, QpStatus::IterationLimit, "limit {limit}");
        assert!(rep.iterations <= limit);
    }
    // settings cap
    let mut capped = DenseActiveSet::new(&p.s, ActiveSetSettings::default().with_max_iter(2)).unwrap();
    let (rep, _) = solve(&mut capped, &p);
    assert_eq!(rep.status, QpStatus::IterationLimit);
    assert!(rep.iterations <= 2);
    // deadline already passed
    let mut z = vec![0.0; p.s.n()];
    let past = Instant::now() - Duration::from_millis(1);
    let rep = solver.solve(&p.q, &p.b_ineq, &p.b_eq, None, QpBudget { max_iter: 1000, deadline: Some(past) }, &mut z);
    assert_eq!(rep.status, QpStatus::TimeLimit);
    // generous deadline
    let rep = solver.solve(
        &p.q,
        &p.b_ineq,
        &p.b_eq,
        None,
        QpBudget { max_iter: 1000, deadline: Some(Instant::now() + Duration::from_secs(60)) },
        &mut z,
    );
    assert!(rep.status.has_solution(), "{:?}", rep.status);
}

#[test]
fn bad_inputs_never_panic() {
    let p = random_problem(11, 5, 8, 1, false);
    let mut solver = DenseActiveSet::new(&p.s, ActiveSetSettings::default()).unwrap();
    let mut z = vec![0.0; 5];
    let mut q = p.q.clone();
    q[2] = f64::NAN;
    let rep = solver.solve(&q, &p.b_ineq, &p.b_eq, None, big(), &mut z);
    assert_eq!(rep.status, QpStatus::NumericalError);
    q[2] = f64::INFINITY;
    let rep = solver.solve(&q, &p.b_ineq, &p.b_eq, None, big(), &mut z);
    assert_eq!(rep.status, QpStatus::NumericalError);
    let mut b = p.b_ineq.clone();
    b[0] = f64::NAN;
    let rep = solver.solve(&p.q, &b, &p.b_eq, None, big(), &mut z);
    assert_eq!(rep.status, QpStatus::NumericalError);
    let rep = solver.solve(&p.q, &p.b_ineq, &[f64::NAN], None, big(), &mut z);
    assert_eq!(rep.status, QpStatus::NumericalError);
    let rep = solver.solve(&p.q[..4], &p.b_ineq, &p.b_eq, None, big(), &mut z);
    assert_eq!(rep.status, QpStatus::NumericalError);
    let rep = solver.solve(&p.q, &p.b_ineq, &p.b_eq, None, big(), &mut z[..3]);
    assert_eq!(rep.status, QpStatus::NumericalError);
    // Huge but finite data.
    let qh: Vec<f64> = p.q.iter().map(|v| v * 1e300).collect();
    let rep = solver.solve(&qh, &p.b_ineq, &p.b_eq, None, big(), &mut z);
    assert!(matches!(rep.status, QpStatus::NumericalError | QpStatus::Optimal | QpStatus::Infeasible));
    // Still fine afterwards.
    let rep = solver.solve(&p.q, &p.b_ineq, &p.b_eq, None, big(), &mut z);
    assert!(rep.status.has_solution(), "{:?}", rep.status);

    // Setup errors.
    let mut s = p.s.clone();
    s.h[(0, 0)] = -1.0;
    assert!(DenseActiveSet::new(&s, ActiveSetSettings::default()).is_err());
    let mut s = p.s.clone();
    s.h[(0, 1)] += 1.0;
    assert!(DenseActiveSet::new(&s, ActiveSetSettings::default()).is_err());
    let mut s = p.s.clone();
    s.a_ineq[(0, 0)] = f64::NAN;
    assert!(DenseActiveSet::new(&s, ActiveSetSettings::default()).is_err());
    let mut s = p.s.clone();
    s.a_eq = DMatrix::zeros(1, 4);
    assert!(DenseActiveSet::new(&s, ActiveSetSettings::default()).is_err());
}

#[test]
fn settings_builder() {
    let d = ActiveSetSettings::default();
    assert_eq!(d.feas_tol, 1e-9);
    assert_eq!(d.lin_dep_tol, 1e-10);
    assert_eq!(d.max_iter, None);
    assert!(d.warm_start);
    let s = d.with_feas_tol(1e-7).with_lin_dep_tol(1e-12).with_max_iter(50).with_warm_start(false).with_time_check_every(0);
    assert_eq!(s.feas_tol, 1e-7);
    assert_eq!(s.lin_dep_tol, 1e-12);
    assert_eq!(s.max_iter, Some(50));
    assert!(!s.warm_start);
    assert_eq!(s.time_check_every, 1);
}

#[test]
fn mpc_shaped_against_clarabel() {
    for c in [5usize, 9, 20] {
        for seed in 0..12u64 {
            let p = mpc_problem(c, seed * 31 + c as u64);
            solve_and_verify(&p, ActiveSetSettings::default(), LOOSE).unwrap_or_else(|e| panic!("c = {c}, seed = {seed}: {e}"));
        }
    }
}

/// A drifting sequence of MPC problems: warm and cold solvers must agree at every step; the
/// warm one should need no more iterations in total (reported, asserted as `<=`).
#[test]
fn warm_start_drifting_sequence() {
    for c in [5usize, 9, 20] {
        let (gamma, lambda, p) = (1.0, 0.1, 2.0);
        let (s, gm) = mpc_structure(c, gamma, lambda, p);
        let mut warm = DenseActiveSet::new(&s, ActiveSetSettings::default()).unwrap();
        let mut cold = DenseActiveSet::new(&s, ActiveSetSettings::default().with_warm_start(false)).unwrap();
        let (mut it_w, mut it_c) = (0u32, 0u32);
        let steps = 120;
        for k in 0..steps {
            let t = k as f64 * 0.05;
            let y0 = 1.2 * (0.7 * t).sin();
            let v0 = 0.8 * (0.5 * t).cos();
            let f: Vec<f64> = (0..c).map(|i| y0 + v0 * 0.1 * (i + 1) as f64).collect();
            let w = if (k / 40) % 2 == 0 { 1.0 } else { -1.0 };
            let u_prev = 0.9 * (0.3 * t).sin();
            let (q, b, beq) = mpc_vectors(c, &gm, gamma, &f, w, u_prev, (-1.0, 1.0, 0.3), (-1.5, 1.5));
            let prob = Problem { s: s.clone(), q, b_ineq: b, b_eq: beq };
            let (rw, zw) = solve(&mut warm, &prob);
            let (rc, zc) = solve(&mut cold, &prob);
            assert_eq!(rw.status, QpStatus::Optimal, "warm, c={c}, k={k}");
            assert_eq!(rc.status, QpStatus::Optimal, "cold, c={c}, k={k}");
            check_kkt(&prob, &warm, &zw).unwrap_or_else(|e| panic!("warm c={c} k={k}: {e}"));
            check_kkt(&prob, &cold, &zc).unwrap_or_else(|e| panic!("cold c={c} k={k}: {e}"));
            let d = zw.iter().zip(&zc).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(d < 1e-8 * (1.0 + inf_norm(&zc)), "c={c} k={k}: |dz| = {d:e}");
            it_w += rw.iterations;
            it_c += rc.iterations;
        }
        eprintln!("c = {c}: mean iterations warm {:.2}, cold {:.2}", it_w as f64 / steps as f64, it_c as f64 / steps as f64);
        assert!(it_w <= it_c, "warm {it_w} > cold {it_c}");
    }
}

#[test]
fn warm_start_random_drift() {
    // Random problem, q and b drifting; also includes infeasible-then-feasible transitions.
    let p0 = random_problem(99, 12, 40, 2, true);
    let mut warm = DenseActiveSet::new(&p0.s, ActiveSetSettings::default()).unwrap();
    let mut cold = DenseActiveSet::new(&p0.s, ActiveSetSettings::default().with_warm_start(false)).unwrap();
    let mut rng = Rng(5);
    let mut p = p0.clone();
    for k in 0..60 {
        for v in p.q.iter_mut() {
            *v += 0.2 * rng.sym();
        }
        for v in p.b_ineq.iter_mut() {
            *v += 0.02 * rng.unit(); // only loosen: stays feasible
        }
        let (rw, zw) = solve(&mut warm, &p);
        let (rc, zc) = solve(&mut cold, &p);
        assert_eq!(rw.status, QpStatus::Optimal, "k={k}");
        assert_eq!(rc.status, QpStatus::Optimal, "k={k}");
        check_kkt(&p, &warm, &zw).unwrap();
        let d = zw.iter().zip(&zc).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(d < 1e-8 * (1.0 + inf_norm(&zc)), "k={k}: {d:e}");
    }
}

/// Rough timing of the MPC-sized problem (c = 20: n = 22, 121 inequality rows, 2 equalities).
/// Run with `cargo test --release -p madrpc --test active_set_qp -- --ignored --nocapture`.
#[test]
#[ignore]
fn timing_report() {
    for c in [5usize, 9, 20, 28] {
        let probs: Vec<Problem> = (0..200).map(|s| mpc_problem(c, s)).collect();
        let mut cold = DenseActiveSet::new(&probs[0].s, ActiveSetSettings::default().with_warm_start(false)).unwrap();
        let mut z = vec![0.0; c + 2];
        let mut iters = 0u64;
        let t0 = Instant::now();
        let reps = 20;
        for _ in 0..reps {
            for p in &probs {
                let r = cold.solve(&p.q, &p.b_ineq, &p.b_eq, None, big(), &mut z);
                iters += r.iterations as u64;
            }
        }
        let per = t0.elapsed().as_secs_f64() / (reps * probs.len()) as f64;
        eprintln!(
            "c = {c}: n = {}, m_ineq = {}: cold solve {:.2} us, mean {:.1} iterations",
            c + 2,
            6 * c + 1,
            per * 1e6,
            iters as f64 / (reps * probs.len()) as f64
        );
    } // Drifting closed-loop-like sequence, warm vs cold.
    for c in [9usize, 20] {
        let (s, gm) = mpc_structure(c, 1.0, 0.1, 2.0);
        let seq: Vec<(Vec<f64>, Vec<f64>, Vec<f64>)> = (0..400)
            .map(|k| {
                let t = k as f64 * 0.05;
                let f: Vec<f64> = (0..c).map(|i| 1.2 * (0.7 * t).sin() + 0.08 * (0.5 * t).cos() * (i + 1) as f64).collect();
                let w = if (k / 100) % 2 == 0 { 1.0 } else { -1.0 };
                let u_prev = 0.9 * (0.3 * t).sin();
                mpc_vectors(c, &gm, 1.0, &f, w, u_prev, (-1.0, 1.0, 0.3), (-1.5, 1.5))
            })
            .collect();
        for warm in [true, false] {
            let mut solver = DenseActiveSet::new(&s, ActiveSetSettings::default().with_warm_start(warm)).unwrap();
            let mut z = vec![0.0; c + 2];
            let mut iters = 0u64;
            let t0 = Instant::now();
            for (q, b, beq) in &seq {
                iters += solver.solve(q, b, beq, None, big(), &mut z).iterations as u64;
            }
            eprintln!(
                "drifting c = {c}, warm = {warm}: {:.2} us/solve, mean {:.1} iterations",
                t0.elapsed().as_secs_f64() * 1e6 / seq.len() as f64,
                iters as f64 / seq.len() as f64
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Property tests
// ---------------------------------------------------------------------------------------------

proptest! {
    // No failure persistence: a test never writes into the source tree; cases found once are
    // kept as explicit regressions below.
    #![proptest_config(ProptestConfig { cases: 96, failure_persistence: None, .. ProptestConfig::default() })]

    #[test]
    fn random_feasible_kkt_and_clarabel(
        seed in any::<u64>(), n in 2usize..=25, mi in 0usize..=120, me in 0usize..=4,
    ) {
        let p = random_problem(seed, n, mi, me, false);
        let r = solve_and_verify(&p, ActiveSetSettings::default(), STRICT);
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
    }

    #[test]
    fn random_degenerate_kkt_and_clarabel(
        seed in any::<u64>(), n in 2usize..=25, mi in 2usize..=120, me in 0usize..=4,
    ) {
        let p = random_problem(seed, n, mi, me, true);
        let r = solve_and_verify(&p, ActiveSetSettings::default(), STRICT);
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
    }

    #[test]
    fn mpc_shaped_random(seed in any::<u64>(), ci in 0usize..3) {
        let c = [5usize, 9, 20][ci];
        let p = mpc_problem(c, seed);
        let r = solve_and_verify(&p, ActiveSetSettings::default(), LOOSE);
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
    }

    /// Random problems made infeasible by a contradictory pair of rows.
    #[test]
    fn random_infeasible(seed in any::<u64>(), n in 2usize..=15, mi in 1usize..=40) {
        let mut p = random_problem(seed, n, mi, 0, false);
        let row = p.s.a_ineq.row(0).clone_owned();
        let mut a = p.s.a_ineq.clone().insert_row(mi, 0.0);
        a.set_row(mi, &(-row * 2.0));
        p.s.a_ineq = a;
        // a0 z <= b0 and -2 a0 z <= -2 (b0 + 1)  =>  a0 z >= b0 + 1: contradiction.
        p.b_ineq.push(-2.0 * (p.b_ineq[0] + 1.0));
        let mut solver = DenseActiveSet::new(&p.s, ActiveSetSettings::default()).unwrap();
        let (rep, _) = solve(&mut solver, &p);
        prop_assert_eq!(rep.status, QpStatus::Infeasible);
    }
}

/// Cases the property tests once found, where clarabel (not the active set) is the inaccurate
/// one: KKT holds exactly, and the active set's objective is the lower one or within the
/// tolerance that clarabel's equality residual allows.
#[test]
fn recorded_regressions() {
    for (c, seed) in [(20usize, 4213111347198677571u64), (5, 4619034332472163789), (20, 17864347525727034959), (20, 4213111347198677571)] {
        let p = mpc_problem(c, seed);
        let r = solve_and_verify(&p, ActiveSetSettings::default(), LOOSE);
        assert!(r.is_ok(), "mpc c = {c}, seed {seed}: {}", r.unwrap_err());
    }
    for degenerate in [false, true] {
        let p = random_problem(14496979133888464311, 4, 41, 3, degenerate);
        let r = solve_and_verify(&p, ActiveSetSettings::default(), STRICT);
        assert!(r.is_ok(), "seed 14496979133888464311 (degenerate {degenerate}): {}", r.unwrap_err());
    }
    for (seed, n, mi, me) in [(1915u64, 21usize, 76usize, 3usize), (3472, 18, 59, 2), (3742, 24, 119, 2)] {
        let p = random_problem(seed, n, mi, me, false);
        let r = solve_and_verify(&p, ActiveSetSettings::default(), STRICT);
        assert!(r.is_ok(), "seed {seed}: {}", r.unwrap_err());
    }
}
