//! What a user of the method needs, in one `use madrpc::prelude::*;`: the controller and its
//! configuration, the step's input and output, the loop facts it is validated against, the
//! limits, the in-process simulation and the metrics, the `Plant` seam and the loop file.

pub use crate::config::{BackendKind, ConfigError, LoopSetup, MadrpcConfig};
pub use crate::control::{Controller, StepInput, StepOutput, StepPath};
pub use crate::factory::{build_controller, validate_tunings, ControllerKind};
pub use crate::madrpc::Madrpc;
pub use crate::metrics::{compute as compute_metrics, Metrics, Segment};
pub use crate::predictive::QpBudget;
pub use crate::sim::{run_with as simulate, DETERMINISTIC_BUDGET};
pub use crate::trace::Trace;
pub use shared_types::{Limits, Plant, PlantError, PlantEvent, Scenario, ScenarioError};
