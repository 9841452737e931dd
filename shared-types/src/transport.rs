//! The transport of a MADRPC loop: node set-up with stale-resource cleanup, the services
//! with their QoS, typed senders and receivers, and the three wake-up strategies. Two
//! implementations behind the same [`Sender`] and [`Receiver`]: iceoryx2 (local, zero-copy) and,
//! with the `zenoh` feature, Zenoh ([`zenoh`], docs/protocol.md §12). Each port holds an enum of
//! the two; the wait logic above it is shared (one predictable branch per call on the iceoryx2
//! path, no dynamic dispatch).
//!
//! Everything that allocates happens in the `open` functions. The per-sample calls
//! ([`Sender::send`], [`Receiver::try_receive`], [`Receiver::receive_until`],
//! [`Receiver::receive_until_with`]) do not allocate, lock, or print on the success path (checked
//! by the `no_alloc` test of this crate with a counting global allocator); they only allocate to
//! format an error message when iceoryx2 reports a failure.

use core::fmt::{self, Debug};
use core::time::Duration;

use iceoryx2::node::CleanupState;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event as event_factory, publish_subscribe as ps_factory};

use crate::clock::mono_ns;
use crate::names::{LoopName, ServiceNames};
use crate::wire::{Actuation, ControllerHello, Measurement, PlantHello};

/// The iceoryx2 service flavour of every MADRPC port: inter-process, single-threaded ports.
pub type Ipc = ipc::Service;

/// A type that can travel on a MADRPC service.
pub trait Wire: Debug + Copy + ZeroCopySend + PlainBytes + 'static {}
impl<T: Debug + Copy + ZeroCopySend + PlainBytes + 'static> Wire for T {}

/// A value that is its bytes: sent over a byte transport (Zenoh) as they are, read back by
/// copying them into an aligned value.
///
/// # Safety
/// `#[repr(C)]`, no implicit padding (every byte initialised), and every bit pattern a valid
/// value: the wire structs of [`crate::wire`], whose layouts are checked at compile time there.
pub unsafe trait PlainBytes: Copy {}
// SAFETY: integers, floats and byte arrays only, no padding (crate::wire's layout checks).
unsafe impl PlainBytes for crate::wire::Measurement {}
// SAFETY: as above.
unsafe impl PlainBytes for crate::wire::Actuation {}
// SAFETY: as above.
unsafe impl PlainBytes for crate::wire::PlantHello {}
// SAFETY: as above.
unsafe impl PlainBytes for crate::wire::ControllerHello {}
// SAFETY: as above.
unsafe impl PlainBytes for crate::wire::CommandRequest {}
// SAFETY: as above.
unsafe impl PlainBytes for crate::wire::CommandReply {}

/// The bytes of `value` (docs/protocol.md: little-endian layout; this crate refuses to build for
/// a big-endian target with the `zenoh` feature).
#[inline]
pub fn bytes_of<T: PlainBytes>(value: &T) -> &[u8] {
    // SAFETY: `T: PlainBytes` has no padding, so all `size_of::<T>()` bytes are initialised.
    unsafe { core::slice::from_raw_parts((value as *const T).cast::<u8>(), core::mem::size_of::<T>()) }
}

/// The value whose bytes are `bytes`, or `None` when their length is not `size_of::<T>()`. The
/// bytes are copied into an aligned value (a received buffer has no alignment guarantee).
#[inline]
pub fn value_of<T: PlainBytes>(bytes: &[u8]) -> Option<T> {
    if bytes.len() != core::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: the length is checked, `read_unaligned` needs no alignment, and every bit pattern
    // is a valid `T` (`PlainBytes`).
    Some(unsafe { core::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) })
}

#[cfg(feature = "zenoh")]
pub mod zenoh;

#[cfg(all(feature = "zenoh", target_endian = "big"))]
compile_error!("the Zenoh transport sends the wire structs' native bytes, which docs/protocol.md defines as little-endian");

/// Which transport a process's ports use (`--transport`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum TransportKind {
    /// iceoryx2 shared memory: the processes share this machine.
    #[default]
    Iceoryx2,
    /// Zenoh over the network (needs the `zenoh` feature; docs/protocol.md §12).
    Zenoh(ZenohEndpoints),
}

impl TransportKind {
    /// The transport of the command-line options `--transport NAME` (`iceoryx2` or `zenoh`),
    /// `--listen`, `--connect` and `--zenoh-config` (Zenoh only: refused with iceoryx2).
    pub fn from_flags(
        name: &str,
        listen: Vec<String>,
        connect: Vec<String>,
        config_file: Option<std::path::PathBuf>,
    ) -> Result<TransportKind, String> {
        match name {
            "iceoryx2" => {
                let zenoh_only =
                    [(!listen.is_empty(), "--listen"), (!connect.is_empty(), "--connect"), (config_file.is_some(), "--zenoh-config")];
                match zenoh_only.iter().find(|(given, _)| *given) {
                    Some((_, flag)) => Err(format!("{flag} needs --transport zenoh (iceoryx2 has no endpoints: it stays on this machine)")),
                    None => Ok(TransportKind::Iceoryx2),
                }
            }
            "zenoh" => Ok(TransportKind::Zenoh(ZenohEndpoints { listen, connect, config_file })),
            other => Err(format!("--transport {other:?}: expected `iceoryx2` or `zenoh`")),
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            TransportKind::Iceoryx2 => "iceoryx2",
            TransportKind::Zenoh(_) => "zenoh",
        }
    }
}

/// Where a Zenoh session listens and connects (`--listen`, `--connect`, `--zenoh-config`).
/// Explicit endpoints only: multicast scouting is always off.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ZenohEndpoints {
    /// `tcp/ADDR:PORT` or `udp/ADDR:PORT` endpoints to listen on.
    pub listen: Vec<String>,
    /// Endpoints of peers to connect to.
    pub connect: Vec<String>,
    /// A Zenoh configuration file (JSON5); `listen`/`connect`, when given, replace its endpoints.
    pub config_file: Option<std::path::PathBuf>,
}

/// How a receiver waits for the next sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum WaitStrategy {
    /// Busy-poll `receive()` with `spin_loop` hints: lowest latency, one core at 100 %.
    Spin,
    /// Block on the loop's event service (iceoryx2 listener, a Unix datagram socket underneath)
    /// until the sender's notification: no spinning, a few µs more latency.
    #[default]
    Event,
    /// Sleep on an absolute `clock_nanosleep` until an adaptive margin before the sample's
    /// expected arrival, poll for a short window, then fall back to the event wait
    /// ([`Receiver::receive_hybrid_from`], rules in [`crate::wake`]): spin latency, with the CPU
    /// spent only around the sample.
    Hybrid,
}

impl WaitStrategy {
    pub const fn as_str(self) -> &'static str {
        match self {
            WaitStrategy::Spin => "spin",
            WaitStrategy::Event => "event",
            WaitStrategy::Hybrid => "hybrid",
        }
    }
    /// Wire code (`ControllerHello::wait`).
    pub const fn code(self) -> u32 {
        match self {
            WaitStrategy::Spin => 0,
            WaitStrategy::Event => 1,
            WaitStrategy::Hybrid => 2,
        }
    }
}

