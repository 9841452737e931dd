//! The plants a MADRPC loop can simulate, behind the one [`Plant`] trait of `shared-types`:
//! the benchmark plants of the paper (DC motor, `G_F`, `G_R`, CSTR; docs/method.md §7), a
//! user's own linear plant as a transfer function, and the interpretation of a loop file's
//! `[plant]` table ([`PlantSpec`]) with every model-dependent rule. The built-in loop files are
//! in [`scenarios`]. The plant server (the `plant-process` binary) serves any of them over
//! iceoryx2; it is private to that binary.
//!
//! Every plant holds its input constant over one sample (zero-order hold) and is integrated in
//! continuous time between samples: exactly (matrix exponential) for the linear plants, with an
//! adaptive Runge–Kutta integrator for the CSTR.

pub mod nominal;
pub mod plants;
pub mod scenarios;
pub mod spec;

pub use shared_types::{Limits, Plant, PlantError, PlantEvent, Scenario, ScenarioError, ScheduledEvent, SetpointStep};
pub use spec::{plant_spec, LoopPlant, PlantSpec};
