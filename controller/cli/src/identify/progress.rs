//! Progress of the experiment on stderr (docs/method.md §10.1): the experiment runs inside the
//! loop, which must not print; it publishes its phase, stage and level through atomics, and a
//! printer thread polls them every 250 ms and prints a line when they changed (at most four
//! lines a second, whatever the loop's rate; a fast lockstep run may skip phases in between, and the
//! final state is always printed). It also records, per sample, the input the plant reports it
//! applied over the previous interval (`Measurement.u_applied`, docs/protocol.md): the
//! identification record holds what the plant applied, not what was commanded.

use madrpc::control::{Controller, StepInput, StepOutput};
use madrpc::identify::experiment::Phase;
use madrpc::identify::Experiment;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// What the experiment publishes.
pub struct Shared {
    phase: AtomicU64,
    stages: AtomicU64,
    samples: AtomicU64,
    level: AtomicU64,
    stop: AtomicBool,
    /// `applied[k]`: the input the step of sample `k` was told was applied over `[k-1, k)`
    /// (the plant's echo; the held command for a sample that never arrived). Allocated before
    /// the run, one slot per sample the experiment file lasts; `NaN` until written.
    applied: Box<[AtomicU64]>,
}

impl Shared {
    /// Room for `samples` echoes.
    pub fn new(samples: usize) -> Shared {
        Shared {
            phase: AtomicU64::new(0),
            stages: AtomicU64::new(0),
            samples: AtomicU64::new(0),
            level: AtomicU64::new(0),
            stop: AtomicBool::new(false),
            applied: (0..samples).map(|_| AtomicU64::new(f64::NAN.to_bits())).collect(),
        }
    }

    /// The input applied over `[k-1, k)` as the step of sample `k` was told, if recorded.
    pub fn applied_before(&self, k: usize) -> Option<f64> {
        self.applied.get(k).map(|a| f64::from_bits(a.load(Ordering::Relaxed))).filter(|v| v.is_finite())
    }
}

fn phase_code(p: Phase) -> u64 {
    match p {
        Phase::Baseline => 0,
        Phase::Test => 1,
        Phase::Reverse => 2,
        Phase::Returning => 3,
        Phase::Done => 4,
    }
}

const PHASE_NAMES: [&str; 5] = ["baseline at u_ss", "test", "second half (doublet)", "returning to u_ss at the rate limit", "done"];

/// The experiment, publishing its progress after every step (atomics only: no lock, no
/// allocation, no print in the loop).
pub struct Reporting {
    inner: Experiment,
    shared: Arc<Shared>,
    k: usize,
}

impl Reporting {
    pub fn new(inner: Experiment, shared: Arc<Shared>) -> Reporting {
        Reporting { inner, shared, k: 0 }
    }
}

impl Controller for Reporting {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn step(&mut self, input: &StepInput) -> StepOutput {
        let out = self.inner.step(input);
        let s = &self.shared;
        if let Some(a) = s.applied.get(self.k) {
            a.store(input.u_applied_prev.to_bits(), Ordering::Relaxed);
        }
        self.k += 1;
        s.phase.store(phase_code(self.inner.phase()), Ordering::Relaxed);
        s.stages.store(self.inner.stages().len() as u64, Ordering::Relaxed);
        s.samples.store(self.inner.samples() as u64, Ordering::Relaxed);
        s.level.store(out.u.to_bits(), Ordering::Relaxed);
        out
    }
    fn finished(&self) -> bool {
        self.inner.finished()
    }
}

/// The printer thread; stops when the returned guard is dropped.
pub struct Printer {
    shared: Arc<Shared>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Printer {
    pub fn start(shared: Arc<Shared>, ts: f64, time_unit: String) -> Printer {
        let s = shared.clone();
        let handle = std::thread::spawn(move || {
            let mut last = (u64::MAX, u64::MAX);
            loop {
                // Read the flag first: the last round prints the final state.
                let stopping = s.stop.load(Ordering::Relaxed);
                let now = (s.phase.load(Ordering::Relaxed), s.stages.load(Ordering::Relaxed));
                let k = s.samples.load(Ordering::Relaxed);
                if now != last && k > 0 {
                    let u = f64::from_bits(s.level.load(Ordering::Relaxed));
                    eprintln!(
                        "identify: t = {:.3} {time_unit} (sample {k}): {}{}, u = {u:.6}",
                        k as f64 * ts,
                        PHASE_NAMES[now.0.min(4) as usize],
                        if now.1 > 0 { format!(", {} stage(s) done", now.1) } else { String::new() }
                    );
                    last = now;
                }
                if stopping {
                    break;
                }
                std::thread::sleep(Duration::from_millis(250));
            }
        });
        Printer { shared, handle: Some(handle) }
    }
}

impl Drop for Printer {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
