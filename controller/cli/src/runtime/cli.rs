//! The terminal side of `madrpc run`: run, print the metrics and the latency report.

use super::{run as run_loop, RunOptions};

pub fn run(opts: RunOptions) -> Result<(), Box<dyn std::error::Error>> {
    let s = run_loop(&opts)?;
    for e in &s.events {
        eprintln!("event: {e}");
    }
    print!("{}", crate::report::metrics_table(&s.metrics, &s.time_unit));
    print!("{}", s.latency.table());
    println!("sessions: {} · end: {} · wrote {}", s.sessions, s.end, s.out.display());
    Ok(())
}
