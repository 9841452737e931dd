//! One session of the deadline-aware control loop: the measurements of one plant run (one
//! PlantHello), answered one by one. After start-up this loop does not allocate, lock or print:
//! histograms, the trace buffer and the event log are sized before the first sample.

use super::latency::LatencySet;
use madrpc::control::{Controller, StepInput, StepPath};
use madrpc::predictive::QpBudget;
use madrpc::trace::{Trace, TraceRow};
use shared_types::clock::mono_ns;
use shared_types::transport::{ControllerPorts, Received, TransportError};
use shared_types::Scenario;
use shared_types::{actuation_flags, measurement_flags, Actuation, Header, Measurement, MessageKind, Mode, PlantHello, ProtocolError};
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
        }
    }
}

/// Counts of every fault the loop handled.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct FaultCounters {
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
    /// Measurements that never arrived (sequence gaps), stepped as missing.
    pub lost_samples: u64,
    /// Waits for a measurement that timed out.
    pub timeouts: u64,
    /// Echoed applied inputs that were unusable (non-finite or outside the limits).
    pub bad_echo: u64,
    pub plant_lost_events: u64,
    pub plant_recoveries: u64,
    /// Trace rows that did not fit the preallocated buffer.
    pub trace_overflow: u64,
}

impl FaultCounters {
    fn count_header(&mut self, e: &ProtocolError) {
        match e {
            ProtocolError::BadMagic { .. } => self.bad_magic += 1,
            ProtocolError::BadVersion { .. } => self.bad_version += 1,
            ProtocolError::BadFingerprint { .. } => self.bad_fingerprint += 1,
            ProtocolError::WrongKind { .. } => self.wrong_kind += 1,
            _ => {}
        }
    }
}

/// A state change worth reporting; kept in a fixed log and printed after the run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoopEvent {
    PlantLost { session: u64, k: u64, at_ns: u64 },
    PlantRecovered { session: u64, k: u64, at_ns: u64 },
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
    fn push(&mut self, e: LoopEvent) {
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
    NewSession(PlantHello),
    /// The plant went silent (or its process died) and did not come back in time.
    PlantGone,
}

/// What a session works with.
pub struct Session<'a> {
    pub ports: &'a ControllerPorts,
    pub hello: PlantHello,
    pub scenario: &'a Scenario,
    pub settings: LoopSettings,
    pub controller: &'a mut dyn Controller,
    pub trace: &'a mut Trace,
    pub latency: &'a mut LatencySet,
    pub faults: &'a mut FaultCounters,
    pub events: &'a mut EventLog,
    /// Answers published after their deadline (real-time mode).
    pub late_answers: &'a mut u64,
    /// Whether the plant process is still alive (always true for external plants).
    pub plant_alive: &'a mut dyn FnMut() -> bool,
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

