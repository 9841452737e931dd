//! What the two processes of a MADRPC loop share, each rule written once.
//!
//! Always available (no transport, used by the method library too):
//! - [`loop_file`]: the loop-file format ([`Scenario`]) and its plant- and controller-independent
//!   rules;
//! - [`limits`]: actuator and output limits, their rules and their numeric form;
//! - [`plant`]: the [`Plant`] trait and the scheduled [`PlantEvent`]s;
//! - [`duration`], [`hgrm`], [`number`]: human durations, latency histograms and their `.hgrm`
//!   text, readable numbers in messages.
//!
//! With the `ipc` feature (default): the sample protocol — `#[repr(C)]` wire types with their
//! layout fingerprint and validation, the service names of a loop, and the iceoryx2 transport
//! both processes use (node set-up with dead-node cleanup, QoS, typed senders/receivers, spin or
//! event wake-up), clock, signals, real-time set-up. The ABI is documented in
//! `docs/protocol.md`; the layout fingerprint printed there is checked against
//! [`LAYOUT_FINGERPRINT`] by a test.

pub mod duration;
pub mod hgrm;
pub mod limits;
pub mod loop_file;
pub mod number;
pub mod plant;

pub use limits::{Bounds, LimitError, Limits};
pub use loop_file::{Scenario, ScenarioError, ScheduledEvent, SetpointStep};
pub use plant::{Plant, PlantError, PlantEvent};

#[cfg(feature = "ipc")]
pub mod clock;
#[cfg(feature = "ipc")]
pub mod error;
#[cfg(feature = "ipc")]
pub mod names;
#[cfg(feature = "ipc")]
pub mod rt;
#[cfg(feature = "ipc")]
pub mod signal;
#[cfg(feature = "ipc")]
pub mod testing;
#[cfg(feature = "ipc")]
pub mod transport;
#[cfg(feature = "ipc")]
pub mod wake;
#[cfg(feature = "ipc")]
pub mod wire;
#[cfg(feature = "zenoh-tls")]
pub mod zenoh_secure;

#[cfg(feature = "ipc")]
pub use error::{ProtocolError, WireStruct};
#[cfg(feature = "ipc")]
pub use names::{validate_loop_name, LoopName, LoopNameError, ServiceNames, DEFAULT_LOOP_NAME};
#[cfg(feature = "ipc")]
pub use transport::{ControllerPorts, PlantPorts, Received, Receiver, Sender, TransportError, WaitStrategy};
#[cfg(feature = "ipc")]
pub use wire::*;
