//! `madrpc serve --config SERVICE.toml`: several named loops hosted by one controller process, a
//! layer over the per-loop runtime ([`crate::runtime::run`]), which it runs unchanged, one loop per
//! thread.
//!
//! Rules (the README's "Many loops in one service" states them for users):
//!
//! * **Refusal first.** The service file and every loop file are checked before any loop starts
//!   ([`config`]); one bad loop refuses the whole service (exit 1), nothing runs.
//! * **Placement.** One controller thread per loop. With `placement = "round_robin"` (default),
//!   loop `i`'s thread is pinned to CPU `i mod n` and its spawned plant to CPU `(i + 1) mod n`
//!   (`n` CPUs available): on 2 cores the loops alternate, and each controller runs beside, not on,
//!   its own plant. With `[service] fifo = P` every loop thread (and plant) asks SCHED_FIFO `P`:
//!   among equal-priority FIFO threads the kernel runs the one woken first, which for loops of
//!   the same `Ts_wall` is the one whose deadline is earliest — deadline order without a scheduler
//!   of our own.
//! * **Isolation.** Each loop has its own iceoryx2 node, services (`madrpc/<loop>/…`), plant child,
//!   restarts, trace and reports in its own folder. A loop that fails (its plant dies and is not
//!   restarted, its external plant never comes, an I/O error, even a panic) ends alone: it is
//!   reported in `service.json` and the table, the other loops run on.
//! * **Stopping.** SIGINT/SIGTERM stop every loop (the termination flag is process-wide): each
//!   loop terminates its plant child, waits for it, and writes its report; then the service
//!   writes its summary and exits 0.

pub mod config;

use crate::runtime::{self, cli::exit, RunOptions, RunSummary};
use config::{Placement, ServiceSpec};
use serde_json::{json, Value};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub use config::ServiceError;

/// How one loop of the service ended.
#[derive(Debug, Clone)]
pub enum LoopOutcome {
    /// The loop ran; `end` as in `latency.json` (`completed`, `signal`, `plant_gone`, …).
    Ran(LoopFigures),
    /// The loop's run returned an error (e.g. no plant announced itself).
    Failed { error: String, exit_code: u8 },
    /// The loop's thread panicked (a bug): reported, the others are unaffected.
    Panicked(String),
}

/// What a loop that ran reports in the service summary.
#[derive(Debug, Clone)]
pub struct LoopFigures {
    pub end: &'static str,
    pub sessions: u32,
    pub samples: usize,
    pub ts_wall_ns: u64,
    pub deadline_misses: u64,
    pub round_trip_p999_ns: Option<u64>,
    pub compute_p999_ns: u64,
    /// Answers later than `Ts_wall / 2` after the measurement, or missing (the deadline of
    /// `madrpc bench loop`).
    pub late_half: u64,
}

impl LoopFigures {
    fn of(s: &RunSummary) -> LoopFigures {
        let p = |name: &str| s.latency.histograms.iter().find(|(n, _)| n == name).map(|(_, p)| p.p999_ns);
        LoopFigures {
            end: s.end,
            sessions: s.sessions,
            samples: s.samples as usize,
            ts_wall_ns: s.latency.ts_wall_ns,
            deadline_misses: s.latency.deadline_misses(),
            round_trip_p999_ns: p("round_trip"),
            compute_p999_ns: p("compute").unwrap_or(0),
            late_half: late_half(s),
        }
    }
}

/// Answers later than half of `Ts_wall` (controller's view) plus samples the plant held without
/// any answer, as `madrpc bench loop` counts them.
fn late_half(s: &RunSummary) -> u64 {
    let ts = s.latency.ts_wall_ns;
    if ts == 0 {
        return 0;
    }
    let answers = &s.histograms.answer;
    let over = |t: u64| answers.count_between(answers.highest_equivalent(t) + 1, u64::MAX);
    over(ts / 2) + s.latency.plant_misses.unwrap_or(0).saturating_sub(over(ts))
}