impl fmt::Display for WaitStrategy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl core::str::FromStr for WaitStrategy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "spin" => Ok(WaitStrategy::Spin),
            "event" => Ok(WaitStrategy::Event),
            "hybrid" => Ok(WaitStrategy::Hybrid),
            _ => Err(format!("unknown wait strategy {s:?} (expected `spin`, `event` or `hybrid`)")),
        }
    }
}

/// Quality of service of one publish-subscribe service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PubSubQos {
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
    pub history_size: usize,
    pub subscriber_max_buffer_size: usize,
    pub subscriber_max_borrowed_samples: usize,
    pub safe_overflow: bool,
}

/// Measurement and actuation services: one publisher (one plant, one controller per loop), a
/// few subscribers (the peer plus monitors), no history, a buffer of 8 that overwrites its
/// oldest sample when full (the publisher never blocks).
pub const DATA_QOS: PubSubQos = PubSubQos {
    max_publishers: 1,
    max_subscribers: 4,
    max_nodes: 8,
    history_size: 0,
    subscriber_max_buffer_size: 8,
    subscriber_max_borrowed_samples: 2,
    safe_overflow: true,
};

/// The actuation service: as [`DATA_QOS`] but two publishers, so a controller can take over a
/// loop whose controller still runs (`madrpc run --take-over`); the plant applies only the
/// actuations of the node whose hello it accepted (docs/protocol.md §5, §10).
pub const ACTUATION_QOS: PubSubQos = PubSubQos { max_publishers: 2, ..DATA_QOS };

/// The controller-hello service: as [`HELLO_QOS`] but two publishers (the controller in charge
/// and one taking over).
pub const CONTROLLER_HELLO_QOS: PubSubQos = PubSubQos { max_publishers: 2, ..HELLO_QOS };

/// Hello services: history 1, so a subscriber that connects late still receives the hello.
pub const HELLO_QOS: PubSubQos = PubSubQos {
    max_publishers: 1,
    max_subscribers: 4,
    max_nodes: 8,
    history_size: 1,
    subscriber_max_buffer_size: 2,
    subscriber_max_borrowed_samples: 2,
    safe_overflow: true,
};

/// Quality of service of the event services.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EventQos {
    pub max_notifiers: usize,
    pub max_listeners: usize,
    pub max_nodes: usize,
    pub event_id_max_value: usize,
}

/// Each event service: the sender's two notifiers (hello + data) plus spares, a few listeners.
pub const EVENT_QOS: EventQos = EventQos { max_notifiers: 4, max_listeners: 4, max_nodes: 8, event_id_max_value: 15 };

/// Which node (process) published a received sample: iceoryx2 writes the publisher's node id
/// into every sample's header, outside the payload, so a process cannot claim another's. The
/// plant fixes the controller's `node` at the hand-shake and refuses actuations of any other
/// node; the controller does the same with the plant's hello (docs/protocol.md §10).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Origin {
    /// iceoryx2's `UniqueNodeId` value (pid, creation time and a counter).
    pub node: u128,
    /// The process id of the publishing node.
    pub pid: i32,
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "pid {} (node {:x})", self.pid, self.node)
    }
}

/// At most this many receive calls per wait call before the termination flag and the deadline
/// are checked again: a flood of samples cannot keep a wait from returning.
pub const MAX_SAMPLES_PER_WAKEUP: u32 = 64;

/// How long [`Receiver::poll_until`] sleeps between polls (hand-shakes only).
pub const HANDSHAKE_POLL: Duration = Duration::from_millis(1);

/// A transport failure, with the service it happened on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TransportError {
    /// The transport (`iceoryx2`, `zenoh`).
    pub via: &'static str,
    /// What was being done (`create node`, `open service`, `send`, …).
    pub op: &'static str,
    /// The service name (or node name) concerned.
    pub on: String,
    /// iceoryx2's error, `Debug`-formatted.
    pub detail: String,
    /// What to do about it, if we know.
    pub hint: &'static str,
}

impl fmt::Display for TransportError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: cannot {} `{}`: {}", self.via, self.op, self.on, self.detail)?;
        if !self.hint.is_empty() {
            write!(f, " ({})", self.hint)?;
        }
        Ok(())
    }
}

impl std::error::Error for TransportError {}

fn terr(op: &'static str, on: &str, detail: impl Debug, hint: &'static str) -> TransportError {
    TransportError { via: "iceoryx2", op, on: on.to_owned(), detail: format!("{detail:?}"), hint }
}

/// A node of this process, created after cleaning up the resources of dead nodes.
pub struct NodeHandle {
    pub node: Node<Ipc>,
    /// Result of the start-up cleanup of dead nodes (crashed or SIGKILLed processes).
    pub cleanup: CleanupState,
    /// Half-created node directories of dead processes removed at start-up (see
    /// [`remove_half_created_nodes`]).
    pub half_created_removed: u64,
}

/// The process id inside an iceoryx2 0.10 node id (`UniqueSystemId`: `#[repr(C)] { seconds:
/// u32, nanoseconds: u32, pid: u32, counter: u32 }`, read as a native-endian `u128`).
pub fn pid_of_node_id(value: u128) -> u32 {
    let bytes = value.to_ne_bytes();
    u32::from_ne_bytes([bytes[8], bytes[9], bytes[10], bytes[11]])
}

fn node_directory_of(config: &Config) -> std::path::PathBuf {
    std::path::PathBuf::from(config.global.root_path().to_string()).join(config.global.node.directory.to_string())
}

/// The folder in which iceoryx2 keeps one directory per node (default configuration).
pub fn node_directory() -> std::path::PathBuf {
    node_directory_of(Config::global_config())
}

fn pid_alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks for existence and permission.
    let rc = unsafe { libc::kill(pid as libc::pid_t, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

/// Remove the node entries (directories and monitoring files) that a process killed while
/// iceoryx2 created its node (or its first port) left behind and that iceoryx2's own dead-node cleanup cannot remove: a node directory
/// holding only the details file (written before the monitoring token, so the node is never
/// listed), or only a port tag still being written (the cleanup fails on it and gives up each
/// time). Removed — the directory and its `iox2_<id>.node_monitor*` files — only when the process
/// named in the node id is gone and the directory has no service tag (so no service refers to
/// the node). Returns how many were removed.
pub fn remove_half_created_nodes(config: &Config) -> u64 {
    let dir = node_directory_of(config);
    let Ok(entries) = std::fs::read_dir(&dir) else { return 0 };
    let mut removed = 0;
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(id_text) = name.to_str() else { continue };
        let Ok(id) = id_text.parse::<u128>() else { continue };
        if !e.file_type().is_ok_and(|t| t.is_dir()) || pid_alive(pid_of_node_id(id)) {
            continue;
        }
        let Ok(files) = std::fs::read_dir(e.path()) else { continue };
        // A finished service tag (iceoryx2 makes its files read-only once written) means the
        // node may be registered with that service: iceoryx2's cleanup's job, not ours.
        let registered = files.flatten().any(|f| {
            use std::os::unix::fs::PermissionsExt;
            let finished = f.metadata().map_or(true, |m| m.permissions().mode() & 0o200 == 0);
            f.file_name().to_str().is_none_or(|n| n.ends_with(".service_tag")) && finished
        });
        if registered || std::fs::remove_dir_all(e.path()).is_err() {
            continue;
        }
        removed += 1;
    }
    // Monitoring files (`iox2_<id>.node_monitor*`) of dead processes without a node directory:
    // the node's creation stopped between them, or the loop above removed the directory.
    let Ok(entries) = std::fs::read_dir(&dir) else { return removed };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(n) = name.to_str() else { continue };
        let Some(id_text) = n.strip_prefix("iox2_").and_then(|r| r.split_once(".node_monitor")).map(|(id, _)| id) else { continue };
        let Ok(id) = id_text.parse::<u128>() else { continue };
        if !dir.join(id_text).exists() && !pid_alive(pid_of_node_id(id)) && std::fs::remove_file(e.path()).is_ok() {
            removed += 1;
        }
    }
    removed
}

