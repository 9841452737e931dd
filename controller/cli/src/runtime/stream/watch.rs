//! Watching a long run while it runs (in the writer thread, never in the loop): latency
//! histograms of every `--report-every` interval appended to `latency.hlog` (HdrHistogram's
//! interval log format, V2 compressed histograms, readable by `HistogramLogProcessor` and the
//! other standard tools), a `latency.json` snapshot (replaced atomically; the final report
//! replaces it at the end), and a status line on stderr every few seconds.

use super::super::latency::{LatencySet, Percentiles};
use super::{StreamOptions, StreamRow, LATE_ANSWER, PLANT_MISS};
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::V2DeflateSerializer;
use hdrhistogram::Histogram;
use madrpc::control::StepPath;
use serde_json::json;
use shared_types::hgrm::latency_histogram;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

/// Histogram tags of the interval log, in the order they are written per interval.
pub const TAGS: [&str; 5] = ["read", "observer", "qp", "compute", "answer"];

fn histograms(set: &LatencySet) -> [&Histogram<u64>; 5] {
    [&set.read, &set.observer, &set.qp, &set.compute, &set.answer]
}

fn reset(set: &mut LatencySet) {
    for h in [&mut set.read, &mut set.observer, &mut set.qp, &mut set.compute, &mut set.answer] {
        h.reset();
    }
}

/// The status line: samples, the last `k`, paths, the answer latency of the interval and the
/// deadline misses.
#[allow(clippy::too_many_arguments)]
pub fn status_line(
    elapsed: Duration,
    samples: u64,
    last_k: u64,
    paths: &[u64; StepPath::ALL.len()],
    answer: &Percentiles,
    misses: u64,
    interval_misses: u64,
    dropped: u64,
) -> String {
    let p: Vec<String> =
        StepPath::ALL.iter().filter(|s| paths[**s as usize] > 0).map(|s| format!("{} {}", s.as_str(), paths[*s as usize])).collect();
    format!(
        "madrpc: {:.0} s · {samples} samples (k = {last_k}) · paths {} · answer p50 {:.1} µs p99.9 {:.1} µs · deadline misses {misses} (+{interval_misses}) · trace rows dropped {dropped}",
        elapsed.as_secs_f64(),
        if p.is_empty() { "-".to_owned() } else { p.join(", ") },
        answer.p50_ns as f64 / 1e3,
        answer.p999_ns as f64 / 1e3,
    )
}

pub(super) struct Watch {
    dir: PathBuf,
    quiet: bool,
    report_every: Duration,
    status_every: Duration,
    start: Instant,
    last_report: Instant,
    last_status: Instant,
    hlog: Option<BufWriter<File>>,
    serializer: V2DeflateSerializer,
    total: LatencySet,
    interval: LatencySet,
    status_answer: Histogram<u64>,
    samples: u64,
    last_k: u64,
    paths: [u64; StepPath::ALL.len()],
    misses: u64,
    status_misses: u64,
    pub(super) snapshots: u64,
    pub(super) error: Option<String>,
}

impl Watch {
    pub(super) fn new(dir: &Path, opts: &StreamOptions) -> Watch {
        let now = Instant::now();
        let mut error = None;
        let hlog = match File::create(dir.join("latency.hlog")) {
            Ok(f) => {
                let mut w = BufWriter::new(f);
                let wall = SystemTime::now();
                let mut ser = V2DeflateSerializer::new();
                let head = IntervalLogWriterBuilder::new()
                    .add_comment(
                        "madrpc run: control-loop latency (ns) per --report-every interval; tags read, observer, qp, compute, answer",
                    )
                    .with_start_time(wall)
                    .with_base_time(wall)
                    .begin_log_with(&mut w, &mut ser)
                    .map(|_| ());
                let legend = writeln!(w, "\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\"");
                match head.and(legend) {
                    Ok(()) => Some(w),
                    Err(e) => {
                        error = Some(format!("latency.hlog: {e}"));
                        None
                    }
                }
            }
            Err(e) => {
                error = Some(format!("latency.hlog: {e}"));
                None
            }
        };
        Watch {
            dir: dir.to_path_buf(),
            quiet: opts.quiet,
            report_every: opts.report_every,
            status_every: opts.status_every,
            start: now,
            last_report: now,
            last_status: now,
            hlog,
            serializer: V2DeflateSerializer::new(),
            total: LatencySet::default(),
            interval: LatencySet::default(),
            status_answer: latency_histogram(),
            samples: 0,
            last_k: 0,
            paths: [0; StepPath::ALL.len()],
            misses: 0,
            status_misses: 0,
            snapshots: 0,
            error,
        }
    }

