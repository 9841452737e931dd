//! Integration tests live in tests/tests/. This library holds their test-only harness (not in the
//! product): network namespaces joined by a veth pair ([`netns`]) and a fault-injecting UDP
//! forwarder between them ([`fault_forwarder`]), for the network-fault tests of the Zenoh
//! transport, and the Python example plant's environment ([`python`]).

pub mod fault_forwarder;
pub mod netns;
pub mod python;
