//! The plant side of the IPC: serves a [`Plant`](shared_types::Plant) over iceoryx2 to one
//! controller process, in lockstep or in real time (see `docs/protocol.md`).
//!
//! - [`run::serve`] — the loop: hello, hand-shake, per sample: events, measurement, wait for the
//!   actuation, clamp / hold / watchdog, advance; end-of-run measurement.
//! - [`actuator`] — hard-limit clamp, hold, watchdog ramp.
//! - [`handover`] — who controls the plant: state requests, hand-shakes, take-overs.
//! - [`report`] — counters, round-trip histogram, `.hgrm` + JSON report.

pub mod actuator;
pub mod handover;
pub mod report;
pub mod run;

pub use report::StopReason;
pub use run::{serve, RunSpec, ServerConfig};

#[cfg(test)]
mod tests;
