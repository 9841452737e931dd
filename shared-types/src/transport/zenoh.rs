//! The Zenoh transport of a MADRPC loop (docs/protocol.md §12): the same wire structs as their
//! bytes, one Zenoh key per iceoryx2 service, the sender's identity in each sample's attachment.
//!
//! - Keys: `madrpc/<loop>/{measurement, actuation, plant_hello, controller_hello}` (publish-
//!   subscribe) and `madrpc/<loop>/command` (queryable; `madrpc ctl` sends a `get`).
//! - Payload: exactly `size_of::<T>()` bytes of the `#[repr(C)]` struct (little-endian); any other
//!   size is dropped and counted ([`Receiver::malformed`]), never read. The bytes are copied
//!   into an aligned value ([`super::value_of`]); the header is checked by the caller with the
//!   same code as over iceoryx2.
//! - Identity: a 20-byte attachment, the sender's 16-byte Zenoh session id then its pid
//!   (little-endian `i32`), read back as [`Origin`] `{ node: session id, pid }`. Over the network
//!   it is only as trustworthy as the transport's authentication: without TLS any peer can
//!   claim any identity.
//! - History: Zenoh keeps none; a hello sender publishes its last hello again when asked
//!   ([`ZenohTx::repeat`], at most every [`REPEAT_EVERY`]) while it waits for its peer.
//! - Waits: subscribers buffer in a bounded ring ([`RingChannel`], the oldest dropped when full, as
//!   iceoryx2's safe overflow), polled with `try_recv` (spin, hybrid) or waited on with a deadline
//!   cut into [`WAIT_SLICE`]s (event), so SIGINT/SIGTERM is seen within one slice.
//! - Allocation: zenoh allocates per sample (the `put` copies the bytes into a new buffer, the
//!   receiving side builds a `Sample`); our code around it does not.

use core::cell::Cell;
use core::time::Duration;
use std::time::Instant;

use zenoh::bytes::ZBytes;
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::query::{Querier, Query, Queryable, Reply};
use zenoh::sample::Sample;
use zenoh::{Config, Session, Wait};

use super::{
    value_of, ControllerPorts, Origin, PlainBytes, PlantPorts, Receiver, RxPort, Sender, TransportError, TxPort, WaitStrategy, Wire,
    CONTROLLER_HELLO_QOS, DATA_QOS, HELLO_QOS, MAX_SAMPLES_PER_WAKEUP,
};
use crate::clock::mono_ns;
use crate::names::LoopName;
use crate::wire::{CommandReply, CommandRequest};

/// The runtimes zenoh starts when `ZENOH_RUNTIME` is not set: the receive and accept runtimes
/// handed over to one one-thread application runtime (zenoh's default is 6–9 threads a process,
/// which on a small machine compete with the loop; measured in issue 14: restricted, the 1 kHz
/// round trip p50 was ~35 µs lower with fewer misses).
pub const DEFAULT_RUNTIME: &str = "(rx: (handover: app), acc: (handover: app), app: (worker_threads: 1))";

/// A hello is published again at most this often while its sender waits for a peer.
pub const REPEAT_EVERY: Duration = Duration::from_millis(50);

/// The longest one blocking wait on a subscriber lasts before the termination flag is looked at
/// again.
pub const WAIT_SLICE: Duration = Duration::from_millis(10);

/// Size of the identity attachment: 16-byte session id, then the pid.
pub const IDENTITY_LEN: usize = 20;

fn zerr(op: &'static str, on: &str, detail: impl core::fmt::Display, hint: &'static str) -> TransportError {
    TransportError { via: "zenoh", op, on: on.to_owned(), detail: detail.to_string(), hint }
}

/// The Zenoh key of a loop's `what` (`measurement`, `actuation`, `plant_hello`,
/// `controller_hello`, `command`).
pub fn key(loop_name: &LoopName, what: &str) -> String {
    format!("madrpc/{}/{what}", loop_name.as_str())
}

