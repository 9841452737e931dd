//! Support for tests that run real processes over real iceoryx2 services.

/// Holds the machine-wide lock that serialises tests running two busy processes (the machines
/// have 2 cores): every such test, in any test binary of the workspace, takes it first.
pub struct ProcessTestLock {
    _file: std::fs::File,
}

/// Block until this test may run its processes; released when the guard is dropped.
pub fn process_test_lock() -> ProcessTestLock {
    use std::os::fd::AsRawFd;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(std::env::temp_dir().join("madrpc-real-process-tests.lock"))
        .expect("open the process-test lock file");
    // SAFETY: valid fd; blocks until the lock is ours; released when the file is closed.
    assert_eq!(unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX) }, 0, "flock");
    ProcessTestLock { _file: file }
}
