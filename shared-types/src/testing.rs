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

use crate::clock::mono_ns;
use crate::transport::{ControllerPorts, Received, WaitStrategy};
use crate::{encode_name, Actuation, ControllerHello, Header, LoopName, Measurement, MessageKind, PlantHello};

/// A minimal controller for plant tests: connects, says hello, and answers measurements with
/// whatever input the test chooses (path `law`). Panics with a clear message on time-outs.
pub struct MinimalController {
    pub ports: ControllerPorts,
    pub hello: PlantHello,
    seq: u64,
}

impl MinimalController {
    /// Open the controller side of `loop_name` and wait (20 s) for the plant's hello.
    pub fn connect(loop_name: &LoopName, wait: WaitStrategy) -> MinimalController {
        let ports =
            ControllerPorts::open_named(loop_name, &format!("test-ctrl-{}", std::process::id()), wait).expect("open controller ports");
        let hello = ports
            .plant_hello
            .poll_until(mono_ns() + 20_000_000_000, |_| true, || false)
            .expect("poll the plant hello")
            .sample()
            .expect("no PlantHello within 20 s");
        hello.check().expect("the plant's hello is invalid");
        MinimalController { ports, hello, seq: 0 }
    }

    /// Send a ControllerHello for the plant's session, after `tamper` had its way with it.
    pub fn say_hello(&self, tamper: impl FnOnce(&mut ControllerHello)) {
        let mut ch = ControllerHello {
            header: Header::new(MessageKind::ControllerHello, self.hello.header.session, 0, mono_ns()),
            pid: std::process::id(),
            wait: self.ports.measurement.strategy().code(),
            controller: encode_name("test"),
            flags: 0,
            _reserved0: 0,
        };
        tamper(&mut ch);
        self.ports.controller_hello.send(&ch).expect("send the controller hello");
    }

    /// The next measurement (checked), or a panic after 20 s.
    pub fn next(&self) -> Measurement {
        match self.ports.measurement.receive_until_with(mono_ns() + 20_000_000_000, |_, _| true).expect("receive") {
            Received::Sample { value, .. } => {
                value.check().expect("invalid measurement");
                value
            }
            Received::TimedOut => panic!("no measurement within 20 s"),
        }
    }

    /// Answer measurement `m` with input `u`.
    pub fn answer(&mut self, m: &Measurement, u: f64) {
        let a = Actuation {
            header: Header::new(MessageKind::Actuation, self.hello.header.session, self.seq, mono_ns()),
            answers_seq: m.header.seq,
            u,
            recv_ns: mono_ns(),
            compute_ns: 0,
            path: 4,
            _reserved0: [0; 3],
            flags: 0,
        };
        self.seq += 1;
        self.ports.actuation.send(&a).expect("send the actuation");
    }

    /// Answer with `law` (None: no answer) until END_OF_RUN; returns every measurement.
    pub fn run(&mut self, mut law: impl FnMut(&Measurement) -> Option<f64>) -> Vec<Measurement> {
        let mut ms = Vec::new();
        loop {
            let m = self.next();
            ms.push(m);
            if m.is_end_of_run() {
                return ms;
            }
            if let Some(u) = law(&m) {
                self.answer(&m, u);
            }
        }
    }
}

/// Wait for `child` to exit; returns its exit code (-1 when killed by a signal), stdout and
/// stderr (those that were piped). Kills it and panics, with its stderr, after `within`.
pub fn wait_exit(child: &mut std::process::Child, within: std::time::Duration) -> (i32, String, String) {
    use std::io::Read;
    let read = |s: Option<&mut dyn Read>| {
        let mut out = String::new();
        if let Some(s) = s {
            let _ = s.read_to_string(&mut out);
        }
        out
    };
    let t0 = std::time::Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait for the child") {
            let out = read(child.stdout.as_mut().map(|s| s as &mut dyn Read));
            let err = read(child.stderr.as_mut().map(|s| s as &mut dyn Read));
            return (status.code().unwrap_or(-1), out, err);
        }
        if t0.elapsed() > within {
            let _ = child.kill();
            let _ = child.wait();
            let err = read(child.stderr.as_mut().map(|s| s as &mut dyn Read));
            panic!("process did not exit within {within:?}; stderr:\n{err}");
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}
