//! The rules of the `hybrid` wake-up (docs/protocol.md §4, "Wake-up"): how early to wake before
//! a sample's expected arrival (a margin that adapts to the observed wake-up lateness), how long
//! to poll, and when a sample is expected. Pure arithmetic on `CLOCK_MONOTONIC` nanoseconds plus
//! one timed sleep; no allocation.
//!
//! The margin rule: `margin = clamp(envelope + GUARD, MIN, cap)` with `cap = min(MAX, period/2)`
//! (at least `MIN`), where `envelope` is a peak hold of the recent wake-up lateness (how much
//! later than asked an absolute `clock_nanosleep` returned) that decays by `1/2^DECAY_SHIFT` of
//! itself per observation: one late wake-up raises the margin at once, and it comes back down
//! with a time constant of 2^DECAY_SHIFT observations (256: 0.26 s at 1 ms, 26 ms at 100 µs).
//! Every observation is clamped to `MAX` first, so the margin is bounded whatever the machine
//! does.
//!
//! The poll window after the expected arrival follows the same rule, fed with how late the
//! samples arrived after their expected instant (the sender's own lateness), and is capped at a
//! quarter of the period: `poll until = expected + min(clamp(arrival envelope + GUARD, MIN,
//! cap), period/4)`. So a waiter spins at most `3/4` of a period even on a machine that is late
//! all the time, and about `2 MIN` per sample on one that is punctual.

use crate::clock::{mono_ns, sleep_until_ns, spin_until_ns};

/// Added on top of the lateness envelope (the polling has to have started, not just the thread
/// to have woken).
pub const HYBRID_GUARD_NS: u64 = 10_000;
/// The smallest margin.
pub const HYBRID_MARGIN_MIN_NS: u64 = 20_000;
/// The largest margin (and the largest lateness an observation counts with).
pub const HYBRID_MARGIN_MAX_NS: u64 = 500_000;
/// The envelope loses `envelope >> DECAY_SHIFT` per observation.
pub const HYBRID_DECAY_SHIFT: u32 = 8;
/// The envelope before the first observation (a typical timer wake-up of a loaded VM).
pub const HYBRID_INITIAL_ENVELOPE_NS: u64 = 50_000;
/// Without a schedule (lockstep): poll this long from the start of the wait, then the event wait.
pub const HYBRID_UNSCHEDULED_POLL_NS: u64 = 50_000;

/// The adaptive wake-up margin of one hybrid waiter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AdaptiveMargin {
    envelope_ns: u64,
    /// Wake-ups observed so far.
    pub observations: u64,
    /// The largest lateness observed (before clamping).
    pub max_lateness_ns: u64,
}

impl Default for AdaptiveMargin {
    fn default() -> Self {
        Self::new()
    }
}

impl AdaptiveMargin {
    pub const fn new() -> Self {
        AdaptiveMargin { envelope_ns: HYBRID_INITIAL_ENVELOPE_NS, observations: 0, max_lateness_ns: 0 }
    }

    /// The largest margin for a loop of period `period_ns` (0 = no schedule): `min(MAX,
    /// period/2)`, at least `MIN` — the waiter sleeps through at least half of each period.
    pub const fn cap_ns(period_ns: u64) -> u64 {
        let half = if period_ns == 0 { HYBRID_MARGIN_MAX_NS } else { period_ns / 2 };
        let cap = if half < HYBRID_MARGIN_MAX_NS { half } else { HYBRID_MARGIN_MAX_NS };
        if cap < HYBRID_MARGIN_MIN_NS {
            HYBRID_MARGIN_MIN_NS
        } else {
            cap
        }
    }

    /// How long before the expected arrival to wake, for a loop of period `period_ns`.
    #[inline]
    pub fn margin_ns(&self, period_ns: u64) -> u64 {
        (self.envelope_ns + HYBRID_GUARD_NS).clamp(HYBRID_MARGIN_MIN_NS, Self::cap_ns(period_ns))
    }

    /// Record how late (ns) a timed sleep returned after the instant it asked for.
    #[inline]
    pub fn observe(&mut self, lateness_ns: u64) {
        self.max_lateness_ns = self.max_lateness_ns.max(lateness_ns);
        self.observations += 1;
        let x = lateness_ns.min(HYBRID_MARGIN_MAX_NS);
        let decayed = self.envelope_ns - (self.envelope_ns >> HYBRID_DECAY_SHIFT);
        self.envelope_ns = decayed.max(x);
    }