impl LoopOutcome {
    /// The loop did its job: completed, stopped by SIGINT/SIGTERM, or by `madrpc ctl --loop NAME
    /// stop` (as `madrpc run`'s exit code 0).
    pub fn ok(&self) -> bool {
        matches!(self, LoopOutcome::Ran(f) if matches!(f.end, "completed" | "signal" | "stopped"))
    }

    fn end(&self) -> &str {
        match self {
            LoopOutcome::Ran(f) => f.end,
            LoopOutcome::Failed { .. } => "failed",
            LoopOutcome::Panicked(_) => "panicked",
        }
    }
}

/// One loop's line of the service summary.
#[derive(Debug, Clone)]
pub struct LoopReport {
    pub name: String,
    pub scenario: String,
    pub mode: &'static str,
    pub wait: &'static str,
    pub out: PathBuf,
    pub cpu: Option<usize>,
    pub plant_cpu: Option<usize>,
    pub wall_s: f64,
    pub outcome: LoopOutcome,
}

/// What a finished service reports.
#[derive(Debug, Clone)]
pub struct ServiceSummary {
    pub out: PathBuf,
    pub loops: Vec<LoopReport>,
}

impl ServiceSummary {
    /// 0 when every loop completed or was stopped (signal, `ctl stop`), else 5 (some loop did not).
    pub fn exit_code(&self) -> u8 {
        if self.loops.iter().all(|l| l.outcome.ok()) {
            exit::OK
        } else {
            exit::PLANT_LOST
        }
    }
}

/// The options of loop `index` of the service: the loop's own keys, the service's real-time
/// set-up, and the placement rule.
pub fn run_options(spec: &ServiceSpec, index: usize, out: &Path) -> RunOptions {
    let l = &spec.loops[index];
    let n = config::available_cpus();
    let rr = spec.placement == Placement::RoundRobin;
    let mut plant_args = Vec::new();
    if let Some(m) = l.watchdog_misses {
        plant_args.push("--watchdog-misses".into());
        plant_args.push(m.to_string().into());
    }
    RunOptions {
        scenario_arg: l.scenario_arg.clone(),
        controller: l.controller,
        mode: l.mode,
        ts_wall: l.ts_wall,
        wait: l.wait,
        out: out.join(&l.out),
        external_plant: l.external_plant,
        loop_name: l.name.clone(),
        settings: l.settings,
        connect_timeout: l.connect_timeout,
        max_restarts: l.restart_plant,
        plant_args,
        cpu: l.cpu.or(rr.then_some(index % n)),
        plant_cpu: if l.external_plant { None } else { l.plant_cpu.or(rr.then_some((index + 1) % n)) },
        fifo: spec.fifo,
        mlock: spec.mlock,
        plot: false,
        take_over: false,
        fresh_run_only: false,
        unbounded: false,
        // The service prints its own table; per-loop status lines would interleave unlabelled.
        stream: crate::runtime::stream::StreamOptions { quiet: true, ..Default::default() },
        transport: shared_types::transport::TransportKind::Iceoryx2,
        plant_connect: None,
    }
}

/// Read and check a service file and every loop file it names; nothing runs.
pub fn load(path: &Path) -> Result<ServiceSpec, ServiceError> {
    let spec = config::load(path)?;
    crate::loops::set_max_memory(spec.max_memory);
    config::check_loop_files(&spec)?;
    Ok(spec)
}

/// Run every loop of a checked service, each on its own thread, until all have ended; write
/// `service.json` into `out`.
pub fn run(spec: &ServiceSpec, out: &Path) -> std::io::Result<ServiceSummary> {
    let opts = (0..spec.loops.len()).map(|i| run_options(spec, i, out)).collect();
    run_loops(spec, out, opts)
}

