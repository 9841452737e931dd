//! The machine's own wake-up floor, measured the way `cyclictest` does: a thread on the
//! controller's core, under the same scheduling policy as the loop, sleeps on an absolute
//! `clock_nanosleep` deadline every `Ts_wall` and records how late it woke; a companion thread
//! does the same, in phase, on the plant's core (so with both processes on one core the floor
//! includes their contention, as the loop does). No software loop can answer earlier than the
//! machine wakes it, so the loop's misses are read against the floor's late wake-ups of the
//! same window.

use hdrhistogram::Histogram;
use shared_types::clock::{mono_ns, sleep_until_ns};
use std::time::Duration;

/// What the floor measurement found.
#[derive(Debug, Clone)]
pub struct Floor {
    /// Wake-up lateness (ns).
    pub lateness: Histogram<u64>,
    /// Wake-ups later than the deadline (the same deadline as the loop's misses).
    pub late_wakeups: u64,
    /// The real-time set-up the measuring thread got (as the loop reports its own).
    pub rt: String,
    /// The cores of the measuring thread (the controller's) and of its companion (the plant's).
    pub cpus: (usize, usize),
    /// Late wake-ups of the companion thread.
    pub companion_late_wakeups: u64,
    /// Cycles in which either thread woke late: a round trip needs both processes awake in
    /// time, so this is the floor the loop's misses are read against.
    pub late_cycles_either: u64,
}

impl Floor {
    /// The figures of the JSON record: `p50_ns, p99_ns, p999_ns, max_ns, late_wakeups`.
    pub fn to_json(&self) -> serde_json::Value {
        let h = &self.lateness;
        serde_json::json!({
            "p50_ns": h.value_at_quantile(0.5),
            "p99_ns": h.value_at_quantile(0.99),
            "p999_ns": h.value_at_quantile(0.999),
            "max_ns": h.max(),
            "late_wakeups": self.late_wakeups,
            "cycles": h.len(),
            "rt": self.rt,
            "cpus": [self.cpus.0, self.cpus.1],
            "companion_late_wakeups": self.companion_late_wakeups,
            "late_cycles_either": self.late_cycles_either,
        })
    }
}

/// `cycles` timed sleeps of `ts_wall` on `cpus.0` (reported) and, in phase, on `cpus.1` (its
/// late wake-ups counted), under SCHED_FIFO `fifo` (when given and permitted), counting
/// wake-ups later than `deadline`. Stops early on SIGINT/SIGTERM.
pub fn measure(ts_wall: Duration, cycles: usize, deadline: Duration, cpus: (usize, usize), fifo: Option<i32>) -> Floor {
    let period = ts_wall.as_nanos() as u64;
    let deadline = deadline.as_nanos() as u64;
    let t0 = mono_ns() + period.max(1_000_000);
    let sleeper = move |cpu: usize| {
        std::thread::spawn(move || {
            let rt = shared_types::rt::setup(Some(cpu), fifo, false).to_string();
            let (lateness, late) = timed_sleeps(t0, period, cycles, deadline);
            (lateness, late, rt)
        })
    };
    let main = sleeper(cpus.0);
    let companion = sleeper(cpus.1);
    let (lateness, main_late, rt) = main.join().expect("the floor thread does not panic");
    let (_, companion_late, _) = companion.join().expect("the floor thread does not panic");
    Floor {
        lateness,
        late_wakeups: main_late.count(),
        rt,
        cpus,
        companion_late_wakeups: companion_late.count(),
        late_cycles_either: main_late.union_count(&companion_late),
    }
}

/// Which cycles of one floor thread woke late: one bit per cycle, far less than the trace row
/// the loop itself keeps per step.
struct LateCycles(Vec<u64>);

impl LateCycles {
    fn new(cycles: usize) -> Self {
        LateCycles(vec![0; cycles.div_ceil(64)])
    }
    fn mark(&mut self, k: usize) {
        self.0[k / 64] |= 1 << (k % 64);
    }
    fn count(&self) -> u64 {
        self.0.iter().map(|w| u64::from(w.count_ones())).sum()
    }
    /// Cycles late in `self` or in `other` (the same cycle counted once).
    fn union_count(&self, other: &LateCycles) -> u64 {
        self.0.iter().zip(&other.0).map(|(a, b)| u64::from((a | b).count_ones())).sum()
    }
}

/// The timed-sleep loop of one floor thread: its lateness histogram and late cycles.
fn timed_sleeps(t0: u64, period: u64, cycles: usize, deadline: u64) -> (Histogram<u64>, LateCycles) {
    let mut lateness = shared_types::hgrm::latency_histogram();
    let mut late = LateCycles::new(cycles);
    for k in 0..cycles {
        if shared_types::signal::termination_requested().is_some() {
            break;
        }
        let target = t0 + k as u64 * period;
        while !sleep_until_ns(target) && shared_types::signal::termination_requested().is_none() {}
        let woke = mono_ns().saturating_sub(target);
        lateness.saturating_record(woke.max(1));
        if woke > deadline {
            late.mark(k);
        }
    }
    (lateness, late)
}

/// CPU time (user + system) of this process and of its reaped children, in ns.
pub fn cpu_times() -> (u64, u64) {
    let get = |who| {
        // SAFETY: getrusage writes into the zeroed struct.
        let mut u: libc::rusage = unsafe { core::mem::zeroed() };
        unsafe { libc::getrusage(who, &mut u) };
        let tv = |t: libc::timeval| t.tv_sec as u64 * 1_000_000_000 + t.tv_usec as u64 * 1000;
        tv(u.ru_utime) + tv(u.ru_stime)
    };
    (get(libc::RUSAGE_SELF), get(libc::RUSAGE_CHILDREN))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cycle_late_on_both_cores_counts_once() {
        let (mut a, mut b) = (LateCycles::new(130), LateCycles::new(130));
        for k in [0, 63, 64, 129] {
            a.mark(k);
        }
        for k in [63, 65, 129] {
            b.mark(k);
        }
        assert_eq!((a.count(), b.count()), (4, 3));
        assert_eq!(a.union_count(&b), 5, "0, 63, 64, 65, 129");
    }

    #[test]
    fn the_floor_counts_every_cycle_and_no_wake_up_is_early() {
        let f = measure(Duration::from_millis(1), 50, Duration::from_millis(10), (0, 0), None);
        assert_eq!(f.lateness.len(), 50);
        assert!(f.companion_late_wakeups <= 50);
        assert_eq!(f.to_json()["cpus"], serde_json::json!([0, 0]));
        assert!(f.lateness.min() >= 1, "lateness is recorded as >= 1 ns");
        assert!(f.late_wakeups <= 50);
        assert!(f.late_cycles_either >= f.late_wakeups.max(f.companion_late_wakeups));
        assert!(f.late_cycles_either <= f.late_wakeups + f.companion_late_wakeups);
        let (me, _) = cpu_times();
        assert!(me > 0);
    }
}
