//! SIGINT/SIGTERM → a flag polled by the loops (no allocation, async-signal-safe handler).

use core::sync::atomic::{AtomicI32, Ordering};

static TERMINATION_SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_termination(sig: libc::c_int) {
    TERMINATION_SIGNAL.store(sig, Ordering::SeqCst);
}

/// Install handlers for SIGINT and SIGTERM that only set a flag (no `SA_RESTART`, so blocking
/// sleeps return early). Call once at start-up. iceoryx2 nodes created by
/// [`crate::transport`] do not install their own handlers.
pub fn install_termination_handler() -> std::io::Result<()> {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: zeroed sigaction is a valid initial value; the handler is async-signal-safe.
        unsafe {
            let mut sa: libc::sigaction = core::mem::zeroed();
            sa.sa_sigaction = on_termination as *const () as usize;
            libc::sigemptyset(&mut sa.sa_mask);
            sa.sa_flags = 0;
            if libc::sigaction(sig, &sa, core::ptr::null_mut()) != 0 {
                return Err(std::io::Error::last_os_error());
            }
        }
    }
    Ok(())
}

/// The signal number that requested termination, if any.
#[inline]
pub fn termination_requested() -> Option<i32> {
    match TERMINATION_SIGNAL.load(Ordering::Relaxed) {
        0 => None,
        s => Some(s),
    }
}

/// Request termination from within the process (tests, give-up paths).
pub fn request_termination(sig: i32) {
    TERMINATION_SIGNAL.store(sig, Ordering::SeqCst);
}
