//! The active-set backend agrees with clarabel on the QPs the controller really solves.
//!
//! The closed loop of every built-in scenario (plus a constructed one whose shared-slack
//! terminal equality is infeasible, so the slack-variable fallback QP runs) is driven step by
//! step, and the vectors `(q, b_ineq, b_eq)` of every nominal QP, and of every fallback QP, are
//! recorded. The *same recorded* QPs are then replayed through a fresh `DenseActiveSet` (in
//! order, warm-started as in the controller) and a fresh clarabel backend: the statuses must
//! agree and `du0` (the first `c` entries of `z`) must agree to 1e-6 (relative to
//! `1 + |du0|`). Clarabel costs up to ~6 ms per solve at `p = 85`: it replays a subsample of
//! at most ~[`CLARABEL_SOLVES`] nominal QPs per scenario (evenly spaced, first and last
//! included) and *every* fallback QP; the active set solves every QP in sequence.

use madrpc::config::{BackendKind, MadrpcConfig};
use madrpc::control::{Controller, StepInput, StepOutput, StepPath};
use madrpc::factory::{loop_setup, tuning};
use madrpc::predictive::{
    ActiveSetSettings, ClarabelBackend, ClarabelSettings, DenseActiveSet, QpBackend, QpBudget, QpStatus, QpStructure,
};
use madrpc::{sim, Madrpc};
use plant_process::{PlantEvent, Scenario, ScheduledEvent};

const CLARABEL_SOLVES: usize = 300;
const TOL: f64 = 1e-6;
/// Clarabel as the controller builds it (default tolerances 1e-9); its answer is polished on
/// its own active set before the comparison (see [`polish`]). Tighter tolerances do not help:
/// at 1e-12 clarabel still stops ~1e-5 inside active bounds on some QPs, or reports
/// insufficient progress (gf QP 24).
const REFERENCE: ClarabelSettings = ClarabelSettings { tol_gap: 1e-9, tol_feas: 1e-9, max_iter: 200 };
const FREE: QpBudget = QpBudget { max_iter: u32::MAX, deadline: None };

type Vectors = (Vec<f64>, Vec<f64>, Vec<f64>);

/// A controller that records the QPs of every step.
struct Recorder {
    inner: Madrpc,
    nominal: Vec<Vectors>,
    fallback: Vec<Vectors>,
    paths: Vec<StepPath>,
}

fn owned((q, b, e): (&[f64], &[f64], &[f64])) -> Vectors {
    (q.to_vec(), b.to_vec(), e.to_vec())
}

impl Controller for Recorder {
    fn name(&self) -> &'static str {
        "recorder"
    }
    fn step(&mut self, input: &StepInput) -> StepOutput {
        let out = self.inner.step(input);
        if input.y.is_some() {
            self.nominal.push(owned(self.inner.last_nominal_vectors()));
            // The fallback QP is filled (and solved) exactly when the nominal one is infeasible.
            if matches!(out.path, StepPath::SlackFallback) {
                self.fallback.push(owned(self.inner.last_fallback_vectors()));
            }
        }
        self.paths.push(out.path);
        out
    }
}

fn record(scenario: &Scenario) -> (Recorder, QpStructure, QpStructure, usize) {
    let plant = madrpc_cli::loops::build_plant(scenario).unwrap();
    let mut cfg = MadrpcConfig::from_table(tuning(scenario, "madrpc").unwrap()).unwrap();
    cfg.backend = BackendKind::ActiveSet;
    let c = cfg.c;
    let inner = Madrpc::new(cfg, loop_setup(scenario, plant.output())).unwrap();
    let (sn, sf) = (inner.nominal_qp().structure.clone(), inner.fallback_qp().structure.clone());
    let mut rec = Recorder { inner, nominal: Vec::new(), fallback: Vec::new(), paths: Vec::new() };
    let mut plant = plant;
    sim::run_with(scenario, plant.as_mut(), &mut rec).unwrap();
    (rec, sn, sf, c)
}

/// Indices replayed through clarabel: evenly spaced, first and last included.
fn subsample(len: usize, max: usize) -> Vec<bool> {
    let mut keep = vec![false; len];
    if len == 0 {
        return keep;
    }
    let stride = len.div_ceil(max).max(1);
    for i in (0..len).step_by(stride) {
        keep[i] = true;
    }
    keep[len - 1] = true;
    keep
}