/// Create a node named `name` and remove the stale resources (shared memory, service
/// registrations, ports) of every dead node first, so that a restart after SIGKILL always works.
/// iceoryx2's own signal handling is disabled (see [`crate::signal`]).
pub fn open_node(name: &str) -> Result<NodeHandle, TransportError> {
    // iceoryx2 logs a warning when no config file exists; keep only errors unless the user
    // asks for more (`IOX2_LOG_LEVEL`).
    set_log_level_from_env_or(LogLevel::Error);
    let node_name = NodeName::new(name).map_err(|e| terr("use node name", name, e, ""))?;
    let mut config = Config::global_config().clone();
    // We clean up explicitly below, to know (and report) what was cleaned.
    config.global.node.cleanup_dead_nodes_on_creation = false;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| terr("create node", name, e, ""))?;
    // Half-created entries first (iceoryx2's listing of nodes must not meet a monitoring file
    // that its killed creator never finished), then iceoryx2's cleanup, then what it skipped.
    let mut half_created_removed = remove_half_created_nodes(&config);
    let cleanup = node.blocking_cleanup_dead_nodes(Duration::from_secs(2));
    half_created_removed += remove_half_created_nodes(&config);
    Ok(NodeHandle { node, cleanup, half_created_removed })
}

fn service_name(name: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(name).map_err(|e| terr("use service name", name, e, ""))
}

const OPEN_RETRIES: u32 = 20;
const OPEN_RETRY_PAUSE: Duration = Duration::from_millis(10);

/// Open or create a publish-subscribe service with `qos` (retried briefly while another process
/// is creating it).
pub fn open_pubsub<T: Wire>(node: &Node<Ipc>, name: &str, qos: &PubSubQos) -> Result<ps_factory::PortFactory<Ipc, T, ()>, TransportError> {
    let sname = service_name(name)?;
    let mut attempt = 0;
    loop {
        let r = node
            .service_builder(&sname)
            .publish_subscribe::<T>()
            .max_publishers(qos.max_publishers)
            .max_subscribers(qos.max_subscribers)
            .max_nodes(qos.max_nodes)
            .history_size(qos.history_size)
            .subscriber_max_buffer_size(qos.subscriber_max_buffer_size)
            .subscriber_max_borrowed_samples(qos.subscriber_max_borrowed_samples)
            .enable_safe_overflow(qos.safe_overflow)
            .open_or_create();
        match r {
            Ok(f) => return Ok(f),
            Err(e) if attempt < OPEN_RETRIES => {
                attempt += 1;
                let _ = e;
                std::thread::sleep(OPEN_RETRY_PAUSE);
            }
            Err(e) => {
                return Err(terr(
                    "open or create publish-subscribe service",
                    name,
                    e,
                    "incompatible types or QoS mean the peer was built from another shared-types",
                ))
            }
        }
    }
}

/// Open or create an event service with `qos`.
pub fn open_event(node: &Node<Ipc>, name: &str, qos: &EventQos) -> Result<event_factory::PortFactory<Ipc>, TransportError> {
    let sname = service_name(name)?;
    let mut attempt = 0;
    loop {
        let r = node
            .service_builder(&sname)
            .event()
            .max_notifiers(qos.max_notifiers)
            .max_listeners(qos.max_listeners)
            .max_nodes(qos.max_nodes)
            .event_id_max_value(qos.event_id_max_value)
            .open_or_create();
        match r {
            Ok(f) => return Ok(f),
            Err(_) if attempt < OPEN_RETRIES => {
                attempt += 1;
                std::thread::sleep(OPEN_RETRY_PAUSE);
            }
            Err(e) => return Err(terr("open or create event service", name, e, "")),
        }
    }
}

/// Publisher of `T` plus (iceoryx2) a notifier on the direction's event service.
pub struct Sender<T: Wire> {
    port: TxPort<T>,
    name: String,
}

/// The transport's end of a [`Sender`].
// The iceoryx2 port is the hot path: held inline (one per port, never in a collection), not
// boxed behind a pointer for the smaller Zenoh variant's sake.
#[allow(clippy::large_enum_variant)]
enum TxPort<T: Wire> {
    Iceoryx2(IoxTx<T>),
    #[cfg(feature = "zenoh")]
    Zenoh(zenoh::ZenohTx<T>),
}

struct IoxTx<T: Wire> {
    publisher: Publisher<Ipc, T, ()>,
    notifier: Notifier<Ipc>,
    _service: ps_factory::PortFactory<Ipc, T, ()>,
    _event: event_factory::PortFactory<Ipc>,
}

impl<T: Wire> Sender<T> {
    /// Create the publisher on service `name` and a notifier on event service `event_name`.
    pub fn open(node: &Node<Ipc>, name: &str, qos: &PubSubQos, event_name: &str) -> Result<Self, TransportError> {
        let service = open_pubsub::<T>(node, name, qos)?;
        let publisher = service.publisher_builder().create().map_err(|e| {
            terr(
                "create publisher on",
                name,
                e,
                "only one publisher per service: is another process already serving this loop? \
                 choose another --loop",
            )
        })?;
        let event = open_event(node, event_name, &EVENT_QOS)?;
        let notifier = event.notifier_builder().create().map_err(|e| terr("create notifier on", event_name, e, ""))?;
        Ok(Sender { port: TxPort::Iceoryx2(IoxTx { publisher, notifier, _service: service, _event: event }), name: name.to_owned() })
    }

    /// iceoryx2: loan a sample, write `value`, send it, then notify the peer's listeners (none if
    /// the peer spins: the notification is then nearly free). Returns the number of subscribers
    /// the sample was delivered to. Zenoh: put the value's bytes with the sender's identity
    /// (docs/protocol.md §12); returns 1 (Zenoh does not count deliveries).
    #[inline]
    pub fn send(&self, value: &T) -> Result<usize, TransportError> {
        match &self.port {
            TxPort::Iceoryx2(p) => p.send(value, &self.name),
            #[cfg(feature = "zenoh")]
            TxPort::Zenoh(z) => z.send(value, &self.name),
        }
    }

    pub fn service_name(&self) -> &str {
        &self.name
    }

    /// iceoryx2: connect to subscribers that appeared since the last send and deliver the history
    /// to them (iceoryx2 delivers history only from the publisher side). Zenoh (no history):
    /// publish the last value again, at most every [`zenoh::REPEAT_EVERY`]. Call it periodically
    /// while waiting for a peer that should receive a hello.
    pub fn update_connections(&self) -> Result<(), TransportError> {
        match &self.port {
            TxPort::Iceoryx2(p) => {
                use iceoryx2::port::update_connections::UpdateConnections;
                p.publisher.update_connections().map_err(|e| terr("update connections of", &self.name, e, ""))
            }
            #[cfg(feature = "zenoh")]
            TxPort::Zenoh(z) => z.repeat(&self.name),
        }
    }