/// Set `ZENOH_RUNTIME` to [`DEFAULT_RUNTIME`] unless the user set it: before the first session
/// opens (zenoh reads it once per process). Returns the value in effect.
pub fn restrict_runtimes() -> String {
    match std::env::var("ZENOH_RUNTIME") {
        Ok(v) => v,
        Err(_) => {
            // Set before zenoh starts its threads (the first `zenoh::open` of the process).
            std::env::set_var("ZENOH_RUNTIME", DEFAULT_RUNTIME);
            DEFAULT_RUNTIME.to_owned()
        }
    }
}

fn check_endpoint(flag: &'static str, e: &str) -> Result<(), TransportError> {
    let ok_scheme = e.starts_with("tcp/") || e.starts_with("udp/");
    if !e.is_ascii() || e.contains(['"', '\\']) || !ok_scheme {
        return Err(zerr(
            "use endpoint",
            e,
            format!("{flag} takes `tcp/ADDR:PORT` or `udp/ADDR:PORT` (ASCII)"),
            "e.g. --listen tcp/0.0.0.0:7447 or --connect tcp/192.0.2.1:7447",
        ));
    }
    e.parse::<zenoh::config::EndPoint>().map_err(|err| zerr("parse endpoint", e, format!("{flag}: {err}"), ""))?;
    Ok(())
}

