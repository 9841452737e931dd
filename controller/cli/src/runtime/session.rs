//! One session of the deadline-aware control loop: the measurements of one plant run (one
//! PlantHello), answered one by one. After start-up this loop does not allocate, lock or print:
//! histograms, the trace ring ([`super::stream`]), the online metrics and the event log are sized
//! before the first sample.

use super::command::{LiveCommands, PollContext};
use super::latency::LatencySet;
use super::plant_clock::PlantClock;
use super::stream::{StreamRow, TraceSink, LATE_ANSWER, PLANT_MISS};
use madrpc::control::{Controller, StepInput, StepPath};
use madrpc::metrics::OnlineMetrics;
use madrpc::predictive::QpBudget;
use madrpc::trace::TraceRow;
use shared_types::clock::mono_ns;
use shared_types::transport::{ControllerPorts, Origin, Received, TransportError, WaitStrategy};
use shared_types::Scenario;
use shared_types::{
    actuation_flags, measurement_flags, Actuation, Announce, Header, Measurement, MessageKind, Mode, PlantHello, ProtocolError,
};
use std::time::{Duration, Instant};

/// Knobs of the loop (the command line of `madrpc run`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopSettings {
    /// Share of `Ts_wall` the QP may use in real-time mode (docs/method.md §5a), e.g. 0.5.
    pub qp_budget_share: f64,
    /// Safety margin before the measurement's deadline, ns.
    pub deadline_margin_ns: u64,
    /// Consecutive rejected or missing samples after which the plant is declared lost.
    pub lost_after: u32,
    /// Lockstep: how long to wait for the next measurement before counting it missing, ns.
    pub sample_timeout_ns: u64,
    /// A lost plant that stays silent this long ends the session, ns.
    pub give_up_ns: u64,
    /// `|y|` above this is implausible and rejected.
    pub y_plausible: f64,
    /// A sequence gap of at most this many samples is predicted through (one observer step per
    /// missing sample); a larger one is a re-synchronisation: no predictions, the observer
    /// continues from the new sample. Bounds the work per received sample to `max_gap + 1`
    /// controller steps.
    pub max_gap: u64,
}

impl Default for LoopSettings {
    fn default() -> Self {
        LoopSettings {
            qp_budget_share: 0.5,
            deadline_margin_ns: 20_000,
            lost_after: 3,
            sample_timeout_ns: 500_000_000,
            give_up_ns: 5_000_000_000,
            y_plausible: 1e9,
            max_gap: 64,
        }
    }
}

/// Counts of every fault the loop handled. Every sample taken from the measurement buffer is
/// counted in `received` and in exactly one of the classes summed by
/// [`FaultCounters::classified`]: `handled` (a valid measurement of the expected or a later
/// sample, stepped with its `y`), `rejected_nan|inf|absurd` (stepped without `y`, answered),
/// `bad_magic|version|fingerprint`, `wrong_kind`, `foreign` (published by a node other than the
/// plant that said hello), `wrong_session`, `stale`, `duplicate`, `beyond_run` (a `seq` at or
/// beyond the hello's `n_samples`), `end_of_run` and `malformed` (dropped by the transport). `rejected_header` is a sub-count of the
/// bad-header classes: those that named the expected sample and were answered with the input held.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct FaultCounters {
    /// Samples taken from the measurement buffer (every one, whatever it held).
    pub received: u64,
    /// Valid measurements stepped with their `y`.
    pub handled: u64,
    pub rejected_nan: u64,
    pub rejected_inf: u64,
    pub rejected_absurd: u64,
    pub rejected_header: u64,
    pub bad_magic: u64,
    pub bad_version: u64,
    pub bad_fingerprint: u64,
    pub wrong_kind: u64,
    pub wrong_session: u64,
    pub stale: u64,
    pub duplicate: u64,
    /// Samples published by a node other than the one whose PlantHello opened the session.
    pub foreign: u64,
    /// `seq >= n_samples` (beyond the run's announced length, not an end-of-run message).
    pub beyond_run: u64,
    /// End-of-run messages taken.
    pub end_of_run: u64,
    /// Payloads that were not a measurement (Zenoh: wrong size, or no sender identity;
    /// docs/protocol.md §12), dropped by the transport before classification.
    pub malformed: u64,
    /// Gaps longer than `max_gap`: re-synchronised without predicting through them.
    pub resyncs: u64,
    /// Observer-only steps for missing samples (at most `max_gap` per received sample).
    pub predicted_steps: u64,
    /// The most controller steps one received sample caused (predictions + its own step).
    pub max_steps_per_sample: u64,
    /// Notifications consumed on the measurement event service (event strategy).
    pub notifications: u64,
    /// Measurements that never arrived (sequence gaps), stepped as missing.
    pub lost_samples: u64,
    /// Waits for a measurement that timed out.
    pub timeouts: u64,
    /// Echoed applied inputs that were unusable (non-finite or outside the limits).
    pub bad_echo: u64,
    pub plant_lost_events: u64,
    pub plant_recoveries: u64,
    /// Trace rows the writer could not keep up with (the ring was full): not in the trace
    /// files, but in the metrics and the histograms.
    pub trace_dropped: u64,
}

