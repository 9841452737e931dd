//! Live commands of a running loop (docs/protocol.md §11): the server of `madrpc/<loop>/command`,
//! polled by the session between two samples, and the state the commands change (reference
//! override, hold, stop, soft limits).
//!
//! Bounded and allocation-free in the steady state: at most [`MAX_COMMANDS_PER_POLL`] requests
//! are taken per poll, each is answered from fixed-size data. A `tune` or `limits` command is
//! validated by the start-up rules and built on a helper thread (never in the loop); the loop
//! swaps the new controller in between two samples, after handing it the observer estimate and
//! the applied input (docs/method.md §5b), and only then answers the request.

// A refusal carries its reason in a fixed 128-byte buffer, so that it is answered from the loop
// without allocating: a large `Err` on purpose (boxing it would allocate).
#![allow(clippy::result_large_err)]

use super::session::{EventLog, FaultCounters, LoopEvent};
use hdrhistogram::Histogram;
use madrpc::control::{Controller, StepPath};
use madrpc::ControllerKind;
use shared_types::transport::{reply, ActiveCommand, CommandServer, TransportError};
use shared_types::{
    reply_state, CommandKind, CommandReply, CommandRequest, Limits, MessageBuf, RefusalCode, ReplyStatus, Scenario, NOT_APPLIED,
};
use std::fmt::Write as _;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TryRecvError};

/// At most this many requests are taken per poll (per sample): a flood of requests cannot
/// delay the loop; the rest wait in iceoryx2's buffer for the next sample.
pub const MAX_COMMANDS_PER_POLL: usize = 4;

/// Every request taken is counted in `received` and in exactly one of the other fields.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CommandCounters {
    pub received: u64,
    pub accepted: u64,
    /// Not a well-formed request (header, command, argument slots).
    pub malformed: u64,
    /// Well-formed but breaking a rule (hard limits, start-up rules of the tuning, …).
    pub forbidden: u64,
    /// A tune or limits command arrived while another was being built.
    pub busy: u64,
    /// The running controller cannot do it.
    pub unsupported: u64,
    /// Replies iceoryx2 could not deliver (the client left).
    pub reply_failures: u64,
}

impl CommandCounters {
    pub fn refused(&self) -> u64 {
        self.malformed + self.forbidden + self.busy + self.unsupported
    }
    /// `received` equals the sum of the classes.
    pub fn every_command_counted(&self) -> bool {
        self.received == self.accepted + self.refused()
    }
}

/// A commanded reference: from sample `start_k` on, `r` moves from `from` to `target` at `rate`
/// per sample (a step when `rate` is infinite).
#[derive(Debug, Clone, Copy, PartialEq)]
struct SetpointOverride {
    start_k: u64,
    from: f64,
    target: f64,
    rate_per_sample: f64,
}

impl SetpointOverride {
    fn at(&self, k: u64) -> f64 {
        if k < self.start_k {
            return self.from;
        }
        let d = self.target - self.from;
        let moved = self.rate_per_sample * (k - self.start_k + 1) as f64;
        if moved >= d.abs() {
            self.target
        } else {
            self.from + moved.copysign(d)
        }
    }
}

/// What the helper thread is asked to build: the loop file's controller with these changes.
struct Rebuild {
    /// `wo, gamma, lambda, p, c`, each optional.
    tune: [Option<f64>; 5],
    limits: Option<Limits>,
    y0: f64,
}

enum ToBuilder {
    Build(Rebuild),
    /// The last build was swapped in: build on it from now on.
    Commit,
    /// The last build was not used.
    Discard,
    /// A new plant session starts from the loop file.
    Reset,
    /// Drop a replaced controller here, not in the loop.
    Retire(Box<dyn Controller>),
}

type Built = Result<Box<dyn Controller>, String>;

/// The helper thread that validates (start-up rules) and builds controllers.
struct Builder {
    to: SyncSender<ToBuilder>,
    from: Receiver<Built>,
}

