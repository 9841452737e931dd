//! Counters, latency histograms and the end-of-run report (`.hgrm` percentile distribution and
//! a JSON summary).

pub use shared_types::hgrm::latency_histogram;
use shared_types::hgrm::{hgrm_path, write_hgrm};
use std::path::{Path, PathBuf};

use hdrhistogram::Histogram;
use serde_json::{json, Value};
use shared_types::ProtocolError;

use super::actuator::ActuatorStats;

/// Actuations refused by the plant, by reason. The first error of each protocol kind is kept
/// (errors are `Copy`; nothing is printed in the loop).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Rejections {
    /// `answers_seq < k`, for a sample never answered (arrived after its deadline).
    pub stale: u64,
    /// `answers_seq < k`, for a sample already answered.
    pub duplicate: u64,
    /// `answers_seq > k` (the controller answers a measurement not yet published).
    pub future: u64,
    pub wrong_session: u64,
    pub bad_magic: u64,
    pub bad_version: u64,
    pub bad_fingerprint: u64,
    pub wrong_kind: u64,
    /// Non-finite `u`, unknown `path`, reserved bits set.
    pub invalid: u64,
    /// Published by a node other than the controller whose hello opened the session (another
    /// process, e.g. one that took the actuation publisher after the controller died).
    pub foreign: u64,
    /// Payloads that were not an actuation (Zenoh: wrong size, or no sender identity;
    /// docs/protocol.md §12), dropped by the transport (counted in `actuations_received` too).
    pub malformed: u64,
    /// Process id of the first foreign publisher.
    pub first_foreign_pid: Option<i32>,
    pub first_protocol_error: Option<ProtocolError>,
    pub first_fingerprint_error: Option<ProtocolError>,
}

impl Rejections {
    #[inline]
    pub fn count(&mut self, e: &ProtocolError) {
        match e {
            ProtocolError::BadMagic { .. } => self.bad_magic += 1,
            ProtocolError::BadVersion { .. } => self.bad_version += 1,
            ProtocolError::BadFingerprint { .. } => {
                self.bad_fingerprint += 1;
                if self.first_fingerprint_error.is_none() {
                    self.first_fingerprint_error = Some(*e);
                }
            }
            ProtocolError::WrongKind { .. } => self.wrong_kind += 1,
            ProtocolError::WrongSession { .. } => self.wrong_session += 1,
            _ => self.invalid += 1,
        }
        if self.first_protocol_error.is_none() {
            self.first_protocol_error = Some(*e);
        }
    }

    pub fn total(&self) -> u64 {
        self.stale
            + self.duplicate
            + self.future
            + self.wrong_session
            + self.bad_magic
            + self.bad_version
            + self.bad_fingerprint
            + self.wrong_kind
            + self.invalid
            + self.foreign
            + self.malformed
    }
}

/// Why the run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// All `n_samples` served.
    Completed,
    /// SIGINT/SIGTERM.
    Signal(i32),
    /// Lockstep: no valid actuation for sample `k` within the give-up time.
    GaveUp { k: u64 },
}

impl StopReason {
    pub fn as_str(&self) -> &'static str {
        match self {
            StopReason::Completed => "completed",
            StopReason::Signal(_) => "signal",
            StopReason::GaveUp { .. } => "gave_up",
        }
    }
}

/// Everything the plant reports at the end of a run.
#[derive(Debug, Clone)]
pub struct RunReport {
    pub scenario: String,
    pub model: String,
    pub loop_name: String,
    pub session: u64,
    pub mode: &'static str,
    pub wait: &'static str,
    pub ts: f64,
    pub ts_wall_ns: u64,
    pub n_samples: u64,
    /// Regular measurements published (`0 .. samples_published-1`).
    pub samples_published: u64,
    pub actuations_accepted: u64,
    pub stop: StopReason,
    pub rejections: Rejections,
    pub actuator: ActuatorStats,
    /// Realtime: measurements published more than `Ts_wall/4` after their schedule.
    pub plant_late: u64,
    /// Measurement publish → matching actuation received, ns.
    pub round_trip: Histogram<u64>,
    /// Realtime: measurement publish time − its schedule instant, ns.
    pub publish_lateness: Histogram<u64>,
    /// The round trip of every accepted actuation cut at the controller's stamps (its
    /// `recv_ns` and its header's `stamp_ns`, same `CLOCK_MONOTONIC`): a diagnostic of where
    /// the time goes (docs/protocol.md §4, "Wake-up").
    pub segments: RoundTripSegments,
    /// Dead nodes cleaned up at start-up.
    pub dead_nodes_cleaned: u64,
    pub controller: String,
    /// Actuations taken from the buffer (every one is accepted or counted in `rejections`).
    pub actuations_received: u64,
    /// Notifications consumed on the actuation event service.
    pub notifications: u64,
    /// Controller hand-shakes (1 + later hellos of new controllers for this session).
    pub controller_handshakes: u64,
    /// Hand-shakes refused: the controller in charge was alive and the newcomer did not ask to
    /// take over (docs/protocol.md §5).
    pub refused_handshakes: u64,
    /// Hand-shakes accepted with the take-over flag while the previous controller was alive.
    pub take_overs: u64,
    /// State requests answered with a re-sent hello.
    pub state_requests: u64,
    /// Process ids of nodes other than the controller's that subscribed to the measurements.
    pub foreign_subscribers: Vec<i32>,
}

