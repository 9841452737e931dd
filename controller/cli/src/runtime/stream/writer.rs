//! The writer thread: rows from the ring into the trace files (one formatting rule:
//! `madrpc::trace::write_csv_row` / `madrpc::trace_binary::encode`), rotation by size, renaming
//! of a finished session's files, and the periodic watch ([`super::watch`]).

use super::watch::Watch;
use super::{RowConsumer, StreamOptions, StreamOutcome, StreamRow, TraceFormat};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Rows taken from the ring between two looks at the clock.
const BATCH: usize = 4096;
/// Sleep when the ring is empty.
const IDLE: Duration = Duration::from_millis(1);

/// `trace.csv`, `trace.1.csv`, … (`base` = `trace` or `trace-session<N>`).
pub(super) fn part_path(dir: &Path, base: &str, part: u32, format: TraceFormat) -> PathBuf {
    if part == 0 {
        dir.join(format!("{base}.{}", format.ext()))
    } else {
        dir.join(format!("{base}.{part}.{}", format.ext()))
    }
}

/// The file header of a part.
fn file_header(format: TraceFormat) -> Vec<u8> {
    match format {
        TraceFormat::Csv => madrpc::trace::csv_header().into_bytes(),
        TraceFormat::Bin => madrpc::trace_binary::header().to_vec(),
    }
}

struct Files {
    dir: PathBuf,
    opts: StreamOptions,
    /// The open part of the current session.
    out: Option<BufWriter<File>>,
    part: u32,
    part_bytes: u64,
    part_rows: u64,
    /// The session whose rows are being written (0: none yet).
    session: u32,
    line: String,
    rows_written: u64,
    /// Rows of the current session's live parts, oldest first (bounded by
    /// [`StreamOptions::keep_parts`] + 1 with `--trace-keep`).
    live_parts: std::collections::VecDeque<(u32, u64)>,
    parts_deleted: u64,
    rows_deleted: u64,
    kept: Vec<madrpc::trace::TraceRow>,
    error: Option<String>,
}

impl Files {
    fn open_part(&mut self) -> std::io::Result<()> {
        let path = part_path(&self.dir, "trace", self.part, self.opts.format);
        let mut w = BufWriter::with_capacity(1 << 18, File::create(&path)?);
        let h = file_header(self.opts.format);
        w.write_all(&h)?;
        self.part_bytes = h.len() as u64;
        self.part_rows = 0;
        self.out = Some(w);
        self.live_parts.push_back((self.part, 0));
        Ok(())
    }

    /// With `--trace-keep N`, delete the oldest parts of the session until at most N are left
    /// (the open one included): a run of months keeps bounded disk; what went is counted.
    fn prune_parts(&mut self) -> std::io::Result<()> {
        let Some(keep) = self.opts.keep_parts else { return Ok(()) };
        while self.live_parts.len() > keep as usize {
            let (part, rows) = self.live_parts.pop_front().expect("more live parts than kept");
            match std::fs::remove_file(part_path(&self.dir, "trace", part, self.opts.format)) {
                Ok(()) => {}
                // removed by someone else: its rows are gone all the same
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(e),
            }
            self.parts_deleted += 1;
            self.rows_deleted += rows;
        }
        Ok(())
    }

    fn close_part(&mut self) -> std::io::Result<()> {
        if let Some(mut w) = self.out.take() {
            w.flush()?;
        }
        Ok(())
    }

    /// The current session's parts become `trace-session<N>.*`; sessions without rows between
    /// it and `next` get a part with the header only.
    fn end_session(&mut self, next: u32) -> std::io::Result<()> {
        self.close_part()?;
        let f = self.opts.format;
        if self.session > 0 {
            for p in 0..=self.part {
                let from = part_path(&self.dir, "trace", p, f);
                if from.exists() {
                    std::fs::rename(&from, part_path(&self.dir, &format!("trace-session{}", self.session), p, f))?;
                }
            }
        }
        for s in (self.session + 1)..next {
            std::fs::write(part_path(&self.dir, &format!("trace-session{s}"), 0, f), file_header(f))?;
        }
        self.session = next;
        self.part = 0;
        self.live_parts.clear();
        self.kept.clear();
        self.open_part()
    }