fn apply_changes(scenario: &mut Scenario, r: &Rebuild) {
    if let Some(l) = r.limits {
        scenario.limits = l;
    }
    if let Some(table) = scenario.controller.get_mut("madrpc") {
        for (i, key) in CommandKind::Tune.arg_names().iter().enumerate() {
            let Some(v) = r.tune[i] else { continue };
            let value = if i >= 3 { toml::Value::Integer(v as i64) } else { toml::Value::Float(v) };
            table.insert((*key).to_owned(), value);
        }
    }
}

impl Builder {
    fn spawn(scenario: Scenario, kind: ControllerKind) -> std::io::Result<Builder> {
        let (to, requests) = sync_channel::<ToBuilder>(4);
        let (results, from) = sync_channel::<Built>(1);
        std::thread::Builder::new().name("madrpc-ctl-build".into()).spawn(move || {
            let original = scenario;
            let mut committed = original.clone();
            let mut candidate: Option<Scenario> = None;
            while let Ok(msg) = requests.recv() {
                match msg {
                    ToBuilder::Build(r) => {
                        let mut s = committed.clone();
                        apply_changes(&mut s, &r);
                        let built = crate::loops::build_controller(kind, &s, r.y0).map(|(c, _)| c).map_err(|e| e.to_string());
                        if built.is_ok() {
                            candidate = Some(s);
                        }
                        if results.send(built).is_err() {
                            return;
                        }
                    }
                    ToBuilder::Commit => {
                        if let Some(s) = candidate.take() {
                            committed = s;
                        }
                    }
                    ToBuilder::Discard => candidate = None,
                    ToBuilder::Reset => {
                        committed = original.clone();
                        candidate = None;
                    }
                    ToBuilder::Retire(c) => drop(c),
                }
            }
        })?;
        Ok(Builder { to, from })
    }
}

/// A tune or limits command waiting for its controller.
struct PendingRebuild {
    request: ActiveCommand,
    seq: u64,
    kind: CommandKind,
    limits: Option<Limits>,
}

/// The last step, for `status`.
#[derive(Debug, Clone, Copy)]
struct Snapshot {
    k: u64,
    y: f64,
    r: f64,
    u: f64,
    paths: [u64; 7],
}

/// The live-command state of a loop, owned by `madrpc run` and lent to each session.
pub struct LiveCommands {
    server: CommandServer,
    builder: Builder,
    hard: Limits,
    limits: Limits,
    ts: f64,
    /// Whether the running controller may be rebuilt (the loop file's controller supports the
    /// hand-over; not the identification experiment).
    rebuildable: bool,
    setpoint: Option<SetpointOverride>,
    held: bool,
    stopping: bool,
    pending: Option<PendingRebuild>,
    interval: Histogram<u64>,
    snapshot: Snapshot,
    session: u64,
    y0: f64,
    pub counters: CommandCounters,
}

/// What a poll works with (borrowed from the session).
pub struct PollContext<'a> {
    pub controller: &'a mut Box<dyn Controller>,
    /// The next sample to be stepped: a command takes effect there.
    pub next_k: u64,
    /// The input applied over the last interval.
    pub u_applied: f64,
    pub faults: &'a FaultCounters,
    pub events: &'a mut EventLog,
}

fn finite_or_inf(v: Option<f64>, absent: f64) -> f64 {
    v.unwrap_or(absent)
}

impl LiveCommands {
    /// Create the command service of the loop (one server per loop) and the builder thread.
    /// `rebuildable`: tune and limits are allowed (the loop file's controller of `kind` runs).
    pub fn open(
        link: &shared_types::transport::Link,
        service: &str,
        scenario: &Scenario,
        kind: ControllerKind,
        rebuildable: bool,
    ) -> Result<LiveCommands, super::RunError> {
        let server = CommandServer::open_on(link, service)?;
        let builder = Builder::spawn(scenario.clone(), kind)?;
        Ok(LiveCommands {
            server,
            builder,
            hard: scenario.limits,
            limits: scenario.limits,
            ts: scenario.ts,
            rebuildable,
            setpoint: None,
            held: false,
            stopping: false,
            pending: None,
            interval: shared_types::hgrm::latency_histogram(),
            snapshot: Snapshot { k: NOT_APPLIED, y: f64::NAN, r: f64::NAN, u: f64::NAN, paths: [0; 7] },
            session: 0,
            y0: 0.0,
            counters: CommandCounters::default(),
        })
    }

