//! `madrpc bridge` (docs/protocol.md §12, "Bridge"): a plant that speaks the local protocol
//! (iceoryx2, any language) made reachable by a controller on another machine over Zenoh,
//! without a change to the plant.
//!
//! On the plant's machine the bridge is the plant's controller; on the network it is the plant.
//! Two threads, one per direction, each with its own ports (iceoryx2 ports stay in the thread
//! that made them):
//!
//! - **up** (plant → controller): the plant's hellos and measurements, taken from iceoryx2 and put
//!   on the loop's Zenoh keys unchanged (the bytes of docs/protocol.md, header and session
//!   included). Zenoh keeps no history, so the last plant hello is put again (at most every
//!   50 ms) until a controller answers it.
//! - **down** (controller → plant): the controllers' hellos and actuations, taken from Zenoh and
//!   published on iceoryx2. The plant tells controllers apart by the iceoryx2 node that publishes
//!   (docs/protocol.md §10), so every remote controller (Zenoh identity) gets a local node of its
//!   own: a take-over across the network is then a take-over at the plant, refused or accepted by
//!   the plant's own rules. An actuation from a remote that never said hello is dropped and
//!   counted (`unknown_origin`). At most [`MAX_REMOTES`] remotes are kept (the plant's services
//!   take two controller publishers: the one in charge and one taking over; the least recently
//!   heard is closed first), and a new one is opened at most every [`OPEN_EVERY`] (a hello of
//!   another new identity in between is dropped and counted), so a flood of identities costs
//!   bounded memory and work.
//!
//! What the bridge adds to the round trip is measured in each direction, from the moment it took
//! a sample to the moment the sample was handed to the other transport (`forward_ns`), and for
//! measurements also from the plant's own stamp (same host clock: `from_plant_ns`, the local
//! leg plus the bridge's wake-up). No timing is asserted anywhere.

use hdrhistogram::Histogram;
use shared_types::clock::mono_ns;
use shared_types::transport::zenoh::{key, ZenohLink};
use shared_types::transport::{
    open_node, Origin, Receiver, Sender, TransportError, ACTUATION_QOS, CONTROLLER_HELLO_QOS, DATA_QOS, HELLO_QOS,
};
use shared_types::{measurement_flags, Actuation, ControllerHello, LoopName, Measurement, PlantHello, WaitStrategy};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::time::Duration;

/// Remote controllers with a local node at a time: as many as the plant's actuation service
/// takes publishers (the controller in charge and one taking over).
pub const MAX_REMOTES: usize = ACTUATION_QOS.max_publishers;

/// A local node for a new remote controller is opened at most this often.
pub const OPEN_EVERY: Duration = Duration::from_millis(100);

/// The longest one wait lasts before the other conditions (signals, the end of the run, a hello
/// to repeat) are looked at again.
const SLICE: Duration = Duration::from_millis(10);

/// After the plant's end-of-run measurement, how long the down direction still forwards (the
/// controller's answer to it) before `--exit-after-run` ends the bridge.
const END_GRACE: Duration = Duration::from_millis(500);

/// What `madrpc bridge` is told.
#[derive(Debug, Clone)]
pub struct BridgeOptions {
    pub loop_name: LoopName,
    pub zenoh: shared_types::transport::ZenohEndpoints,
    /// `event` (block on the plant's notifications and Zenoh's channel) or `spin`.
    pub wait: WaitStrategy,
    /// End after the plant's end-of-run measurement was forwarded (else: until SIGINT/SIGTERM).
    pub exit_after_run: bool,
}

/// Counts and latencies of one direction.
#[derive(Debug, Clone)]
pub struct DirectionReport {
    /// Data samples forwarded (measurements up, actuations down).
    pub forwarded: u64,
    /// Hellos forwarded (repeats of the same hello not counted).
    pub hellos: u64,
    /// Samples that were not the message they claimed to be (Zenoh: wrong size or no identity).
    pub malformed: u64,
    /// Taken → handed to the other transport (ns).
    pub forward_ns: Histogram<u64>,
    /// Up only: the plant's stamp → handed to Zenoh (ns).
    pub from_plant_ns: Histogram<u64>,
    /// Down only: actuations from a remote that never said hello.
    pub unknown_origin: u64,
    /// Down only: remote controllers given a local node.
    pub remotes: u64,
    /// Down only: hellos of a new remote dropped (within [`OPEN_EVERY`] of the last one opened,
    /// or its local node could not be opened).
    pub remotes_refused: u64,
    /// A send that failed (the sample was lost; counted, not retried).
    pub send_errors: u64,
}