fn json_list(items: &[String]) -> String {
    // Endpoints are checked ASCII without quotes or backslashes: `{:?}` is valid JSON for them.
    let quoted: Vec<String> = items.iter().map(|i| format!("{i:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// The Zenoh configuration of a MADRPC process: `config_file` if given (JSON5, else the
/// default configuration in peer mode), multicast scouting and gossip always off (explicit
/// endpoints only), the `listen` and `connect` endpoints when given.
pub fn zenoh_config(endpoints: &ZenohEndpoints) -> Result<Config, TransportError> {
    let mut config = match &endpoints.config_file {
        Some(path) => Config::from_file(path)
            .map_err(|e| zerr("load the configuration file", &path.display().to_string(), e, "a Zenoh JSON5 configuration"))?,
        None => {
            let mut c = Config::default();
            c.insert_json5("mode", "\"peer\"").map_err(|e| zerr("set", "mode", e, ""))?;
            c
        }
    };
    let set = |c: &mut Config, k: &'static str, v: &str| c.insert_json5(k, v).map_err(|e| zerr("set", k, e, ""));
    set(&mut config, "scouting/multicast/enabled", "false")?;
    set(&mut config, "scouting/gossip/enabled", "false")?;
    for e in &endpoints.listen {
        check_endpoint("--listen", e)?;
    }
    for e in &endpoints.connect {
        check_endpoint("--connect", e)?;
    }
    if !endpoints.listen.is_empty() {
        set(&mut config, "listen/endpoints", &json_list(&endpoints.listen))?;
    }
    if !endpoints.connect.is_empty() {
        set(&mut config, "connect/endpoints", &json_list(&endpoints.connect))?;
        // A peer that starts after us (or restarts) is reached within ~1 s, not zenoh's 4 s.
        set(&mut config, "connect/retry", "{ period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2 }")?;
    }
    Ok(config)
}

use super::ZenohEndpoints;

/// An open Zenoh session, and the identity its senders attach.
pub struct ZenohLink {
    session: Session,
    identity: [u8; IDENTITY_LEN],
    /// `ZENOH_RUNTIME` in effect.
    pub runtime: String,
}

impl ZenohLink {
    /// Restrict zenoh's runtimes ([`restrict_runtimes`]) and open a session with
    /// [`zenoh_config`].
    pub fn open(endpoints: &ZenohEndpoints) -> Result<ZenohLink, TransportError> {
        let config = zenoh_config(endpoints)?;
        let runtime = restrict_runtimes();
        let session = zenoh::open(config).wait().map_err(|e| {
            zerr(
                "open a session with",
                &format!("listen {:?}, connect {:?}", endpoints.listen, endpoints.connect),
                e,
                "is the --listen address free and local?",
            )
        })?;
        let mut identity = [0u8; IDENTITY_LEN];
        identity[..16].copy_from_slice(&session.zid().to_le_bytes());
        identity[16..].copy_from_slice(&(std::process::id() as i32).to_le_bytes());
        Ok(ZenohLink { session, identity, runtime })
    }

    /// This session's identity as its peers see it.
    pub fn origin(&self) -> Origin {
        origin_of(&self.identity).unwrap_or_default()
    }

    /// A publisher of `T` on `key` with this session's identity (the ports use it; so can a
    /// test or a tool that publishes on a loop's key).
    pub fn sender<T: Wire>(&self, key: &str) -> Result<Sender<T>, TransportError> {
        let publisher = self
            .session
            .declare_publisher(key.to_owned())
            // never block the loop on a slow link: a sample that cannot go is dropped (and
            // counted as missing by the peer)
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::RealTime)
            .express(true)
            .wait()
            .map_err(|e| zerr("declare a publisher on", key, e, ""))?;
        let tx = ZenohTx { publisher, identity: ZBytes::from(self.identity.to_vec()), last: Cell::new(None), last_sent_ns: Cell::new(0) };
        Ok(Sender { port: TxPort::Zenoh(tx), name: key.to_owned() })
    }

    /// A subscriber of `T` on `key` with a ring buffer of `buffer` samples (the ports use it; so
    /// does `madrpc bridge`).
    pub fn receiver<T: Wire>(&self, key: &str, buffer: usize, strategy: WaitStrategy) -> Result<Receiver<T>, TransportError> {
        let subscriber = self
            .session
            .declare_subscriber(key.to_owned())
            .with(RingChannel::new(buffer.max(1)))
            .wait()
            .map_err(|e| zerr("declare a subscriber on", key, e, ""))?;
        let rx = ZenohRx { subscriber, pending: Cell::new(None), malformed: Cell::new(0) };
        Ok(Receiver::with_port(RxPort::Zenoh(rx), strategy, key))
    }

    /// Every plant port over this session (subscribers first, as over iceoryx2).
    pub fn plant_ports(self, loop_name: &LoopName, wait: WaitStrategy) -> Result<PlantPorts, TransportError> {
        let actuation = self.receiver(&key(loop_name, "actuation"), DATA_QOS.subscriber_max_buffer_size, wait)?;
        let controller_hello =
            self.receiver(&key(loop_name, "controller_hello"), CONTROLLER_HELLO_QOS.subscriber_max_buffer_size, WaitStrategy::Spin)?;
        let measurement = self.sender(&key(loop_name, "measurement"))?;
        let hello = self.sender(&key(loop_name, "plant_hello"))?;
        Ok(PlantPorts { hello, measurement, actuation, controller_hello, names: zenoh_names(loop_name), link: super::Link::Zenoh(self) })
    }

    /// Every controller port over this session.
    pub fn controller_ports(self, loop_name: &LoopName, wait: WaitStrategy) -> Result<ControllerPorts, TransportError> {
        let measurement = self.receiver(&key(loop_name, "measurement"), DATA_QOS.subscriber_max_buffer_size, wait)?;
        let plant_hello = self.receiver(&key(loop_name, "plant_hello"), HELLO_QOS.subscriber_max_buffer_size, WaitStrategy::Spin)?;
        let actuation = self.sender(&key(loop_name, "actuation"))?;
        let controller_hello = self.sender(&key(loop_name, "controller_hello"))?;
        Ok(ControllerPorts {
            plant_hello,
            measurement,
            actuation,
            controller_hello,
            names: zenoh_names(loop_name),
            link: super::Link::Zenoh(self),
        })
    }

    /// The controller's queryable on `key` (the loop's command key).
    pub fn command_queryable(&self, key: &str) -> Result<CommandQueryable, TransportError> {
        let queryable = self
            .session
            .declare_queryable(key.to_owned())
            .with(RingChannel::new(super::COMMAND_QOS.max_clients))
            .wait()
            .map_err(|e| zerr("declare a queryable on", key, e, ""))?;
        Ok(CommandQueryable { queryable })
    }

    /// A client of the command queryable on `key`.
    pub fn command_getter(&self, key: &str) -> Result<CommandGetter, TransportError> {
        let querier = self.session.declare_querier(key.to_owned()).wait().map_err(|e| zerr("declare a querier on", key, e, ""))?;
        Ok(CommandGetter { querier, key: key.to_owned() })
    }
}

/// The loop's names with the Zenoh keys in place of the iceoryx2 services (no event services).
fn zenoh_names(loop_name: &LoopName) -> crate::names::ServiceNames {
    crate::names::ServiceNames {
        plant_hello: key(loop_name, "plant_hello"),
        controller_hello: key(loop_name, "controller_hello"),
        measurement: key(loop_name, "measurement"),
        actuation: key(loop_name, "actuation"),
        measurement_event: String::new(),
        actuation_event: String::new(),
        command: key(loop_name, "command"),
    }
}

/// The sender identity of an attachment (see the module documentation).
pub fn origin_of(attachment: &[u8]) -> Option<Origin> {
    if attachment.len() != IDENTITY_LEN {
        return None;
    }
    let mut zid = [0u8; 16];
    zid.copy_from_slice(&attachment[..16]);
    let mut pid = [0u8; 4];
    pid.copy_from_slice(&attachment[16..]);
    Some(Origin { node: u128::from_le_bytes(zid), pid: i32::from_le_bytes(pid) })
}

/// A received sample as a `T` with its origin: `None` (malformed) when the payload is not
/// exactly a `T` or the identity attachment is missing or of the wrong size.
pub fn decode<T: PlainBytes>(sample: &Sample) -> Option<(T, Origin)> {
    let value = value_of::<T>(&sample.payload().to_bytes())?;
    let origin = origin_of(&sample.attachment()?.to_bytes())?;
    Some((value, origin))
}

/// A Zenoh publisher of `T`.
pub struct ZenohTx<T: Wire> {
    publisher: Publisher<'static>,
    /// The identity attachment (reference-counted: cloned per sample without copying).
    identity: ZBytes,
    /// The last value sent (for [`ZenohTx::repeat`]).
    last: Cell<Option<T>>,
    last_sent_ns: Cell<u64>,
}

impl<T: Wire> ZenohTx<T> {
    #[inline]
    pub(super) fn send(&self, value: &T, name: &str) -> Result<usize, TransportError> {
        self.publisher.put(super::bytes_of(value)).attachment(self.identity.clone()).wait().map_err(|e| zerr("put on", name, e, ""))?;
        self.last.set(Some(*value));
        self.last_sent_ns.set(mono_ns());
        Ok(1)
    }

    /// Publish the last value again if [`REPEAT_EVERY`] passed since it was sent (the history
    /// Zenoh does not keep: a peer that connected since receives the hello).
    pub(super) fn repeat(&self, name: &str) -> Result<(), TransportError> {
        let Some(v) = self.last.get() else { return Ok(()) };
        if mono_ns().saturating_sub(self.last_sent_ns.get()) < REPEAT_EVERY.as_nanos() as u64 {
            return Ok(());
        }
        self.send(&v, name).map(|_| ())
    }
}

/// A Zenoh subscriber of `T` with a bounded ring buffer.
pub struct ZenohRx<T: Wire> {
    subscriber: Subscriber<RingChannelHandler<Sample>>,
    /// A sample taken by a blocking wait, handed out by the next [`ZenohRx::try_receive`].
    pending: Cell<Option<(T, Origin)>>,
    malformed: Cell<u64>,
}

impl<T: Wire> ZenohRx<T> {
    pub(super) fn malformed(&self) -> u64 {
        self.malformed.get()
    }

    fn take(&self, got: zenoh::Result<Option<Sample>>, name: &str) -> Result<Option<Option<(T, Origin)>>, TransportError> {
        match got {
            Ok(Some(sample)) => match decode::<T>(&sample) {
                Some(v) => Ok(Some(Some(v))),
                None => {
                    self.malformed.set(self.malformed.get() + 1);
                    Ok(Some(None))
                }
            },
            Ok(None) => Ok(None),
            Err(e) => Err(zerr("receive on", name, e, "")),
        }
    }

    /// The oldest well-formed buffered sample. Malformed ones are counted and skipped, at most
    /// [`MAX_SAMPLES_PER_WAKEUP`] per call (then `None`: the caller checks its deadline).
    #[inline]
    pub(super) fn try_receive(&self, name: &str) -> Result<Option<(T, Origin)>, TransportError> {
        if let Some(p) = self.pending.take() {
            return Ok(Some(p));
        }
        for _ in 0..MAX_SAMPLES_PER_WAKEUP {
            match self.take(self.subscriber.try_recv(), name)? {
                Some(Some(v)) => return Ok(Some(v)),
                Some(None) => continue,
                None => return Ok(None),
            }
        }
        Ok(None)
    }

    /// Spin once (spin), or block until a sample arrives, `deadline_ns` or one [`WAIT_SLICE`]
    /// (event, hybrid's fallback); a sample received is kept for the next `try_receive`.
    pub(super) fn wait_once(&self, deadline_ns: u64, strategy: WaitStrategy, name: &str) -> Result<(), TransportError> {
        if strategy == WaitStrategy::Spin {
            core::hint::spin_loop();
            return Ok(());
        }
        let now = mono_ns();
        if now >= deadline_ns {
            return Ok(());
        }
        let rem = Duration::from_nanos(deadline_ns - now).min(WAIT_SLICE);
        if let Some(Some(v)) = self.take(self.subscriber.recv_deadline(Instant::now() + rem), name)? {
            self.pending.set(Some(v));
        }
        Ok(())
    }
}

/// The controller's command queryable.
pub struct CommandQueryable {
    queryable: Queryable<RingChannelHandler<Query>>,
}

impl CommandQueryable {
    /// The oldest pending query with its request (all zeros when the payload is not exactly a
    /// [`CommandRequest`]: the caller's check refuses and counts it).
    pub(super) fn try_receive(&self, name: &str) -> Result<Option<(CommandRequest, Query)>, TransportError> {
        let Some(query) = self.queryable.try_recv().map_err(|e| zerr("receive on", name, e, ""))? else { return Ok(None) };
        let zeroed = value_of::<CommandRequest>(&[0u8; core::mem::size_of::<CommandRequest>()]).expect("size matches");
        let request = query.payload().and_then(|p| value_of::<CommandRequest>(&p.to_bytes())).unwrap_or(zeroed);
        Ok(Some((request, query)))
    }
}

/// Answer a command query with the reply's bytes.
pub(super) fn reply(query: &Query, reply: &CommandReply) -> Result<(), TransportError> {
    query.reply(query.key_expr().clone(), super::bytes_of(reply)).wait().map_err(|e| zerr("reply on", query.key_expr().as_str(), e, ""))
}

/// `madrpc ctl`'s end: one `get` per request.
pub struct CommandGetter {
    querier: Querier<'static>,
    key: String,
}

impl CommandGetter {
    /// Wait until a controller's queryable is reachable (the session may still be connecting),
    /// send `request` once, and wait for the reply until `deadline_ns` (in [`WAIT_SLICE`]s, ends
    /// early on SIGINT/SIGTERM): `None` when no (well-formed) reply came.
    pub(super) fn request(&self, request: &CommandRequest, deadline_ns: u64) -> Result<Option<CommandReply>, TransportError> {
        loop {
            let matching = self.querier.matching_status().wait().map_err(|e| zerr("look for a queryable on", &self.key, e, ""))?;
            if matching.matching() {
                break;
            }
            if mono_ns() >= deadline_ns || crate::signal::termination_requested().is_some() {
                return Ok(None);
            }
            std::thread::sleep(WAIT_SLICE);
        }
        let replies = self
            .querier
            .get()
            .payload(super::bytes_of(request))
            .with(RingChannel::new(2))
            .wait()
            .map_err(|e| zerr("send a query on", &self.key, e, ""))?;

        loop {
            let now = mono_ns();
            if now >= deadline_ns || crate::signal::termination_requested().is_some() {
                return Ok(None);
            }
            let slice = Duration::from_nanos(deadline_ns - now).min(WAIT_SLICE);
            match replies.recv_deadline(Instant::now() + slice) {
                Ok(Some(r)) => {
                    if let Some(v) = reply_value(&r) {
                        return Ok(Some(v));
                    }
                }
                Ok(None) => {}
                // the query's end (timeout or all replies in): no reply
                Err(_) => return Ok(None),
            }
        }
    }
}

fn reply_value(r: &Reply) -> Option<CommandReply> {
    value_of::<CommandReply>(&r.result().ok()?.payload().to_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{Header, Measurement, MessageKind};

    fn measurement() -> Measurement {
        Measurement {
            header: Header::new(MessageKind::Measurement, 7, 42, 123),
            y: -1.25,
            u_applied: 3.5,
            deadline_ns: 99,
            u_applied_source: 1,
            flags: 2,
        }
    }

    #[test]
    fn a_value_survives_its_bytes_even_unaligned_and_a_wrong_size_is_refused() {
        let m = measurement();
        let bytes = super::super::bytes_of(&m);
        assert_eq!(bytes.len(), 72);
        // little-endian layout of docs/protocol.md §3: the magic first, `y` at offset 40
        assert_eq!(&bytes[0..4], b"MDRP");
        assert_eq!(&bytes[40..48], &(-1.25f64).to_le_bytes());
        let mut shifted = vec![0u8; 73];
        shifted[1..].copy_from_slice(bytes);
        assert_eq!(value_of::<Measurement>(&shifted[1..]), Some(m), "read from an odd address");
        assert_eq!(value_of::<Measurement>(&shifted), None, "73 bytes");
        assert_eq!(value_of::<Measurement>(&bytes[..71]), None, "71 bytes");
        assert_eq!(value_of::<Measurement>(&[]), None);
    }

    #[test]
    fn the_identity_attachment_maps_to_the_origin() {
        let mut a = [0u8; IDENTITY_LEN];
        a[..16].copy_from_slice(&0x0102_0304_0506_0708_090a_0b0c_0d0e_0f10u128.to_le_bytes());
        a[16..].copy_from_slice(&4242i32.to_le_bytes());
        assert_eq!(origin_of(&a), Some(Origin { node: 0x0102_0304_0506_0708_090a_0b0c_0d0e_0f10, pid: 4242 }));
        assert_eq!(origin_of(&a[..19]), None);
        assert_eq!(origin_of(&[0u8; 21]), None);
    }

    #[test]
    fn the_config_has_explicit_endpoints_and_no_multicast() {
        let ep =
            ZenohEndpoints { listen: vec!["tcp/127.0.0.1:7447".into()], connect: vec!["tcp/127.0.0.1:7448".into()], config_file: None };
        let c = zenoh_config(&ep).unwrap();
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("scouting/gossip/enabled").unwrap(), "false");
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert!(c.get_json("listen/endpoints").unwrap().contains("tcp/127.0.0.1:7447"));
        assert!(c.get_json("connect/endpoints").unwrap().contains("tcp/127.0.0.1:7448"));
        for bad in ["127.0.0.1:7447", "quic/127.0.0.1:7447", "tcp/\"x\":1", "tcp/hôte:1"] {
            let ep = ZenohEndpoints { connect: vec![bad.into()], ..Default::default() };
            let e = zenoh_config(&ep).unwrap_err();
            assert!(e.to_string().contains("--connect"), "{bad}: {e}");
        }
    }

    #[test]
    fn a_config_file_keeps_multicast_off() {
        let dir = std::env::temp_dir().join(format!("madrpc-zenoh-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("z.json5");
        std::fs::write(&path, "{ mode: \"peer\", scouting: { multicast: { enabled: true } } }").unwrap();
        let c = zenoh_config(&ZenohEndpoints { config_file: Some(path.clone()), ..Default::default() }).unwrap();
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        let missing = zenoh_config(&ZenohEndpoints { config_file: Some(dir.join("none.json5")), ..Default::default() });
        assert!(missing.unwrap_err().to_string().contains("none.json5"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
