//! The terminal side of `madrpc run`: run, print the metrics and the latency report, and the
//! process exit code of the outcome.

use super::{run as run_loop, RunError, RunOptions};

/// Exit codes of `madrpc` (the README lists them).
pub mod exit {
    /// The job was done: the run completed, or was stopped by SIGINT/SIGTERM (report written).
    pub const OK: u8 = 0;
    /// Refused before anything ran (invalid loop file, configuration or option) or an I/O error.
    pub const ERROR: u8 = 1;
    /// Command-line usage error (clap's own code).
    pub const USAGE: u8 = 2;
    /// The plant speaks another protocol version or layout, or runs another loop file.
    pub const INCOMPATIBLE_PLANT: u8 = 3;
    /// No plant announced itself within the connect time-out.
    pub const NO_PLANT: u8 = 4;
    /// The plant went away (or ended its run early) and did not come back: the run did not
    /// complete (the report of what ran is written).
    pub const PLANT_LOST: u8 = 5;
    /// Another controller controls the loop: this one was replaced by a take-over (`madrpc run
    /// --take-over` of another process), or the plant refused its hand-shake because the
    /// controller in charge is alive (docs/protocol.md §5).
    pub const NOT_IN_CONTROL: u8 = 6;
}

/// The exit code of an error that ended `madrpc run`.
pub fn exit_code(e: &RunError) -> u8 {
    match e {
        RunError::IncompatiblePlant(_) | RunError::ScenarioMismatch { .. } => exit::INCOMPATIBLE_PLANT,
        RunError::NoPlant { .. } => exit::NO_PLANT,
        _ => exit::ERROR,
    }
}

/// Run, print the reports, and return the exit code of the outcome.
pub fn run(opts: RunOptions) -> Result<u8, RunError> {
    let s = run_loop(&opts)?;
    // An open-ended run has no completion: the plant's end of run (a stopped plant's interrupted
    // end) is its normal end (docs/protocol.md §6a).
    let ended_by_plant = opts.unbounded && s.end == "plant_interrupted";
    for e in &s.events {
        eprintln!("event: {e}");
    }
    print!("{}", crate::report::metrics_table(&s.metrics, &s.time_unit));
    print!("{}", s.latency.table());
    let files: Vec<String> = s.stream.files.iter().filter_map(|f| f.file_name().map(|n| n.to_string_lossy().into_owned())).collect();
    println!(
        "trace: {} rows written to {} ({} dropped: the writer could not keep up)",
        s.stream.rows_written,
        files.join(", "),
        s.stream.rows_dropped
    );
    if s.stream.parts_deleted > 0 {
        println!("trace: {} older part(s) of {} rows deleted (--trace-keep)", s.stream.parts_deleted, s.stream.rows_deleted);
    }
    println!("sessions: {} · end: {} · wrote {}", s.sessions, s.end, s.out.display());
    Ok(match s.end {
        "completed" | "signal" | "stopped" => exit::OK,
        "taken_over" | "refused" => exit::NOT_IN_CONTROL,
        _ if ended_by_plant => exit::OK,
        _ => {
            eprintln!("error: the run did not complete (end: {}); the report holds what ran", s.end);
            exit::PLANT_LOST
        }
    })
}