impl DirectionReport {
    fn new() -> DirectionReport {
        DirectionReport {
            forwarded: 0,
            hellos: 0,
            malformed: 0,
            forward_ns: shared_types::hgrm::latency_histogram(),
            from_plant_ns: shared_types::hgrm::latency_histogram(),
            unknown_origin: 0,
            remotes: 0,
            remotes_refused: 0,
            send_errors: 0,
        }
    }

    fn to_json(&self) -> serde_json::Value {
        let h = |h: &Histogram<u64>| {
            serde_json::json!({
                "count": h.len(),
                "p50": h.value_at_quantile(0.5),
                "p99": h.value_at_quantile(0.99),
                "p999": h.value_at_quantile(0.999),
                "max": h.max(),
            })
        };
        serde_json::json!({
            "forwarded": self.forwarded,
            "hellos": self.hellos,
            "malformed": self.malformed,
            "unknown_origin": self.unknown_origin,
            "remotes": self.remotes,
            "remotes_refused": self.remotes_refused,
            "send_errors": self.send_errors,
            "forward_ns": h(&self.forward_ns),
            "from_plant_ns": h(&self.from_plant_ns),
        })
    }
}

/// What the bridge did.
#[derive(Debug, Clone)]
pub struct BridgeReport {
    pub up: DirectionReport,
    pub down: DirectionReport,
    /// `signal N`, `end of run`, or the error that ended it.
    pub end: String,
}

impl BridgeReport {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({ "up": self.up.to_json(), "down": self.down.to_json(), "end": self.end })
    }

    /// The one-paragraph summary printed at the end.
    pub fn summary(&self, loop_name: &LoopName) -> String {
        let us = |v: u64| v as f64 / 1e3;
        format!(
            "madrpc bridge: loop `{}` ended ({}): up {} measurements, {} hellos (added p50 {:.1} us, p99.9 {:.1} us; from the plant's stamp p50 {:.1} us); down {} actuations, {} hellos from {} controller(s) (added p50 {:.1} us, p99.9 {:.1} us); dropped: {} malformed, {} from unknown controllers, {} send errors",
            loop_name.as_str(),
            self.end,
            self.up.forwarded,
            self.up.hellos,
            us(self.up.forward_ns.value_at_quantile(0.5)),
            us(self.up.forward_ns.value_at_quantile(0.999)),
            us(self.up.from_plant_ns.value_at_quantile(0.5)),
            self.down.forwarded,
            self.down.hellos,
            self.down.remotes,
            us(self.down.forward_ns.value_at_quantile(0.5)),
            us(self.down.forward_ns.value_at_quantile(0.999)),
            self.up.malformed + self.down.malformed,
            self.down.unknown_origin,
            self.up.send_errors + self.down.send_errors,
        )
    }
}

/// Why the bridge could not run.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("{0}")]
    Transport(#[from] TransportError),
    #[error("install the SIGINT/SIGTERM handler: {0}")]
    Signal(std::io::Error),
}

/// Run the bridge until SIGINT/SIGTERM (or the end of the plant's run with `exit_after_run`).
pub fn run(opts: &BridgeOptions) -> Result<BridgeReport, BridgeError> {
    shared_types::signal::install_termination_handler().map_err(BridgeError::Signal)?;
    let link = ZenohLink::open(&opts.zenoh)?;
    let stop = AtomicBool::new(false);
    let end_of_run = AtomicBool::new(false);
    let hello_pid = AtomicU32::new(0);
    let (up, down) = std::thread::scope(|s| {
        let up = s.spawn(|| up(&link, opts, &stop, &end_of_run, &hello_pid));
        let down = down(&link, opts, &stop, &hello_pid);
        stop.store(true, Ordering::Relaxed);
        (up.join().expect("the up direction does not panic"), down)
    });
    let end = match (&up, &down) {
        (Err(e), _) | (_, Err(e)) => return Err(BridgeError::Transport(e.clone())),
        _ if end_of_run.load(Ordering::Relaxed) => "end of run".to_owned(),
        _ => match shared_types::signal::termination_requested() {
            Some(sig) => format!("signal {sig}"),
            None => "stopped".to_owned(),
        },
    };
    Ok(BridgeReport { up: up?, down: down?, end })
}