impl Session<'_> {
    /// Run until the plant ends the run, goes away, or a signal arrives.
    pub fn run(&mut self) -> Result<SessionEnd, TransportError> {
        let session = self.hello.header.session;
        let realtime = self.hello.mode == Mode::Realtime as u32;
        let ts_wall = self.hello.ts_wall_ns;
        let y0 = self.hello.y0;
        let s = self.settings;
        let wait_ns = if realtime { ts_wall + ts_wall / 2 } else { s.sample_timeout_ns };
        let mut expected: u64 = 0;
        let mut u_last = self.hello.u_ss;
        let mut consecutive_bad: u32 = 0;
        let mut lost = false;
        let mut actuation_seq: u64 = 0;
        let mut last_progress = mono_ns();
        let limits = self.scenario.limits;
        let echo_ok = |u: f64| u.is_finite() && limits.u_min.is_none_or(|v| u >= v - 1e-6) && limits.u_max.is_none_or(|v| u <= v + 1e-6);
        loop {
            if let Some(sig) = shared_types::signal::termination_requested() {
                return Ok(SessionEnd::Signal(sig));
            }
            let m: Measurement;
            let recv_ns;
            match self.ports.measurement.receive_until(mono_ns() + wait_ns)? {
                Received::TimedOut => {
                    self.faults.timeouts += 1;
                    consecutive_bad = consecutive_bad.saturating_add(1);
                    if consecutive_bad >= s.lost_after && !lost {
                        lost = true;
                        self.faults.plant_lost_events += 1;
                        self.events.push(LoopEvent::PlantLost { session, k: expected, at_ns: mono_ns() });
                    }
                    if let Some(h) = self.ports.plant_hello.try_receive_newest()? {
                        if h.header.session != session {
                            return Ok(SessionEnd::NewSession(h));
                        }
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

            // Header: a corrupted header is rejected and counted; when it still names this
            // session's next sample, that step is answered with the input held.
            let header_ok = match m.header.check(MessageKind::Measurement) {
                Ok(()) => true,
                Err(e) => {
                    self.faults.count_header(&e);
                    if !(m.header.session == session && m.header.seq == expected) {
                        continue;
                    }
                    self.faults.rejected_header += 1;
                    false
                }
            };
            if m.header.session != session {
                self.faults.wrong_session += 1;
                continue;
            }
            if header_ok && m.flags & measurement_flags::END_OF_RUN != 0 {
                return Ok(if m.flags & measurement_flags::INTERRUPTED != 0 { SessionEnd::Interrupted } else { SessionEnd::Completed });
            }
            let k = m.header.seq;
            if k < expected {
                if k + 1 == expected {
                    self.faults.duplicate += 1;
                } else {
                    self.faults.stale += 1;
                }
                continue;
            }
            // Samples that never arrived: the observer predicts through them with the input
            // held, so it stays aligned with the plant's clock.
            while expected < k {
                self.faults.lost_samples += 1;
                consecutive_bad = consecutive_bad.saturating_add(1);
                if consecutive_bad >= s.lost_after && !lost {
                    lost = true;
                    self.faults.plant_lost_events += 1;
                    self.events.push(LoopEvent::PlantLost { session, k: expected, at_ns: mono_ns() });
                }
                let r = self.scenario.reference_at(expected as usize, y0);
                let out =
                    self.controller.step(&StepInput { y: None, r, u_applied_prev: u_last, budget: madrpc::sim::DETERMINISTIC_BUDGET });
                let mut out = out;
                if lost {
                    out.path = StepPath::PlantLost;
                }
                self.record(TraceRow { k: expected as usize, t: expected as f64 * self.hello.ts, r, y: f64::NAN, step: out });
                u_last = out.u;
                expected += 1;
            }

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
                    true
                };
            let u_prev = if echo_ok(m.u_applied) {
                m.u_applied
            } else {
                self.faults.bad_echo += 1;
                u_last
            };
            let r = self.scenario.reference_at(k as usize, y0);
            let b = budget(realtime, &s, ts_wall, recv_ns, m.deadline_ns);
            let t0 = mono_ns();
            let mut out = self.controller.step(&StepInput { y: y_ok.then_some(m.y), r, u_applied_prev: u_prev, budget: b });
            let t1 = mono_ns();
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
            if realtime && m.deadline_ns != 0 && sent_ns > m.deadline_ns {
                *self.late_answers += 1;
            }
            let timing = self.controller.last_timing();
            self.latency.read.saturating_record(t0.saturating_sub(recv_ns).max(1));
            self.latency.compute.saturating_record((t1 - t0).max(1));
            self.latency.observer.saturating_record(timing.observer_ns.max(1));
            self.latency.qp.saturating_record(timing.qp_ns.max(1));
            self.latency.answer.saturating_record(sent_ns.saturating_sub(m.header.stamp_ns).max(1));
            self.record(TraceRow { k: k as usize, t: k as f64 * self.hello.ts, r, y: m.y, step: out });
            u_last = out.u;
            expected = k + 1;
            last_progress = sent_ns;
        }
    }

    fn record(&mut self, row: TraceRow) {
        if self.trace.rows.len() < self.trace.rows.capacity() {
            self.trace.rows.push(row);
        } else {
            self.faults.trace_overflow += 1;
        }
    }
}