    /// A new plant session: it starts from the loop file (schedule, limits, tuning).
    pub fn start_session(&mut self, session: u64, y0: f64) {
        self.session = session;
        self.y0 = y0;
        self.setpoint = None;
        self.held = false;
        self.limits = self.hard;
        self.snapshot = Snapshot { k: NOT_APPLIED, y: f64::NAN, r: f64::NAN, u: f64::NAN, paths: [0; 7] };
        if let Some(p) = self.pending.take() {
            let mut m = MessageBuf::default();
            let _ = write!(m, "the plant started a new session before the controller was built");
            self.answer_refused(&p.request, p.seq, RefusalCode::Forbidden, &m);
            self.counters.accepted -= 1;
            self.counters.forbidden += 1;
        }
        let _ = self.builder.to.try_send(ToBuilder::Reset);
    }

    /// The reference of sample `k`: the commanded one once a setpoint command took effect,
    /// else the loop file's schedule.
    #[inline]
    pub fn reference(&self, k: u64, scheduled: f64) -> f64 {
        self.setpoint.map_or(scheduled, |s| s.at(k))
    }

    /// Whether the loop holds its input.
    #[inline]
    pub fn held(&self) -> bool {
        self.held
    }

    /// Whether a `stop` was accepted.
    #[inline]
    pub fn stopping(&self) -> bool {
        self.stopping
    }

    /// A step the session recorded (for `status`).
    #[inline]
    pub fn observe(&mut self, k: u64, y: f64, r: f64, u: f64, path: StepPath) {
        self.snapshot.k = k;
        self.snapshot.y = y;
        self.snapshot.r = r;
        self.snapshot.u = u;
        self.snapshot.paths[path as usize] += 1;
    }

    /// The answer latency of a sample (measurement publish to actuation sent), for `status`.
    #[inline]
    pub fn record_answer(&mut self, ns: u64) {
        self.interval.saturating_record(ns.max(1));
    }

    fn base_reply(&mut self, seq: u64, faults: &FaultCounters) -> CommandReply {
        let mut r = CommandReply::new(self.session, seq, shared_types::clock::mono_ns());
        let s = &self.snapshot;
        r.k = s.k;
        r.y = s.y;
        r.r = s.r;
        r.u = s.u;
        r.paths = s.paths;
        r.state = (if self.held { reply_state::HELD } else { 0 })
            | (if self.pending.is_some() { reply_state::REBUILDING } else { 0 })
            | (if self.stopping { reply_state::STOPPING } else { 0 })
            | (if self.setpoint.is_some() { reply_state::SETPOINT_OVERRIDDEN } else { 0 })
            | (if self.setpoint.is_some_and(|o| s.k != NOT_APPLIED && o.at(s.k) != o.target) { reply_state::RAMPING } else { 0 });
        r.faults = [
            faults.received,
            faults.handled,
            faults.rejected_nan + faults.rejected_inf + faults.rejected_absurd + faults.rejected_header,
            faults.lost_samples,
            faults.timeouts,
            self.counters.refused(),
        ];
        r
    }

    fn send_reply(&mut self, request: &ActiveCommand, r: &CommandReply) {
        if reply(request, r).is_err() {
            self.counters.reply_failures += 1;
        }
    }

    fn answer_refused(&mut self, request: &ActiveCommand, seq: u64, code: RefusalCode, m: &MessageBuf) {
        // The counters of the caller's class are updated by the caller.
        let mut r = CommandReply::new(self.session, seq, shared_types::clock::mono_ns());
        r.status = ReplyStatus::Refused as u32;
        r.code = code as u32;
        r.message = m.bytes;
        r.k = self.snapshot.k;
        self.send_reply(request, &r);
    }

