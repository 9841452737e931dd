//! QP backend on clarabel (interior point). The solver object is built once from the constant
//! structure; each step only calls `update_q` / `update_b` (presolve off, structural zeros
//! kept, so in-place updates are allowed) and `solve`. The wall-clock deadline and the step's
//! iteration budget are enforced through clarabel's termination callback.

use super::backend::{QpBackend, QpBudget, QpReport, QpSetupError, QpStatus, QpStructure};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, ZeroConeT};
use nalgebra::DMatrix;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// Settings of the clarabel backend, with documented defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct ClarabelSettings {
    /// Absolute and relative duality-gap tolerance (default 1e-9).
    pub tol_gap: f64,
    /// Feasibility tolerance (default 1e-9).
    pub tol_feas: f64,
    /// Hard iteration cap of the solver object (default 200); a step's budget may be lower.
    pub max_iter: u32,
}

impl Default for ClarabelSettings {
    fn default() -> Self {
        ClarabelSettings { tol_gap: 1e-9, tol_feas: 1e-9, max_iter: 200 }
    }
}

/// Shared with the termination callback: the step's budget.
#[derive(Debug, Default)]
struct BudgetCell {
    deadline_ns: AtomicU64,
    max_iter: AtomicU32,
    hit_deadline: AtomicBool,
}

/// The clarabel (interior-point) backend: the reference solver, and the numerical fallback of
/// the active set (docs/method.md §5a). Its solver object is built once for a [`QpStructure`];
/// [`QpBackend::solve`] then only updates `q` and `b` in place.
pub struct ClarabelBackend {
    solver: DefaultSolver<f64>,
    n: usize,
    m_eq: usize,
    q: Vec<f64>,
    b: Vec<f64>,
    budget: Arc<BudgetCell>,
    epoch: Instant,
}

/// Column-compressed copy of the nonzeros of `m` (upper triangle only when `upper`).
fn to_csc(m: &DMatrix<f64>, upper: bool) -> CscMatrix<f64> {
    let (rows, cols) = m.shape();
    let mut colptr = Vec::with_capacity(cols + 1);
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    colptr.push(0);
    for j in 0..cols {
        let last = if upper { (j + 1).min(rows) } else { rows };
        for i in 0..last {
            let v = m[(i, j)];
            if v != 0.0 {
                rowval.push(i);
                nzval.push(v);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(rows, cols, colptr, rowval, nzval)
}

impl ClarabelBackend {
    /// Build the solver for `structure` with `settings` (equality rows as a zero cone, then the
    /// inequality rows as a nonnegative cone); fails when clarabel refuses the settings or the data.
    pub fn new(structure: &QpStructure, settings: &ClarabelSettings) -> Result<Self, QpSetupError> {
        let (n, m_eq, m_in) = (structure.n(), structure.m_eq(), structure.m_ineq());
        let p = to_csc(&structure.h, true);
        let mut a_full = DMatrix::zeros(m_eq + m_in, n);
        a_full.rows_mut(0, m_eq).copy_from(&structure.a_eq);
        a_full.rows_mut(m_eq, m_in).copy_from(&structure.a_ineq);
        let a = to_csc(&a_full, false);
        let q = vec![0.0; n];
        let b = vec![0.0; m_eq + m_in];
        let mut cones = Vec::new();
        if m_eq > 0 {
            cones.push(ZeroConeT(m_eq));
        }
        if m_in > 0 {
            cones.push(NonnegativeConeT(m_in));
        }
        let s: DefaultSettings<f64> = DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .max_iter(settings.max_iter)
            .tol_gap_abs(settings.tol_gap)
            .tol_gap_rel(settings.tol_gap)
            .tol_feas(settings.tol_feas)
            .build()
            .map_err(|e| QpSetupError::Setup { backend: "clarabel", message: format!("{e:?}") })?;
        let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, s)
            .map_err(|e| QpSetupError::Setup { backend: "clarabel", message: e.to_string() })?;
        let budget = Arc::new(BudgetCell::default());
        let epoch = Instant::now();
        let cell = Arc::clone(&budget);
        solver.set_termination_callback(move |info: &clarabel::solver::DefaultInfo<f64>| {
            if info.iterations >= cell.max_iter.load(Ordering::Relaxed) {
                return true;
            }
            let deadline = cell.deadline_ns.load(Ordering::Relaxed);
            if deadline != u64::MAX && epoch.elapsed().as_nanos() as u64 >= deadline {
                cell.hit_deadline.store(true, Ordering::Relaxed);
                return true;
            }
            false
        });
        if !solver.is_data_update_allowed() {
            return Err(QpSetupError::Setup { backend: "clarabel", message: "in-place data updates are not allowed".into() });
        }
        Ok(ClarabelBackend { solver, n, m_eq, q, b, budget, epoch })
    }
}

impl QpBackend for ClarabelBackend {
    fn name(&self) -> &'static str {
        "clarabel"
    }

    fn solve(&mut self, q: &[f64], b_ineq: &[f64], b_eq: &[f64], _warm: Option<&[f64]>, budget: QpBudget, z: &mut [f64]) -> QpReport {
        let fail = |status| QpReport { status, iterations: 0, objective: f64::NAN };
        if q.iter().chain(b_ineq).chain(b_eq).any(|v| !v.is_finite()) {
            return fail(QpStatus::NumericalError);
        }
        self.q.copy_from_slice(q);
        self.b[..self.m_eq].copy_from_slice(b_eq);
        self.b[self.m_eq..].copy_from_slice(b_ineq);
        if self.solver.update_q(&self.q).is_err() || self.solver.update_b(&self.b).is_err() {
            return fail(QpStatus::NumericalError);
        }
        let deadline_ns = budget.deadline.map_or(u64::MAX, |d| d.saturating_duration_since(self.epoch).as_nanos() as u64);
        self.budget.deadline_ns.store(deadline_ns, Ordering::Relaxed);
        self.budget.max_iter.store(budget.max_iter, Ordering::Relaxed);
        self.budget.hit_deadline.store(false, Ordering::Relaxed);
        self.solver.solve();
        let sol = &self.solver.solution;
        let status = match sol.status {
            SolverStatus::Solved => QpStatus::Optimal,
            SolverStatus::AlmostSolved => QpStatus::AlmostOptimal,
            SolverStatus::PrimalInfeasible => QpStatus::Infeasible,
            SolverStatus::AlmostPrimalInfeasible => QpStatus::AlmostInfeasible,
            SolverStatus::MaxIterations => QpStatus::IterationLimit,
            SolverStatus::MaxTime => QpStatus::TimeLimit,
            SolverStatus::CallbackTerminated if self.budget.hit_deadline.load(Ordering::Relaxed) => QpStatus::TimeLimit,
            SolverStatus::CallbackTerminated => QpStatus::IterationLimit,
            _ => QpStatus::NumericalError,
        };
        if status.has_solution() {
            if sol.x.iter().any(|v| !v.is_finite()) {
                return fail(QpStatus::NumericalError);
            }
            z[..self.n].copy_from_slice(&sol.x);
        }
        QpReport { status, iterations: sol.iterations, objective: sol.obj_val }
    }
}
