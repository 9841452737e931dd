//! Latency histograms of the control loop (hdrhistogram, ns) and their report: a table on the
//! terminal, `latency.json`, and one `.hgrm` percentile distribution per histogram.

use hdrhistogram::Histogram;
use madrpc::control::StepPath;
use serde_json::{json, Value};
use shared_types::hgrm::{latency_histogram, write_hgrm};
use std::fmt::Write as _;
use std::path::Path;

/// The loop's histograms, allocated at start-up; recording never allocates.
pub struct LatencySet {
    /// Sample received → start of the control step (reading, checks, sequence handling).
    pub read: Histogram<u64>,
    /// Observer update and compensation.
    pub observer: Histogram<u64>,
    /// QP solve(s).
    pub qp: Histogram<u64>,
    /// The whole control step (`Controller::step`).
    pub compute: Histogram<u64>,
    /// Measurement published by the plant → actuation published by the controller
    /// (controller-side view of the round trip; same `CLOCK_MONOTONIC`).
    pub answer: Histogram<u64>,
}

impl Default for LatencySet {
    fn default() -> Self {
        LatencySet {
            read: latency_histogram(),
            observer: latency_histogram(),
            qp: latency_histogram(),
            compute: latency_histogram(),
            answer: latency_histogram(),
        }
    }
}

/// The percentiles of one histogram.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Percentiles {
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub p9999_ns: u64,
    pub max_ns: u64,
    pub count: u64,
}

impl Percentiles {
    pub fn of(h: &Histogram<u64>) -> Percentiles {
        if h.is_empty() {
            return Percentiles::default();
        }
        let q = |p: f64| h.value_at_quantile(p);
        Percentiles {
            p50_ns: q(0.5),
            p90_ns: q(0.9),
            p99_ns: q(0.99),
            p999_ns: q(0.999),
            p9999_ns: q(0.9999),
            max_ns: h.max(),
            count: h.len(),
        }
    }

    /// From the plant's JSON report (`round_trip_ns` object).
    pub fn from_plant_json(v: &Value) -> Option<Percentiles> {
        let g = |k: &str| v.get(k).and_then(Value::as_u64);
        Some(Percentiles {
            p50_ns: g("p50")?,
            p90_ns: g("p90")?,
            p99_ns: g("p99")?,
            p999_ns: g("p999")?,
            p9999_ns: g("p9999").or_else(|| g("max"))?,
            max_ns: g("max")?,
            count: g("count")?,
        })
    }

    pub fn to_json(self) -> Value {
        json!({
            "p50_ns": self.p50_ns, "p90_ns": self.p90_ns, "p99_ns": self.p99_ns,
            "p999_ns": self.p999_ns, "p9999_ns": self.p9999_ns, "max_ns": self.max_ns, "count": self.count,
        })
    }

    fn row(&self, name: &str, ts_wall_ns: u64, out: &mut String) {
        let us = |v: u64| v as f64 / 1e3;
        let _ = write!(
            out,
            "{name:<22} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>10.2} {:>9}",
            us(self.p50_ns),
            us(self.p90_ns),
            us(self.p99_ns),
            us(self.p999_ns),
            us(self.p9999_ns),
            us(self.max_ns),
            self.count
        );
        if ts_wall_ns > 0 {
            let pct = |v: u64| 100.0 * v as f64 / ts_wall_ns as f64;
            let _ = write!(out, "   {:>6.2} % {:>6.2} % {:>7.2} %", pct(self.p50_ns), pct(self.p999_ns), pct(self.max_ns));
        }
        out.push('\n');
    }
}

/// Everything `madrpc run` reports about timing and faults.
#[derive(Debug, Clone, Default)]
pub struct LatencyReport {
    pub mode: String,
    pub wait: String,
    pub ts_wall_ns: u64,
    pub histograms: Vec<(String, Percentiles)>,
    /// Answers published after the measurement's deadline (controller side, realtime).
    pub late_answers: u64,
    /// Samples the plant had to hold because no valid actuation arrived (plant side).
    pub plant_misses: Option<u64>,
    pub path_counts: Vec<(StepPath, u64)>,
    pub faults: Value,
}

impl LatencyReport {
    pub fn deadline_misses(&self) -> u64 {
        self.plant_misses.unwrap_or(0).max(self.late_answers)
    }

    pub fn to_json(&self) -> Value {
        let mut hist = serde_json::Map::new();
        for (name, p) in &self.histograms {
            hist.insert(name.clone(), p.to_json());
        }
        let paths: serde_json::Map<String, Value> = self.path_counts.iter().map(|(p, n)| (p.as_str().to_owned(), json!(n))).collect();
        json!({
            "mode": self.mode,
            "wait": self.wait,
            "ts_wall_ns": self.ts_wall_ns,
            "deadline_misses": self.deadline_misses(),
            "late_answers": self.late_answers,
            "plant_misses": self.plant_misses,
            "paths": paths,
            "histograms": hist,
            "faults": self.faults,
        })
    }

    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "latency ({} mode, {} wait, Ts_wall {} µs), in µs:", self.mode, self.wait, self.ts_wall_ns as f64 / 1e3);
        let _ = write!(s, "{:<22} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10} {:>9}", "", "p50", "p90", "p99", "p99.9", "p99.99", "max", "count");
        if self.ts_wall_ns > 0 {
            let _ = write!(s, "   {:>8} {:>8} {:>9}", "p50/Ts", "p99.9/Ts", "max/Ts");
        }
        s.push('\n');
        for (name, p) in &self.histograms {
            p.row(name, self.ts_wall_ns, &mut s);
        }
        let _ = writeln!(
            s,
            "deadline misses: {} (plant held the input: {}, answers after the deadline: {})",
            self.deadline_misses(),
            self.plant_misses.map_or_else(|| "unknown (external plant)".to_owned(), |v| v.to_string()),
            self.late_answers
        );
        let paths: Vec<String> = self.path_counts.iter().filter(|(_, n)| *n > 0).map(|(p, n)| format!("{} {n}", p.as_str())).collect();
        let _ = writeln!(s, "paths: {}", paths.join(", "));
        s
    }
}

/// Write one `.hgrm` file per histogram (values in µs) into `dir`.
pub fn write_hgrms(dir: &Path, set: &LatencySet) -> std::io::Result<()> {
    for (name, h) in [("read", &set.read), ("observer", &set.observer), ("qp", &set.qp), ("compute", &set.compute), ("answer", &set.answer)]
    {
        let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join(format!("{name}.hgrm")))?);
        write_hgrm(&mut f, h, 1000.0)?;
    }
    Ok(())
}