impl RunReport {
    /// More notifications than a controller legitimately gives (one per actuation and hello).
    pub fn notification_flood(&self) -> bool {
        self.notifications
            > 4 * (self.actuations_received + self.controller_handshakes + self.refused_handshakes + self.state_requests) + 1024
    }
}

/// The round trip in three segments, from the stamps an actuation carries: measurement
/// published → taken by the controller (`recv_ns`), → actuation stamped just before its send
/// (`header.stamp_ns`), → taken by the plant. The controller's stamps are only recorded (a lying
/// controller distorts this diagnostic, nothing else).
#[derive(Debug, Clone)]
pub struct RoundTripSegments {
    pub to_controller: Histogram<u64>,
    pub in_controller: Histogram<u64>,
    pub to_plant: Histogram<u64>,
}

impl Default for RoundTripSegments {
    fn default() -> Self {
        RoundTripSegments { to_controller: latency_histogram(), in_controller: latency_histogram(), to_plant: latency_histogram() }
    }
}

impl RoundTripSegments {
    /// Record the segments of one answer published at `t_pub`, received at `recv_ns`.
    pub fn record(&mut self, t_pub: u64, controller_recv_ns: u64, controller_send_ns: u64, recv_ns: u64) {
        self.to_controller.saturating_record(controller_recv_ns.saturating_sub(t_pub).max(1));
        self.in_controller.saturating_record(controller_send_ns.saturating_sub(controller_recv_ns).max(1));
        self.to_plant.saturating_record(recv_ns.saturating_sub(controller_send_ns).max(1));
    }
}

fn hist_json(h: &Histogram<u64>, ts_wall_ns: u64) -> Value {
    if h.is_empty() {
        return json!({ "count": 0 });
    }
    let q = |p: f64| h.value_at_quantile(p);
    let mut v = json!({
        "count": h.len(),
        "min": h.min(),
        "mean": h.mean(),
        "p50": q(0.5),
        "p90": q(0.9),
        "p99": q(0.99),
        "p999": q(0.999),
        "p9999": q(0.9999),
        "max": h.max(),
    });
    if ts_wall_ns > 0 {
        let f = |x: u64| x as f64 / ts_wall_ns as f64;
        v["over_ts_wall"] = json!({
            "p50": f(q(0.5)), "p99": f(q(0.99)), "max": f(h.max()),
        });
    }
    v
}

impl RunReport {
    pub fn to_json(&self) -> Value {
        let r = &self.rejections;
        let a = &self.actuator;
        json!({
            "scenario": self.scenario,
            "model": self.model,
            "loop": self.loop_name,
            "session": format!("{:#018x}", self.session),
            "controller": self.controller,
            "mode": self.mode,
            "wait": self.wait,
            "ts": self.ts,
            "ts_wall_ns": self.ts_wall_ns,
            "n_samples": self.n_samples,
            "unbounded": self.n_samples == shared_types::UNBOUNDED_SAMPLES,
            "samples_published": self.samples_published,
            "completed": self.stop == StopReason::Completed,
            "stop": self.stop.as_str(),
            "gave_up_at_sample": match self.stop { StopReason::GaveUp { k } => json!(k), _ => Value::Null },
            "actuations": {
                "accepted": self.actuations_accepted,
                "missed": a.misses,
                "max_consecutive_misses": a.max_consecutive_misses,
            },
            "rejected": {
                "total": r.total(),
                "stale": r.stale,
                "duplicate": r.duplicate,
                "future": r.future,
                "wrong_session": r.wrong_session,
                "bad_magic": r.bad_magic,
                "bad_version": r.bad_version,
                "bad_fingerprint": r.bad_fingerprint,
                "wrong_kind": r.wrong_kind,
                "invalid": r.invalid,
                "foreign": r.foreign,
                "malformed": r.malformed,
                "first_foreign_pid": r.first_foreign_pid,
                "first_error": r.first_protocol_error.map(|e| e.to_string()),
            },
            "clamps": { "count": a.clamps, "max": a.max_clamp },
            "watchdog": {
                "activations": a.watchdog_activations,
                "samples": a.watchdog_samples,
                "first_sample": a.first_watchdog_sample,
                "recoveries": a.watchdog_recoveries,
            },
            "plant_late": self.plant_late,
            "round_trip_ns": hist_json(&self.round_trip, self.ts_wall_ns),
            "publish_lateness_ns": hist_json(&self.publish_lateness, self.ts_wall_ns),
            "round_trip_segments_ns": {
                "to_controller": hist_json(&self.segments.to_controller, self.ts_wall_ns),
                "in_controller": hist_json(&self.segments.in_controller, self.ts_wall_ns),
                "to_plant": hist_json(&self.segments.to_plant, self.ts_wall_ns),
            },
            "dead_nodes_cleaned": self.dead_nodes_cleaned,
            "actuations_received": self.actuations_received,
            "every_actuation_counted": self.actuations_received == self.actuations_accepted + r.total(),
            "notifications": self.notifications,
            "notification_flood": self.notification_flood(),
            "controller_handshakes": self.controller_handshakes,
            "refused_handshakes": self.refused_handshakes,
            "take_overs": self.take_overs,
            "state_requests": self.state_requests,
            "foreign_subscribers": self.foreign_subscribers,
        })
    }

