//! The plant's actuator: hard-limit clamp (defence in depth), hold on a missing actuation, and
//! the watchdog that ramps to a safe input after too many consecutive misses.

use shared_types::{measurement_flags, InputSource};
use shared_types::{Bounds, Limits};

/// A clamp larger than this is counted (smaller ones are solver round-off).
pub const CLAMP_TOLERANCE: f64 = 1e-9;

/// What the actuator applies over the next interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Applied {
    pub u: f64,
    pub source: InputSource,
    /// `measurement_flags` bits describing this input (`CLAMPED`, `DEADLINE_MISS`,
    /// `WATCHDOG_ACTIVE`).
    pub flags: u32,
}

/// Counters of the actuator.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ActuatorStats {
    /// Controller inputs clamped by more than [`CLAMP_TOLERANCE`].
    pub clamps: u64,
    /// Largest clamp `|u_cmd - u_applied|`.
    pub max_clamp: f64,
    /// Samples without a valid actuation by the deadline.
    pub misses: u64,
    /// Longest run of consecutive misses.
    pub max_consecutive_misses: u32,
    /// Times the watchdog engaged.
    pub watchdog_activations: u64,
    /// Samples (intervals) under watchdog control.
    pub watchdog_samples: u64,
    /// The sample whose interval the watchdog first controlled.
    pub first_watchdog_sample: Option<u64>,
    /// Times the controller took over again after the watchdog.
    pub watchdog_recoveries: u64,
}

/// The actuator state machine.
#[derive(Debug, Clone)]
pub struct Actuator {
    limits: Bounds,
    safe_input: f64,
    watchdog_misses: u32,
    u_prev: f64,
    consecutive_misses: u32,
    watchdog_active: bool,
    pub stats: ActuatorStats,
}

impl Actuator {
    /// `u_initial` (= `u_ss`) must be within the magnitude limits; `safe_input` is clamped to
    /// them. `watchdog_misses = 0` disables the watchdog (misses hold the input forever).
    pub fn new(limits: &Limits, u_initial: f64, safe_input: f64, watchdog_misses: u32) -> Result<Self, String> {
        limits.validate().map_err(|e| e.to_string())?;
        limits.validate_initial_input(u_initial).map_err(|e| format!("outside the actuator limits: {e}"))?;
        let limits = limits.bounds();
        if !safe_input.is_finite() {
            return Err(format!("safe input {safe_input} must be finite"));
        }
        Ok(Actuator {
            limits,
            safe_input: safe_input.max(limits.u_min).min(limits.u_max),
            watchdog_misses,
            u_prev: u_initial,
            consecutive_misses: 0,
            watchdog_active: false,
            stats: ActuatorStats::default(),
        })
    }

    /// The input applied over the last interval.
    pub fn u_prev(&self) -> f64 {
        self.u_prev
    }

    /// Consecutive samples without a valid actuation.
    pub fn consecutive_misses(&self) -> u32 {
        self.consecutive_misses
    }

    /// The safe input actually targeted (after the magnitude clamp).
    pub fn safe_input(&self) -> f64 {
        self.safe_input
    }

    #[cfg(test)]
    pub fn watchdog_active(&self) -> bool {
        self.watchdog_active
    }

    /// A valid actuation `u_cmd` arrived for sample `k`: clamp and apply it.
    #[inline]
    pub fn on_actuation(&mut self, u_cmd: f64) -> Applied {
        if self.watchdog_active {
            self.watchdog_active = false;
            self.stats.watchdog_recoveries += 1;
        }
        self.consecutive_misses = 0;
        let u = self.limits.clamp_input(u_cmd, self.u_prev);
        let mut flags = 0;
        let d = (u - u_cmd).abs();
        if d > CLAMP_TOLERANCE {
            self.stats.clamps += 1;
            flags |= measurement_flags::CLAMPED;
        }
        if d > self.stats.max_clamp {
            self.stats.max_clamp = d;
        }
        self.u_prev = u;
        Applied { u, source: InputSource::Controller, flags }
    }