    /// Between two samples: finish a rebuild whose controller is ready (swap it in), then take
    /// and answer at most [`MAX_COMMANDS_PER_POLL`] requests.
    pub fn poll(&mut self, cx: &mut PollContext<'_>) -> Result<(), TransportError> {
        self.finish_rebuild(cx);
        for _ in 0..MAX_COMMANDS_PER_POLL {
            let Some(request) = self.server.try_receive()? else { break };
            self.handle(request, cx);
        }
        Ok(())
    }

    fn log(&self, events: &mut EventLog, kind: CommandKind, req: &CommandRequest, applied_k: u64, code: RefusalCode) {
        events.push(LoopEvent::Command {
            session: self.session,
            kind,
            k: applied_k,
            code,
            present: req.present,
            args: req.args,
            at_ns: shared_types::clock::mono_ns(),
        });
    }

    fn handle(&mut self, request: ActiveCommand, cx: &mut PollContext<'_>) {
        let req = *request.payload();
        self.counters.received += 1;
        let seq = req.header.seq;
        let kind = match req.check() {
            Ok(k) => k,
            Err(e) => {
                self.counters.malformed += 1;
                let mut m = MessageBuf::default();
                let _ = write!(m, "{e}");
                self.answer_refused(&request, seq, RefusalCode::Malformed, &m);
                return;
            }
        };
        if req.header.session != 0 && req.header.session != self.session {
            self.counters.forbidden += 1;
            let mut m = MessageBuf::default();
            let _ = write!(m, "`header.session` {:#x} is not the running session {:#x} (0 = any)", req.header.session, self.session);
            self.answer_refused(&request, seq, RefusalCode::Forbidden, &m);
            self.log(cx.events, kind, &req, NOT_APPLIED, RefusalCode::Forbidden);
            return;
        }
        let next_k = cx.next_k;
        let mut m = MessageBuf::default();
        let verdict: Result<(), (RefusalCode, MessageBuf)> = match kind {
            CommandKind::Status => Ok(()),
            CommandKind::Setpoint => self.setpoint_command(&req, next_k, &mut m),
            CommandKind::Hold => {
                self.held = true;
                let _ = write!(m, "holding the applied input from sample {next_k}");
                Ok(())
            }
            CommandKind::Resume => {
                self.held = false;
                let _ = write!(m, "the controller decides again from sample {next_k}");
                Ok(())
            }
            CommandKind::Stop => {
                self.stopping = true;
                let _ = write!(m, "stopping: sample {next_k} is not answered");
                Ok(())
            }
            CommandKind::Tune | CommandKind::Limits => match self.rebuild_command(&req, kind, cx) {
                Ok(limits) => {
                    // Answered when the controller is in place (finish_rebuild).
                    self.counters.accepted += 1;
                    self.pending = Some(PendingRebuild { request, seq, kind, limits });
                    return;
                }
                Err(e) => Err(e),
            },
        };
        match verdict {
            Ok(()) => {
                self.counters.accepted += 1;
                let mut r = self.base_reply(seq, cx.faults);
                if kind == CommandKind::Status {
                    let h = &self.interval;
                    if !h.is_empty() {
                        r.latency_ns = [h.value_at_quantile(0.5), h.value_at_quantile(0.99), h.value_at_quantile(0.999), h.max()];
                    }
                    self.interval.reset();
                } else {
                    r.applied_k = next_k;
                    r.message = m.bytes;
                    self.log(cx.events, kind, &req, next_k, RefusalCode::None);
                }
                self.send_reply(&request, &r);
            }
            Err((code, m)) => {
                match code {
                    RefusalCode::Busy => self.counters.busy += 1,
                    RefusalCode::Unsupported => self.counters.unsupported += 1,
                    _ => self.counters.forbidden += 1,
                }
                self.answer_refused(&request, seq, code, &m);
                self.log(cx.events, kind, &req, NOT_APPLIED, code);
            }
        }
    }

