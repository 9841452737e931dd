//! The plant server loop.

use core::cell::RefCell;
use core::time::Duration;
use std::fmt;

use shared_types::clock::{mono_ns, spin_until_ns, wait_until_ns};
use shared_types::signal::termination_requested;
use shared_types::transport::{Origin, PlantPorts, Received, TransportError, TransportKind, WaitStrategy};
use shared_types::wake::{sleep_then_spin, AdaptiveMargin, LowEstimate};
use shared_types::{
    encode_name, measurement_flags, Actuation, Announce, ControllerHello, Header, InputSource, LoopName, Measurement, MessageKind, Mode,
    PlantHello, ProtocolError,
};

use super::actuator::Actuator;
use super::handover::{PlantState, Seat};
use super::report::{latency_histogram, Rejections, RoundTripSegments, RunReport, StopReason};
use shared_types::{Limits, Scenario};
use shared_types::{Plant, PlantError, PlantEvent};

/// What the plant serves: the parts of a [`Scenario`] the plant side needs.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSpec {
    pub scenario: String,
    pub ts: f64,
    /// Samples `k = 0 .. n_samples-1` (docs/method.md §7: `round(duration/Ts) + 1`);
    /// [`shared_types::UNBOUNDED_SAMPLES`]: an open-ended run.
    pub n_samples: u64,
    pub u_ss: f64,
    pub limits: Limits,
    /// Events by sample, sorted by sample (stable: file order within a sample).
    pub events: Vec<(u64, PlantEvent)>,
    /// Time unit of `ts` (`s`, `min`), for the default `Ts_wall`.
    pub time_unit: String,
}

impl RunSpec {
    /// The run of a (validated) scenario: docs/method.md §7's sample conventions come from
    /// `Scenario::n_samples()` and `Scenario::event_schedule()`.
    pub fn from_scenario(s: &Scenario) -> Result<RunSpec, ServerError> {
        s.validate().map_err(|e| ServerError::Config(e.to_string()))?;
        let n = s.n_samples() as u64;
        // Markers only window the controller's metrics: the plant has nothing to do with them.
        let mut events: Vec<(u64, PlantEvent)> =
            s.event_schedule().into_iter().filter(|(_, e)| e.acts_on_plant()).map(|(k, e)| (k as u64, e)).collect();
        events.sort_by_key(|(k, _)| *k);
        Ok(RunSpec {
            scenario: s.name.clone(),
            ts: s.ts,
            n_samples: n,
            u_ss: s.u_ss,
            limits: s.limits,
            events,
            time_unit: s.time_unit.clone(),
        })
    }

    /// Default wall-clock period: `Ts` in real time (`s` or `min` time units).
    pub fn default_ts_wall(&self) -> Option<Duration> {
        let secs = match self.time_unit.as_str() {
            "s" => self.ts,
            "min" => self.ts * 60.0,
            _ => return None,
        };
        Some(Duration::from_secs_f64(secs))
    }
}

/// Configuration of the plant server (the command line).
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub loop_name: LoopName,
    pub mode: Mode,
    /// Realtime: the wall-clock sample period.
    pub ts_wall: Option<Duration>,
    pub wait: WaitStrategy,
    /// Consecutive missing actuations that engage the watchdog (0 = never).
    pub watchdog_misses: u32,
    /// Watchdog target; `None` = `u_ss`.
    pub safe_input: Option<f64>,
    pub session: u64,
    /// Lockstep: how long to wait for one actuation before giving up.
    pub give_up: Duration,
    /// How long to wait for the controller's hello.
    pub start_timeout: Duration,
    /// Realtime with `WaitStrategy::Event`: sleep until this long before each deadline, then
    /// spin (precision). 0 = pure sleep.
    pub spin_margin: Duration,
    /// iceoryx2 (this machine) or Zenoh (`--transport zenoh`, docs/protocol.md §12).
    pub transport: TransportKind,
}

impl ServerConfig {
    pub fn new(loop_name: LoopName, mode: Mode) -> ServerConfig {
        ServerConfig {
            loop_name,
            mode,
            ts_wall: None,
            wait: WaitStrategy::Event,
            watchdog_misses: 5,
            safe_input: None,
            session: default_session(),
            give_up: Duration::from_secs(10),
            start_timeout: Duration::from_secs(60),
            spin_margin: Duration::from_micros(200),
            transport: TransportKind::Iceoryx2,
        }
    }
}