    fn write(&mut self, r: &StreamRow) -> std::io::Result<()> {
        if r.session != self.session || self.out.is_none() {
            self.end_session(r.session.max(self.session))?;
        }
        let mut line = std::mem::take(&mut self.line);
        let result = self.write_formatted(r, &mut line);
        self.line = line;
        result
    }

    fn write_formatted(&mut self, r: &StreamRow, line: &mut String) -> std::io::Result<()> {
        let bin;
        let bytes: &[u8] = match self.opts.format {
            TraceFormat::Csv => {
                line.clear();
                madrpc::trace::write_csv_row(line, &r.row);
                line.as_bytes()
            }
            TraceFormat::Bin => {
                bin = madrpc::trace_binary::encode(&r.row);
                &bin
            }
        };
        if let Some(max) = self.opts.max_part_bytes {
            if self.part_rows > 0 && self.part_bytes + bytes.len() as u64 > max {
                if let Some(mut w) = self.out.take() {
                    w.flush()?;
                }
                self.part += 1;
                self.open_part()?;
                self.prune_parts()?;
            }
        }
        let w = self.out.as_mut().expect("a part is open");
        w.write_all(bytes)?;
        self.part_bytes += bytes.len() as u64;
        self.part_rows += 1;
        self.rows_written += 1;
        if let Some(last) = self.live_parts.back_mut() {
            last.1 += 1;
        }
        if self.opts.keep_rows {
            self.kept.push(r.row);
        }
        Ok(())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self.out.as_mut() {
            Some(w) => w.flush(),
            None => Ok(()),
        }
    }

    /// The parts of the current session, in order.
    fn current_files(&self) -> Vec<PathBuf> {
        (0..=self.part).map(|p| part_path(&self.dir, "trace", p, self.opts.format)).filter(|p| p.exists()).collect()
    }
}

/// The writer thread's body: until the loop's end of the ring is gone and the ring is empty.
pub(super) fn run(dir: PathBuf, opts: StreamOptions, mut ring: RowConsumer) -> StreamOutcome {
    let mut watch = Watch::new(&dir, &opts);
    let mut files = Files {
        dir,
        opts,
        out: None,
        part: 0,
        part_bytes: 0,
        part_rows: 0,
        session: 0,
        line: String::with_capacity(512),
        rows_written: 0,
        live_parts: std::collections::VecDeque::new(),
        parts_deleted: 0,
        rows_deleted: 0,
        kept: Vec::new(),
        error: None,
    };
    loop {
        let gone = ring.producer_gone();
        let mut got = 0;
        while let Some(r) = ring.pop() {
            watch.row(&r);
            if files.error.is_none() {
                if let Err(e) = files.write(&r) {
                    files.error = Some(format!("writing the trace: {e}"));
                }
            }
            got += 1;
            if got == BATCH {
                break;
            }
        }
        watch.tick(Instant::now(), ring.dropped(), files.rows_written);
        if got == 0 {
            if gone {
                break;
            }
            // Rows in the OS's hands while the loop is idle (a watcher reads a complete file).
            if files.error.is_none() {
                if let Err(e) = files.flush() {
                    files.error = Some(format!("writing the trace: {e}"));
                }
            }
            std::thread::sleep(IDLE);
        }
    }
    // A run without rows still has a trace (its header).
    if files.error.is_none() && files.out.is_none() && files.session == 0 {
        if let Err(e) = files.open_part() {
            files.error = Some(format!("writing the trace: {e}"));
        }
    }
    if let Err(e) = files.close_part() {
        files.error.get_or_insert(format!("writing the trace: {e}"));
    }
    if let Err(e) = watch.finish() {
        files.error.get_or_insert(format!("writing the latency interval log: {e}"));
    }
    StreamOutcome {
        rows_written: files.rows_written,
        rows_dropped: ring.dropped(),
        parts_deleted: files.parts_deleted,
        rows_deleted: files.rows_deleted,
        files: files.current_files(),
        kept: std::mem::take(&mut files.kept),
        snapshots: watch.snapshots,
        write_error: files.error.or(watch.error.take()),
    }
}