/// Replay `qps` through both backends; returns (compared, largest du0 difference).
fn replay(label: &str, s: &QpStructure, c: usize, qps: &[Vectors], keep: &[bool]) -> (usize, f64) {
    let mut active = DenseActiveSet::new(s, ActiveSetSettings::default()).unwrap();
    let mut clarabel = ClarabelBackend::new(s, &REFERENCE).unwrap();
    let n = s.n();
    let (mut za, mut zc) = (vec![0.0; n], vec![0.0; n]);
    let mut compared = 0;
    let mut worst = 0.0f64;
    let mut raw_worst = 0.0f64;
    for (k, (q, b, e)) in qps.iter().enumerate() {
        let ra = active.solve(q, b, e, None, FREE, &mut za);
        assert_ne!(ra.status, QpStatus::NumericalError, "{label} QP {k}: active set numerical error");
        if !keep[k] {
            continue;
        }
        let rc = clarabel.solve(q, b, e, None, FREE, &mut zc);
        assert_eq!(ra.status, rc.status, "{label} QP {k}: active set {:?}, clarabel {:?}", ra.status, rc.status);
        if ra.status.has_solution() {
            let scale = 1.0 + zc[..c].iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let raw = za[..c].iter().zip(&zc[..c]).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            raw_worst = raw_worst.max(raw / scale);
            let zp = polish(s, q, b, e, &zc).unwrap_or_else(|| panic!("{label} QP {k}: clarabel's active set gives no KKT point"));
            let diff = za[..c].iter().zip(&zp[..c]).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                diff <= TOL * scale,
                "{label} QP {k}: du0 differs by {diff:e} (scale {scale})\n active {:?}\n clarabel {:?}",
                &za[..c],
                &zc[..c]
            );
            worst = worst.max(diff / scale);
        }
        compared += 1;
    }
    if compared > 0 {
        eprintln!("{label}: raw clarabel (interior point, stops inside active bounds) vs active set: worst relative du0 difference {raw_worst:.1e}");
    }
    (compared, worst)
}

/// Clarabel's answer polished on its own active set: the rows it leaves within 1e-6 of their
/// bound (and the equalities) are imposed as equalities and the KKT system
/// `[H A'; A 0] [z; y] = [-q; b]` is solved exactly (LU with full pivoting); a row
/// with a negative multiplier is released, a violated one added, for a few rounds (a primal
/// active-set refinement seeded by clarabel). `None` when that does not end at a KKT point.
/// This is the reference: on these ill-conditioned QPs (slack weights 1e5 next to input
/// weights 0.1) an interior point stops up to ~1e-5 inside active bounds even at 1e-12
/// tolerances.
fn polish(s: &QpStructure, q: &[f64], b: &[f64], e: &[f64], zc: &[f64]) -> Option<Vec<f64>> {
    use nalgebra::{DMatrix, DVector};
    let n = s.n();
    let bv = DVector::from_column_slice(b);
    let z = DVector::from_column_slice(zc);
    let slack = &bv - &s.a_ineq * &z;
    // Near-tight rows, tightest first, kept only when independent of the equalities and the
    // rows kept before (a row that is only nearly tight can make the set inconsistent).
    let mut cand: Vec<usize> = (0..s.m_ineq()).filter(|&i| slack[i] <= 1e-6 * (1.0 + b[i].abs())).collect();
    cand.sort_by(|&i, &j| slack[i].total_cmp(&slack[j]));
    let mut act: Vec<usize> = Vec::new();
    let rank = |rows: &[usize]| {
        let m = DMatrix::from_fn(
            s.m_eq() + rows.len(),
            n,
            |r, j| if r < s.m_eq() { s.a_eq[(r, j)] } else { s.a_ineq[(rows[r - s.m_eq()], j)] },
        );
        m.rank(1e-10 * m.amax().max(1.0))
    };
    for i in cand {
        act.push(i);
        if rank(&act) < s.m_eq() + act.len() {
            act.pop();
        }
    }
    for _round in 0..50 {
        let m = s.m_eq() + act.len();
        let mut kkt = DMatrix::zeros(n + m, n + m);
        let mut rhs = DVector::zeros(n + m);
        kkt.view_mut((0, 0), (n, n)).copy_from(&s.h);
        for j in 0..n {
            rhs[j] = -q[j];
        }
        for (r, (row, bi)) in (0..s.m_eq()).map(|i| (s.a_eq.row(i), e[i])).chain(act.iter().map(|&i| (s.a_ineq.row(i), b[i]))).enumerate() {
            for j in 0..n {
                kkt[(n + r, j)] = row[j];
                kkt[(j, n + r)] = row[j];
            }
            rhs[n + r] = bi;
        }
        let sol = kkt.full_piv_lu().solve(&rhs)?;
        let zp = sol.rows(0, n).clone_owned();
        let lam_scale = 1.0 + sol.rows(n, m).amax();
        let (mut lam_min, mut drop) = (-1e-9 * lam_scale, None);
        for (k, &i) in act.iter().enumerate() {
            let lam = sol[n + s.m_eq() + k];
            if lam < lam_min {
                lam_min = lam;
                drop = Some(i);
            }
        }
        if let Some(i) = drop {
            act.retain(|&r| r != i);
            continue;
        }
        let resid = &s.a_ineq * &zp - &bv;
        let (mut worst, mut add) = (0.0, None);
        for i in 0..s.m_ineq() {
            let v = resid[i] / (1.0 + b[i].abs());
            if v > 1e-9 && v > worst {
                if act.contains(&i) {
                    if v <= 1e-8 {
                        continue; // roundoff of the solve on an imposed row
                    }
                    eprintln!("polish: active row {i} violated by {v:e} (inconsistent rows)");
                    return None;
                }
                worst = v;
                add = Some(i);
            }
        }
        match add {
            Some(i) => act.push(i),
            None => return Some(zp.iter().copied().collect()),
        }
    }
    None
}

