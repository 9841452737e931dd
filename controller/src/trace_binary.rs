//! The compact binary form of a trace (`trace.bin`, `madrpc run --trace-format bin`): a 16-byte
//! file header, then one fixed-size little-endian record per row. `madrpc trace-convert` turns
//! it into the `trace.csv` that the CSV writer would have written (the same rows, formatted by
//! [`crate::trace::write_csv_row`]).
//!
//! File header: the 8 bytes `MADRPCTB`, the format version (u32, [`VERSION`]), the record size
//! (u32, [`ROW_BYTES`]). Record ([`ROW_BYTES`] = 112 bytes): `k` u64; `t, r, y, u, u0, xh1, xh2,
//! xh3, cost, yt1, yt2, du0_first` f64; `qp_iterations` u32; `path` u8 (the wire code of
//! docs/protocol.md §3); `guard_clamped` u8 (0 or 1); 2 bytes 0.

use crate::control::{StepOutput, StepPath};
use crate::trace::TraceRow;
use std::io::{Read, Write};

/// The first 8 bytes of a binary trace.
pub const MAGIC: [u8; 8] = *b"MADRPCTB";
/// Format version of the records.
pub const VERSION: u32 = 1;
/// Size of the file header.
pub const HEADER_BYTES: usize = 16;
/// Size of one record.
pub const ROW_BYTES: usize = 112;

/// The file header.
pub fn header() -> [u8; HEADER_BYTES] {
    let mut h = [0u8; HEADER_BYTES];
    h[..8].copy_from_slice(&MAGIC);
    h[8..12].copy_from_slice(&VERSION.to_le_bytes());
    h[12..16].copy_from_slice(&(ROW_BYTES as u32).to_le_bytes());
    h
}

/// The record of `row` (no allocation).
pub fn encode(row: &TraceRow) -> [u8; ROW_BYTES] {
    let mut b = [0u8; ROW_BYTES];
    let o = &row.step;
    b[0..8].copy_from_slice(&(row.k as u64).to_le_bytes());
    let floats = [row.t, row.r, row.y, o.u, o.u0, o.xh[0], o.xh[1], o.xh[2], o.cost, o.terminal[0], o.terminal[1], o.du0_first];
    for (i, v) in floats.iter().enumerate() {
        b[8 + 8 * i..16 + 8 * i].copy_from_slice(&v.to_le_bytes());
    }
    b[104..108].copy_from_slice(&o.qp_iterations.to_le_bytes());
    b[108] = o.path as u8;
    b[109] = o.guard_clamped as u8;
    b
}

