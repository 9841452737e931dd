//! The streamed trace of `madrpc run`: the loop pushes one fixed-size [`StreamRow`] per step into
//! a preallocated lock-free ring ([`ring`]); a writer thread outside the loop turns the rows into
//! `trace.csv` (or `trace.bin`), rotates the files by size, and watches the run (interval
//! latency histograms in `latency.hlog` and `latency.json`, a status line on stderr). Memory is
//! flat whatever the length of the run; rows the writer could not keep up with are counted,
//! never waited for.
//!
//! Files (in the run folder): the rows of the current session go to `trace.csv`, then, when
//! `--trace-max-mb` is reached, `trace.1.csv`, `trace.2.csv`, … in order (each part starts with
//! the header line; the parts concatenated without their headers are the whole trace). With
//! `--trace-keep N` only the newest N parts are kept (the oldest is deleted when a part opens;
//! the parts and rows deleted are counted in the report), so a run of months keeps bounded disk:
//! the parts left, concatenated, are the trace's most recent rows. When a
//! new plant session starts, the parts of the previous one are renamed `trace-session<N>.csv`,
//! `trace-session<N>.1.csv`, … With `--trace-format bin` the same with `.bin`
//! (`madrpc::trace_binary`; `madrpc trace-convert` makes the CSV).

pub mod ring;
mod watch;
mod writer;

use madrpc::trace::TraceRow;
use ring::{Consumer, Producer};
use std::path::{Path, PathBuf};
use std::time::Duration;

pub use watch::status_line;

/// Rows the ring holds (about 12 MiB): at 1 kHz, 65 s of rows the writer may lag behind.
pub const RING_ROWS: usize = 1 << 16;

/// How often the status line is printed (unless `--quiet`).
pub const STATUS_EVERY: Duration = Duration::from_secs(5);

/// The file format of the streamed trace.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TraceFormat {
    /// `trace.csv` (`madrpc::trace::write_csv_row`).
    Csv,
    /// `trace.bin` (`madrpc::trace_binary`).
    Bin,
}

impl TraceFormat {
    /// The file extension.
    pub fn ext(self) -> &'static str {
        match self {
            TraceFormat::Csv => "csv",
            TraceFormat::Bin => "bin",
        }
    }
}

impl std::str::FromStr for TraceFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "csv" => Ok(TraceFormat::Csv),
            "bin" => Ok(TraceFormat::Bin),
            _ => Err(format!("trace format {s:?}: expected `csv` or `bin`")),
        }
    }
}

/// How the trace is streamed and the run watched.
#[derive(Debug, Clone)]
pub struct StreamOptions {
    pub format: TraceFormat,
    /// Start a new part when a part would exceed this many bytes (`--trace-max-mb`).
    pub max_part_bytes: Option<u64>,
    /// Keep only this many parts of the current session (`--trace-keep`, with
    /// `--trace-max-mb`): the oldest are deleted at each rotation, counted in the outcome.
    pub keep_parts: Option<u32>,
    /// Interval of the latency snapshots (`latency.json`, `latency.hlog`), `--report-every`.
    pub report_every: Duration,
    /// Interval of the status line.
    pub status_every: Duration,
    /// No status line (`--quiet`).
    pub quiet: bool,
    /// Also keep the last session's rows in memory (for `madrpc identify` and tests; bounded
    /// runs only).
    pub keep_rows: bool,
}

impl Default for StreamOptions {
    fn default() -> Self {
        StreamOptions {
            format: TraceFormat::Csv,
            max_part_bytes: None,
            keep_parts: None,
            report_every: Duration::from_secs(10),
            status_every: STATUS_EVERY,
            quiet: true,
            keep_rows: false,
        }
    }
}

/// [`StreamRow::flags`]: the answer was published after the measurement's deadline.
pub const LATE_ANSWER: u8 = 1;
/// [`StreamRow::flags`]: the plant reported that it held the input over the previous sample.
pub const PLANT_MISS: u8 = 2;

/// What the loop hands to the writer per step: the trace row and the step's timings (0: none,
/// a step predicted through a missing sample).
#[derive(Debug, Clone, Copy)]
pub struct StreamRow {
    /// The plant session (1, 2, … in the order they came).
    pub session: u32,
    pub flags: u8,
    pub row: TraceRow,
    pub read_ns: u64,
    pub observer_ns: u64,
    pub qp_ns: u64,
    pub compute_ns: u64,
    pub answer_ns: u64,
}

/// The loop's end of the stream.
pub struct TraceSink {
    producer: Producer<StreamRow>,
    /// The session the pushed rows belong to.
    pub session: u32,
    /// Rows per step path ([`madrpc::control::StepPath::ALL`] order), every session, dropped
    /// rows included.
    pub paths: [u64; madrpc::control::StepPath::ALL.len()],
}

impl TraceSink {
    /// Hand a row to the writer; `false` when the ring is full (the row is dropped and counted).
    #[inline]
    pub fn push(&mut self, mut r: StreamRow) -> bool {
        r.session = self.session;
        self.paths[r.row.step.path as usize] += 1;
        self.producer.push(r)
    }

    /// Rows dropped so far because the writer could not keep up.
    pub fn dropped(&self) -> u64 {
        self.producer.dropped()
    }
}

/// What the writer did.
#[derive(Debug, Default)]
pub struct StreamOutcome {
    /// Rows written to files (every session).
    pub rows_written: u64,
    /// Rows dropped because the writer could not keep up (ring full).
    pub rows_dropped: u64,
    /// Parts deleted by `--trace-keep`, and the rows they held (counted in `rows_written`).
    pub parts_deleted: u64,
    pub rows_deleted: u64,
    /// The trace files of the last session, in order.
    pub files: Vec<PathBuf>,
    /// The last session's rows, with [`StreamOptions::keep_rows`].
    pub kept: Vec<TraceRow>,
    /// Latency snapshots written.
    pub snapshots: u64,
    /// The first I/O error of the writer (it then stops writing and only drains the ring).
    pub write_error: Option<String>,
}

/// The writer thread.
pub struct TraceWriter {
    handle: std::thread::JoinHandle<StreamOutcome>,
}

impl TraceWriter {
    /// Start the writer thread on `dir` (created before); the ring is allocated here.
    pub fn start(dir: &Path, opts: StreamOptions) -> std::io::Result<(TraceSink, TraceWriter)> {
        let (producer, consumer) = ring::ring(RING_ROWS);
        let dir = dir.to_path_buf();
        let handle = std::thread::Builder::new().name("madrpc-trace".into()).spawn(move || writer::run(dir, opts, consumer))?;
        Ok((TraceSink { producer, session: 1, paths: [0; madrpc::control::StepPath::ALL.len()] }, TraceWriter { handle }))
    }

    /// Close the stream (`sink` is dropped), wait for the writer to write every row, and say
    /// what it did.
    pub fn finish(self, sink: TraceSink) -> StreamOutcome {
        drop(sink);
        match self.handle.join() {
            Ok(o) => o,
            Err(_) => StreamOutcome { write_error: Some("the trace writer thread panicked".into()), ..StreamOutcome::default() },
        }
    }
}

/// Used by the writer: the consumer type.
type RowConsumer = Consumer<StreamRow>;