fn check(scenario: &Scenario) -> (usize, usize) {
    let (rec, sn, sf, c) = record(scenario);
    let name = &scenario.name;
    assert!(!rec.paths.iter().any(|p| matches!(p, StepPath::WarmPoint | StepPath::Hold)), "{name}: the solver failed to answer");
    // Subsampled for clarabel, but every step whose nominal QP was infeasible is compared.
    let mut keep = subsample(rec.nominal.len(), CLARABEL_SOLVES);
    for (k, p) in rec.paths.iter().enumerate() {
        if *p == StepPath::SlackFallback && k < keep.len() {
            keep[k] = true;
        }
    }
    let fb = rec.paths.iter().filter(|p| **p == StepPath::SlackFallback).count();
    let (n1, w1) = replay(&format!("{name} nominal"), &sn, c, &rec.nominal, &keep);
    let (n2, w2) = replay(&format!("{name} fallback"), &sf, c, &rec.fallback, &vec![true; rec.fallback.len()]);
    assert_eq!(n2, fb);
    eprintln!(
        "{name}: {} steps, {n1} nominal and {n2} fallback QPs compared, worst relative du0 difference to polished clarabel {:.1e}",
        rec.nominal.len(),
        w1.max(w2)
    );
    (n1, n2)
}

#[test]
fn every_builtin_scenario_agrees() {
    for name in plant_process::scenarios::builtin_names() {
        let s = madrpc_cli::loops::builtin(name).unwrap();
        let (n1, _) = check(&s);
        assert!(n1 > 0, "{name}: nothing compared");
    }
}

/// DC motor with `|u| <= 1` and an input disturbance of 3 V from t = 2 s: the rejector cannot
/// compensate it within the limits, the shared-slack terminal equality becomes infeasible and
/// the slack-variable fallback QP answers.
#[test]
fn slack_fallback_problems_agree() {
    let mut s = madrpc_cli::loops::builtin("dcmotor").unwrap();
    s.name = "dcmotor-tight".into();
    s.limits.u_min = Some(-1.0);
    s.limits.u_max = Some(1.0);
    s.events.push(ScheduledEvent { t: 2.0, event: PlantEvent::InputDisturbance { value: 3.0 } });
    let (_, n2) = check(&s);
    assert!(n2 > 0, "no fallback problem was produced");
}