fn done(stop: &AtomicBool) -> bool {
    stop.load(Ordering::Relaxed) || shared_types::signal::termination_requested().is_some()
}

/// Plant → controller: hellos and measurements from iceoryx2 to Zenoh.
///
/// The plant names the controller in charge by the pid of its local publisher, which for every
/// remote is the bridge's: a hello that names the bridge goes on naming the remote controller in
/// charge instead (the one whose hand-shake the plant accepted last: `hello_pid` holds the pid of
/// the last hand-shake forwarded down), so each remote controller recognises itself (§5a).
fn up(
    link: &ZenohLink,
    opts: &BridgeOptions,
    stop: &AtomicBool,
    end_of_run: &AtomicBool,
    hello_pid: &AtomicU32,
) -> Result<DirectionReport, TransportError> {
    let me = std::process::id();
    let mut in_charge = 0u32;
    let names = opts.loop_name.services();
    let node = open_node(&format!("madrpc-bridge-up-{}", opts.loop_name.as_str()))?;
    let measurement = Receiver::<Measurement>::open(&node.node, &names.measurement, &DATA_QOS, &names.measurement_event, opts.wait)?;
    let hello = Receiver::<PlantHello>::open(&node.node, &names.plant_hello, &HELLO_QOS, &names.measurement_event, WaitStrategy::Spin)?;
    let remote_measurement = link.sender::<Measurement>(&key(&opts.loop_name, "measurement"))?;
    let remote_hello = link.sender::<PlantHello>(&key(&opts.loop_name, "plant_hello"))?;
    let mut r = DirectionReport::new();
    let mut last_hello: Option<PlantHello> = None;
    let mut end_seen_ns: Option<u64> = None;
    while !done(stop) {
        if let Some(t) = end_seen_ns {
            if mono_ns().saturating_sub(t) >= END_GRACE.as_nanos() as u64 {
                end_of_run.store(true, Ordering::Relaxed);
                stop.store(true, Ordering::Relaxed);
                break;
            }
        }
        // Hellos: every new one at once (a session, an announce), the last one again while no
        // controller has answered it (Zenoh has no history for a controller that connects later).
        for _ in 0..shared_types::transport::MAX_SAMPLES_PER_WAKEUP {
            let Some(h) = hello.try_receive()? else { break };
            let t = mono_ns();
            if last_hello != Some(h) {
                r.hellos += 1;
                last_hello = Some(h);
                if h.announce() == Some(shared_types::Announce::Accepted) && h.controller_pid == me {
                    in_charge = hello_pid.load(Ordering::Acquire);
                }
            }
            let mut remote = h;
            if remote.controller_pid == me {
                remote.controller_pid = in_charge;
            }
            forward(&remote_hello, &remote, t, &mut r);
        }
        if last_hello.is_some() {
            remote_hello.update_connections()?;
        }
        let got = measurement.receive_until_from(mono_ns() + SLICE.as_nanos() as u64, opts.wait == WaitStrategy::Spin, |_, _, _| true)?;
        if let shared_types::Received::Sample { value, recv_ns } = got {
            forward(&remote_measurement, &value, recv_ns, &mut r);
            r.from_plant_ns.saturating_record(mono_ns().saturating_sub(value.header.stamp_ns).max(1));
            r.forwarded += 1;
            if opts.exit_after_run && value.flags & measurement_flags::END_OF_RUN != 0 {
                end_seen_ns = Some(mono_ns());
            }
        }
    }
    r.malformed = measurement.malformed() + hello.malformed();
    Ok(r)
}

/// Send `value` (taken at `taken_ns`), record the time it took; a failed send is counted (the
/// peer sees a missing sample, as on a lossy link).
fn forward<T: shared_types::transport::Wire>(tx: &Sender<T>, value: &T, taken_ns: u64, r: &mut DirectionReport) {
    if tx.send(value).is_err() {
        r.send_errors += 1;
        return;
    }
    r.forward_ns.saturating_record(mono_ns().saturating_sub(taken_ns).max(1));
}