/// A session id unlikely to repeat: wall-clock ns mixed with the pid, never 0.
pub fn default_session() -> u64 {
    let wall = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0);
    let x = shared_types::fnv1a64(&[wall.to_le_bytes(), (std::process::id() as u64).to_le_bytes(), mono_ns().to_le_bytes()].concat());
    x.max(1)
}

/// Failures that prevent or abort a run.
#[derive(Debug)]
pub enum ServerError {
    Config(String),
    Transport(TransportError),
    Plant {
        k: u64,
        error: PlantError,
    },
    /// The controller's hello speaks another protocol (magic, version, fingerprint).
    IncompatibleController(ProtocolError),
    /// No controller hello for the session within the start time-out.
    NoController {
        waited: Duration,
        ignored_hellos: u64,
    },
}

impl ServerError {
    /// Process exit code: 1 set-up/transport/plant, 3 incompatible controller, 4 no controller.
    pub fn exit_code(&self) -> i32 {
        match self {
            ServerError::Config(_) | ServerError::Transport(_) | ServerError::Plant { .. } => 1,
            ServerError::IncompatibleController(_) => 3,
            ServerError::NoController { .. } => 4,
        }
    }
}

impl fmt::Display for ServerError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ServerError::Config(m) => f.write_str(m),
            ServerError::Transport(e) => write!(f, "{e}"),
            ServerError::Plant { k, error } => write!(f, "at sample {k}: {error}"),
            ServerError::IncompatibleController(e) => {
                write!(f, "refusing the controller: {e}")
            }
            ServerError::NoController { waited, ignored_hellos } => {
                write!(f, "no controller said hello within {:?} ({ignored_hellos} hello(s) of other sessions ignored)", waited)
            }
        }
    }
}

impl std::error::Error for ServerError {}

impl From<TransportError> for ServerError {
    fn from(e: TransportError) -> Self {
        ServerError::Transport(e)
    }
}

/// A finished (or stopped) run.
#[derive(Debug)]
pub struct RunOutcome {
    pub report: RunReport,
}

impl RunOutcome {
    /// 0 when completed or stopped by a signal, 4 when the plant gave up waiting.
    pub fn exit_code(&self) -> i32 {
        match self.report.stop {
            StopReason::Completed | StopReason::Signal(_) => 0,
            StopReason::GaveUp { .. } => 4,
        }
    }
}

/// Longest blocking wait between checks of the termination flag.
const STOP_CHECK: u64 = 100_000_000;
/// Lockstep: how often a plant waiting for an actuation looks for a new controller's hello.
const LOCKSTEP_HELLO_CHECK: u64 = 10_000_000;
/// Consecutive misses after which a silent controller may be replaced, when the watchdog is
/// disabled (otherwise the watchdog's `watchdog_misses`).
const DEFAULT_SILENCE: u32 = 5;

