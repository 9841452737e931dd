//! Real-time set-up of a loop process: pin to a core, SCHED_FIFO, locked memory. Each call says
//! clearly whether it was permitted (on shared machines `ulimit -l` is small and SCHED_FIFO is
//! often refused); nothing here is fatal.

use std::fmt;

/// What the real-time set-up achieved.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtStatus {
    pub cpu: Option<Result<usize, String>>,
    pub fifo: Option<Result<i32, String>>,
    pub mlock: Option<Result<(), String>>,
}

impl fmt::Display for RtStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = Vec::new();
        match &self.cpu {
            Some(Ok(c)) => parts.push(format!("pinned to CPU {c}")),
            Some(Err(e)) => parts.push(format!("CPU pinning refused ({e})")),
            None => parts.push("not pinned".to_owned()),
        }
        match &self.fifo {
            Some(Ok(p)) => parts.push(format!("SCHED_FIFO priority {p}")),
            Some(Err(e)) => parts.push(format!("SCHED_FIFO refused ({e})")),
            None => parts.push("SCHED_OTHER".to_owned()),
        }
        match &self.mlock {
            Some(Ok(())) => parts.push("memory locked".to_owned()),
            Some(Err(e)) => parts.push(format!("mlockall refused ({e})")),
            None => parts.push("memory not locked".to_owned()),
        }
        f.write_str(&parts.join(", "))
    }
}

fn last_error() -> String {
    std::io::Error::last_os_error().to_string()
}

/// Pin the calling thread (and what it spawns later) to one CPU.
pub fn pin_to_cpu(cpu: usize) -> Result<usize, String> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes within it.
    unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        if cpu >= libc::CPU_SETSIZE as usize {
            return Err(format!("CPU {cpu} is out of range"));
        }
        libc::CPU_SET(cpu, &mut set);
        if libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(last_error());
        }
    }
    Ok(cpu)
}

/// Switch the calling thread to SCHED_FIFO at `priority` (1..=99).
pub fn set_fifo(priority: i32) -> Result<i32, String> {
    let param = libc::sched_param { sched_priority: priority };
    // SAFETY: plain syscall with a valid parameter struct.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        return Err(last_error());
    }
    Ok(priority)
}

/// Lock all current and future pages in memory.
pub fn lock_memory() -> Result<(), String> {
    // SAFETY: plain syscall.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: valid out-pointer.
        unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim) };
        return Err(format!("{}; RLIMIT_MEMLOCK = {} bytes", last_error(), lim.rlim_cur));
    }
    Ok(())
}

/// The SCHED_FIFO priority a `hybrid` real-time loop asks for when none is given: it spins only
/// around its samples and sleeps the rest of the period, so a FIFO policy is not throttled by the
/// kernel (`sched_rt_runtime_us`), unlike a busy-polling one (docs/protocol.md §4).
pub const HYBRID_FIFO_PRIORITY: i32 = 50;

/// The SCHED_FIFO priority to ask for: `requested`, else [`HYBRID_FIFO_PRIORITY`] for a hybrid
/// wait in real time, else none. Refusal is reported by [`setup`], never fatal.
pub fn fifo_for(wait: crate::transport::WaitStrategy, realtime: bool, requested: Option<i32>) -> Option<i32> {
    requested.or((realtime && wait == crate::transport::WaitStrategy::Hybrid).then_some(HYBRID_FIFO_PRIORITY))
}

/// The wake-up strategy of a loop that does not name one: `hybrid` in real time (its latency
/// is near busy-polling's at a small share of its CPU, with no more deadline misses than the
/// event wait: README, "Hybrid wake-up against spin and event"), `event` in lockstep (no
/// schedule to sleep on: the hybrid wait would only poll 50 µs before blocking).
pub fn default_wait(realtime: bool) -> crate::transport::WaitStrategy {
    if realtime {
        crate::transport::WaitStrategy::Hybrid
    } else {
        crate::transport::WaitStrategy::Event
    }
}

/// Whether the calling thread and process `peer` (its main thread) may each run on exactly one
/// CPU, the same one: then a waiter that polls for its peer only keeps it from running (under
/// SCHED_FIFO it never yields), so the hybrid wait blocks instead (docs/protocol.md §4). `false`
/// when either affinity cannot be read. Two syscalls: at a hand-shake, not per sample.
pub fn shares_single_cpu_with(peer: i32) -> bool {
    fn single_cpu(pid: libc::pid_t) -> Option<usize> {
        // SAFETY: a zeroed cpu_set_t is valid; sched_getaffinity writes within it.
        let set = unsafe {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            if libc::sched_getaffinity(pid, core::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
                return None;
            }
            set
        };
        // SAFETY: CPU_COUNT and CPU_ISSET only read the set.
        if unsafe { libc::CPU_COUNT(&set) } != 1 {
            return None;
        }
        (0..libc::CPU_SETSIZE as usize).find(|&c| unsafe { libc::CPU_ISSET(c, &set) })
    }
    peer > 0 && matches!((single_cpu(0), single_cpu(peer)), (Some(a), Some(b)) if a == b)
}

