//! The plant's clock on the controller's side (docs/protocol.md §12, "Clocks").
//!
//! Every stamp and deadline a plant sends is its own `CLOCK_MONOTONIC`. On one host (iceoryx2)
//! that is the controller's clock too. Over Zenoh the plant may run on another machine, whose
//! monotonic clock counts from its own boot: its deadlines mean nothing on ours until translated.
//! The translation is the offset `ours − theirs` estimated as the lower envelope of
//! `received − stamped` over the samples (the estimate of NTP's minimum-delay filter, without a
//! reply): it is the true offset plus the smallest one-way delay seen, so a translated deadline
//! is at most that delay late, never early by more than the clocks drifted since. The envelope may
//! rise by [`DRIFT_PPM`] of the time elapsed (two quartz clocks drift apart by tens of ppm), so
//! it follows a drifting pair instead of keeping a stale minimum.

/// How fast the envelope may rise: parts per million of the time elapsed between samples.
pub const DRIFT_PPM: u64 = 100;

/// The plant's clock as seen from here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlantClock {
    /// The plant shares this host's clock (iceoryx2): no translation.
    same_host: bool,
    /// `ours − theirs` (ns), once a sample was seen.
    offset_ns: Option<i64>,
    /// Our time at the last sample (for the drift allowance).
    last_recv_ns: u64,
}

impl PlantClock {
    /// The clock of a plant on this host (`same_host`) or possibly another one.
    pub fn new(same_host: bool) -> PlantClock {
        PlantClock { same_host, offset_ns: None, last_recv_ns: 0 }
    }

    /// A message stamped `stamp_ns` by the plant was received at `recv_ns` (ours).
    #[inline]
    pub fn observe(&mut self, stamp_ns: u64, recv_ns: u64) {
        if self.same_host || stamp_ns == 0 {
            return;
        }
        let sample = recv_ns as i64 - stamp_ns as i64;
        let allowed = |o: i64| o + (recv_ns.saturating_sub(self.last_recv_ns).saturating_mul(DRIFT_PPM) / 1_000_000) as i64;
        self.offset_ns = Some(match self.offset_ns {
            Some(o) => sample.min(allowed(o)),
            None => sample,
        });
        self.last_recv_ns = recv_ns;
    }

    /// The plant's instant `t_ns` on our clock (0 — "no deadline" — stays 0; before any sample
    /// from another host: unchanged).
    #[inline]
    pub fn local(&self, t_ns: u64) -> u64 {
        match (t_ns, self.offset_ns) {
            (0, _) | (_, None) => t_ns,
            (t, Some(o)) => (t as i64).saturating_add(o).max(1) as u64,
        }
    }

    /// The current estimate (`ours − theirs`, ns), `None` on one host or before a sample.
    pub fn offset_ns(&self) -> Option<i64> {
        self.offset_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plant whose clock runs 5 s behind ours, messages taking 200 µs to 1.2 ms: the estimate
    /// is the offset plus the smallest delay seen, a translated deadline is never early and late
    /// by at most that delay.
    #[test]
    fn another_hosts_deadlines_are_translated_by_the_lower_envelope() {
        let offset = 5_000_000_000i64;
        let mut c = PlantClock::new(false);
        let delays = [1_200_000u64, 400_000, 900_000, 200_000, 700_000, 1_000_000];
        for (i, d) in delays.iter().enumerate() {
            let theirs = 1_000_000_000 + i as u64 * 10_000_000;
            c.observe(theirs, (theirs as i64 + offset) as u64 + d);
        }
        // the minimum delay (200 µs), plus what the drift allowance let it rise since (100 ppm of
        // the 20.8 ms between its reception and the last one: 2.08 µs)
        let o = c.offset_ns().unwrap();
        assert!(o >= offset + 200_000 && o <= offset + 202_100, "{o}");
        let deadline_theirs = 2_000_000_000u64;
        let local = c.local(deadline_theirs) as i64;
        let truth = deadline_theirs as i64 + offset;
        assert!(local >= truth && local - truth <= 202_100, "{local} vs {truth}");
        assert_eq!(c.local(0), 0, "no deadline stays no deadline");
    }

    /// The envelope follows a plant clock that runs slower than ours (the offset grows by 50 ppm)
    /// instead of keeping the first minimum; on one host nothing is translated.
    #[test]
    fn the_envelope_follows_drift_and_one_host_is_untranslated() {
        let mut c = PlantClock::new(false);
        let mut last = 0;
        for i in 0..10_000u64 {
            let ours = 1_000_000_000 + i * 1_000_000; // 1 ms apart
            let drift = (i * 1_000_000) * 50 / 1_000_000; // 50 ppm of the time elapsed
            let theirs = ours - 3_000_000 - drift;
            c.observe(theirs, ours + 100_000);
            last = 3_000_000 + drift + 100_000;
        }
        let o = c.offset_ns().unwrap() as u64;
        assert!(o <= last && last - o <= 60_000, "the estimate {o} lags the true {last} by more than 60 µs");

        let mut same = PlantClock::new(true);
        same.observe(10, 1_000_000);
        assert_eq!((same.local(12_345), same.offset_ns()), (12_345, None));
    }
}