/// Serve `plant` for the run `spec` (see `docs/protocol.md` for the protocol):
///
/// 1. open the ports (after cleaning up dead nodes), publish the [`PlantHello`];
/// 2. wait for a [`ControllerHello`] of this session (refuse an incompatible one);
/// 3. per sample `k`: apply the events of `k`, publish `Measurement { seq: k, y_k, u_applied
///    over [k-1,k) }`, wait for the actuation answering `k` (lockstep: until it comes or
///    `give_up`; realtime: until the deadline `t0 + (k+1) Ts_wall`), clamp / hold / watchdog,
///    `advance`;
/// 4. publish the end-of-run measurement.
pub fn serve(plant: &mut dyn Plant, spec: &RunSpec, cfg: &ServerConfig) -> Result<RunOutcome, ServerError> {
    let limits = spec.limits.bounds();
    let safe = cfg.safe_input.unwrap_or(spec.u_ss);
    let mut actuator = Actuator::new(&spec.limits, spec.u_ss, safe, cfg.watchdog_misses)
        .map_err(|m| ServerError::Config(format!("scenario `{}`: {m}", spec.scenario)))?;
    let ts_wall_ns: u64 = match cfg.mode {
        Mode::Lockstep => 0,
        Mode::Realtime => {
            let d = cfg
                .ts_wall
                .or_else(|| spec.default_ts_wall())
                .ok_or_else(|| ServerError::Config("realtime mode needs --ts-wall (unknown time unit)".into()))?;
            if d.as_nanos() < 1_000 {
                return Err(ServerError::Config(format!("--ts-wall {d:?} is below 1 us")));
            }
            d.as_nanos() as u64
        }
    };
    let session = cfg.session;
    let ports = PlantPorts::open_with(&cfg.loop_name, cfg.wait, &cfg.transport)?;

    // 1. hello
    let y0 = plant.output();
    let hello = PlantHello {
        header: Header::new(MessageKind::PlantHello, session, 0, mono_ns()),
        ts: spec.ts,
        ts_wall_ns,
        n_samples: spec.n_samples,
        u_min: limits.u_min,
        u_max: limits.u_max,
        du_min: limits.du_min,
        du_max: limits.du_max,
        u_ss: spec.u_ss,
        y0,
        safe_input: actuator.safe_input(),
        mode: cfg.mode as u32,
        watchdog_misses: cfg.watchdog_misses,
        model: encode_name(plant.model()),
        scenario: encode_name(&spec.scenario),
        k: 0,
        y: y0,
        u_applied: spec.u_ss,
        controller_pid: 0,
        announce: Announce::Start as u32,
    };
    hello.check().map_err(|e| ServerError::Config(format!("own hello invalid: {e}")))?;
    ports.hello.send(&hello)?;

    // 2. hand-shake
    let mut ignored = 0u64;
    let mut incompatible: Option<ProtocolError> = None;
    let start_deadline = mono_ns() + cfg.start_timeout.as_nanos() as u64;
    let mut controller_origin = Origin::default();
    let got = ports.controller_hello.poll_until_from(
        start_deadline,
        |h: &ControllerHello, origin| match h.check() {
            Err(e) => {
                incompatible = Some(e);
                true
            }
            // a state request: the hello (history) already answers it
            Ok(()) if h.is_state_request() => false,
            Ok(()) if h.header.session != session => {
                ignored += 1;
                false
            }
            Ok(()) => {
                controller_origin = origin;
                true
            }
        },
        || {
            // deliver the hello's history to controllers that subscribed since
            let _ = ports.hello.update_connections();
            termination_requested().is_some()
        },
    )?;
    if let Some(e) = incompatible {
        return Err(ServerError::IncompatibleController(e));
    }
    let controller_hello = match got {
        Received::Sample { value, .. } => value,
        Received::TimedOut => {
            if let Some(sig) = termination_requested() {
                let report = empty_report(spec, cfg, plant, ts_wall_ns, StopReason::Signal(sig), &ports);
                return Ok(RunOutcome { report });
            }
            return Err(ServerError::NoController { waited: cfg.start_timeout, ignored_hellos: ignored });
        }
    };

    // 3. the loop — nothing below allocates until the report (the histograms and the
    //    `answered` table are allocated here).
    let mut rtt = latency_histogram();
    let mut lateness = latency_histogram();
    let mut segments = RoundTripSegments::default();
    let mut rej = Rejections::default();
    let mut answered = AnsweredWindow::default();
    let mut plant_late = 0u64;
    let mut accepted = 0u64;
    let mut next_event = 0usize;
    let mut prev_source = InputSource::Initial;
    let mut prev_flags = 0u32;
    let mut stop = StopReason::Completed;
    let precise_margin = match cfg.wait {
        WaitStrategy::Spin => u64::MAX,
        WaitStrategy::Event => cfg.spin_margin.as_nanos() as u64,
        // adaptive: `sched_margin` below
        WaitStrategy::Hybrid => 0,
    };
    // Hybrid (docs/protocol.md §4): the schedule's sleeps wake an adaptive margin early and spin
    // to the instant; the answer is expected at publication + an early-biased round trip.
    let hybrid = cfg.wait == WaitStrategy::Hybrid;
    // On the controller's only CPU the hybrid plant blocks instead of polling for the answer and
    // sleeps to its instants without the spin (its own poll would keep the controller off it).
    let shared_cpu = ports.actuation.set_hybrid_peer(controller_origin.pid);
    let precise_margin = if hybrid && shared_cpu { 0 } else { precise_margin };
    let hybrid_spins = hybrid && !shared_cpu;
    let mut sched_margin = AdaptiveMargin::new();
    let mut round_trip_low = LowEstimate::default();
    let t0 = match cfg.mode {
        Mode::Lockstep => 0,
        Mode::Realtime => mono_ns() + ts_wall_ns.max(1_000_000),
    };
    let mut published = 0u64;
    let mut y_last = y0;
    // The controller's identity: iceoryx2 stamps every sample with its publisher's node id, so
    // only the node whose hello opened the session can actuate; another process (say one that
    // took the actuation publisher after the controller died) must hand-shake first, and is
    // accepted only when the controller in charge is gone or it asks to take over (§5).
    let seat = RefCell::new(Seat::new(controller_hello, controller_origin, hello));
    let silence = if cfg.watchdog_misses > 0 { cfg.watchdog_misses } else { DEFAULT_SILENCE };
    let loop_name = cfg.loop_name.to_string();
    // The run is under way: the hello's history now names the controller in charge, so a
    // controller that subscribes later never mistakes it for a plant waiting for its first one.
    seat.borrow_mut().announce(&ports, Announce::Accepted, PlantState { k: 0, y: y0, u_applied: spec.u_ss, consecutive_misses: 0 })?;
    let mut actuations_received = 0u64;
    for p in seat.borrow_mut().survey(&ports) {
        eprintln!("plant-process: warning: a foreign process subscribes to the measurements of loop `{}`: pid {p}", cfg.loop_name);
    }

    'samples: for k in 0..spec.n_samples {
        answered.begin(k);
        // events of sample k
        let mut flags = prev_flags;
        while next_event < spec.events.len() && spec.events[next_event].0 == k {
            plant.apply(&spec.events[next_event].1).map_err(|error| ServerError::Plant { k, error })?;
            flags |= measurement_flags::EVENT_APPLIED;
            next_event += 1;
        }
        // realtime: wait for the schedule instant of sample k (already there for k > 0)
        let t_k = t0 + k * ts_wall_ns;
        if cfg.mode == Mode::Realtime {
            let waited = if hybrid_spins {
                wait_hybrid_or_stop(t_k, ts_wall_ns, &mut sched_margin)
            } else {
                wait_until_or_stop(t_k, precise_margin)
            };
            if let Some(sig) = waited {
                stop = StopReason::Signal(sig);
                break 'samples;
            }
        }
        let y = plant.output();
        y_last = y;
        let deadline = match cfg.mode {
            Mode::Lockstep => 0,
            Mode::Realtime => t_k + ts_wall_ns,
        };
        let t_pub = mono_ns();
        if cfg.mode == Mode::Realtime {
            let late = t_pub.saturating_sub(t_k);
            lateness.saturating_record(late.max(1));
            if late > ts_wall_ns / 4 {
                plant_late += 1;
                flags |= measurement_flags::PLANT_LATE;
            }
        }
        let m = Measurement {
            header: Header::new(MessageKind::Measurement, session, k, t_pub),
            y,
            u_applied: actuator.u_prev(),
            deadline_ns: deadline,
            u_applied_source: prev_source as u32,
            flags,
        };
        ports.measurement.send(&m)?;
        published = k + 1;

        // State requests and new controllers (§5): a few hellos per sample (bounded work).
        let state = PlantState { k, y, u_applied: actuator.u_prev(), consecutive_misses: actuator.consecutive_misses() };
        seat.borrow_mut().look(&ports, state, silence, &loop_name)?;
        let mut look_error: Option<TransportError> = None;

        // wait for the actuation answering k
        let mut accept = |a: &Actuation, _recv: u64, origin: Origin| -> bool {
            actuations_received += 1;
            // A successor's hello may have arrived since the last look (§5): look again before
            // refusing (bounded: a few hellos per foreign actuation).
            if origin.node != seat.borrow().node {
                if let Err(e) = seat.borrow_mut().look(&ports, state, silence, &loop_name) {
                    look_error.get_or_insert(e);
                }
            }
            if origin.node != seat.borrow().node {
                rej.foreign += 1;
                if rej.first_foreign_pid.is_none() {
                    rej.first_foreign_pid = Some(origin.pid);
                    for p in seat.borrow_mut().survey(&ports) {
                        eprintln!(
                            "plant-process: warning: a foreign process subscribes to the measurements of loop `{loop_name}`: pid {p}"
                        );
                    }
                }
                return false;
            }
            if let Err(e) = a.check() {
                rej.count(&e);
                return false;
            }
            if a.header.session != session {
                rej.wrong_session += 1;
                if rej.first_protocol_error.is_none() {
                    rej.first_protocol_error = a.header.check_session(MessageKind::Actuation, session).err();
                }
                return false;
            }
            if a.answers_seq == k {
                return true;
            }
            if a.answers_seq > k {
                rej.future += 1;
            } else if answered.contains(k, a.answers_seq) {
                rej.duplicate += 1;
            } else {
                rej.stale += 1;
            }
            false
        };
        let answer: Option<(Actuation, u64)> = match cfg.mode {
            Mode::Lockstep => {
                let give_up_at = t_pub + cfg.give_up.as_nanos() as u64;
                loop {
                    let chunk = give_up_at.min(mono_ns() + LOCKSTEP_HELLO_CHECK);
                    let got = if hybrid {
                        ports.actuation.receive_hybrid_from(None, 0, chunk, &mut accept)?
                    } else {
                        ports.actuation.receive_until_from(chunk, false, &mut accept)?
                    };
                    match got {
                        Received::Sample { value, recv_ns } => break Some((value, recv_ns)),
                        Received::TimedOut => {
                            // The controller is silent: a successor may be knocking (§5); its
                            // actuations count from the next turn of this wait. In lockstep only
                            // a dead controller or a take-over request hands the seat on.
                            seat.borrow_mut().look(&ports, PlantState { consecutive_misses: 0, ..state }, 0, &loop_name)?;
                            if let Some(sig) = termination_requested() {
                                stop = StopReason::Signal(sig);
                                break 'samples;
                            }
                            if mono_ns() >= give_up_at {
                                stop = StopReason::GaveUp { k };
                                break 'samples;
                            }
                        }
                    }
                }
            }
            Mode::Realtime => {
                let precise_margin = if hybrid_spins { sched_margin.margin_ns(ts_wall_ns) } else { precise_margin };
                let coarse_until = deadline.saturating_sub(precise_margin.min(deadline));
                let mut got = None;
                // hybrid: poll from the expected answer on (the sleep, if any, then the poll,
                // then the event wait below)
                if hybrid {
                    let expected = round_trip_low.get().map(|r| t_pub + r);
                    let until = coarse_until.min(mono_ns() + STOP_CHECK);
                    if let Received::Sample { value, recv_ns } =
                        ports.actuation.receive_hybrid_from(expected, ts_wall_ns, until, &mut accept)?
                    {
                        got = Some((value, recv_ns));
                    }
                }
                // blocking (event) or spinning (spin) part, in chunks to notice signals
                while got.is_none() && mono_ns() < coarse_until {
                    let chunk = coarse_until.min(mono_ns() + STOP_CHECK);
                    if let Received::Sample { value, recv_ns } = ports.actuation.receive_until_from(chunk, false, &mut accept)? {
                        got = Some((value, recv_ns));
                    } else if let Some(sig) = termination_requested() {
                        stop = StopReason::Signal(sig);
                        break 'samples;
                    }
                }
                // last stretch before the deadline: spin for precision
                if got.is_none() {
                    if let Received::Sample { value, recv_ns } = ports.actuation.receive_until_from(deadline, true, &mut accept)? {
                        got = Some((value, recv_ns));
                    }
                }
                // the answer came early: the plant still advances at the deadline
                if got.is_some() {
                    let waited = if hybrid_spins {
                        wait_hybrid_or_stop(deadline, ts_wall_ns, &mut sched_margin)
                    } else {
                        wait_until_or_stop(deadline, precise_margin)
                    };
                    if let Some(sig) = waited {
                        stop = StopReason::Signal(sig);
                        break 'samples;
                    }
                }
                got
            }
        };

        if let Some(e) = look_error {
            return Err(e.into());
        }
        let engaged_before = actuator.stats.watchdog_activations;
        let recovered_before = actuator.stats.watchdog_recoveries;
        let applied = match answer {
            Some((a, recv_ns)) => {
                accepted += 1;
                answered.insert(k);
                rtt.saturating_record(recv_ns.saturating_sub(t_pub).max(1));
                round_trip_low.observe(recv_ns.saturating_sub(t_pub));
                segments.record(t_pub, a.recv_ns, a.header.stamp_ns, recv_ns);
                actuator.on_actuation(a.u)
            }
            None => actuator.on_miss(k),
        };
        plant.advance(applied.u);
        prev_source = applied.source;
        prev_flags = applied.flags;
        // Watchdog transitions are logged when they happen: after the sample's deadline, before
        // the next schedule instant, and only on a change (never in the steady state).
        if actuator.stats.watchdog_activations != engaged_before {
            eprintln!(
                "plant-process: WATCHDOG engaged at sample {k}: {} consecutive missing actuations; ramping to the safe input {} at the rate limit",
                cfg.watchdog_misses,
                shared_types::number::readable(actuator.safe_input())
            );
        }
        if actuator.stats.watchdog_recoveries != recovered_before {
            eprintln!("plant-process: watchdog released at sample {k}: the controller's actuations are applied again");
        }
    }
    let mut seat = seat.into_inner();
    seat.survey(&ports);

    // 4. end of run
    let end_flags = measurement_flags::END_OF_RUN | if stop == StopReason::Completed { 0 } else { measurement_flags::INTERRUPTED };
    let (y_end, src, fl) =
        if stop == StopReason::Completed { (plant.output(), prev_source, prev_flags) } else { (y_last, prev_source, prev_flags) };
    let end = Measurement {
        header: Header::new(MessageKind::Measurement, session, published, mono_ns()),
        y: y_end,
        u_applied: actuator.u_prev(),
        deadline_ns: 0,
        u_applied_source: src as u32,
        flags: (fl & !measurement_flags::EVENT_APPLIED) | end_flags,
    };
    ports.measurement.send(&end)?;
    // Payloads the transport dropped before they could be read (Zenoh): received and rejected.
    rej.malformed = ports.actuation.malformed();
    let actuations_received = actuations_received + rej.malformed;

    let report = RunReport {
        scenario: spec.scenario.clone(),
        model: plant.model().to_owned(),
        loop_name: cfg.loop_name.to_string(),
        session,
        mode: cfg.mode.as_str(),
        wait: cfg.wait.as_str(),
        ts: spec.ts,
        ts_wall_ns,
        n_samples: spec.n_samples,
        samples_published: published,
        actuations_accepted: accepted,
        stop,
        rejections: rej,
        actuator: actuator.stats,
        plant_late,
        round_trip: rtt,
        publish_lateness: lateness,
        segments,
        dead_nodes_cleaned: ports.link.dead_nodes_cleaned(),
        controller: seat.hello.controller_name().to_owned(),
        actuations_received,
        notifications: ports.actuation.notifications(),
        controller_handshakes: seat.handshakes,
        refused_handshakes: seat.refused,
        take_overs: seat.take_overs,
        state_requests: seat.state_requests,
        foreign_subscribers: seat.foreign_subscribers.clone(),
    };
    Ok(RunOutcome { report })
}

