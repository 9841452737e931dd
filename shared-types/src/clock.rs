//! `CLOCK_MONOTONIC` time stamps (comparable across the processes of one host) and absolute-time
//! waiting: sleep, spin, or sleep then spin the last stretch.

/// `CLOCK_MONOTONIC` in nanoseconds. No allocation, one vDSO call.
#[inline]
pub fn mono_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: valid pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleep until the absolute `CLOCK_MONOTONIC` instant `t_ns` (`clock_nanosleep` with
/// `TIMER_ABSTIME`, so no drift accumulates). Returns `false` if a signal interrupted the sleep
/// before `t_ns` (the caller checks its stop flag and calls again).
pub fn sleep_until_ns(t_ns: u64) -> bool {
    let ts = libc::timespec { tv_sec: (t_ns / 1_000_000_000) as libc::time_t, tv_nsec: (t_ns % 1_000_000_000) as libc::c_long };
    // SAFETY: valid pointers.
    let rc = unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, core::ptr::null_mut()) };
    rc == 0
}

/// Busy-wait until `t_ns`.
#[inline]
pub fn spin_until_ns(t_ns: u64) {
    while mono_ns() < t_ns {
        core::hint::spin_loop();
    }
}

/// Sleep until `t_ns - spin_margin_ns`, then spin to `t_ns` (precision of the spin, CPU cost of
/// the sleep). `spin_margin_ns = 0`: pure sleep; `u64::MAX`: pure spin. Returns `false` if a
/// signal interrupted the sleep part.
pub fn wait_until_ns(t_ns: u64, spin_margin_ns: u64) -> bool {
    let wake = t_ns.saturating_sub(spin_margin_ns);
    if wake > mono_ns() && !sleep_until_ns(wake) {
        return false;
    }
    spin_until_ns(t_ns);
    true
}

/// Set this thread's timer slack to 1 ns (default 50 µs), so that sleeps and `ppoll` time-outs
/// wake closer to their deadline. Returns whether the kernel accepted it.
pub fn minimise_timer_slack() -> bool {
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) == 0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_and_sleeps_to_the_deadline() {
        let t0 = mono_ns();
        let t = t0 + 2_000_000;
        assert!(wait_until_ns(t, 100_000));
        let t1 = mono_ns();
        assert!(t1 >= t, "woke {} ns early", t - t1);
        assert!(t1 - t < 5_000_000, "woke {} ns late", t1 - t);
    }
}
