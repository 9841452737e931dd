//! The seam between the predictive controller and a QP solver.
//!
//! Every QP this controller solves has *constant* matrices and per-step vectors (docs/method.md §5, §5a):
//!
//! ```text
//! minimise   1/2 z' H z + q' z
//! subject to A_ineq z <= b_ineq      (rows of absent limits are simply not there)
//!            A_eq   z  = b_eq
//! ```
//!
//! A backend is built once from the [`QpStructure`] (factorisations, KKT pattern and buffers
//! allocated then) and afterwards only receives new `q`, `b_ineq`, `b_eq`. `solve` must not
//! allocate.

use nalgebra::DMatrix;
use std::time::Instant;

/// The constant part of a QP.
#[derive(Debug, Clone, PartialEq)]
pub struct QpStructure {
    /// Hessian, symmetric positive definite, `n x n`.
    pub h: DMatrix<f64>,
    /// Inequality rows, `m_ineq x n`.
    pub a_ineq: DMatrix<f64>,
    /// Equality rows, `m_eq x n`.
    pub a_eq: DMatrix<f64>,
}

impl QpStructure {
    /// Number of decision variables.
    pub fn n(&self) -> usize {
        self.h.nrows()
    }
    /// Number of inequality rows.
    pub fn m_ineq(&self) -> usize {
        self.a_ineq.nrows()
    }
    /// Number of equality rows.
    pub fn m_eq(&self) -> usize {
        self.a_eq.nrows()
    }
}

/// How the per-step vectors depend on a small parameter vector `theta` (docs/method.md §5: `q`,
/// `b_eq` and the output rows of `b_ineq` are affine in `(r_k, x_k, u0_{k-1})`):
///
/// ```text
/// q = Fq theta,   b_eq = Fe theta + e0,   b_ineq[rows[i]] = Fi[i] theta + i0[i]
/// ```
///
/// exactly in real arithmetic on these stored values; the caller computes its vectors from the
/// same `theta` in floating point (rounding errors of order `eps` times the sizes of the terms).
/// Inequality rows not listed in `rows` are not described. A backend may use it to bound work
/// per solve (the active set: its start point from `theta` with `n m` products, and a cheap
/// rigorous lower bound on the slack of every listed row there, so rows that cannot be violated
/// are not evaluated); the answer may differ from the plain solve's by rounding only.
#[derive(Debug, Clone, PartialEq)]
pub struct ParametricVectors {
    /// `Fq`, `n x m`.
    pub q: DMatrix<f64>,
    /// `Fe`, `m_eq x m`.
    pub b_eq: DMatrix<f64>,
    /// `e0`, length `m_eq`.
    pub b_eq0: Vec<f64>,
    /// The inequality rows described, ascending.
    pub rows: Vec<usize>,
    /// `Fi`, `rows.len() x m`.
    pub b_ineq: DMatrix<f64>,
    /// `i0`, length `rows.len()`.
    pub b_ineq0: Vec<f64>,
}

impl ParametricVectors {
    /// Number of parameters `m`.
    pub fn m(&self) -> usize {
        self.q.ncols()
    }
}

/// How much work one solve may do. In `sim` and lockstep runs only `max_iter` is set, so runs
/// are deterministic; in real-time runs `deadline` bounds the wall-clock time too (docs/method.md §5a).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QpBudget {
    /// Iteration cap of this solve; the backend stops at the smaller of this and its own cap
    /// (the configuration's `max_iter`), so `u32::MAX` leaves only the latter.
    pub max_iter: u32,
    /// Wall-clock deadline of this solve ([`QpStatus::TimeLimit`] past it); `None` means no clock.
    pub deadline: Option<Instant>,
}

