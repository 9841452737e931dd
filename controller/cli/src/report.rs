//! Writing a run to disk (`trace.csv`, `metrics.json`) and the metrics table printed on the
//! terminal.

use madrpc::metrics::{Metrics, Segment};
use madrpc::trace::Trace;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A fresh folder `./runs/<label>-<unix seconds>[-n]`, created.
pub fn fresh_run_dir(label: &str) -> std::io::Result<PathBuf> {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let base = PathBuf::from("runs");
    std::fs::create_dir_all(&base)?;
    for n in 0.. {
        let name = if n == 0 { format!("{label}-{secs}") } else { format!("{label}-{secs}-{n}") };
        let dir = base.join(name);
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
    unreachable!()
}

/// Write `trace.csv` and `metrics.json` into `dir` (created if needed).
pub fn write_run(dir: &Path, trace: &Trace, metrics: &Metrics) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("trace.csv"), trace.to_csv())?;
    let json = serde_json::to_string_pretty(metrics).map_err(std::io::Error::other)?;
    std::fs::write(dir.join("metrics.json"), json + "\n")?;
    Ok(())
}

fn opt(v: Option<f64>) -> String {
    v.map_or_else(|| "never".to_owned(), |v| format!("{v:.3}"))
}

/// The metrics as a plain-text table.
pub fn metrics_table(m: &Metrics, time_unit: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "scenario {} · controller {}", m.scenario, m.controller);
    let _ = writeln!(
        s,
        "{:<11} {:>9} {:>9} {:>10} {:>10} {:>9} {:>9} {:>9} {:>10}",
        "segment", "start", "end", "r_from", "r_to", "t98", "OS %", "US", "TV"
    );
    for seg in &m.segments {
        match seg {
            Segment::Servo { t_start, t_end, r_from, r_to, t98, os_pct, us, tv } => {
                let _ = writeln!(
                    s,
                    "{:<11} {:>9.3} {:>9.3} {:>10.4} {:>10.4} {:>9} {:>9.3} {:>9.4} {:>10.4}",
                    "servo",
                    t_start,
                    t_end,
                    r_from,
                    r_to,
                    opt(*t98),
                    os_pct,
                    us,
                    tv
                );
            }
            Segment::Regulatory { t_start, t_end, md_pct, itae, tv } => {
                let _ = writeln!(
                    s,
                    "{:<11} {:>9.3} {:>9.3} {:>10} {:>10} {:>9} {:>9} {:>9} {:>10.4}   MD {:.3} %  ITAE {:.4}",
                    "regulatory", t_start, t_end, "", "", "", "", "", tv, md_pct, itae
                );
            }
        }
    }
    let a = &m.audit;
    let _ = writeln!(s, "(times in {time_unit})");
    let _ = writeln!(
        s,
        "audit: u violation {:.3e}, du violation {:.3e}, y violation {:.3e}, guard clamps {}, slack fallbacks {}, warm points {}, holds {}",
        a.u_violation_max, a.du_violation_max, a.y_violation_max, a.guard_clamps, a.slack_fallbacks, a.warm_point_uses, a.hold_uses
    );
    s
}