    /// The process ids of the nodes subscribed to this service (the peer, and any monitor or
    /// intruder of the same user). Allocates: for reports and hand-shakes, not per sample.
    /// Zenoh: empty (a remote subscriber has no pid here; docs/protocol.md §12).
    pub fn subscriber_pids(&self) -> Vec<i32> {
        let mut pids = Vec::new();
        match &self.port {
            TxPort::Iceoryx2(p) => p._service.dynamic_config().list_subscribers(|d| {
                pids.push(d.node_id.pid::<Ipc>().map_or(-1, |p| p.value()));
                CallbackProgression::Continue
            }),
            #[cfg(feature = "zenoh")]
            TxPort::Zenoh(_) => {}
        }
        pids
    }
}

impl<T: Wire> IoxTx<T> {
    #[inline]
    fn send(&self, value: &T, name: &str) -> Result<usize, TransportError> {
        let sample = match self.publisher.loan_uninit() {
            Ok(s) => s,
            Err(e) => return Err(terr("loan a sample on", name, e, "")),
        };
        let sample = sample.write_payload(*value);
        let delivered = match sample.send() {
            Ok(n) => n,
            Err(e) => return Err(terr("send on", name, e, "")),
        };
        if let Err(e) = self.notifier.notify() {
            return Err(terr("notify after sending on", name, e, ""));
        }
        Ok(delivered)
    }
}

/// Subscriber of `T`, with a listener on the direction's event service when the strategy is
/// [`WaitStrategy::Event`] or [`WaitStrategy::Hybrid`] (its fallback).
pub struct Receiver<T: Wire> {
    port: RxPort<T>,
    strategy: WaitStrategy,
    /// Notifications consumed so far (a flood is reported by the caller).
    notifications: core::cell::Cell<u64>,
    /// The hybrid wait's adaptive margin and counters.
    hybrid: core::cell::Cell<HybridStats>,
    name: String,
}

/// The transport's end of a [`Receiver`].
// The iceoryx2 port is the hot path: held inline (one per port, never in a collection), not
// boxed behind a pointer for the smaller Zenoh variant's sake.
#[allow(clippy::large_enum_variant)]
enum RxPort<T: Wire> {
    Iceoryx2(IoxRx<T>),
    #[cfg(feature = "zenoh")]
    Zenoh(zenoh::ZenohRx<T>),
}

struct IoxRx<T: Wire> {
    subscriber: Subscriber<Ipc, T, ()>,
    listener: Option<Listener<Ipc>>,
    /// The listener's socket, for `ppoll` (iceoryx2's `timed_wait` uses `SO_RCVTIMEO`, whose
    /// timeout is rounded up to the kernel tick: several ms late on a 250 Hz kernel).
    listener_fd: i32,
    _service: ps_factory::PortFactory<Ipc, T, ()>,
    _event: Option<event_factory::PortFactory<Ipc>>,
}

/// Outcome of a wait.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Received<T> {
    /// A sample, and the `CLOCK_MONOTONIC` time it was taken from the buffer.
    Sample { value: T, recv_ns: u64 },
    /// The deadline passed.
    TimedOut,
}

impl<T> Received<T> {
    pub fn sample(self) -> Option<T> {
        match self {
            Received::Sample { value, .. } => Some(value),
            Received::TimedOut => None,
        }
    }
}

/// What the hybrid waits of one receiver did: the adaptive margin, and how the waits ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct HybridStats {
    /// Wake-up margin, fed with the sleeps' lateness.
    pub margin: crate::wake::AdaptiveMargin,
    /// Poll window after the expected arrival, fed with the samples' lateness after it.
    pub arrival: crate::wake::AdaptiveMargin,
    /// The margin of the last wait (ns).
    pub margin_ns: u64,
    /// Waits that slept before polling.
    pub sleeps: u64,
    /// Waits whose sample was taken by the polling.
    pub polled: u64,
    /// Waits whose poll window found nothing: they fell back to the event wait.
    pub fallbacks: u64,
    /// Waits that ran the caller's warm-up after their sleep ([`Receiver::receive_hybrid_warm_from`]).
    pub warm_ups: u64,
    /// The peer shares this waiter's only CPU ([`Receiver::set_hybrid_peer`]): the waits block
    /// on the event service at once (polling would only keep the peer from running).
    pub shared_cpu: bool,
}

impl<T: Wire> Receiver<T> {
    /// Create the subscriber on service `name`; with [`WaitStrategy::Event`] or [`WaitStrategy::Hybrid`] also a listener on
    /// `event_name`.
    pub fn open(node: &Node<Ipc>, name: &str, qos: &PubSubQos, event_name: &str, strategy: WaitStrategy) -> Result<Self, TransportError> {
        let service = open_pubsub::<T>(node, name, qos)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(qos.subscriber_max_buffer_size)
            .create()
            .map_err(|e| terr("create subscriber on", name, e, ""))?;
        let (listener, event, listener_fd) = match strategy {
            WaitStrategy::Spin => (None, None, -1),
            WaitStrategy::Event | WaitStrategy::Hybrid => {
                let event = open_event(node, event_name, &EVENT_QOS)?;
                let listener = event.listener_builder().create().map_err(|e| terr("create listener on", event_name, e, ""))?;
                // SAFETY: only polled for readiness, never closed or read by us; it lives as long
                // as the listener, which lives as long as this receiver.
                let fd = unsafe { listener.file_descriptor().native_handle() };
                (Some(listener), Some(event), fd)
            }
        };
        Ok(Receiver::with_port(
            RxPort::Iceoryx2(IoxRx { subscriber, listener, listener_fd, _service: service, _event: event }),
            strategy,
            name,
        ))
    }

    fn with_port(port: RxPort<T>, strategy: WaitStrategy, name: &str) -> Self {
        Receiver {
            port,
            strategy,
            notifications: core::cell::Cell::new(0),
            hybrid: core::cell::Cell::new(HybridStats::default()),
            name: name.to_owned(),
        }
    }

    /// Received payloads that were not a `T` (Zenoh: wrong size, or no sender identity;
    /// docs/protocol.md §12), dropped before the caller saw them; always 0 over iceoryx2, whose
    /// samples are typed. A caller counts them with the samples it classified.
    pub fn malformed(&self) -> u64 {
        match &self.port {
            RxPort::Iceoryx2(_) => 0,
            #[cfg(feature = "zenoh")]
            RxPort::Zenoh(z) => z.malformed(),
        }
    }

    pub fn strategy(&self) -> WaitStrategy {
        self.strategy
    }

    pub fn service_name(&self) -> &str {
        &self.name
    }

    /// Notifications consumed by the waits so far (event strategy; 0 with spin).
    pub fn notifications(&self) -> u64 {
        self.notifications.get()
    }

    /// The hybrid wait's margin and counters so far (all zero until the first hybrid wait).
    pub fn hybrid_stats(&self) -> HybridStats {
        self.hybrid.get()
    }

