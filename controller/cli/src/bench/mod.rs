//! `madrpc bench`: latency benchmarks.
//!
//! * [`step`]: the controller's `step` alone, replayed on recorded closed-loop sequences of
//!   every built-in scenario, per QP backend, with the unconstrained optimum as the lower bound.
//!
//! * [`loop_bench`]: controller and plant as two processes over iceoryx2 in real time.
//!
//! * [`serve_bench`]: many loops in one `madrpc serve` process in real time.
//!
//! The plot ([`plot`]) and the summary helpers are shared; histograms are written by
//! `shared_types::hgrm`.

pub mod floor;
pub mod loop_bench;
pub mod plot;
pub mod serve_bench;
pub mod step;

use std::error::Error;

/// The `bench` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// The controller's step alone, replayed on recorded closed-loop sequences of every built-in
    /// scenario, per QP backend plus the unconstrained lower bound: markdown summary, `.hgrm`
    /// files, a PNG percentile plot and optionally JSON.
    Step(step::StepArgs),
    /// Controller and plant as two processes over iceoryx2 in real time, pinned to one core each
    /// (SCHED_FIFO and locked memory when permitted), for each Ts_wall and wake-up strategy:
    /// round trip, compute and deadline misses against Ts_wall.
    Loop(loop_bench::LoopArgs),
    /// Many loops in one `madrpc serve` process in real time (one thread per loop, placed
    /// round-robin): per-loop deadline miss rate for each loop count, and the largest count
    /// served with the single loop's miss rate.
    Serve(serve_bench::ServeArgs),
}

/// Run a `bench` subcommand.
pub fn run(cmd: BenchCommand) -> Result<(), Box<dyn Error>> {
    match cmd {
        BenchCommand::Step(args) => step::run(&args),
        BenchCommand::Loop(args) => loop_bench::run(&args),
        BenchCommand::Serve(args) => serve_bench::run(&args),
    }
}

/// The machine a benchmark ran on (for the summary): CPU model, logical CPUs, load average.
pub fn machine_line() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_owned()))
        .unwrap_or_else(|| "unknown CPU".to_owned());
    let ncpu = std::thread::available_parallelism().map_or(0, |n| n.get());
    let load = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default();
    format!("{cpu}, {ncpu} logical CPUs available, load average {load}")
}