    pub(super) fn row(&mut self, r: &StreamRow) {
        self.samples += 1;
        self.last_k = r.row.k as u64;
        self.paths[r.row.step.path as usize] += 1;
        if r.flags & (LATE_ANSWER | PLANT_MISS) != 0 {
            self.misses += 1;
            self.status_misses += 1;
        }
        if r.answer_ns > 0 {
            let v = [r.read_ns, r.observer_ns, r.qp_ns, r.compute_ns, r.answer_ns];
            for set in [&mut self.total, &mut self.interval] {
                for (h, v) in [&mut set.read, &mut set.observer, &mut set.qp, &mut set.compute, &mut set.answer].into_iter().zip(v) {
                    h.saturating_record(v.max(1));
                }
            }
            self.status_answer.saturating_record(r.answer_ns.max(1));
        }
    }

    pub(super) fn tick(&mut self, now: Instant, dropped: u64, written: u64) {
        if now.duration_since(self.last_status) >= self.status_every {
            if !self.quiet {
                let line = status_line(
                    now.duration_since(self.start),
                    self.samples,
                    self.last_k,
                    &self.paths,
                    &Percentiles::of(&self.status_answer),
                    self.misses,
                    self.status_misses,
                    dropped,
                );
                eprintln!("{line}");
            }
            self.status_answer.reset();
            self.status_misses = 0;
            self.last_status = now;
        }
        if now.duration_since(self.last_report) >= self.report_every {
            if let Err(e) = self.snapshot(now, dropped, written) {
                self.error.get_or_insert(e);
            }
        }
    }

    /// Append the interval's histograms to the interval log and replace `latency.json`.
    fn snapshot(&mut self, now: Instant, dropped: u64, written: u64) -> Result<(), String> {
        let start = self.last_report.duration_since(self.start);
        let length = now.duration_since(self.last_report);
        if let Some(w) = self.hlog.as_mut() {
            let mut log =
                IntervalLogWriterBuilder::new().begin_log_with(w, &mut self.serializer).map_err(|e| format!("latency.hlog: {e}"))?;
            for (tag, h) in TAGS.iter().zip(histograms(&self.interval)) {
                log.write_histogram(h, start, length, Tag::new(tag)).map_err(|e| format!("latency.hlog: {e}"))?;
            }
            w.flush().map_err(|e| format!("latency.hlog: {e}"))?;
        }
        let hist = |set: &LatencySet| -> serde_json::Map<String, serde_json::Value> {
            TAGS.iter().zip(histograms(set)).map(|(t, h)| (t.to_string(), Percentiles::of(h).to_json())).collect()
        };
        let paths: serde_json::Map<String, serde_json::Value> =
            StepPath::ALL.iter().map(|p| (p.as_str().to_owned(), json!(self.paths[*p as usize]))).collect();
        let snap = json!({
            "running": true,
            "elapsed_s": now.duration_since(self.start).as_secs_f64(),
            "samples": self.samples,
            "last_k": self.last_k,
            "paths": paths,
            "deadline_misses": self.misses,
            "trace_rows_written": written,
            "trace_rows_dropped": dropped,
            "histograms": hist(&self.total),
            "interval": { "start_s": start.as_secs_f64(), "length_s": length.as_secs_f64(), "histograms": hist(&self.interval) },
            "note": "a snapshot of a running loop (histograms from the streamed rows); the final report replaces it",
        });
        let tmp = self.dir.join("latency.json.tmp");
        let text = serde_json::to_string_pretty(&snap).map_err(|e| e.to_string())? + "\n";
        std::fs::write(&tmp, text)
            .and_then(|_| std::fs::rename(&tmp, self.dir.join("latency.json")))
            .map_err(|e| format!("latency.json: {e}"))?;
        reset(&mut self.interval);
        self.last_report = now;
        self.snapshots += 1;
        Ok(())
    }

    /// The last (partial) interval into the interval log.
    pub(super) fn finish(&mut self) -> std::io::Result<()> {
        let now = Instant::now();
        if !self.interval.answer.is_empty() || !self.interval.compute.is_empty() {
            let start = self.last_report.duration_since(self.start);
            let length = now.duration_since(self.last_report);
            if let Some(w) = self.hlog.as_mut() {
                let mut log = IntervalLogWriterBuilder::new().begin_log_with(w, &mut self.serializer)?;
                for (tag, h) in TAGS.iter().zip(histograms(&self.interval)) {
                    log.write_histogram(h, start, length, Tag::new(tag)).map_err(|e| std::io::Error::other(e.to_string()))?;
                }
            }
        }
        if let Some(w) = self.hlog.as_mut() {
            w.flush()?;
        }
        Ok(())
    }
}