    /// The current lateness envelope (ns).
    pub fn envelope_ns(&self) -> u64 {
        self.envelope_ns
    }
}

/// When the polling of a hybrid wait starts and ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PollWindow {
    /// Sleep (absolute) until here; `<= now` means poll at once.
    pub wake_ns: u64,
    /// Poll until here, then the event wait.
    pub poll_end_ns: u64,
}

/// The window of a wait that starts at `now_ns` and must end by `deadline_ns`, for a sample
/// expected at `expected_ns` (`None`: no schedule — poll [`HYBRID_UNSCHEDULED_POLL_NS`] at once):
/// wake `margin` before it, poll until the `arrival` margin (capped at a quarter of the period)
/// after it.
pub fn poll_window(
    now_ns: u64,
    deadline_ns: u64,
    expected_ns: Option<u64>,
    period_ns: u64,
    margin: &AdaptiveMargin,
    arrival: &AdaptiveMargin,
) -> PollWindow {
    match expected_ns {
        None => PollWindow { wake_ns: now_ns, poll_end_ns: deadline_ns.min(now_ns.saturating_add(HYBRID_UNSCHEDULED_POLL_NS)) },
        Some(t) => {
            let after = arrival.margin_ns(period_ns);
            let after = if period_ns == 0 { after } else { after.min(period_ns / 4) };
            let wake = t.saturating_sub(margin.margin_ns(period_ns)).min(deadline_ns);
            PollWindow { wake_ns: wake, poll_end_ns: t.saturating_add(after).min(deadline_ns).max(now_ns.min(deadline_ns)) }
        }
    }
}

/// Sleep (absolute `clock_nanosleep`) until `wake_ns` if it is in the future, and feed the
/// lateness of the wake-up to `margin`. Returns `false` when a signal interrupted the sleep (the
/// caller checks its termination flag).
#[inline]
pub fn sleep_observed(wake_ns: u64, margin: &mut AdaptiveMargin) -> bool {
    if wake_ns <= mono_ns() {
        return true;
    }
    if !sleep_until_ns(wake_ns) {
        return false;
    }
    margin.observe(mono_ns().saturating_sub(wake_ns));
    true
}

/// Sleep until `margin` before `t_ns`, then spin to `t_ns` (the hybrid plant's own schedule).
/// Returns `false` when a signal interrupted the sleep.
#[inline]
pub fn sleep_then_spin(t_ns: u64, period_ns: u64, margin: &mut AdaptiveMargin) -> bool {
    if !sleep_observed(t_ns.saturating_sub(margin.margin_ns(period_ns)), margin) {
        return false;
    }
    spin_until_ns(t_ns);
    true
}

/// An early-biased estimate of an interval (the plant's expected round trip): falls at once to
/// a shorter observation, rises by 1/16 of the difference to a longer one, so the waiter wakes
/// for the fast answers and only polls a little longer for the slow ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LowEstimate {
    value_ns: Option<u64>,
}