    /// Tell the hybrid wait which process sends to it (at a hand-shake): when both are confined
    /// to the same single CPU ([`crate::rt::shares_single_cpu_with`]) it does not poll.
    /// Returns whether they share it.
    pub fn set_hybrid_peer(&self, peer_pid: i32) -> bool {
        let mut s = self.hybrid.get();
        s.shared_cpu = self.strategy == WaitStrategy::Hybrid && crate::rt::shares_single_cpu_with(peer_pid);
        self.hybrid.set(s);
        s.shared_cpu
    }

    /// The process ids of the nodes that have a publisher on this service (at most one: the
    /// peer). Allocates: for reports and hand-shakes, not per sample.
    /// Zenoh: empty (a remote publisher has no pid here).
    pub fn publisher_pids(&self) -> Vec<i32> {
        let mut pids = Vec::new();
        match &self.port {
            RxPort::Iceoryx2(p) => p._service.dynamic_config().list_publishers(|d| {
                pids.push(d.node_id.pid::<Ipc>().map_or(-1, |p| p.value()));
                CallbackProgression::Continue
            }),
            #[cfg(feature = "zenoh")]
            RxPort::Zenoh(_) => {}
        }
        pids
    }

    /// Take the oldest buffered sample, if any (copied out; the shared-memory chunk is released
    /// immediately).
    #[inline]
    pub fn try_receive(&self) -> Result<Option<T>, TransportError> {
        Ok(self.try_receive_from()?.map(|(v, _)| v))
    }

    /// Take the oldest buffered sample with the node that published it.
    #[inline]
    pub fn try_receive_from(&self) -> Result<Option<(T, Origin)>, TransportError> {
        // one arm without the `zenoh` feature
        #[cfg_attr(not(feature = "zenoh"), allow(clippy::infallible_destructuring_match))]
        let p = match &self.port {
            RxPort::Iceoryx2(p) => p,
            #[cfg(feature = "zenoh")]
            RxPort::Zenoh(z) => return z.try_receive(&self.name),
        };
        match p.subscriber.receive() {
            Ok(Some(sample)) => {
                let id = sample.header().node_id();
                let pid = id.pid::<Ipc>().map_or(-1, |p| p.value());
                Ok(Some((*sample.payload(), Origin { node: id.value(), pid })))
            }
            Ok(None) => Ok(None),
            Err(e) => Err(terr("receive on", &self.name, e, "")),
        }
    }

    /// Drain the buffer; return the newest sample, if any. Drops the older ones uncounted: for
    /// hellos (history) only, never for the data path.
    #[inline]
    pub fn try_receive_newest(&self) -> Result<Option<T>, TransportError> {
        let mut newest = None;
        while let Some(v) = self.try_receive()? {
            newest = Some(v);
        }
        Ok(newest)
    }

    /// Consume pending notifications without blocking (event strategy) and count them. The work
    /// is bounded: iceoryx2's listener keeps one counter per event id (`event_id_max_value + 1`
    /// of them) in shared memory, however many notifications arrived.
    #[inline]
    fn drain_notifications(&self) -> Result<(), TransportError> {
        // one arm without the `zenoh` feature
        #[cfg_attr(not(feature = "zenoh"), allow(clippy::infallible_destructuring_match))]
        let p = match &self.port {
            RxPort::Iceoryx2(p) => p,
            #[cfg(feature = "zenoh")]
            RxPort::Zenoh(_) => return Ok(()),
        };
        if let Some(l) = &p.listener {
            match l.try_wait(|_| {}) {
                Ok(n) => self.notifications.set(self.notifications.get().wrapping_add(n)),
                Err(e) => return Err(terr("consume notifications of", &self.name, e, "")),
            }
        }
        Ok(())
    }

    /// Block (event: `ppoll` on the listener's socket, hrtimer precision) or spin until
    /// something may have arrived or `deadline_ns` passed.
    #[inline]
    fn wait_once(&self, deadline_ns: u64) -> Result<(), TransportError> {
        // one arm without the `zenoh` feature
        #[cfg_attr(not(feature = "zenoh"), allow(clippy::infallible_destructuring_match))]
        let p = match &self.port {
            RxPort::Iceoryx2(p) => p,
            #[cfg(feature = "zenoh")]
            RxPort::Zenoh(z) => return z.wait_once(deadline_ns, self.strategy, &self.name),
        };
        if p.listener.is_none() {
            core::hint::spin_loop();
            return Ok(());
        }
        let now = mono_ns();
        if now >= deadline_ns {
            return Ok(());
        }
        let rem = deadline_ns - now;
        let ts = libc::timespec { tv_sec: (rem / 1_000_000_000) as libc::time_t, tv_nsec: (rem % 1_000_000_000) as libc::c_long };
        let mut pfd = libc::pollfd { fd: p.listener_fd, events: libc::POLLIN, revents: 0 };
        // SAFETY: one valid pollfd, valid timespec, no signal mask change.
        let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
        if rc < 0 {
            let err = std::io::Error::last_os_error();
            if err.kind() != std::io::ErrorKind::Interrupted {
                return Err(terr("poll the listener of", &self.name, err, ""));
            }
        }
        Ok(())
    }

    /// Wait until `accept` returns `true` for a received sample, or `deadline_ns` passed, or
    /// SIGINT/SIGTERM was requested ([`crate::signal`]; then [`Received::TimedOut`], and the
    /// caller checks the flag). Every sample received is shown to `accept` in arrival order with
    /// its receive time and origin (so the caller can classify and count each one); samples after
    /// the accepted one stay buffered. At most [`MAX_SAMPLES_PER_WAKEUP`] samples are taken
    /// between two checks of the deadline and the flag.
    #[inline]
    pub fn receive_until_from<F: FnMut(&T, u64, Origin) -> bool>(
        &self,
        deadline_ns: u64,
        spin: bool,
        mut accept: F,
    ) -> Result<Received<T>, TransportError> {
        loop {
            if !spin {
                self.drain_notifications()?;
            }
            let mut taken = 0;
            while taken < MAX_SAMPLES_PER_WAKEUP {
                let Some((value, origin)) = self.try_receive_from()? else { break };
                taken += 1;
                let recv_ns = mono_ns();
                if accept(&value, recv_ns, origin) {
                    return Ok(Received::Sample { value, recv_ns });
                }
            }
            if mono_ns() >= deadline_ns || crate::signal::termination_requested().is_some() {
                return Ok(Received::TimedOut);
            }
            if taken < MAX_SAMPLES_PER_WAKEUP {
                if spin {
                    core::hint::spin_loop();
                } else {
                    self.wait_once(deadline_ns)?;
                }
            }
        }
    }

    /// Wait until a sample is available or the `CLOCK_MONOTONIC` instant `deadline_ns` has
    /// passed; return the oldest one (the others stay buffered).
    #[inline]
    pub fn receive_until(&self, deadline_ns: u64) -> Result<Received<T>, TransportError> {
        self.receive_until_from(deadline_ns, false, |_, _, _| true)
    }

    /// [`Receiver::receive_until_from`] without the origin.
    #[inline]
    pub fn receive_until_with<F: FnMut(&T, u64) -> bool>(&self, deadline_ns: u64, mut accept: F) -> Result<Received<T>, TransportError> {
        self.receive_until_from(deadline_ns, false, |v, t, _| accept(v, t))
    }

