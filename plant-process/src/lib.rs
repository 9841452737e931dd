//! Benchmark plants of the MADRPC paper (spec §7) behind one [`Plant`] trait, the scenario files
//! that describe an experiment, and (in the binary) the plant process that serves a plant over
//! iceoryx2.
//!
//! Every plant holds its input constant over one sample (zero-order hold) and is integrated in
//! continuous time between samples: exactly (matrix exponential) for the linear plants, with an
//! adaptive Runge–Kutta integrator for the CSTR.

pub mod plant;
pub mod plants;
pub mod scenario;

pub use plant::{build_plant, Plant, PlantError, PlantEvent};
pub use scenario::{CstrParams, Limits, PlantSpec, Scenario, ScenarioError, ScheduledEvent, SetpointStep};
pub mod server;