/// How many CPUs the calling thread may run on (`sched_getaffinity`); `None` when unreadable.
pub fn allowed_cpus() -> Option<usize> {
    // SAFETY: a zeroed cpu_set_t is valid; sched_getaffinity writes within it; CPU_COUNT reads it.
    unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        if libc::sched_getaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return None;
        }
        Some(libc::CPU_COUNT(&set) as usize)
    }
}

/// Why a loop must not busy-poll on both sides (`None`: it may): with `wait = spin` both
/// processes poll without ever yielding, so when they are pinned to the same CPU
/// (`controller_cpu == plant_cpu`), or neither is pinned and only one CPU is allowed
/// (`allowed_cpus == Some(1)`), each one spins through the other's time slice and (almost)
/// every sample misses its deadline (measured: 20 000 misses in 20 000 samples at 1 ms;
/// docs/protocol.md §4, "One CPU for both"). `hybrid` and `event` sleep between samples and
/// are fine there.
pub fn spin_on_one_cpu(
    wait: crate::transport::WaitStrategy,
    controller_cpu: Option<usize>,
    plant_cpu: Option<usize>,
    allowed_cpus: Option<usize>,
) -> Option<String> {
    if wait != crate::transport::WaitStrategy::Spin {
        return None;
    }
    match (controller_cpu, plant_cpu) {
        (Some(c), Some(p)) if c == p => Some(format!(
            "--wait spin with the controller and the plant both on CPU {c}: two busy-polling processes on one CPU starve \
             each other (nearly every sample misses its deadline); use --wait hybrid or event, or pin them to different CPUs"
        )),
        (None, None) if allowed_cpus == Some(1) => Some(
            "--wait spin on a machine (or affinity mask) with a single CPU: two busy-polling processes on one CPU starve \
             each other (nearly every sample misses its deadline); use --wait hybrid or event"
                .to_owned(),
        ),
        _ => None,
    }
}

/// Apply what is asked; report what was achieved.
pub fn setup(cpu: Option<usize>, fifo: Option<i32>, mlock: bool) -> RtStatus {
    RtStatus { cpu: cpu.map(pin_to_cpu), fifo: fifo.map(set_fifo), mlock: mlock.then(lock_memory) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pinning_to_cpu_0_works_and_refusals_are_reported_not_fatal() {
        // Run in a thread so the test harness's own threads are unaffected.
        let s = std::thread::spawn(|| setup(Some(0), Some(10), false)).join().unwrap();
        assert_eq!(s.cpu, Some(Ok(0)));
        // SCHED_FIFO may or may not be permitted here; either way it is reported.
        assert!(s.fifo.is_some());
        assert!(!s.to_string().is_empty());
        assert!(pin_to_cpu(100_000).is_err());
    }

    #[test]
    fn a_thread_pinned_to_one_cpu_shares_it_with_itself_and_with_no_stranger() {
        let (pinned, unknown, invalid) = std::thread::spawn(move || {
            pin_to_cpu(0).unwrap();
            // This thread's own tid is pinned to CPU 0; the process's main thread may not be.
            let tid = unsafe { libc::gettid() };
            (shares_single_cpu_with(tid), shares_single_cpu_with(i32::MAX), shares_single_cpu_with(0))
        })
        .join()
        .unwrap();
        assert!(pinned);
        assert!(!unknown, "no such process");
        assert!(!invalid);
    }

    #[test]
    fn real_time_loops_default_to_hybrid_and_lockstep_ones_to_event() {
        use crate::transport::WaitStrategy::*;
        assert_eq!(default_wait(true), Hybrid);
        assert_eq!(default_wait(false), Event);
    }

    #[test]
    fn busy_polling_is_refused_only_when_both_processes_share_one_cpu() {
        use crate::transport::WaitStrategy::*;
        let refused = spin_on_one_cpu(Spin, Some(1), Some(1), Some(2)).expect("same CPU: refused");
        assert!(refused.contains("--wait spin") && refused.contains("CPU 1") && refused.contains("hybrid"), "{refused}");
        assert!(spin_on_one_cpu(Spin, None, None, Some(1)).is_some_and(|r| r.contains("single CPU")));
        assert_eq!(spin_on_one_cpu(Spin, Some(1), Some(0), Some(2)), None, "separate CPUs");
        assert_eq!(spin_on_one_cpu(Spin, None, None, Some(2)), None, "two CPUs, unpinned");
        assert_eq!(spin_on_one_cpu(Spin, None, None, None), None, "affinity unknown: not refused");
        assert_eq!(spin_on_one_cpu(Spin, Some(0), None, Some(1)), None, "only one side pinned: not known to share");
        for w in [Event, Hybrid] {
            assert_eq!(spin_on_one_cpu(w, Some(1), Some(1), Some(1)), None, "{w} sleeps between samples");
        }
        assert!(allowed_cpus().is_some_and(|n| n >= 1));
    }

    #[test]
    fn a_hybrid_real_time_loop_asks_for_fifo_unless_told_otherwise() {
        use crate::transport::WaitStrategy::*;
        assert_eq!(fifo_for(Hybrid, true, None), Some(HYBRID_FIFO_PRIORITY));
        assert_eq!(fifo_for(Hybrid, true, Some(7)), Some(7));
        assert_eq!(fifo_for(Hybrid, false, None), None);
        assert_eq!(fifo_for(Spin, true, None), None);
        assert_eq!(fifo_for(Event, true, Some(3)), Some(3));
    }
}