    /// Like [`Receiver::receive_until_with`], but busy-polls whatever the strategy (the last
    /// stretch before a deadline, for precision).
    #[inline]
    pub fn spin_until_with<F: FnMut(&T, u64) -> bool>(&self, deadline_ns: u64, mut accept: F) -> Result<Received<T>, TransportError> {
        self.receive_until_from(deadline_ns, true, |v, t, _| accept(v, t))
    }

    /// The hybrid wait (docs/protocol.md §4, "Wake-up"): sleep on an absolute
    /// `clock_nanosleep` until the adaptive margin before `expected_ns` (the sample's expected
    /// arrival on the sender's schedule of period `period_ns`; `None`: no schedule, poll at
    /// once), feeding the wake-up's lateness to the margin; then poll until the sample is
    /// accepted or the poll window after `expected_ns` ends ([`crate::wake::poll_window`]: it
    /// adapts to how late the samples arrived, fed here); then fall back to the
    /// event wait until `deadline_ns` ([`Receiver::receive_until_from`]). `accept` as there; the
    /// same bounds (at most [`MAX_SAMPLES_PER_WAKEUP`] samples between checks of the deadline and
    /// SIGINT/SIGTERM). A waiter whose peer shares its only CPU ([`Receiver::set_hybrid_peer`])
    /// waits on the event service at once. In the steady state (the sample arrives in the window) the only syscall
    /// is the sleep: the notifications are drained only by the fallback (iceoryx2's notifier
    /// does not write to the socket again while a notification is pending), and nothing
    /// allocates.
    #[inline]
    pub fn receive_hybrid_from<F: FnMut(&T, u64, Origin) -> bool>(
        &self,
        expected_ns: Option<u64>,
        period_ns: u64,
        deadline_ns: u64,
        accept: F,
    ) -> Result<Received<T>, TransportError> {
        self.receive_hybrid_warm_from(expected_ns, period_ns, deadline_ns, |_| {}, accept)
    }

    /// [`Receiver::receive_hybrid_from`], calling `warm(expected_ns)` once after the sleep when
    /// the sample is expected and not yet due (docs/protocol.md §4, "Warm-up"): the caller runs
    /// the code its answer will run through (a rehearsal step, a loan), so the answer does not
    /// start on caches that went cold while it slept. `warm` must be bounded and end before the
    /// expected arrival; what it costs is counted in [`HybridStats::warm_ups`].
    #[inline]
    pub fn receive_hybrid_warm_from<W: FnOnce(u64), F: FnMut(&T, u64, Origin) -> bool>(
        &self,
        expected_ns: Option<u64>,
        period_ns: u64,
        deadline_ns: u64,
        warm: W,
        mut accept: F,
    ) -> Result<Received<T>, TransportError> {
        let mut stats = self.hybrid.get();
        if stats.shared_cpu {
            stats.fallbacks += 1;
            self.hybrid.set(stats);
            return self.receive_until_from(deadline_ns, false, accept);
        }
        let window = crate::wake::poll_window(mono_ns(), deadline_ns, expected_ns, period_ns, &stats.margin, &stats.arrival);
        let slept = window.wake_ns > mono_ns();
        let woke = crate::wake::sleep_observed(window.wake_ns, &mut stats.margin);
        stats.sleeps += u64::from(slept);
        stats.margin_ns = stats.margin.margin_ns(period_ns);
        if !woke && crate::signal::termination_requested().is_some() {
            self.hybrid.set(stats);
            return Ok(Received::TimedOut);
        }
        if let Some(t) = expected_ns.filter(|&t| slept && mono_ns() < t) {
            stats.warm_ups += 1;
            warm(t);
        }
        // Poll (after an interrupted sleep too: the window is bounded).
        loop {
            let mut taken = 0;
            while taken < MAX_SAMPLES_PER_WAKEUP {
                let Some((value, origin)) = self.try_receive_from()? else { break };
                taken += 1;
                let recv_ns = mono_ns();
                if accept(&value, recv_ns, origin) {
                    stats.polled += 1;
                    if let Some(t) = expected_ns {
                        stats.arrival.observe(recv_ns.saturating_sub(t));
                    }
                    self.hybrid.set(stats);
                    return Ok(Received::Sample { value, recv_ns });
                }
            }
            let now = mono_ns();
            if now >= deadline_ns || crate::signal::termination_requested().is_some() {
                self.hybrid.set(stats);
                return Ok(Received::TimedOut);
            }
            if now >= window.poll_end_ns {
                break;
            }
            if taken < MAX_SAMPLES_PER_WAKEUP {
                core::hint::spin_loop();
            }
        }
        stats.fallbacks += 1;
        let got = self.receive_until_from(deadline_ns, false, accept)?;
        if let (Received::Sample { recv_ns, .. }, Some(t)) = (&got, expected_ns) {
            stats.arrival.observe(recv_ns.saturating_sub(t));
        }
        self.hybrid.set(stats);
        Ok(got)
    }

    /// Poll every [`HANDSHAKE_POLL`] (sleeping in between, whatever the strategy) until
    /// `accept` takes a sample or `deadline_ns` passes; also stops when `stop()` returns true
    /// or SIGINT/SIGTERM was requested. For hand-shakes, not for the per-sample path.
    pub fn poll_until<F: FnMut(&T) -> bool, S: FnMut() -> bool>(
        &self,
        deadline_ns: u64,
        mut accept: F,
        stop: S,
    ) -> Result<Received<T>, TransportError> {
        self.poll_until_from(deadline_ns, |v, _| accept(v), stop)
    }

    /// [`Receiver::poll_until`] with the origin of each sample.
    pub fn poll_until_from<F: FnMut(&T, Origin) -> bool, S: FnMut() -> bool>(
        &self,
        deadline_ns: u64,
        mut accept: F,
        mut stop: S,
    ) -> Result<Received<T>, TransportError> {
        loop {
            let mut taken = 0;
            while taken < MAX_SAMPLES_PER_WAKEUP {
                let Some((value, origin)) = self.try_receive_from()? else { break };
                taken += 1;
                if accept(&value, origin) {
                    return Ok(Received::Sample { value, recv_ns: mono_ns() });
                }
            }
            if mono_ns() >= deadline_ns || stop() || crate::signal::termination_requested().is_some() {
                return Ok(Received::TimedOut);
            }
            if taken < MAX_SAMPLES_PER_WAKEUP {
                std::thread::sleep(HANDSHAKE_POLL);
            }
        }
    }
}

/// Node name of the plant of a loop.
pub fn plant_node_name(loop_name: &LoopName) -> String {
    format!("madrpc-plant-{loop_name}")
}

/// Node name of the controller of a loop.
pub fn controller_node_name(loop_name: &LoopName) -> String {
    format!("madrpc-controller-{loop_name}")
}

/// What a process's ports live on: an iceoryx2 node, or a Zenoh session. Dropped after the ports.
pub enum Link {
    Iceoryx2(NodeHandle),
    #[cfg(feature = "zenoh")]
    Zenoh(zenoh::ZenohLink),
}

