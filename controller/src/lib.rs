//! MADRPC: Modified Active Disturbance Rejection Predictive Control (B. V. Martínez Carvajal
//! et al., *ISA Transactions*, 2023), as a library: the method is described in the repository's
//! `docs/method.md`, which the comments cite by section.
//!
//! A current-type extended state observer and a compensation term make an unknown plant behave
//! like a lag plus integrator with two parameters (`tau`, `b0`); a constrained MPC with a fixed
//! two-state prediction model controls that *modified plant*, with input constraints that
//! include the compensation, so the input actually applied respects the actuator's limits.
//! Every step is bounded: a slack-variable fallback, a constraint-only warm point and "hold the
//! input" answer when the QP is infeasible, runs out of budget or fails.
//!
//! ```
//! use madrpc::prelude::*;
//!
//! // The DC motor of the paper, K/(s (T s + 1)), tuned as there (docs/method.md §7).
//! let cfg = MadrpcConfig {
//!     tau: 0.9, b0: 2.8, wo: 20.0, p: 40, c: 9, gamma: 1.0, lambda: 0.1,
//!     eps1: 1e5, eps2: 1e5, max_iter: 200, backend: BackendKind::ActiveSet,
//! };
//! let limits = Limits { u_min: Some(-24.0), u_max: Some(24.0), du_min: Some(-5.0), du_max: Some(5.0), ..Limits::default() };
//! let mut controller = Madrpc::new(cfg, LoopSetup { ts: 0.05, limits, u_ss: 0.0, y0: 0.0 })?;
//!
//! // One step: the measured output, the setpoint, and the input the plant really applied.
//! let out = controller.step(&StepInput { y: Some(0.0), r: 15.0, u_applied_prev: 0.0, budget: DETERMINISTIC_BUDGET });
//! assert_eq!(out.path, StepPath::Optimal);
//! assert!(out.u > 0.0 && out.u <= 5.0, "the first move respects the rate limit: {}", out.u);
//! # Ok::<(), ConfigError>(())
//! ```
//!
//! The crate knows no plant, transport, command line or plot: plants come in through the
//! [`Plant`](shared_types::Plant) trait (`plant-process` has the paper's benchmark plants and
//! transfer-function plants), loop files are `shared_types::Scenario`, and the `madrpc` command
//! (package `madrpc-cli`) runs controller and plant as two processes.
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
#![deny(missing_docs)]

pub mod comparison;
pub mod config;
pub mod control;
pub mod factory;
pub mod identify;
pub mod madrpc;
pub mod metrics;
pub mod predictive;
pub mod prelude;
pub mod rejector;
pub mod sim;
pub mod trace;

pub use config::{ConfigError, LoopSetup, MadrpcConfig};
pub use control::{Controller, HandOver, StepInput, StepOutput, StepPath, StepTiming};
pub use factory::{build_controller, ControllerKind};
pub use madrpc::Madrpc;
