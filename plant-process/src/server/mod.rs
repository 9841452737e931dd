//! The plant side of the IPC: serves a [`Plant`](crate::Plant) over iceoryx2 to one
//! controller process, in lockstep or in real time (see `docs/protocol.md`).
//!
//! - [`run::serve`] — the loop: hello, hand-shake, per sample: events, measurement, wait for the
//!   actuation, clamp / hold / watchdog, advance; end-of-run measurement.
//! - [`actuator`] — hard-limit clamp, hold, watchdog ramp.
//! - [`report`] — counters, round-trip histogram, `.hgrm` + JSON report.
//! - [`duration`] — `1ms`, `100us`, `0.05s` … command-line durations.

pub mod actuator;
pub mod duration;
pub mod report;
pub mod run;

pub use actuator::{Actuator, HardLimits};
pub use duration::parse_duration;
pub use report::{RunReport, StopReason};
pub use run::{serve, RunOutcome, RunSpec, ServerConfig, ServerError};

#[cfg(test)]
mod tests;