impl Link {
    /// An iceoryx2 node named `node_name` (cleaning up dead nodes first), or a Zenoh session.
    pub fn open(transport: &TransportKind, node_name: &str) -> Result<Link, TransportError> {
        match transport {
            TransportKind::Iceoryx2 => Ok(Link::Iceoryx2(open_node(node_name)?)),
            #[cfg(feature = "zenoh")]
            TransportKind::Zenoh(endpoints) => Ok(Link::Zenoh(zenoh::ZenohLink::open(endpoints)?)),
            #[cfg(not(feature = "zenoh"))]
            TransportKind::Zenoh(_) => Err(TransportError {
                via: "zenoh",
                op: "open a session for",
                on: node_name.to_owned(),
                detail: "this build has no Zenoh transport".into(),
                hint: "rebuild with `--features zenoh`",
            }),
        }
    }

    /// The iceoryx2 node, if the link is one.
    pub fn iceoryx2(&self) -> Option<&NodeHandle> {
        match self {
            Link::Iceoryx2(n) => Some(n),
            #[cfg(feature = "zenoh")]
            Link::Zenoh(_) => None,
        }
    }

    /// Dead iceoryx2 nodes cleaned up at start-up (0 over Zenoh).
    pub fn dead_nodes_cleaned(&self) -> u64 {
        self.iceoryx2().map_or(0, |n| n.cleanup.cleanups)
    }

    pub fn transport(&self) -> &'static str {
        match self {
            Link::Iceoryx2(_) => "iceoryx2",
            #[cfg(feature = "zenoh")]
            Link::Zenoh(_) => "zenoh",
        }
    }
}

/// Every port of the plant side of a loop. Fields drop in declaration order: ports first, the
/// node last.
pub struct PlantPorts {
    /// `madrpc/<loop>/hello`, history 1.
    pub hello: Sender<PlantHello>,
    /// `madrpc/<loop>/measurement`.
    pub measurement: Sender<Measurement>,
    /// `madrpc/<loop>/actuation` (listener on `actuation_event` with `WaitStrategy::Event` or `Hybrid`).
    pub actuation: Receiver<Actuation>,
    /// `madrpc/<loop>/controller_hello` (polled; no listener).
    pub controller_hello: Receiver<ControllerHello>,
    pub names: ServiceNames,
    pub link: Link,
}

impl PlantPorts {
    /// Create the node (cleaning up dead nodes first) and every plant port. The subscribers
    /// exist before anything is published, so a controller that has seen the hello can rely on
    /// its actuations being received.
    pub fn open(loop_name: &LoopName, wait: WaitStrategy) -> Result<PlantPorts, TransportError> {
        Self::open_with(loop_name, wait, &TransportKind::Iceoryx2)
    }

    /// As [`PlantPorts::open`], over `transport`.
    pub fn open_with(loop_name: &LoopName, wait: WaitStrategy, transport: &TransportKind) -> Result<PlantPorts, TransportError> {
        let link = Link::open(transport, &plant_node_name(loop_name))?;
        // one arm without the `zenoh` feature
        #[cfg_attr(not(feature = "zenoh"), allow(clippy::infallible_destructuring_match))]
        let node = match link {
            Link::Iceoryx2(node) => node,
            #[cfg(feature = "zenoh")]
            Link::Zenoh(z) => return z.plant_ports(loop_name, wait),
        };
        let names = loop_name.services();
        let n = &node.node;
        let actuation = Receiver::open(n, &names.actuation, &ACTUATION_QOS, &names.actuation_event, wait)?;
        let controller_hello =
            Receiver::open(n, &names.controller_hello, &CONTROLLER_HELLO_QOS, &names.actuation_event, WaitStrategy::Spin)?;
        let measurement = Sender::open(n, &names.measurement, &DATA_QOS, &names.measurement_event)?;
        let hello = Sender::open(n, &names.plant_hello, &HELLO_QOS, &names.measurement_event)?;
        Ok(PlantPorts { hello, measurement, actuation, controller_hello, names, link: Link::Iceoryx2(node) })
    }
}

/// Every port of the controller side of a loop.
pub struct ControllerPorts {
    /// `madrpc/<loop>/hello`, history 1 (polled; no listener).
    pub plant_hello: Receiver<PlantHello>,
    /// `madrpc/<loop>/measurement` (listener on `measurement_event` with `WaitStrategy::Event` or `Hybrid`).
    pub measurement: Receiver<Measurement>,
    /// `madrpc/<loop>/actuation`.
    pub actuation: Sender<Actuation>,
    /// `madrpc/<loop>/controller_hello`, history 1.
    pub controller_hello: Sender<ControllerHello>,
    pub names: ServiceNames,
    pub link: Link,
}

impl ControllerPorts {
    /// Create the node (cleaning up dead nodes first) and every controller port. Send the
    /// [`ControllerHello`] only after this returned: the measurement subscriber then exists.
    pub fn open(loop_name: &LoopName, wait: WaitStrategy) -> Result<ControllerPorts, TransportError> {
        Self::open_named(loop_name, &controller_node_name(loop_name), wait)
    }

    /// As [`ControllerPorts::open`] with an explicit node name.
    pub fn open_named(loop_name: &LoopName, node_name: &str, wait: WaitStrategy) -> Result<ControllerPorts, TransportError> {
        Self::open_with(loop_name, node_name, wait, &TransportKind::Iceoryx2)
    }

    /// As [`ControllerPorts::open_named`], over `transport`.
    pub fn open_with(
        loop_name: &LoopName,
        node_name: &str,
        wait: WaitStrategy,
        transport: &TransportKind,
    ) -> Result<ControllerPorts, TransportError> {
        let link = Link::open(transport, node_name)?;
        // one arm without the `zenoh` feature
        #[cfg_attr(not(feature = "zenoh"), allow(clippy::infallible_destructuring_match))]
        let node = match link {
            Link::Iceoryx2(node) => node,
            #[cfg(feature = "zenoh")]
            Link::Zenoh(z) => return z.controller_ports(loop_name, wait),
        };
        let names = loop_name.services();
        let n = &node.node;
        let measurement = Receiver::open(n, &names.measurement, &DATA_QOS, &names.measurement_event, wait)?;
        let plant_hello = Receiver::open(n, &names.plant_hello, &HELLO_QOS, &names.measurement_event, WaitStrategy::Spin)?;
        let actuation = Sender::open(n, &names.actuation, &ACTUATION_QOS, &names.actuation_event)?;
        let controller_hello = Sender::open(n, &names.controller_hello, &CONTROLLER_HELLO_QOS, &names.actuation_event)?;
        Ok(ControllerPorts { plant_hello, measurement, actuation, controller_hello, names, link: Link::Iceoryx2(node) })
    }
}

// ---------------------------------------------------------------------------------------------
// Live commands: the request-response service `madrpc/<loop>/command` (docs/protocol.md §11)
// ---------------------------------------------------------------------------------------------

use crate::wire::{CommandReply, CommandRequest};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::client::Client;
use iceoryx2::port::server::Server;
use iceoryx2::service::port_factory::request_response as rr_factory;

/// Quality of service of the command service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommandQos {
    /// One controller answers a loop's commands.
    pub max_servers: usize,
    pub max_clients: usize,
    pub max_nodes: usize,
    /// Requests one client may have in flight (a client sends one and waits).
    pub max_active_requests_per_client: usize,
    pub max_response_buffer_size: usize,
    pub max_loaned_requests: usize,
}