impl FaultCounters {
    /// The sum of the classes: equals `received` (every sample counted exactly once).
    pub fn classified(&self) -> u64 {
        self.handled
            + self.rejected_nan
            + self.rejected_inf
            + self.rejected_absurd
            + self.bad_magic
            + self.bad_version
            + self.bad_fingerprint
            + self.wrong_kind
            + self.foreign
            + self.wrong_session
            + self.stale
            + self.duplicate
            + self.beyond_run
            + self.end_of_run
            + self.malformed
    }

    /// More notifications than a sender can legitimately give (one per sample plus a margin).
    pub fn notification_flood(&self) -> bool {
        self.notifications > 4 * self.received + 1024
    }

    fn count_header(&mut self, e: &ProtocolError) {
        match e {
            ProtocolError::BadMagic { .. } => self.bad_magic += 1,
            ProtocolError::BadVersion { .. } => self.bad_version += 1,
            ProtocolError::BadFingerprint { .. } => self.bad_fingerprint += 1,
            // Header::check returns nothing else; counted somewhere all the same
            _ => self.wrong_kind += 1,
        }
    }
}

/// A state change worth reporting; kept in a fixed log and printed after the run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoopEvent {
    PlantLost {
        session: u64,
        k: u64,
        at_ns: u64,
    },
    PlantRecovered {
        session: u64,
        k: u64,
        at_ns: u64,
    },
    /// A live command (docs/protocol.md §11): in effect from sample `k` (`NOT_APPLIED` when
    /// refused with `code`).
    Command {
        session: u64,
        kind: shared_types::CommandKind,
        k: u64,
        code: shared_types::RefusalCode,
        present: u32,
        args: [f64; shared_types::COMMAND_ARGS],
        at_ns: u64,
    },
}

/// A fixed-capacity event log (no allocation when full: later events are only counted).
pub struct EventLog {
    pub events: Vec<LoopEvent>,
    pub dropped: u64,
}

impl EventLog {
    pub fn with_capacity(n: usize) -> Self {
        EventLog { events: Vec::with_capacity(n), dropped: 0 }
    }
    pub(crate) fn push(&mut self, e: LoopEvent) {
        if self.events.len() < self.events.capacity() {
            self.events.push(e);
        } else {
            self.dropped += 1;
        }
    }
}

/// How a session ended (returned once per session, so the 224-byte hello is not boxed).
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SessionEnd {
    /// The plant sent END_OF_RUN after its last sample.
    Completed,
    /// The plant sent END_OF_RUN | INTERRUPTED.
    Interrupted,
    /// SIGINT/SIGTERM to the controller.
    Signal(i32),
    /// A new plant announced itself (another session) while this one was silent.
    NewSession(PlantHello, Origin),
    /// The plant announced that another controller (`controller_pid`) controls the loop: this
    /// one was taken over, or (`refused`) its own hand-shake was refused (docs/protocol.md §5).
    LostLoop { controller_pid: u32, refused: bool },
    /// The plant went silent (or its process died) and did not come back in time.
    PlantGone,
    /// A `stop` command (docs/protocol.md §11).
    Stopped,
    /// The controller has nothing more to do ([`Controller::finished`], the identification
    /// experiment): the loop stops answering.
    ControllerDone,
}

