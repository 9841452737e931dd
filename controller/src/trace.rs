//! One row per sample of a closed-loop run, and its CSV form (`trace.csv`).

use crate::control::{StepOutput, StepPath};
use std::fmt::Write as _;

/// One sample of a closed-loop run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceRow {
    /// Sample index `k` (0 is the first sample).
    pub k: usize,
    /// Time `t_k = k Ts` (time unit of the scenario); the `t` column.
    pub t: f64,
    /// Reference `r_k` given to the step.
    pub r: f64,
    /// Measured output `y_k`.
    pub y: f64,
    /// What the controller's step reported (`u_k`, `u0_k`, observer state, path, QP data, guard).
    pub step: StepOutput,
}

/// The columns of `trace.csv`, in order.
pub const TRACE_COLUMNS: &[&str] =
    &["t", "r", "y", "u", "u0", "xh1", "xh2", "xh3", "path", "qp_iterations", "cost", "yt1", "yt2", "guard_clamped"];

/// A whole run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trace {
    /// One row per sample, in order of `k`.
    pub rows: Vec<TraceRow>,
}

/// Full `f64` precision (shortest representation that round-trips); empty for NaN (a column a
/// controller does not have).
fn num(out: &mut String, v: f64) {
    if !v.is_nan() {
        let _ = write!(out, "{v}");
    }
}

/// The header line of `trace.csv` ([`TRACE_COLUMNS`] and a newline).
pub fn csv_header() -> String {
    let mut s = TRACE_COLUMNS.join(",");
    s.push('\n');
    s
}

/// Append one line of `trace.csv` for `row` (the one formatting rule of the trace: used by
/// [`Trace::to_csv`], the streamed trace of `madrpc run` and the binary trace's converter).
/// Numbers are written at full precision (they round-trip); a NaN (a column the controller does
/// not have) is an empty field, `qp_iterations` is empty on the `law` path, `path` is
/// [`StepPath::as_str`] and `guard_clamped` is `0` or `1`. Appending to a `String` with enough
/// capacity does not allocate.
pub fn write_csv_row(s: &mut String, row: &TraceRow) {
    let o = &row.step;
    for (i, v) in [row.t, row.r, row.y, o.u, o.u0, o.xh[0], o.xh[1], o.xh[2]].into_iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        num(s, v);
    }
    s.push(',');
    s.push_str(o.path.as_str());
    s.push(',');
    if o.path != StepPath::Law {
        let _ = write!(s, "{}", o.qp_iterations);
    }
    for v in [o.cost, o.terminal[0], o.terminal[1]] {
        s.push(',');
        num(s, v);
    }
    s.push(',');
    s.push_str(if o.guard_clamped { "1" } else { "0" });
    s.push('\n');
}

impl Trace {
    /// The text of `trace.csv`: [`csv_header`], then one line per row ([`write_csv_row`]).
    pub fn to_csv(&self) -> String {
        let mut s = String::with_capacity(self.rows.len() * 160 + 128);
        s.push_str(&csv_header());
        for row in &self.rows {
            write_csv_row(&mut s, row);
        }
        s
    }

    /// Count of rows per path, in [`StepPath::ALL`] order.
    pub fn path_counts(&self) -> [usize; StepPath::ALL.len()] {
        let mut counts = [0; StepPath::ALL.len()];
        for row in &self.rows {
            counts[row.step.path as usize] += 1;
        }
        counts
    }
}