/// Which of the last [`AnsweredWindow::SPAN`] samples were answered (a duplicate answer is told
/// from a stale one within it; an older answer counts as stale): fixed size, whatever the length
/// of the run.
#[derive(Default)]
struct AnsweredWindow {
    bits: [u64; AnsweredWindow::WORDS],
}

impl AnsweredWindow {
    const WORDS: usize = 16;
    /// Samples remembered.
    const SPAN: u64 = 64 * Self::WORDS as u64;

    fn slot(k: u64) -> (usize, u64) {
        let i = k % Self::SPAN;
        ((i / 64) as usize, 1u64 << (i % 64))
    }

    /// Sample `k` was answered (the current sample; it clears the slot's previous owner).
    fn insert(&mut self, k: u64) {
        let (w, b) = Self::slot(k);
        self.bits[w] |= b;
    }

    /// Whether `seq` (before the current sample `k`) was answered.
    fn contains(&self, k: u64, seq: u64) -> bool {
        if seq >= k || k - seq > Self::SPAN - 1 {
            return false;
        }
        let (w, b) = Self::slot(seq);
        self.bits[w] & b != 0
    }

    /// Forget the slot of the current sample `k` before it is served.
    fn begin(&mut self, k: u64) {
        let (w, b) = Self::slot(k);
        self.bits[w] &= !b;
    }
}

