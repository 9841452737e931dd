//! [`ActiveSetWithFallback`]: the dense active-set backend, with a clarabel backend for the same
//! structure built beside it at start-up and used when the active set reports
//! [`QpStatus::NumericalError`].
//!
//! Only numerical failure is handed over. `Infeasible` stays `Infeasible` (the controller then
//! solves its slack-variable fallback QP), and `IterationLimit` / `TimeLimit` stay as they are:
//! the step's budget is spent, and clarabel is slower, so the warm point answers instead.
//!
//! The active set never allocates; clarabel's solve allocates once per call (~400 bytes,
//! measured by `tests/tests/step_allocation.rs`), so the rare fallback path is the only one of
//! this backend that touches the allocator.

use super::active_set::{ActiveSetSettings, DenseActiveSet};
use super::backend::{ParametricVectors, QpBackend, QpBudget, QpReport, QpSetupError, QpStatus, QpStructure};
use super::clarabel_backend::{ClarabelBackend, ClarabelSettings};

/// Active set first, clarabel on numerical failure. (Generic over the primary so that the
/// hand-over can be tested with a primary that fails on purpose.)
pub struct ActiveSetWithFallback<P: QpBackend = DenseActiveSet> {
    primary: P,
    fallback: ClarabelBackend,
    last: &'static str,
    fallback_uses: u64,
}

impl ActiveSetWithFallback {
    /// Build both solvers for `structure`; `max_iter` caps the iterations of each.
    pub fn new(structure: &QpStructure, max_iter: u32) -> Result<Self, QpSetupError> {
        let primary = DenseActiveSet::new(structure, ActiveSetSettings::default().with_max_iter(max_iter))?;
        let fallback = ClarabelBackend::new(structure, &ClarabelSettings { max_iter, ..Default::default() })?;
        Ok(Self::from_parts(primary, fallback))
    }
}

impl<P: QpBackend> ActiveSetWithFallback<P> {
    /// Combine two already built solvers.
    pub fn from_parts(primary: P, fallback: ClarabelBackend) -> Self {
        ActiveSetWithFallback { primary, fallback, last: "active_set", fallback_uses: 0 }
    }

    /// How many solves clarabel answered so far.
    pub fn fallback_uses(&self) -> u64 {
        self.fallback_uses
    }

    /// The primary solver (for the active set: active set, multipliers of the last solve).
    pub fn primary(&self) -> &P {
        &self.primary
    }
}

impl<P: QpBackend> QpBackend for ActiveSetWithFallback<P> {
    fn name(&self) -> &'static str {
        "active_set"
    }

    fn solve(&mut self, q: &[f64], b_ineq: &[f64], b_eq: &[f64], warm: Option<&[f64]>, budget: QpBudget, z: &mut [f64]) -> QpReport {
        let rep = self.primary.solve(q, b_ineq, b_eq, warm, budget, z);
        self.after_primary(rep, q, b_ineq, b_eq, warm, budget, z)
    }

    fn set_parametric_start(&mut self, on: bool) {
        self.primary.set_parametric_start(on);
    }

    fn set_parametrisation(&mut self, p: &ParametricVectors) -> bool {
        self.primary.set_parametrisation(p)
    }

    fn solve_parametric(
        &mut self,
        theta: &[f64],
        q: &[f64],
        b_ineq: &[f64],
        b_eq: &[f64],
        warm: Option<&[f64]>,
        budget: QpBudget,
        z: &mut [f64],
    ) -> QpReport {
        let rep = self.primary.solve_parametric(theta, q, b_ineq, b_eq, warm, budget, z);
        self.after_primary(rep, q, b_ineq, b_eq, warm, budget, z)
    }

    fn last_solver(&self) -> &'static str {
        self.last
    }
}

impl<P: QpBackend> ActiveSetWithFallback<P> {
    /// Hand a numerical failure of the primary to clarabel.
    #[allow(clippy::too_many_arguments)]
    fn after_primary(
        &mut self,
        rep: QpReport,
        q: &[f64],
        b_ineq: &[f64],
        b_eq: &[f64],
        warm: Option<&[f64]>,
        budget: QpBudget,
        z: &mut [f64],
    ) -> QpReport {
        if rep.status != QpStatus::NumericalError {
            self.last = self.primary.name();
            return rep;
        }
        // (The active set keeps the active set of its last *optimal* solve for its warm start,
        // and has already retried cold once itself.)
        self.fallback_uses += 1;
        self.last = self.fallback.name();
        let fb = self.fallback.solve(q, b_ineq, b_eq, warm, budget, z);
        QpReport { iterations: rep.iterations + fb.iterations, ..fb }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;

    /// A primary that fails numerically on every other solve.
    struct Flaky {
        inner: DenseActiveSet,
        calls: u32,
    }

    impl QpBackend for Flaky {
        fn name(&self) -> &'static str {
            "active_set"
        }
        fn solve(&mut self, q: &[f64], b: &[f64], e: &[f64], w: Option<&[f64]>, budget: QpBudget, z: &mut [f64]) -> QpReport {
            self.calls += 1;
            if self.calls.is_multiple_of(2) {
                return QpReport { status: QpStatus::NumericalError, iterations: 3, objective: f64::NAN };
            }
            self.inner.solve(q, b, e, w, budget, z)
        }
    }

    /// min 1/2 |z|^2 - z0 - z1  s.t.  z0 <= 0.5,  z0 + z1 = 1.5  (optimum z = (0.5, 1)).
    fn structure() -> QpStructure {
        QpStructure {
            h: DMatrix::identity(2, 2),
            a_ineq: DMatrix::from_row_slice(1, 2, &[1.0, 0.0]),
            a_eq: DMatrix::from_row_slice(1, 2, &[1.0, 1.0]),
        }
    }

    #[test]
    fn numerical_error_is_answered_by_clarabel_and_reported() {
        let s = structure();
        let primary = Flaky { inner: DenseActiveSet::new(&s, ActiveSetSettings::default()).unwrap(), calls: 0 };
        let mut b = ActiveSetWithFallback::from_parts(primary, ClarabelBackend::new(&s, &ClarabelSettings::default()).unwrap());
        let budget = QpBudget { max_iter: 100, deadline: None };
        for k in 0..4 {
            let mut z = [0.0; 2];
            let rep = b.solve(&[-1.0, -1.0], &[0.5], &[1.5], None, budget, &mut z);
            assert!(rep.status.has_solution(), "{:?}", rep.status);
            assert!((z[0] - 0.5).abs() < 1e-7 && (z[1] - 1.0).abs() < 1e-7, "{z:?}");
            let expected = if k % 2 == 1 { "clarabel" } else { "active_set" };
            assert_eq!(b.last_solver(), expected);
        }
        assert_eq!(b.fallback_uses(), 2);
        assert_eq!(b.name(), "active_set");
    }

    #[test]
    fn infeasible_stays_infeasible() {
        let s = structure();
        let mut b = ActiveSetWithFallback::new(&s, 100).unwrap();
        let mut z = [0.0; 2];
        // z0 <= -inf admits no point: the active set says so, clarabel is not asked.
        let rep = b.solve(&[-1.0, -1.0], &[f64::NEG_INFINITY], &[1.5], None, QpBudget { max_iter: 100, deadline: None }, &mut z);
        assert_eq!(rep.status, QpStatus::Infeasible);
        assert_eq!(b.last_solver(), "active_set");
        assert_eq!(b.fallback_uses(), 0);
    }
}