/// Why a binary trace could not be read.
#[derive(Debug, thiserror::Error)]
pub enum BinaryTraceError {
    /// The file does not start with [`MAGIC`].
    #[error("not a binary trace: the file starts with {found:?}, not \"MADRPCTB\"")]
    BadMagic {
        /// Its first bytes.
        found: Vec<u8>,
    },
    /// Another format version.
    #[error("binary trace version {found}: this build reads version {VERSION}")]
    BadVersion {
        /// The version in the file.
        found: u32,
    },
    /// Another record size.
    #[error("binary trace record size {found}: version {VERSION} has {ROW_BYTES}")]
    BadRowSize {
        /// The record size in the file.
        found: u32,
    },
    /// A record with an impossible field.
    #[error("record {index} (byte {offset}): field `{field}` = {value} is invalid: {rule}")]
    BadRecord {
        /// Record number (0 is the first).
        index: u64,
        /// Its byte offset in the file.
        offset: u64,
        /// The field.
        field: &'static str,
        /// Its value.
        value: u64,
        /// The rule it breaks.
        rule: &'static str,
    },
    /// The file ends inside a record.
    #[error("truncated: {bytes} byte(s) after record {complete} do not make a record of {ROW_BYTES}")]
    Truncated {
        /// Complete records before.
        complete: u64,
        /// Bytes of the incomplete one.
        bytes: usize,
    },
    /// Reading or writing failed.
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

fn f(b: &[u8], i: usize) -> f64 {
    f64::from_le_bytes(b[8 + 8 * i..16 + 8 * i].try_into().expect("8 bytes"))
}

/// The row of a record; `index` only names it in an error.
pub fn decode(b: &[u8; ROW_BYTES], index: u64) -> Result<TraceRow, BinaryTraceError> {
    let offset = HEADER_BYTES as u64 + index * ROW_BYTES as u64;
    let path = StepPath::from_u8(b[108]).ok_or(BinaryTraceError::BadRecord {
        index,
        offset,
        field: "path",
        value: b[108] as u64,
        rule: "must be a step path code 0..=6 (docs/protocol.md §3)",
    })?;
    if b[109] > 1 {
        return Err(BinaryTraceError::BadRecord { index, offset, field: "guard_clamped", value: b[109] as u64, rule: "must be 0 or 1" });
    }
    let k = u64::from_le_bytes(b[0..8].try_into().expect("8 bytes"));
    let step = StepOutput {
        u: f(b, 3),
        u0: f(b, 4),
        xh: [f(b, 5), f(b, 6), f(b, 7)],
        path,
        qp_iterations: u32::from_le_bytes(b[104..108].try_into().expect("4 bytes")),
        cost: f(b, 8),
        terminal: [f(b, 9), f(b, 10)],
        du0_first: f(b, 11),
        guard_clamped: b[109] == 1,
    };
    Ok(TraceRow { k: k as usize, t: f(b, 0), r: f(b, 1), y: f(b, 2), step })
}

/// Check the file header of `input`.
pub fn read_header(input: &mut dyn Read) -> Result<(), BinaryTraceError> {
    let mut h = [0u8; HEADER_BYTES];
    let got = read_full(input, &mut h)?;
    if got < HEADER_BYTES || h[..8] != MAGIC {
        return Err(BinaryTraceError::BadMagic { found: h[..got.min(8)].to_vec() });
    }
    let version = u32::from_le_bytes(h[8..12].try_into().expect("4 bytes"));
    if version != VERSION {
        return Err(BinaryTraceError::BadVersion { found: version });
    }
    let size = u32::from_le_bytes(h[12..16].try_into().expect("4 bytes"));
    if size as usize != ROW_BYTES {
        return Err(BinaryTraceError::BadRowSize { found: size });
    }
    Ok(())
}

/// Read into `buf` until it is full or the input ends; the bytes read.
fn read_full(input: &mut dyn Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match input.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(m) => n += m,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// Every row of a binary trace, in order, given to `each` (one record in memory at a time).
/// Returns the number of rows.
pub fn for_each_row(input: &mut dyn Read, mut each: impl FnMut(&TraceRow) -> std::io::Result<()>) -> Result<u64, BinaryTraceError> {
    read_header(input)?;
    let mut rec = [0u8; ROW_BYTES];
    let mut index = 0u64;
    loop {
        match read_full(input, &mut rec)? {
            0 => return Ok(index),
            n if n < ROW_BYTES => return Err(BinaryTraceError::Truncated { complete: index, bytes: n }),
            _ => {}
        }
        each(&decode(&rec, index)?)?;
        index += 1;
    }
}

/// Convert a binary trace into the text of `trace.csv` (header and rows), streaming.
pub fn to_csv(input: &mut dyn Read, output: &mut dyn Write) -> Result<u64, BinaryTraceError> {
    output.write_all(crate::trace::csv_header().as_bytes())?;
    let mut line = String::with_capacity(512);
    let n = for_each_row(input, |row| {
        line.clear();
        crate::trace::write_csv_row(&mut line, row);
        output.write_all(line.as_bytes())
    })?;
    output.flush()?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trace::Trace;

    fn rows() -> Vec<TraceRow> {
        let mut a = StepOutput::law(1.5, StepPath::Optimal, [0.1, -2.0, 3e-9]);
        a.qp_iterations = 7;
        a.cost = 12.25;
        a.terminal = [1.0, f64::NAN];
        a.guard_clamped = true;
        let b = StepOutput::law(-0.25, StepPath::Law, [f64::NAN; 3]);
        vec![TraceRow { k: 0, t: 0.0, r: 1.0, y: f64::NAN, step: a }, TraceRow { k: 1, t: 0.05, r: 1.0, y: 0.123456789, step: b }]
    }

    #[test]
    fn binary_rows_convert_to_the_csv_of_the_same_rows() {
        let rows = rows();
        let mut bin = header().to_vec();
        for r in &rows {
            bin.extend_from_slice(&encode(r));
        }
        let mut csv = Vec::new();
        assert_eq!(to_csv(&mut bin.as_slice(), &mut csv).unwrap(), 2);
        assert_eq!(String::from_utf8(csv).unwrap(), Trace { rows: rows.clone() }.to_csv());
        // every field round-trips (NaN as NaN)
        let back = decode(&encode(&rows[0]), 0).unwrap();
        assert_eq!(encode(&back), encode(&rows[0]));
    }

    #[test]
    fn a_damaged_binary_trace_is_refused_naming_what() {
        let rows = rows();
        let mut bin = header().to_vec();
        bin.extend_from_slice(&encode(&rows[0]));
        let mut sink = Vec::new();
        let mut bad = bin.clone();
        bad[0] = b'X';
        assert!(matches!(to_csv(&mut bad.as_slice(), &mut sink), Err(BinaryTraceError::BadMagic { .. })));
        let mut bad = bin.clone();
        bad[HEADER_BYTES + 108] = 9;
        let e = to_csv(&mut bad.as_slice(), &mut sink).unwrap_err();
        assert!(e.to_string().contains("`path` = 9"), "{e}");
        let mut bad = bin.clone();
        bad.extend_from_slice(&[0; 5]);
        assert!(matches!(to_csv(&mut bad.as_slice(), &mut sink), Err(BinaryTraceError::Truncated { complete: 1, bytes: 5 })));
        let mut bad = bin.clone();
        bad[8] = 2;
        assert!(matches!(to_csv(&mut bad.as_slice(), &mut sink), Err(BinaryTraceError::BadVersion { found: 2 })));
    }
}