/// The controller creates the command service with these values; clients open it as it is.
pub const COMMAND_QOS: CommandQos = CommandQos {
    max_servers: 1,
    max_clients: 8,
    max_nodes: 16,
    max_active_requests_per_client: 2,
    max_response_buffer_size: 2,
    max_loaned_requests: 2,
};

/// A received command, to be answered with [`reply`] (at once, or later: a tune is answered when
/// the new controller is in place).
pub struct ActiveCommand {
    request: CommandRequest,
    responder: Responder,
}

enum Responder {
    Iceoryx2(ActiveRequest<Ipc, CommandRequest, (), CommandReply, ()>),
    #[cfg(feature = "zenoh")]
    Zenoh(::zenoh::query::Query),
}

impl ActiveCommand {
    /// The request as received (over Zenoh, a payload of the wrong size reads as all zeros, which
    /// [`CommandRequest::check`] refuses).
    pub fn payload(&self) -> &CommandRequest {
        &self.request
    }
}

/// Answer `request` (one reply per request; the client stops waiting after it).
pub fn reply(request: &ActiveCommand, reply: &CommandReply) -> Result<(), TransportError> {
    match &request.responder {
        Responder::Iceoryx2(r) => r.send_copy(*reply).map_err(|e| terr("reply on", "command", e, "")),
        #[cfg(feature = "zenoh")]
        Responder::Zenoh(q) => zenoh::reply(q, reply),
    }
}

/// The controller's end of `madrpc/<loop>/command`.
pub struct CommandServer {
    port: CommandPort,
    name: String,
}

enum CommandPort {
    Iceoryx2 {
        server: Server<Ipc, CommandRequest, (), CommandReply, ()>,
        _service: rr_factory::PortFactory<Ipc, CommandRequest, (), CommandReply, ()>,
    },
    #[cfg(feature = "zenoh")]
    Zenoh(zenoh::CommandQueryable),
}

impl CommandServer {
    /// Create (or open) the command service of the loop on `link`: over iceoryx2 with
    /// [`COMMAND_QOS`] and its one server (a second controller on the loop is refused here,
    /// `max_servers = 1`); over Zenoh a queryable (docs/protocol.md §12).
    pub fn open_on(link: &Link, name: &str) -> Result<CommandServer, TransportError> {
        match link {
            Link::Iceoryx2(n) => Self::open(&n.node, name),
            #[cfg(feature = "zenoh")]
            Link::Zenoh(z) => Ok(CommandServer { port: CommandPort::Zenoh(z.command_queryable(name)?), name: name.to_owned() }),
        }
    }

    /// Create (or open) the iceoryx2 service with [`COMMAND_QOS`] and its one server. A second
    /// controller on the loop is refused here (`max_servers = 1`).
    pub fn open(node: &Node<Ipc>, name: &str) -> Result<CommandServer, TransportError> {
        let sname = service_name(name)?;
        let q = COMMAND_QOS;
        let mut attempt = 0;
        let service = loop {
            let r = node
                .service_builder(&sname)
                .request_response::<CommandRequest, CommandReply>()
                .max_servers(q.max_servers)
                .max_clients(q.max_clients)
                .max_nodes(q.max_nodes)
                .max_active_requests_per_client(q.max_active_requests_per_client)
                .max_response_buffer_size(q.max_response_buffer_size)
                .max_loaned_requests(q.max_loaned_requests)
                .open_or_create();
            match r {
                Ok(f) => break f,
                Err(_) if attempt < OPEN_RETRIES => {
                    attempt += 1;
                    std::thread::sleep(OPEN_RETRY_PAUSE);
                }
                Err(e) => return Err(terr("open or create request-response service", name, e, "")),
            }
        };
        let server = service
            .server_builder()
            .create()
            .map_err(|e| terr("create the command server of", name, e, "another controller serves this loop's commands"))?;
        Ok(CommandServer { port: CommandPort::Iceoryx2 { server, _service: service }, name: name.to_owned() })
    }

    /// Take the oldest pending request, if any (non-blocking).
    #[inline]
    pub fn try_receive(&self) -> Result<Option<ActiveCommand>, TransportError> {
        match &self.port {
            CommandPort::Iceoryx2 { server, .. } => match server.receive() {
                Ok(r) => Ok(r.map(|r| ActiveCommand { request: *r.payload(), responder: Responder::Iceoryx2(r) })),
                Err(e) => Err(terr("receive on", &self.name, e, "")),
            },
            #[cfg(feature = "zenoh")]
            CommandPort::Zenoh(q) => {
                Ok(q.try_receive(&self.name)?.map(|(request, query)| ActiveCommand { request, responder: Responder::Zenoh(query) }))
            }
        }
    }
}

/// A client of `madrpc/<loop>/command` (`madrpc ctl`).
pub struct CommandClient {
    port: ClientPort,
}

enum ClientPort {
    Iceoryx2 {
        client: Client<Ipc, CommandRequest, (), CommandReply, ()>,
        _service: rr_factory::PortFactory<Ipc, CommandRequest, (), CommandReply, ()>,
    },
    #[cfg(feature = "zenoh")]
    Zenoh(zenoh::CommandGetter),
}

impl CommandClient {
    /// A client on `link` (over Zenoh, a `get` on the loop's command key per request).
    pub fn open_on(link: &Link, name: &str) -> Result<CommandClient, TransportError> {
        match link {
            Link::Iceoryx2(n) => Self::open(&n.node, name),
            #[cfg(feature = "zenoh")]
            Link::Zenoh(z) => Ok(CommandClient { port: ClientPort::Zenoh(z.command_getter(name)?) }),
        }
    }

    /// Open the existing service (the controller creates it; nothing is created here).
    pub fn open(node: &Node<Ipc>, name: &str) -> Result<CommandClient, TransportError> {
        let sname = service_name(name)?;
        let service =
            node.service_builder(&sname).request_response::<CommandRequest, CommandReply>().open().map_err(|e| {
                terr("open request-response service", name, e, "no controller runs this loop (start `madrpc run --loop …`)")
            })?;
        let client = service.client_builder().create().map_err(|e| terr("create a command client of", name, e, ""))?;
        Ok(CommandClient { port: ClientPort::Iceoryx2 { client, _service: service } })
    }

    /// Send `request` and wait for its reply until `deadline_ns` (polled every 1 ms, ends early on
    /// SIGINT/SIGTERM): `None` when no reply came.
    pub fn request(&self, request: &CommandRequest, deadline_ns: u64) -> Result<Option<CommandReply>, TransportError> {
        let client = match &self.port {
            ClientPort::Iceoryx2 { client, .. } => client,
            #[cfg(feature = "zenoh")]
            ClientPort::Zenoh(g) => return g.request(request, deadline_ns),
        };
        let pending = client.send_copy(*request).map_err(|e| terr("send a request on", "command", e, ""))?;
        loop {
            match pending.receive() {
                Ok(Some(r)) => return Ok(Some(*r.payload())),
                Ok(None) => {}
                Err(e) => return Err(terr("receive a reply on", "command", e, "")),
            }
            if mono_ns() >= deadline_ns || crate::signal::termination_requested().is_some() {
                return Ok(None);
            }
            std::thread::sleep(HANDSHAKE_POLL);
        }
    }
}