/// [`run`] with each loop's [`RunOptions`] given (`opts[i]` for `spec.loops[i]`; benchmarks add
/// plant arguments).
pub fn run_loops(spec: &ServiceSpec, out: &Path, opts: Vec<RunOptions>) -> std::io::Result<ServiceSummary> {
    assert_eq!(opts.len(), spec.loops.len(), "one RunOptions per loop");
    std::fs::create_dir_all(out)?;
    // Process-wide: SIGINT/SIGTERM stop every loop (each loop's own installation is a no-op).
    shared_types::signal::install_termination_handler()?;
    let spin = spec.loops.iter().filter(|l| l.wait == shared_types::WaitStrategy::Spin).count();
    if spin > config::available_cpus() {
        eprintln!(
            "madrpc serve: warning: {spin} busy-polling loops on {} CPUs: each spinning loop keeps a CPU busy; prefer wait = \"event\"",
            config::available_cpus()
        );
    }
    let mut handles = Vec::with_capacity(spec.loops.len());
    for (i, opts) in opts.iter().cloned().enumerate() {
        let name = spec.loops[i].name.to_string();
        let spawned = std::thread::Builder::new().name(format!("loop-{name}")).spawn(move || {
            let t0 = Instant::now();
            let r = runtime::run(&opts);
            (t0.elapsed().as_secs_f64(), r.map(|s| LoopFigures::of(&s)).map_err(|e| (e.to_string(), runtime::cli::exit_code(&e))))
        });
        match spawned {
            Ok(h) => handles.push(h),
            Err(e) => {
                // The loops already started are stopped (their plants with them) before the
                // error is returned: none outlives the service.
                shared_types::signal::request_termination(libc::SIGTERM);
                for h in handles {
                    let _ = h.join();
                }
                return Err(std::io::Error::new(e.kind(), format!("cannot start the thread of loop `{name}`: {e}")));
            }
        }
    }
    let mut loops = Vec::with_capacity(handles.len());
    for (i, h) in handles.into_iter().enumerate() {
        let (l, opts) = (&spec.loops[i], &opts[i]);
        let (wall_s, outcome) = match h.join() {
            Ok((t, Ok(f))) => (t, LoopOutcome::Ran(f)),
            Ok((t, Err((error, exit_code)))) => (t, LoopOutcome::Failed { error, exit_code }),
            Err(p) => {
                let msg = p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()));
                (0.0, LoopOutcome::Panicked(msg.unwrap_or_else(|| "panic".into())))
            }
        };
        if let LoopOutcome::Failed { error, .. } | LoopOutcome::Panicked(error) = &outcome {
            eprintln!("madrpc serve: loop `{}` failed: {error}", l.name);
        }
        loops.push(LoopReport {
            name: l.name.to_string(),
            scenario: l.scenario_arg.clone(),
            mode: l.mode.as_str(),
            wait: l.wait.as_str(),
            out: opts.out.clone(),
            cpu: opts.cpu,
            plant_cpu: opts.plant_cpu,
            wall_s,
            outcome,
        });
    }
    let summary = ServiceSummary { out: out.to_path_buf(), loops };
    let doc = summary_json(spec, &summary);
    std::fs::write(out.join("service.json"), serde_json::to_string_pretty(&doc).map_err(std::io::Error::other)? + "\n")?;
    Ok(summary)
}