    /// One or two lines for stderr.
    pub fn summary(&self) -> String {
        let a = &self.actuator;
        let r = &self.rejections;
        let mut s = format!(
            "plant-process: loop `{}` session {:#x} {} ({}): {} / {} samples, {}; accepted {}, missed {}, clamps {}, rejected {}",
            self.loop_name,
            self.session,
            self.mode,
            self.wait,
            self.samples_published,
            if self.n_samples == shared_types::UNBOUNDED_SAMPLES { "unbounded".to_owned() } else { self.n_samples.to_string() },
            self.stop.as_str(),
            self.actuations_accepted,
            a.misses,
            a.clamps,
            r.total(),
        );
        if r.total() > 0 {
            s += &format!(
                " (stale {}, duplicate {}, future {}, wrong session {}, bad magic {}, bad version {}, bad fingerprint {}, wrong kind {}, invalid {}, foreign {}, malformed {})",
                r.stale, r.duplicate, r.future, r.wrong_session, r.bad_magic, r.bad_version,
                r.bad_fingerprint, r.wrong_kind, r.invalid, r.foreign, r.malformed
            );
        }
        if r.foreign > 0 {
            s += &format!(
                "\nplant-process: REFUSED {} actuation(s) from a process that did not hand-shake (first: pid {})",
                r.foreign,
                r.first_foreign_pid.unwrap_or(-1)
            );
        }
        if self.notification_flood() {
            s += &format!(
                "\nplant-process: NOTIFICATION FLOOD: {} notifications for {} actuations",
                self.notifications, self.actuations_received
            );
        }
        if !self.foreign_subscribers.is_empty() {
            s += &format!("\nplant-process: foreign subscriber(s) to the measurements: pid {:?}", self.foreign_subscribers);
        }
        if !self.round_trip.is_empty() {
            let us = |v: u64| v as f64 * 1e-3;
            s += &format!(
                "; round trip p50 {:.1} us, p99 {:.1} us, max {:.1} us",
                us(self.round_trip.value_at_quantile(0.5)),
                us(self.round_trip.value_at_quantile(0.99)),
                us(self.round_trip.max())
            );
        }
        if a.watchdog_activations > 0 {
            s += &format!(
                "\nplant-process: WATCHDOG engaged {} time(s), first at sample {}, {} sample(s) under watchdog, {} recovery(ies)",
                a.watchdog_activations,
                a.first_watchdog_sample.unwrap_or(0),
                a.watchdog_samples,
                a.watchdog_recoveries
            );
        }
        if let Some(e) = r.first_protocol_error {
            s += &format!("\nplant-process: first rejected actuation: {e}");
        }
        s
    }

    /// Write the JSON summary to `path` and the round-trip distribution next to it (`path` with
    /// the extension `.hgrm`). Returns the `.hgrm` path.
    pub fn write(&self, path: &Path) -> std::io::Result<PathBuf> {
        if let Some(dir) = path.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir)?;
            }
        }
        let mut text = serde_json::to_string_pretty(&self.to_json()).map_err(std::io::Error::other)?;
        text.push('\n');
        std::fs::write(path, text)?;
        let hgrm = hgrm_path(path);
        let mut f = std::fs::File::create(&hgrm)?;
        write_hgrm(&mut f, &self.round_trip, 1000.0)?;
        Ok(hgrm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejections_count_by_kind() {
        let mut r = Rejections::default();
        let e = ProtocolError::BadFingerprint { wire: shared_types::WireStruct::Actuation, expected: 1, got: 2 };
        r.count(&e);
        r.count(&ProtocolError::NonFinite { wire: shared_types::WireStruct::Actuation, field: "u", value: f64::NAN });
        assert_eq!((r.bad_fingerprint, r.invalid, r.total()), (1, 1, 2));
        assert_eq!(r.first_fingerprint_error, Some(e));
    }
}
