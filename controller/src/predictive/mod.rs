//! The modified predictive controller (spec §5): prediction matrices, QP assembly and solver
//! backends.
pub mod active_set;
pub mod backend;
