//! The `madrpc` application: what the command does, as a library so that its tests and
//! benchmarks can call it. The method itself is the `madrpc` library; the plants are
//! `plant-process`; the wire protocol and transport are `shared-types`.
//!
//! - [`loops`]: a loop file checked by every rule (format, plant, every controller tuning),
//!   controllers built for it (the OF-MPC's model from the plant side), the in-process
//!   simulation of a simulatable plant;
//! - [`runtime`]: `madrpc run`, controller and plant as two processes over iceoryx2;
//! - [`serve`]: `madrpc serve`, several loops hosted by one process, one thread per loop;
//! - [`reproduce`]: the paper's comparison, report and figures;
//! - [`identify`]: `madrpc identify`, open-loop test, fit and tuning of a plant over the protocol;
//! - [`bench`]: latency benchmarks;
//! - `bridge` (feature `zenoh`): `madrpc bridge`, a local plant reachable over Zenoh;
//! - [`report`]: run folders, `trace.csv`, `metrics.json`, the metrics table.
// `!(a <= b)` is deliberate throughout: it is also true when a value is NaN, which must be refused.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod bench;
#[cfg(feature = "zenoh")]
pub mod bridge;
pub mod ctl;
pub mod identify;
pub mod loops;
pub mod report;
pub mod reproduce;
pub mod runtime;
pub mod serve;
pub mod transport_args;