impl LowEstimate {
    pub fn observe(&mut self, x_ns: u64) {
        self.value_ns = Some(match self.value_ns {
            None => x_ns,
            Some(v) if x_ns <= v => x_ns,
            Some(v) => v + ((x_ns - v) >> 4),
        });
    }
    pub fn get(&self) -> Option<u64> {
        self.value_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_margin_is_bounded_whatever_the_lateness() {
        let mut m = AdaptiveMargin::new();
        for x in [0, 1, 5_000_000, u64::MAX, 30_000, u64::MAX / 2] {
            m.observe(x);
            for period in [0, 1, 10_000, 100_000, 1_000_000, 10_000_000_000] {
                let v = m.margin_ns(period);
                assert!(v >= HYBRID_MARGIN_MIN_NS, "{v} below the minimum");
                assert!(v <= HYBRID_MARGIN_MAX_NS, "{v} above the maximum");
                assert!(v <= AdaptiveMargin::cap_ns(period));
                if period >= 2 * HYBRID_MARGIN_MIN_NS {
                    assert!(v <= period / 2, "margin {v} more than half of the period {period}");
                }
            }
        }
        assert_eq!(m.max_lateness_ns, u64::MAX);
        assert_eq!(m.observations, 6);
    }

    #[test]
    fn the_margin_rises_at_once_on_a_late_wake_up_and_decays_with_the_stated_time_constant() {
        let mut m = AdaptiveMargin::new();
        // Punctual wake-ups: the envelope decays geometrically from its initial value.
        for _ in 0..5000 {
            m.observe(1_000);
        }
        assert_eq!(m.envelope_ns(), 1_000, "decays down to the observations");
        assert_eq!(m.margin_ns(1_000_000), HYBRID_MARGIN_MIN_NS, "punctual wake-ups: the smallest margin");
        // One wake-up 200 µs late: the next margin covers it.
        m.observe(200_000);
        assert_eq!(m.margin_ns(1_000_000), 200_000 + HYBRID_GUARD_NS);
        // At 100 µs the same lateness is capped at half the period.
        assert_eq!(m.margin_ns(100_000), 50_000);
        // After 256 punctual wake-ups it has fallen by about 1/e (independent computation:
        // (1 - 1/256)^256 = 0.3672; the integer floor of each decrement keeps it < 256 ns higher).
        for _ in 0..256 {
            m.observe(1_000);
        }
        let expected = 200_000.0 * (1.0f64 - 1.0 / 256.0).powi(256);
        let got = m.envelope_ns() as f64;
        assert!(got >= expected - 1.0 && got < expected + 256.0, "envelope {got} vs {expected}");
        // And it keeps decaying to the floor.
        for _ in 0..5000 {
            m.observe(1_000);
        }
        assert!(m.envelope_ns() < 1_300);
    }

    #[test]
    fn the_poll_window_sleeps_until_the_margin_before_the_expected_arrival() {
        let m = AdaptiveMargin::new(); // envelope 50 µs: margin 60 µs
        let mut late = AdaptiveMargin::new();
        for _ in 0..5000 {
            late.observe(0);
        }
        late.observe(30_000); // arrivals up to 30 µs late: poll 40 µs after
        let w = poll_window(1_000_000, 3_000_000, Some(2_000_000), 1_000_000, &m, &late);
        assert_eq!(w, PollWindow { wake_ns: 2_000_000 - 60_000, poll_end_ns: 2_000_000 + 40_000 });
        // 100 µs period: the margin is capped at 50 µs, the poll after the expected arrival at 25 µs.
        let w = poll_window(1_000_000, 3_000_000, Some(2_000_000), 100_000, &m, &late);
        assert_eq!(w, PollWindow { wake_ns: 2_000_000 - 50_000, poll_end_ns: 2_000_000 + 25_000 });
        // Never past the deadline.
        let w = poll_window(1_000_000, 1_500_000, Some(2_000_000), 1_000_000, &m, &m);
        assert_eq!(w, PollWindow { wake_ns: 1_500_000, poll_end_ns: 1_500_000 });
        // Expected arrival already past: poll at once, until the poll window after it.
        let w = poll_window(5_000_000, 9_000_000, Some(2_000_000), 1_000_000, &m, &m);
        assert!(w.wake_ns <= 5_000_000);
        assert_eq!(w.poll_end_ns, 5_000_000);
        // No schedule: poll at once for the unscheduled window.
        let w = poll_window(1_000_000, 9_000_000, None, 0, &m, &m);
        assert_eq!(w, PollWindow { wake_ns: 1_000_000, poll_end_ns: 1_000_000 + HYBRID_UNSCHEDULED_POLL_NS });
    }

    #[test]
    fn the_low_estimate_falls_at_once_and_rises_slowly() {
        let mut e = LowEstimate::default();
        assert_eq!(e.get(), None);
        e.observe(10_000);
        assert_eq!(e.get(), Some(10_000));
        e.observe(26_000);
        assert_eq!(e.get(), Some(11_000));
        e.observe(4_000);
        assert_eq!(e.get(), Some(4_000));
    }

    #[test]
    fn a_sleep_observes_its_lateness_and_a_past_instant_does_not_sleep() {
        let mut m = AdaptiveMargin::new();
        assert!(sleep_observed(0, &mut m));
        assert_eq!(m.observations, 0);
        let t = mono_ns() + 200_000;
        assert!(sleep_observed(t, &mut m));
        assert!(mono_ns() >= t);
        assert_eq!(m.observations, 1);
        let t = mono_ns() + 300_000;
        assert!(sleep_then_spin(t, 1_000_000, &mut m));
        assert!(mono_ns() >= t);
    }
}