/// `service.json`: the service's set-up and one record per loop.
pub fn summary_json(spec: &ServiceSpec, s: &ServiceSummary) -> Value {
    let loops: Vec<Value> = s
        .loops
        .iter()
        .map(|l| {
            let mut v = json!({
                "name": l.name,
                "scenario": l.scenario,
                "mode": l.mode,
                "wait": l.wait,
                "out": l.out,
                "cpu": l.cpu,
                "plant_cpu": l.plant_cpu,
                "wall_s": l.wall_s,
                "end": l.outcome.end(),
                "ok": l.outcome.ok(),
            });
            match &l.outcome {
                LoopOutcome::Ran(f) => {
                    v["sessions"] = json!(f.sessions);
                    v["samples"] = json!(f.samples);
                    v["ts_wall_ns"] = json!(f.ts_wall_ns);
                    v["deadline_misses"] = json!(f.deadline_misses);
                    v["miss_rate"] = json!(f.deadline_misses as f64 / f.samples.max(1) as f64);
                    v["round_trip_p999_ns"] = json!(f.round_trip_p999_ns);
                    v["compute_p999_ns"] = json!(f.compute_p999_ns);
                    v["answers_after_half_ts_wall"] = json!(f.late_half);
                }
                LoopOutcome::Failed { error, exit_code } => {
                    v["error"] = json!(error);
                    v["exit_code"] = json!(exit_code);
                }
                LoopOutcome::Panicked(msg) => v["error"] = json!(msg),
            }
            v
        })
        .collect();
    json!({
        "service_file": spec.path,
        "placement": spec.placement.as_str(),
        "cpus": config::available_cpus(),
        "fifo": spec.fifo,
        "mlock": spec.mlock,
        "loops": loops,
        "all_ok": s.loops.iter().all(|l| l.outcome.ok()),
        "exit_code": s.exit_code(),
    })
}

/// The summary table printed on stdout.
pub fn table(s: &ServiceSummary) -> String {
    let mut t = String::new();
    let _ = writeln!(
        t,
        "{:<24} {:<10} {:<9} {:<18} {:>8} {:>8} {:>9} {:>16} {:>9}  out",
        "loop", "mode", "cpu/plant", "end", "sessions", "samples", "misses", "round trip p99.9", "wall s"
    );
    for l in &s.loops {
        let cpus = format!("{}/{}", l.cpu.map_or("-".into(), |c| c.to_string()), l.plant_cpu.map_or("-".into(), |c| c.to_string()));
        let (sessions, samples, misses, rt) = match &l.outcome {
            LoopOutcome::Ran(f) => (
                f.sessions.to_string(),
                f.samples.to_string(),
                f.deadline_misses.to_string(),
                f.round_trip_p999_ns.map_or("-".into(), |v| format!("{:.1} µs", v as f64 / 1e3)),
            ),
            _ => ("-".into(), "-".into(), "-".into(), "-".into()),
        };
        let _ = writeln!(
            t,
            "{:<24} {:<10} {:<9} {:<18} {:>8} {:>8} {:>9} {:>16} {:>9.2}  {}",
            l.name,
            l.mode,
            cpus,
            l.outcome.end(),
            sessions,
            samples,
            misses,
            rt,
            l.wall_s,
            l.out.display()
        );
        if let LoopOutcome::Failed { error, .. } | LoopOutcome::Panicked(error) = &l.outcome {
            let _ = writeln!(t, "    {}: {error}", l.name);
        }
    }
    let ok = s.loops.iter().filter(|l| l.outcome.ok()).count();
    let _ = writeln!(t, "{ok} of {} loops completed or were stopped · wrote {}", s.loops.len(), s.out.join("service.json").display());
    t
}

/// `madrpc serve`: load, run, print the table; the exit code.
pub fn main(config: &Path, out: Option<PathBuf>) -> u8 {
    let spec = match load(config) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return exit::ERROR;
        }
    };
    let out = match out.or_else(|| spec.out.clone()) {
        Some(d) => d,
        None => {
            let stem = config.file_stem().map_or("service".into(), |s| s.to_string_lossy().replace(['/', '.'], "_"));
            match crate::report::fresh_run_dir(&format!("serve-{stem}")) {
                Ok(d) => d,
                Err(e) => {
                    eprintln!("error: {e}");
                    return exit::ERROR;
                }
            }
        }
    };
    match run(&spec, &out) {
        Ok(s) => {
            print!("{}", table(&s));
            s.exit_code()
        }
        Err(e) => {
            eprintln!("error: {e}");
            exit::ERROR
        }
    }
}
