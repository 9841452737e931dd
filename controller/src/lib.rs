//! MADRPC: Modified Active Disturbance Rejection Predictive Control (spec `madrpc.md`).
pub mod control;
pub mod predictive;

pub use control::{Controller, StepInput, StepOutput, StepPath};
