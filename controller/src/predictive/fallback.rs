//! [`ActiveSetWithFallback`]: the dense active-set backend, with a clarabel backend for the same
//! structure built beside it at start-up and used when the active set reports
//! [`QpStatus::NumericalError`].
//!
//! Only numerical failure is handed over. `Infeasible` stays `Infeasible` (the controller then
//! solves its slack-variable fallback QP), and `IterationLimit` / `TimeLimit` stay as they are:
//! the step's budget is spent, and clarabel is slower, so the warm point answers instead.

use super::active_set::{ActiveSetSettings, DenseActiveSet};
use super::backend::{QpBackend, QpBudget, QpReport, QpSetupError, QpStatus, QpStructure};
use super::clarabel_backend::{ClarabelBackend, ClarabelSettings};

/// Active set first, clarabel on numerical failure.
pub struct ActiveSetWithFallback {
    primary: DenseActiveSet,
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

    /// Combine two already built solvers (for tests that need a particular primary).
    pub fn from_parts(primary: DenseActiveSet, fallback: ClarabelBackend) -> Self {
        ActiveSetWithFallback { primary, fallback, last: "active_set", fallback_uses: 0 }
    }

    /// How many solves clarabel answered so far.
    pub fn fallback_uses(&self) -> u64 {
        self.fallback_uses
    }

    /// The active-set solver (active set, multipliers of the last solve).
    pub fn primary(&self) -> &DenseActiveSet {
        &self.primary
    }
}

impl QpBackend for ActiveSetWithFallback {
    fn name(&self) -> &'static str {
        "active_set"
    }

    fn solve(&mut self, q: &[f64], b_ineq: &[f64], b_eq: &[f64], warm: Option<&[f64]>, budget: QpBudget, z: &mut [f64]) -> QpReport {
        let rep = self.primary.solve(q, b_ineq, b_eq, warm, budget, z);
        if rep.status != QpStatus::NumericalError {
            self.last = self.primary.name();
            return rep;
        }
        self.fallback_uses += 1;
        self.last = self.fallback.name();
        // The active set remembered nothing useful from a failed solve: start it cold next time.
        self.primary.reset_warm_start();
        let fb = self.fallback.solve(q, b_ineq, b_eq, warm, budget, z);
        QpReport { iterations: rep.iterations + fb.iterations, ..fb }
    }

    fn last_solver(&self) -> &'static str {
        self.last
    }
}