    /// No valid actuation for sample `k` by the deadline: hold, or (from the
    /// `watchdog_misses`-th consecutive miss on) ramp towards the safe input at the rate limit.
    #[inline]
    pub fn on_miss(&mut self, k: u64) -> Applied {
        self.stats.misses += 1;
        self.consecutive_misses = self.consecutive_misses.saturating_add(1);
        self.stats.max_consecutive_misses = self.stats.max_consecutive_misses.max(self.consecutive_misses);
        let mut flags = measurement_flags::DEADLINE_MISS;
        if self.watchdog_misses > 0 && self.consecutive_misses >= self.watchdog_misses {
            if !self.watchdog_active {
                self.watchdog_active = true;
                self.stats.watchdog_activations += 1;
                if self.stats.first_watchdog_sample.is_none() {
                    self.stats.first_watchdog_sample = Some(k);
                }
            }
            self.stats.watchdog_samples += 1;
            let u = self.limits.clamp_input(self.safe_input, self.u_prev);
            self.u_prev = u;
            flags |= measurement_flags::WATCHDOG_ACTIVE;
            Applied { u, source: InputSource::Watchdog, flags }
        } else {
            Applied { u: self.u_prev, source: InputSource::Held, flags }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits { u_min: Some(-1.2), u_max: Some(1.2), du_min: Some(-0.5), du_max: Some(0.5), y_min: None, y_max: None }
    }

    #[test]
    fn clamps_magnitude_and_rate_and_counts() {
        let mut a = Actuator::new(&limits(), 0.0, 0.0, 3).unwrap();
        let x = a.on_actuation(0.3);
        assert_eq!((x.u, x.flags), (0.3, 0));
        let x = a.on_actuation(2.0); // rate: 0.3 + 0.5
        assert_eq!(x.u, 0.8);
        assert_eq!(x.flags, measurement_flags::CLAMPED);
        let x = a.on_actuation(2.0); // magnitude
        assert_eq!(x.u, 1.2);
        assert_eq!(a.stats.clamps, 2);
        let x = a.on_actuation(1.2 + 1e-12); // round-off: clamped, not counted
        assert_eq!(x.u, 1.2);
        assert_eq!(a.stats.clamps, 2);
    }

    #[test]
    fn watchdog_holds_then_ramps_at_the_rate_limit_then_recovers() {
        let mut a = Actuator::new(&limits(), 0.0, -1.0, 3).unwrap();
        a.on_actuation(0.5);
        a.on_actuation(1.0);
        assert_eq!(a.on_miss(2).source, InputSource::Held);
        assert_eq!(a.on_miss(3).u, 1.0);
        let r: Vec<f64> = (4..9).map(|k| a.on_miss(k).u).collect();
        assert_eq!(r, vec![0.5, 0.0, -0.5, -1.0, -1.0]);
        assert!(a.watchdog_active());
        assert_eq!(a.stats.watchdog_activations, 1);
        assert_eq!(a.stats.first_watchdog_sample, Some(4));
        assert_eq!(a.stats.watchdog_samples, 5);
        let x = a.on_actuation(0.2); // rate limited from -1.0
        assert_eq!(x.u, -0.5);
        assert_eq!(x.source, InputSource::Controller);
        assert!(!a.watchdog_active());
        assert_eq!(a.stats.watchdog_recoveries, 1);
        assert_eq!(a.stats.misses, 7);
        assert_eq!(a.stats.max_consecutive_misses, 7);
    }

    #[test]
    fn disabled_watchdog_holds_forever_and_unlimited_rate_jumps() {
        let mut a = Actuator::new(&limits(), 0.5, 0.0, 0).unwrap();
        for k in 0..20 {
            assert_eq!(a.on_miss(k).u, 0.5);
        }
        let mut a = Actuator::new(&Limits::default(), 3.0, 0.0, 1).unwrap();
        assert_eq!(a.on_miss(0).u, 0.0);
    }

    #[test]
    fn refuses_inconsistent_set_up() {
        assert!(Actuator::new(&limits(), 2.0, 0.0, 3).unwrap_err().contains("outside"));
        let bad = Limits { du_min: Some(0.1), ..limits() };
        assert!(Actuator::new(&bad, 0.0, 0.0, 3).is_err());
        // safe input clamped to the magnitude limits
        assert_eq!(Actuator::new(&limits(), 0.0, 5.0, 3).unwrap().safe_input(), 1.2);
    }
}