/// Wait until `t_ns` (sleep, then spin the last `margin` ns; `u64::MAX` = pure spin); returns the
/// signal if termination was requested meanwhile.
fn wait_until_or_stop(t_ns: u64, margin: u64) -> Option<i32> {
    loop {
        if let Some(sig) = termination_requested() {
            return Some(sig);
        }
        if margin == u64::MAX {
            // pure spin, in slices so a signal is noticed
            let now = mono_ns();
            if now >= t_ns {
                return None;
            }
            spin_until_ns(t_ns.min(now + STOP_CHECK));
            continue;
        }
        if wait_until_ns(t_ns, margin) {
            return None;
        }
    }
}

/// Hybrid: sleep until the adaptive margin before `t_ns`, spin to it, and feed the sleep's
/// lateness to `margin` (docs/protocol.md §4); returns the signal if termination was requested.
fn wait_hybrid_or_stop(t_ns: u64, period_ns: u64, margin: &mut AdaptiveMargin) -> Option<i32> {
    loop {
        if let Some(sig) = termination_requested() {
            return Some(sig);
        }
        if sleep_then_spin(t_ns, period_ns, margin) {
            return None;
        }
    }
}

fn empty_report(spec: &RunSpec, cfg: &ServerConfig, plant: &dyn Plant, ts_wall_ns: u64, stop: StopReason, ports: &PlantPorts) -> RunReport {
    RunReport {
        scenario: spec.scenario.clone(),
        model: plant.model().to_owned(),
        loop_name: cfg.loop_name.to_string(),
        session: cfg.session,
        mode: cfg.mode.as_str(),
        wait: cfg.wait.as_str(),
        ts: spec.ts,
        ts_wall_ns,
        n_samples: spec.n_samples,
        samples_published: 0,
        actuations_accepted: 0,
        stop,
        rejections: Rejections::default(),
        actuator: Default::default(),
        plant_late: 0,
        round_trip: latency_histogram(),
        publish_lateness: latency_histogram(),
        segments: RoundTripSegments::default(),
        dead_nodes_cleaned: ports.link.dead_nodes_cleaned(),
        controller: String::new(),
        actuations_received: 0,
        notifications: ports.actuation.notifications(),
        controller_handshakes: 0,
        refused_handshakes: 0,
        take_overs: 0,
        state_requests: 0,
        foreign_subscribers: Vec::new(),
    }
}

#[cfg(test)]
mod answered_window_tests {
    use super::AnsweredWindow;

    /// Duplicate (answered) and stale (never answered) answers are told apart over the last
    /// `SPAN` samples, whatever the run's length; older ones count as stale.
    #[test]
    fn the_window_remembers_the_last_span_samples_only() {
        let mut w = AnsweredWindow::default();
        let span = AnsweredWindow::SPAN;
        for k in 0..3 * span + 7 {
            w.begin(k);
            if !k.is_multiple_of(3) {
                w.insert(k);
            }
            if k >= 1 {
                // the sample before: answered unless k - 1 is a multiple of 3
                assert_eq!(w.contains(k, k - 1), !(k - 1).is_multiple_of(3), "k = {k}");
            }
            assert!(!w.contains(k, k), "the current sample is not 'before'");
        }
        let k = 3 * span + 7;
        w.begin(k);
        assert_eq!(w.contains(k, k - span + 1), !(k - span + 1).is_multiple_of(3));
        assert!(!w.contains(k, k - span), "older than the window: stale");
        assert!(!w.contains(k, 1));
    }
}