    fn setpoint_command(&mut self, req: &CommandRequest, next_k: u64, m: &mut MessageBuf) -> Result<(), (RefusalCode, MessageBuf)> {
        let target = req.args[0];
        let rate = req.arg(1);
        if let Some(rate) = rate {
            if rate <= 0.0 {
                let mut e = MessageBuf::default();
                let _ = write!(e, "`ramp` = {rate}: must be > 0 (output units per time unit)");
                return Err((RefusalCode::Forbidden, e));
            }
        }
        // The ramp starts from the reference in effect at the last sample.
        let from = if self.snapshot.k == NOT_APPLIED { self.y0 } else { self.snapshot.r };
        let rate_per_sample = rate.map_or(f64::INFINITY, |v| v * self.ts);
        self.setpoint = Some(SetpointOverride { start_k: next_k, from, target, rate_per_sample });
        let _ = write!(m, "r = {target} from sample {next_k}");
        if let Some(v) = rate {
            let _ = write!(m, ", ramp {v} per time unit");
        }
        Ok(())
    }

    /// Check a tune or limits command and hand it to the builder; the new limits on success.
    fn rebuild_command(
        &mut self,
        req: &CommandRequest,
        kind: CommandKind,
        cx: &mut PollContext<'_>,
    ) -> Result<Option<Limits>, (RefusalCode, MessageBuf)> {
        let mut e = MessageBuf::default();
        if !self.rebuildable || cx.controller.hand_over().is_none() {
            let _ = write!(
                e,
                "{} needs a controller that supports the bumpless hand-over (madrpc); this loop runs `{}`",
                kind.as_str(),
                cx.controller.name()
            );
            return Err((RefusalCode::Unsupported, e));
        }
        if self.pending.is_some() {
            let _ = write!(e, "another tune or limits command is being built; retry after its reply");
            return Err((RefusalCode::Busy, e));
        }
        let mut rebuild = Rebuild { tune: [None; 5], limits: None, y0: self.y0 };
        if kind == CommandKind::Tune {
            for (i, name) in kind.arg_names().iter().enumerate() {
                let Some(v) = req.arg(i) else { continue };
                if i >= 3 && (v.fract() != 0.0 || !(1.0..=1e6).contains(&v)) {
                    let _ = write!(e, "`{name}` = {v}: must be a positive integer");
                    return Err((RefusalCode::Forbidden, e));
                }
                rebuild.tune[i] = Some(v);
            }
            if req.present == 0 {
                let _ = write!(e, "tune: give at least one of wo, gamma, lambda, p, c");
                return Err((RefusalCode::Forbidden, e));
            }
        } else {
            let limits = checked_limits(&self.hard, &self.limits, req, cx.u_applied)?;
            rebuild.limits = Some(limits);
        }
        let limits = rebuild.limits;
        if self.builder.to.try_send(ToBuilder::Build(rebuild)).is_err() {
            let _ = write!(e, "the builder thread is not available");
            return Err((RefusalCode::Busy, e));
        }
        Ok(limits)
    }

