//! MADRPC: Modified Active Disturbance Rejection Predictive Control (docs/method.md).
//!
//! Layout mirrors the method:
//! - [`rejector`]: the disturbance rejector (modified plant, current ESO, compensation), docs/method.md §3–§4;
//! - [`predictive`]: the modified predictive controller (prediction matrices, QP assembly,
//!   warm point, solver backends), docs/method.md §5, §5a;
//! - [`madrpc`]: both blocks behind one deterministic [`Controller::step`];
//! - [`config`]: configuration and start-up validation, docs/method.md §2;
//! - [`sim`], [`trace`], [`metrics`]: the in-process closed loop and what it reports (docs/method.md §8);
//! - [`identify`]: open-loop experiment, fit and tuning of a plant (docs/method.md §10).
// `!(a <= b)` is deliberate throughout: it is also true when a value is NaN, which must be refused.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod comparison;
pub mod config;
pub mod control;
pub mod factory;
pub mod identify;
pub mod madrpc;
pub mod metrics;
pub mod predictive;
pub mod rejector;
pub mod sim;
pub mod trace;

pub use config::{ConfigError, LoopSetup, MadrpcConfig};
pub use control::{Controller, StepInput, StepOutput, StepPath, StepTiming};
pub use factory::{build_controller, ControllerKind};
pub use madrpc::Madrpc;