/// How a solve ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum QpStatus {
    /// Optimal to the backend's tolerance; `z` holds the solution.
    Optimal,
    /// The constraints admit no point (primal infeasible).
    Infeasible,
    /// Stopped at the iteration limit without a solution.
    IterationLimit,
    /// Stopped at the deadline without a solution.
    TimeLimit,
    /// Numerical trouble (singular system, NaN, …).
    NumericalError,
    /// Solved to a reduced accuracy (clarabel's `AlmostSolved`); `z` holds the solution, which
    /// the controllers use as an optimum and count.
    AlmostOptimal,
    /// Infeasible to a reduced accuracy (clarabel's `AlmostPrimalInfeasible`); treated as
    /// infeasible and counted.
    AlmostInfeasible,
}

impl QpStatus {
    /// `z` holds a solution: `Optimal` or `AlmostOptimal`.
    pub fn has_solution(self) -> bool {
        matches!(self, QpStatus::Optimal | QpStatus::AlmostOptimal)
    }
    /// `Infeasible` or `AlmostInfeasible`.
    pub fn is_infeasible(self) -> bool {
        matches!(self, QpStatus::Infeasible | QpStatus::AlmostInfeasible)
    }
}

/// What one solve reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpReport {
    /// How the solve ended.
    pub status: QpStatus,
    /// Iterations spent, in the backend's own unit (active set: one row added or dropped,
    /// equalities included; clarabel: interior-point iterations).
    pub iterations: u32,
    /// Objective `1/2 z'Hz + q'z` at `z` (meaningful when `Optimal`).
    pub objective: f64,
}

/// A QP solver for a fixed [`QpStructure`].
pub trait QpBackend: Send {
    /// Short name used in reports and on the command line (`clarabel`, …).
    fn name(&self) -> &'static str;
    /// Whether `solve` uses the `warm` point (when false the caller need not form it).
    fn uses_warm_point(&self) -> bool {
        false
    }
    /// Solve with new vectors. `warm`, when given, is a point that satisfies the hard rows (the
    /// constraint-only warm point of docs/method.md §5a); backends may use or ignore it. On `Optimal` the
    /// solution is written to `z` (length `n`). Must not allocate.
    fn solve(&mut self, q: &[f64], b_ineq: &[f64], b_eq: &[f64], warm: Option<&[f64]>, budget: QpBudget, z: &mut [f64]) -> QpReport;
    /// Whether a parametrisation given afterwards may also form the start point of a solve
    /// (the active set: [`ActiveSetSettings::parametric_start`](super::ActiveSetSettings::parametric_start);
    /// off: only work bounds, the plain solve's answer bit for bit). Default: ignored.
    fn set_parametric_start(&mut self, _on: bool) {}
    /// Take the parametrisation of the vectors (once, at start-up); returns whether this backend
    /// uses it. Default: not used.
    fn set_parametrisation(&mut self, _p: &ParametricVectors) -> bool {
        false
    }
    /// [`QpBackend::solve`] with the parameter `theta` the vectors were computed from (see
    /// [`ParametricVectors`]); the result is `solve`'s to rounding. Must not allocate.
    #[allow(clippy::too_many_arguments)]
    fn solve_parametric(
        &mut self,
        _theta: &[f64],
        q: &[f64],
        b_ineq: &[f64],
        b_eq: &[f64],
        warm: Option<&[f64]>,
        budget: QpBudget,
        z: &mut [f64],
    ) -> QpReport {
        self.solve(q, b_ineq, b_eq, warm, budget, z)
    }
    /// Name of the solver that produced the last answer. Differs from [`QpBackend::name`] only
    /// for composite backends (e.g. the active set answered by its clarabel fallback).
    fn last_solver(&self) -> &'static str {
        self.name()
    }
}

/// A backend could not be built for a structure.
#[derive(Debug, thiserror::Error)]
pub enum QpSetupError {
    /// The backend refused the structure or its settings (e.g. a Hessian that is not positive
    /// definite, or data the solver does not accept).
    #[error("QP backend `{backend}`: {message}")]
    Setup {
        /// Name of the backend ([`QpBackend::name`]).
        backend: &'static str,
        /// The backend's reason.
        message: String,
    },
}