    /// Swap in a built controller (or refuse the command the builder refused).
    fn finish_rebuild(&mut self, cx: &mut PollContext<'_>) {
        if self.pending.is_none() {
            return;
        }
        let built = match self.builder.from.try_recv() {
            Ok(b) => b,
            Err(TryRecvError::Empty) => return,
            Err(TryRecvError::Disconnected) => Err("the builder thread ended".to_owned()),
        };
        let Some(p) = self.pending.take() else { return };
        let req = *p.request.payload();
        let refuse = |this: &mut Self, cx: &mut PollContext<'_>, text: &str| {
            let mut m = MessageBuf::default();
            let _ = write!(m, "{text}");
            this.counters.accepted -= 1;
            this.counters.forbidden += 1;
            this.answer_refused(&p.request, p.seq, RefusalCode::Forbidden, &m);
            this.log(cx.events, p.kind, &req, NOT_APPLIED, RefusalCode::Forbidden);
            let _ = this.builder.to.try_send(ToBuilder::Discard);
        };
        let mut new = match built {
            Ok(c) => c,
            Err(text) => return refuse(self, cx, &text),
        };
        if let Some(l) = p.limits {
            let b = l.bounds();
            if cx.u_applied < b.u_min || cx.u_applied > b.u_max {
                return refuse(self, cx, "the applied input left the new limits while the controller was built: refused, nothing changed");
            }
        }
        let Some(state) = cx.controller.hand_over() else {
            return refuse(self, cx, "the running controller cannot hand over its state");
        };
        // docs/method.md §5b: the estimate continues, the plan starts from the applied input.
        let state = madrpc::control::HandOver { u_prev: cx.u_applied, ..state };
        if !new.take_over(&state) {
            return refuse(self, cx, "the new controller cannot take over");
        }
        // The loop's observer/QP histograms continue with the new controller.
        new.set_step_timing(true);
        let old = std::mem::replace(cx.controller, new);
        let _ = self.builder.to.try_send(ToBuilder::Retire(old));
        let _ = self.builder.to.try_send(ToBuilder::Commit);
        if let Some(l) = p.limits {
            self.limits = l;
        }
        let mut r = self.base_reply(p.seq, cx.faults);
        r.applied_k = cx.next_k;
        let mut m = MessageBuf::default();
        let _ = write!(m, "{} in effect from sample {}", p.kind.as_str(), cx.next_k);
        r.message = m.bytes;
        self.send_reply(&p.request, &r);
        self.log(cx.events, p.kind, &req, cx.next_k, RefusalCode::None);
    }

    /// The soft limits in effect.
    pub fn limits(&self) -> Limits {
        self.limits
    }
}

/// New soft limits: each inside the plant's hard limits, consistent, and containing the
/// applied input (a limit that excludes it would make the input jump past the rate limit).
pub fn checked_limits(hard: &Limits, current: &Limits, req: &CommandRequest, u_applied: f64) -> Result<Limits, (RefusalCode, MessageBuf)> {
    let mut e = MessageBuf::default();
    if req.present == 0 {
        let _ = write!(e, "limits: give at least one of u_min, u_max, du_min, du_max");
        return Err((RefusalCode::Forbidden, e));
    }
    let h = hard.bounds();
    let mut l = *current;
    let names = CommandKind::Limits.arg_names();
    let hard = [h.u_min, h.u_max, h.du_min, h.du_max];
    for (i, name) in names.iter().enumerate() {
        let Some(v) = req.arg(i) else { continue };
        let inside = if i % 2 == 0 { v >= hard[i] } else { v <= hard[i] };
        if !inside {
            let _ = write!(e, "`{name}` = {v}: outside the plant's hard limit {name} = {}", hard[i]);
            return Err((RefusalCode::Forbidden, e));
        }
        match i {
            0 => l.u_min = Some(v),
            1 => l.u_max = Some(v),
            2 => l.du_min = Some(v),
            _ => l.du_max = Some(v),
        }
    }
    let b = l.bounds();
    if b.u_min >= b.u_max {
        let _ = write!(e, "`u_min` = {}: must be < u_max = {}", b.u_min, b.u_max);
        return Err((RefusalCode::Forbidden, e));
    }
    if b.du_min >= 0.0 || b.du_max <= 0.0 {
        let _ = write!(e, "`du_min` = {}, `du_max` = {}: need du_min < 0 < du_max", b.du_min, b.du_max);
        return Err((RefusalCode::Forbidden, e));
    }
    if u_applied < b.u_min || u_applied > b.u_max {
        let _ = write!(
            e,
            "the applied input u = {u_applied} is outside [{}, {}]: it would jump past the rate limit",
            finite_or_inf(l.u_min, f64::NEG_INFINITY),
            finite_or_inf(l.u_max, f64::INFINITY)
        );
        return Err((RefusalCode::Forbidden, e));
    }
    Ok(l)
}