/// One remote controller's local face: its own node, so the plant tells it from the others.
struct Remote {
    origin: Origin,
    last_heard_ns: u64,
    last_hello: Option<ControllerHello>,
    actuation: Sender<Actuation>,
    hello: Sender<ControllerHello>,
    _node: shared_types::transport::NodeHandle,
}

/// The local node and ports of the `n`-th remote controller.
fn open_remote(loop_name: &LoopName, n: u64, origin: Origin, now_ns: u64) -> Result<Remote, TransportError> {
    let names = loop_name.services();
    let node = open_node(&format!("madrpc-bridge-{}-{n}", loop_name.as_str()))?;
    let actuation = Sender::open(&node.node, &names.actuation, &ACTUATION_QOS, &names.actuation_event)?;
    let hello = Sender::open(&node.node, &names.controller_hello, &CONTROLLER_HELLO_QOS, &names.actuation_event)?;
    Ok(Remote { origin, last_heard_ns: now_ns, last_hello: None, actuation, hello, _node: node })
}

/// Controller → plant: hellos and actuations from Zenoh to iceoryx2.
fn down(link: &ZenohLink, opts: &BridgeOptions, stop: &AtomicBool, hello_pid: &AtomicU32) -> Result<DirectionReport, TransportError> {
    let actuation = link.receiver::<Actuation>(&key(&opts.loop_name, "actuation"), DATA_QOS.subscriber_max_buffer_size, opts.wait)?;
    let hello = link.receiver::<ControllerHello>(
        &key(&opts.loop_name, "controller_hello"),
        CONTROLLER_HELLO_QOS.subscriber_max_buffer_size,
        WaitStrategy::Spin,
    )?;
    let mut r = DirectionReport::new();
    let mut remotes: Vec<Remote> = Vec::with_capacity(MAX_REMOTES);
    let mut opened = 0u64;
    let mut last_open_ns = 0u64;
    while !done(stop) {
        for _ in 0..shared_types::transport::MAX_SAMPLES_PER_WAKEUP {
            let Some((h, origin)) = hello.try_receive_from()? else { break };
            let t = mono_ns();
            let i = match remotes.iter().position(|x| x.origin == origin) {
                Some(i) => i,
                None if opened > 0 && t.saturating_sub(last_open_ns) < OPEN_EVERY.as_nanos() as u64 => {
                    r.remotes_refused += 1;
                    continue;
                }
                None => {
                    if remotes.len() == MAX_REMOTES {
                        let oldest = (0..remotes.len()).min_by_key(|&i| remotes[i].last_heard_ns).unwrap_or(0);
                        remotes.swap_remove(oldest);
                    }
                    opened += 1;
                    last_open_ns = t;
                    match open_remote(&opts.loop_name, opened, origin, t) {
                        Ok(remote) => remotes.push(remote),
                        Err(_) => {
                            r.remotes_refused += 1;
                            continue;
                        }
                    }
                    r.remotes += 1;
                    remotes.len() - 1
                }
            };
            let remote = &mut remotes[i];
            remote.last_heard_ns = t;
            if remote.last_hello != Some(h) {
                r.hellos += 1;
                remote.last_hello = Some(h);
            }
            // The plant checks the liveness of the process that publishes (the bridge), not of a
            // pid on another machine: the hello carries the bridge's pid.
            let mut local = h;
            local.pid = std::process::id();
            if !h.is_state_request() {
                hello_pid.store(h.pid, Ordering::Release);
            }
            forward(&remote.hello, &local, t, &mut r);
        }
        let mut from = None;
        let got = actuation.receive_until_from(mono_ns() + SLICE.as_nanos() as u64, opts.wait == WaitStrategy::Spin, |_, _, o| {
            from = Some(o);
            true
        })?;
        if let shared_types::Received::Sample { value, recv_ns } = got {
            match from.and_then(|o| remotes.iter_mut().find(|x| x.origin == o)) {
                Some(remote) => {
                    remote.last_heard_ns = recv_ns;
                    forward(&remote.actuation, &value, recv_ns, &mut r);
                    r.forwarded += 1;
                }
                None => r.unknown_origin += 1,
            }
        }
    }
    r.malformed = actuation.malformed() + hello.malformed();
    Ok(r)
}
