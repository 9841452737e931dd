//! The modified predictive controller (docs/method.md §5): prediction matrices, QP assembly, the
//! constraint-only warm point, and solver backends behind [`backend::QpBackend`].
pub mod active_set;
pub mod backend;
pub mod clarabel_backend;
pub mod fallback;
pub mod mpc_core;
pub mod prediction;
pub mod qp;
pub mod warm_point;

pub use active_set::{ActiveSetSettings, DenseActiveSet};
pub use backend::{ParametricVectors, QpBackend, QpBudget, QpReport, QpSetupError, QpStatus, QpStructure};
pub use clarabel_backend::{ClarabelBackend, ClarabelSettings};
pub use fallback::ActiveSetWithFallback;
pub use prediction::PredictionMatrices;
pub use qp::{MpcQp, StepVectors, TerminalSlack, Weights};

use crate::config::BackendKind;

/// Build a backend of the given kind for a constant QP structure. `active_set` is the dense
/// active set with a clarabel fallback for numerical failure ([`ActiveSetWithFallback`]).
pub fn build_backend(kind: BackendKind, structure: &QpStructure, max_iter: u32) -> Result<Box<dyn QpBackend>, QpSetupError> {
    match kind {
        BackendKind::Clarabel => Ok(Box::new(ClarabelBackend::new(structure, &ClarabelSettings { max_iter, ..Default::default() })?)),
        BackendKind::ActiveSet => Ok(Box::new(ActiveSetWithFallback::new(structure, max_iter)?)),
    }
}