/// One line of the event log for a command (report `faults.events`).
pub fn describe_event(
    session: u64,
    kind: CommandKind,
    k: u64,
    code: RefusalCode,
    present: u32,
    args: &[f64; shared_types::COMMAND_ARGS],
) -> String {
    let mut a = String::new();
    for (i, name) in kind.arg_names().iter().enumerate() {
        if present & (1 << i) != 0 {
            let _ = write!(a, " {name}={}", args[i]);
        }
    }
    if code == RefusalCode::None {
        format!("command {}{a} (session {session:#x}) in effect from sample {k}", kind.as_str())
    } else {
        format!("command {}{a} (session {session:#x}) refused: {}", kind.as_str(), code.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ramp_moves_at_its_rate_and_stops_at_the_target() {
        let o = SetpointOverride { start_k: 10, from: 1.0, target: 2.0, rate_per_sample: 0.25 };
        let want = [(9, 1.0), (10, 1.25), (11, 1.5), (12, 1.75), (13, 2.0), (100, 2.0)];
        for (k, r) in want {
            assert!((o.at(k) - r).abs() < 1e-12, "k {k}: {} vs {r}", o.at(k));
        }
        let down = SetpointOverride { start_k: 0, from: 0.0, target: -1.0, rate_per_sample: 0.4 };
        assert!((down.at(0) + 0.4).abs() < 1e-12 && (down.at(1) + 0.8).abs() < 1e-12 && down.at(2) == -1.0);
        let step = SetpointOverride { start_k: 5, from: 0.0, target: 3.0, rate_per_sample: f64::INFINITY };
        assert_eq!((step.at(4), step.at(5)), (0.0, 3.0));
    }

    #[test]
    fn limits_stay_inside_the_hard_limits_and_around_the_applied_input() {
        let hard = Limits { u_min: Some(-24.0), u_max: Some(24.0), du_min: Some(-5.0), du_max: Some(5.0), y_min: None, y_max: None };
        let req = |args: &[(usize, f64)]| args.iter().fold(CommandRequest::new(CommandKind::Limits, 0, 0), |r, (i, v)| r.with_arg(*i, *v));
        let ok = checked_limits(&hard, &hard, &req(&[(1, 20.0), (3, 2.0)]), 3.0).unwrap();
        assert_eq!((ok.u_min, ok.u_max, ok.du_min, ok.du_max), (Some(-24.0), Some(20.0), Some(-5.0), Some(2.0)));
        // Built on the limits in effect, not on the hard ones.
        let again = checked_limits(&hard, &ok, &req(&[(0, -10.0)]), 3.0).unwrap();
        assert_eq!((again.u_min, again.u_max), (Some(-10.0), Some(20.0)));
        let refused = |r: CommandRequest, u: f64| {
            let (code, m) = checked_limits(&hard, &hard, &r, u).unwrap_err();
            assert_eq!(code, RefusalCode::Forbidden);
            m.as_str().to_owned()
        };
        assert!(refused(req(&[(1, 25.0)]), 0.0).contains("hard limit u_max = 24"));
        assert!(refused(req(&[(2, -6.0)]), 0.0).contains("hard limit du_min = -5"));
        assert!(refused(req(&[(0, 5.0), (1, 4.0)]), 4.5).contains("must be < u_max"));
        assert!(refused(req(&[(3, 0.0)]), 0.0).contains("du_min < 0 < du_max"));
        assert!(refused(req(&[(1, 10.0)]), 12.0).contains("rate limit"), "the applied input 12 is outside [.., 10]");
        assert!(refused(req(&[]), 0.0).contains("at least one"));
        // Without a hard limit any value is inside it.
        let open = Limits::default();
        assert!(checked_limits(&open, &open, &req(&[(1, 1e6), (2, -1.0), (3, 1.0)]), 0.0).is_ok());
    }

    #[test]
    fn every_class_adds_up() {
        let c = CommandCounters { received: 7, accepted: 3, malformed: 1, forbidden: 1, busy: 1, unsupported: 1, reply_failures: 0 };
        assert!(c.every_command_counted());
        assert!(!CommandCounters { received: 8, ..c }.every_command_counted());
    }
}