/// Where a take-over starts: the running plant's state from its hello (docs/protocol.md §5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resume {
    /// The sample the state belongs to (the plant's current sample).
    pub k: u64,
    pub y: f64,
    /// The input applied over `[k-1, k)`.
    pub u_applied: f64,
}

/// What a session works with.
pub struct Session<'a> {
    pub ports: &'a ControllerPorts,
    pub hello: PlantHello,
    /// The node that published `hello`: measurements of any other node are counted `foreign`
    /// and ignored. `None`: not checked (in-process tests).
    pub plant_origin: Option<Origin>,
    /// A take-over: the controller was initialised at this state
    /// ([`Controller::initialise_at`]); the session starts at its sample.
    pub resume: Option<Resume>,
    /// When our ControllerHello was sent: later hellos of the plant that name another
    /// controller end the session ([`SessionEnd::LostLoop`]).
    pub hello_sent_ns: u64,
    pub scenario: &'a Scenario,
    pub settings: LoopSettings,
    /// Boxed, so that a live `tune` or `limits` command can swap it between two samples.
    pub controller: &'a mut Box<dyn Controller>,
    /// A twin of the controller for the hybrid warm-up (docs/protocol.md §4, "Warm-up"): stepped
    /// once with the last sample's input after each hybrid sleep, before the next sample is
    /// due, its output discarded, so the real step runs through warm caches. `None`: no warm-up.
    pub rehearsal: Option<&'a mut Box<dyn Controller>>,
    /// The streamed trace (rows to the writer thread).
    pub trace: &'a mut TraceSink,
    /// The session's metrics, accumulated row by row (docs/method.md §8).
    pub metrics: &'a mut OnlineMetrics,
    pub latency: &'a mut LatencySet,
    pub faults: &'a mut FaultCounters,
    pub events: &'a mut EventLog,
    /// Answers published after their deadline (real-time mode).
    pub late_answers: &'a mut u64,
    /// Whether the plant process is still alive (always true for external plants).
    pub plant_alive: &'a mut dyn FnMut() -> bool,
    /// The loop's live commands, polled between two samples (`None`: no command service).
    pub commands: Option<&'a mut LiveCommands>,
}

/// The budget of one step: deterministic (iterations only) in lockstep; in real time also a
/// wall-clock deadline, the earlier of `recv + share Ts_wall` and the plant's deadline minus a
/// margin (docs/method.md §5a).
fn budget(realtime: bool, settings: &LoopSettings, ts_wall_ns: u64, recv_ns: u64, plant_deadline_ns: u64) -> QpBudget {
    if !realtime {
        return madrpc::sim::DETERMINISTIC_BUDGET;
    }
    let by_share = recv_ns + (settings.qp_budget_share * ts_wall_ns as f64) as u64;
    let by_plant = plant_deadline_ns.saturating_sub(settings.deadline_margin_ns);
    let deadline_ns = by_share.min(by_plant);
    let now_ns = mono_ns();
    let deadline = Instant::now() + Duration::from_nanos(deadline_ns.saturating_sub(now_ns));
    QpBudget { max_iter: u32::MAX, deadline: Some(deadline) }
}

/// The warm-up's rehearsal: one step of the twin with `input` (the last sample's), its budget
/// ending at the next sample's expected arrival `expected_ns` (so it never delays the real
/// step by more than one iteration), its output discarded.
fn rehearse(twin: &mut dyn Controller, input: &StepInput, expected_ns: u64) {
    let now_ns = mono_ns();
    let deadline = Instant::now() + Duration::from_nanos(expected_ns.saturating_sub(now_ns));
    let _ = twin.step(&StepInput { budget: QpBudget { max_iter: u32::MAX, deadline: Some(deadline) }, ..*input });
}

