//! Wire types of the MADRPC sample protocol (`#[repr(C)]`, iceoryx2 zero-copy), their layout
//! fingerprint and validation, the service names of a loop, and the transport helpers both
//! processes use (node set-up with dead-node cleanup, QoS, typed senders/receivers, spin or
//! event wake-up).
//!
//! The ABI is documented in `docs/protocol.md`; the layout fingerprint printed there is checked
//! against [`LAYOUT_FINGERPRINT`] by a test.

pub mod clock;
pub mod error;
pub mod names;
pub mod rt;
pub mod signal;
pub mod testing;
pub mod transport;
pub mod wire;

pub use error::{ProtocolError, WireStruct};
pub use names::{validate_loop_name, LoopName, LoopNameError, ServiceNames, DEFAULT_LOOP_NAME};
pub use transport::{ControllerPorts, PlantPorts, Received, Receiver, Sender, TransportError, WaitStrategy};
pub use wire::*;
