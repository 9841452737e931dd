//! MADRPC: Modified Active Disturbance Rejection Predictive Control (spec `madrpc.md`).
pub mod predictive;