impl Session<'_> {
    /// Run until the plant ends the run, goes away, or a signal arrives.
    pub fn run(&mut self) -> Result<SessionEnd, TransportError> {
        let session = self.hello.header.session;
        let realtime = self.hello.mode == Mode::Realtime as u32;
        let ts_wall = self.hello.ts_wall_ns;
        let y0 = self.hello.y0;
        let s = self.settings;
        let wait_ns = if realtime { ts_wall + ts_wall / 2 } else { s.sample_timeout_ns };
        let mut expected: u64 = self.resume.map_or(0, |r| r.k);
        let mut u_last = self.resume.map_or(self.hello.u_ss, |r| r.u_applied);
        // Take-over (docs/protocol.md §5): until the first sample is stepped, a gap is the time
        // the hand-shake took, not lost samples: the controller restarts at the sample's state.
        let mut resuming = self.resume.is_some();
        // Lockstep: the plant waits for the answer to the hello's sample `k`, which this
        // controller may never have received (it subscribed after it was published); the hello
        // carries that sample's `y` and applied input, so it is stepped from there.
        let mut from_hello: Option<Measurement> = self.resume.filter(|_| !realtime).map(|r| Measurement {
            header: Header::new(MessageKind::Measurement, session, r.k, self.hello.header.stamp_ns),
            y: r.y,
            u_applied: r.u_applied,
            deadline_ns: 0,
            u_applied_source: shared_types::InputSource::Held as u32,
            flags: 0,
        });
        let mut consecutive_bad: u32 = 0;
        let mut lost = false;
        let mut actuation_seq: u64 = 0;
        let mut last_progress = mono_ns();
        let limits = self.scenario.limits;
        let echo_ok = |u: f64| u.is_finite() && limits.u_min.is_none_or(|v| u >= v - 1e-6) && limits.u_max.is_none_or(|v| u <= v + 1e-6);
        let n_samples = self.hello.n_samples;
        let plant_node = self.plant_origin.map(|o| o.node);
        // The next measurement's instant on the plant's schedule (real time): the deadline of
        // the last one stepped, `t_{k+1}` (docs/protocol.md §7). `None`: not known.
        let mut next_arrival: Option<u64> = None;
        // The plant's stamps and deadlines on our clock (another host over Zenoh: translated).
        let mut plant_clock = PlantClock::new(self.ports.link.transport() == "iceoryx2");
        // The last step's input, for the warm-up's rehearsal (real time only).
        let mut last_input: Option<StepInput> = None;
        if let Some(o) = self.plant_origin {
            // Hybrid: no polling when the plant shares our only CPU (docs/protocol.md §4).
            self.ports.measurement.set_hybrid_peer(o.pid);
        }
        if let Some(c) = self.commands.as_deref_mut() {
            c.start_session(session, y0);
        }
        loop {
            if let Some(sig) = shared_types::signal::termination_requested() {
                return Ok(SessionEnd::Signal(sig));
            }
            if self.commands.as_deref().is_some_and(|c| c.stopping()) {
                return Ok(SessionEnd::Stopped);
            }
            // Every buffered sample is taken in arrival order, classified and counted; the first
            // one that is to be stepped (the expected sample or a later one of this run, or the
            // end of the run) is returned, the rest stay buffered for the next turn.
            let faults = &mut *self.faults;
            let got = if let Some(m) = from_hello.take() {
                faults.received += 1;
                Received::Sample { value: m, recv_ns: mono_ns() }
            } else {
                let accept = |m: &Measurement, _, origin: Origin| {
                    faults.received += 1;
                    if plant_node.is_some_and(|n| n != origin.node) {
                        faults.foreign += 1;
                        return false;
                    }
                    if let Err(e) = m.header.check(MessageKind::Measurement) {
                        faults.count_header(&e);
                        // still names this session's next sample: stepped as rejected
                        return m.header.session == session && m.header.seq == expected && expected < n_samples;
                    }
                    if m.header.session != session {
                        faults.wrong_session += 1;
                        return false;
                    }
                    if m.flags & measurement_flags::END_OF_RUN != 0 {
                        faults.end_of_run += 1;
                        return true;
                    }
                    let k = m.header.seq;
                    if k >= n_samples {
                        faults.beyond_run += 1;
                        false
                    } else if k + 1 == expected {
                        faults.duplicate += 1;
                        false
                    } else if k < expected {
                        faults.stale += 1;
                        false
                    } else {
                        true
                    }
                };
                // Hybrid: sleep until shortly before the sample's instant on the plant's schedule,
                // poll, then the event wait (docs/protocol.md §4, "Wake-up").
                let rx = &self.ports.measurement;
                if rx.strategy() == WaitStrategy::Hybrid {
                    let twin = self.rehearsal.as_deref_mut();
                    let warm = |expected_ns: u64| {
                        if let (Some(twin), Some(input)) = (twin, last_input) {
                            rehearse(twin.as_mut(), &input, expected_ns);
                        }
                    };
                    rx.receive_hybrid_warm_from(next_arrival, ts_wall, mono_ns() + wait_ns, warm, accept)?
                } else {
                    rx.receive_until_from(mono_ns() + wait_ns, false, accept)?
                }
            };
            self.faults.notifications = self.ports.measurement.notifications();
            // Payloads the transport dropped (cumulative per receiver, across sessions).
            let malformed = self.ports.measurement.malformed();
            if malformed > self.faults.malformed {
                self.faults.received += malformed - self.faults.malformed;
                self.faults.malformed = malformed;
            }
            let m: Measurement;
            let recv_ns;
            match got {
                Received::TimedOut => {
                    next_arrival = None;
                    if shared_types::signal::termination_requested().is_some() {
                        continue;
                    }
                    self.faults.timeouts += 1;
                    self.poll_commands(expected, u_last)?;
                    consecutive_bad = consecutive_bad.saturating_add(1);
                    if consecutive_bad >= s.lost_after && !lost {
                        lost = true;
                        self.faults.plant_lost_events += 1;
                        self.events.push(LoopEvent::PlantLost { session, k: expected, at_ns: mono_ns() });
                    }
                    if let Some(end) = self.look_at_hellos(session, true, &mut plant_clock)? {
                        return Ok(end);
                    }
                    if !(self.plant_alive)() || (lost && mono_ns() - last_progress > s.give_up_ns) {
                        return Ok(SessionEnd::PlantGone);
                    }
                    continue;
                }
                Received::Sample { value, recv_ns: t } => {
                    m = value;
                    recv_ns = t;
                }
            }

            // A corrupted header naming this session's next sample (counted by kind above): that
            // step is answered with the input held.
            let header_ok = m.header.check(MessageKind::Measurement).is_ok();
            if !header_ok {
                self.faults.rejected_header += 1;
            } else {
                plant_clock.observe(m.header.stamp_ns, recv_ns);
            }
            let (stamp_ns, deadline_ns) = (plant_clock.local(m.header.stamp_ns), plant_clock.local(m.deadline_ns));
            if header_ok && m.flags & measurement_flags::END_OF_RUN != 0 {
                return Ok(if m.flags & measurement_flags::INTERRUPTED != 0 { SessionEnd::Interrupted } else { SessionEnd::Completed });
            }
            let k = m.header.seq;
            // The samples since the hello were another controller's or the watchdog's: restart
            // at this one's state (a non-finite one keeps the hello's and predicts through).
            if resuming && header_ok && k > expected && self.controller.initialise_at(m.y, m.u_applied).is_ok() {
                u_last = m.u_applied;
                expected = k;
            }
            resuming = false;
            let gap = k - expected;
            let mut steps = 1u64;
            if gap > s.max_gap {
                // Re-synchronisation: the observer continues from sample k (bounded work).
                self.faults.resyncs += 1;
                self.faults.lost_samples += gap;
                consecutive_bad = consecutive_bad.saturating_add(gap.min(u32::MAX as u64) as u32);
                if consecutive_bad >= s.lost_after && !lost {
                    lost = true;
                    self.faults.plant_lost_events += 1;
                    self.events.push(LoopEvent::PlantLost { session, k: expected, at_ns: mono_ns() });
                }
                expected = k;
            }
            // Samples that never arrived: the observer predicts through them with the input
            // held, so it stays aligned with the plant's clock.
            while expected < k {
                self.faults.lost_samples += 1;
                self.faults.predicted_steps += 1;
                steps += 1;
                consecutive_bad = consecutive_bad.saturating_add(1);
                if consecutive_bad >= s.lost_after && !lost {
                    lost = true;
                    self.faults.plant_lost_events += 1;
                    self.events.push(LoopEvent::PlantLost { session, k: expected, at_ns: mono_ns() });
                }
                let r = self.reference(expected, y0);
                let out =
                    self.controller.step(&StepInput { y: None, r, u_applied_prev: u_last, budget: madrpc::sim::DETERMINISTIC_BUDGET });
                let mut out = out;
                if lost {
                    out.path = StepPath::PlantLost;
                }
                self.record(StreamRow {
                    session: 0,
                    flags: 0,
                    row: TraceRow { k: expected as usize, t: expected as f64 * self.hello.ts, r, y: f64::NAN, step: out },
                    read_ns: 0,
                    observer_ns: 0,
                    qp_ns: 0,
                    compute_ns: 0,
                    answer_ns: 0,
                });
                u_last = out.u;
                expected += 1;
            }
            self.faults.max_steps_per_sample = self.faults.max_steps_per_sample.max(steps);

            let y_ok = header_ok
                && if m.y.is_nan() {
                    self.faults.rejected_nan += 1;
                    false
                } else if m.y.is_infinite() {
                    self.faults.rejected_inf += 1;
                    false
                } else if m.y.abs() > s.y_plausible {
                    self.faults.rejected_absurd += 1;
                    false
                } else {
                    self.faults.handled += 1;
                    true
                };
            let u_prev = if echo_ok(m.u_applied) {
                m.u_applied
            } else {
                self.faults.bad_echo += 1;
                u_last
            };
            let r = self.reference(k, y0);
            let b = budget(realtime, &s, ts_wall, recv_ns, deadline_ns);
            let held = self.commands.as_deref().is_some_and(|c| c.held());
            let t0 = mono_ns();
            let input = StepInput { y: y_ok.then_some(m.y), r, u_applied_prev: u_prev, budget: b };
            // `hold` (docs/protocol.md §11): the applied input again, the observer keeps running.
            let mut out = if held { self.controller.hold(&input, u_prev) } else { self.controller.step(&input) };
            let t1 = mono_ns();
            last_input = realtime.then_some(input);
            if y_ok {
                consecutive_bad = 0;
                if lost {
                    lost = false;
                    self.faults.plant_recoveries += 1;
                    self.events.push(LoopEvent::PlantRecovered { session, k, at_ns: t1 });
                }
            } else {
                consecutive_bad = consecutive_bad.saturating_add(1);
                if consecutive_bad >= s.lost_after && !lost {
                    lost = true;
                    self.faults.plant_lost_events += 1;
                    self.events.push(LoopEvent::PlantLost { session, k, at_ns: t1 });
                }
                if lost {
                    out.path = StepPath::PlantLost;
                }
            }
            let act = Actuation {
                header: Header::new(MessageKind::Actuation, session, actuation_seq, mono_ns()),
                answers_seq: k,
                u: out.u,
                recv_ns,
                compute_ns: t1 - t0,
                path: out.path as u8,
                _reserved0: [0; 3],
                flags: if y_ok { 0 } else { actuation_flags::MEASUREMENT_REJECTED },
            };
            self.ports.actuation.send(&act)?;
            let sent_ns = mono_ns();
            actuation_seq += 1;
            if realtime && deadline_ns != 0 && sent_ns > deadline_ns {
                *self.late_answers += 1;
            }
            let late = realtime && deadline_ns != 0 && sent_ns > deadline_ns;
            let timing = self.controller.last_timing();
            let (read_ns, compute_ns, answer_ns) =
                (t0.saturating_sub(recv_ns).max(1), (t1 - t0).max(1), sent_ns.saturating_sub(stamp_ns).max(1));
            let (observer_ns, qp_ns) = (timing.observer_ns.max(1), timing.qp_ns.max(1));
            self.latency.read.saturating_record(read_ns);
            self.latency.compute.saturating_record(compute_ns);
            self.latency.observer.saturating_record(observer_ns);
            self.latency.qp.saturating_record(qp_ns);
            self.latency.answer.saturating_record(answer_ns);
            if let Some(c) = self.commands.as_deref_mut() {
                c.record_answer(sent_ns.saturating_sub(stamp_ns));
            }
            let plant_miss = header_ok && m.flags & measurement_flags::DEADLINE_MISS != 0;
            self.record(StreamRow {
                session: 0,
                flags: if late { LATE_ANSWER } else { 0 } | if plant_miss { PLANT_MISS } else { 0 },
                row: TraceRow { k: k as usize, t: k as f64 * self.hello.ts, r, y: m.y, step: out },
                read_ns,
                observer_ns,
                qp_ns,
                compute_ns,
                answer_ns,
            });
            u_last = out.u;
            expected = k + 1;
            next_arrival = (realtime && header_ok && deadline_ns != 0).then_some(deadline_ns);
            last_progress = sent_ns;
            // Between two samples: live commands (bounded, after the answer was sent).
            self.poll_commands(expected, u_last)?;
            if self.controller.finished() {
                return Ok(SessionEnd::ControllerDone);
            }
            // After the answer, outside its latency: did the plant hand the loop to another
            // controller? (One hello at most per sample: bounded work, no allocation.)
            if let Some(end) = self.look_at_hellos(session, false, &mut plant_clock)? {
                return Ok(end);
            }
        }
    }

    /// Read the plant's hellos (all buffered ones when `drain`, else at most one): one that
    /// names another controller in charge after our hand-shake ends the session
    /// ([`SessionEnd::LostLoop`]); one of another session is a new plant run
    /// ([`SessionEnd::NewSession`]).
    fn look_at_hellos(&self, session: u64, drain: bool, clock: &mut PlantClock) -> Result<Option<SessionEnd>, TransportError> {
        let me = std::process::id();
        let plant_node = self.plant_origin.map(|o| o.node);
        let mut newest_other: Option<(PlantHello, Origin)> = None;
        let n = if drain { shared_types::transport::MAX_SAMPLES_PER_WAKEUP } else { 1 };
        for _ in 0..n {
            let Some((h, origin)) = self.ports.plant_hello.try_receive_from()? else { break };
            if h.header.session != session {
                newest_other = Some((h, origin));
                continue;
            }
            if plant_node.is_some_and(|n| n != origin.node) || h.check().is_err() {
                continue;
            }
            clock.observe(h.header.stamp_ns, mono_ns());
            let decision = matches!(h.announce(), Some(Announce::Accepted | Announce::Refused));
            if decision && clock.local(h.header.stamp_ns) > self.hello_sent_ns && h.controller_pid != me {
                return Ok(Some(SessionEnd::LostLoop {
                    controller_pid: h.controller_pid,
                    refused: h.announce() == Some(Announce::Refused),
                }));
            }
        }
        // another session's hello: the plant of this one is gone (its publisher is released)
        Ok(newest_other.map(|(h, o)| SessionEnd::NewSession(h, o)))
    }

    /// The reference of sample `k`: the loop file's schedule unless a setpoint command overrides it.
    fn reference(&self, k: u64, y0: f64) -> f64 {
        let scheduled = self.scenario.reference_at(k as usize, y0);
        self.commands.as_deref().map_or(scheduled, |c| c.reference(k, scheduled))
    }

    fn poll_commands(&mut self, next_k: u64, u_applied: f64) -> Result<(), TransportError> {
        let Some(c) = self.commands.as_deref_mut() else { return Ok(()) };
        let mut cx = PollContext { controller: self.controller, next_k, u_applied, faults: self.faults, events: self.events };
        c.poll(&mut cx)
    }

    /// Account the step in the metrics and hand it to the trace writer (never waits for it: a
    /// full ring drops the row and counts it).
    fn record(&mut self, row: StreamRow) {
        if let Some(c) = self.commands.as_deref_mut() {
            c.observe(row.row.k as u64, row.row.y, row.row.r, row.row.step.u, row.row.step.path);
        }
        if self.metrics.rows() == 0 && row.row.k > 0 {
            // a take-over: the samples before the first one are unknown (docs/protocol.md §5a)
            self.metrics.start_at(row.row.k, self.hello.y0);
        }
        self.metrics.push(&row.row);
        if !self.trace.push(row) {
            self.faults.trace_dropped += 1;
        }
    }
}
