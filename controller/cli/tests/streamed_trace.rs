//! The streamed trace of `madrpc run` (real processes over iceoryx2, no mocks): a long lockstep
//! run writes a complete trace equal to the in-process simulation's; rotation by size and the
//! binary format give the same rows; an open-ended run (`--duration unbounded`) stopped by
//! SIGTERM ends with exit 0, a complete trace, interval latency logs readable by hdrhistogram's
//! reader; and a loop file of 1e8 samples runs (its memory does not follow its length). No
//! timing is asserted.

use shared_types::testing::{process_test_lock as serial, wait_exit};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{json, madrpc_exe};

const TWO_LAGS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/two_lags.toml");

/// The two-lags example loop file with another duration, written into `dir`.
fn two_lags_lasting(dir: &Path, duration: &str) -> PathBuf {
    let text = std::fs::read_to_string(TWO_LAGS).unwrap().replace("duration = 40.0", &format!("duration = {duration}"));
    let p = dir.join("long.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn run(args: &[&str], out: &Path) -> Child {
    common::spawn_run(args, out)
}

fn sim(scenario: &str, out: &Path) {
    let o = Command::new(madrpc_exe()).args(["sim", "--scenario", scenario, "--out"]).arg(out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The rows (without the header line) of the CSV parts, in order.
fn rows_of(parts: &[PathBuf]) -> String {
    let mut s = String::new();
    for p in parts {
        let t = std::fs::read_to_string(p).unwrap();
        let (head, rest) = t.split_once('\n').unwrap();
        assert_eq!(head, madrpc::trace::TRACE_COLUMNS.join(","), "{}", p.display());
        s.push_str(rest);
    }
    s
}

/// `trace.<ext>`, `trace.1.<ext>`, … that exist in `dir`.
fn parts(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut v = vec![dir.join(format!("trace.{ext}"))];
    for i in 1.. {
        let p = dir.join(format!("trace.{i}.{ext}"));
        if !p.exists() {
            break;
        }
        v.push(p);
    }
    v
}

fn terminate(child: &Child) {
    let rc = unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert_eq!(rc, 0);
}

/// Resident memory of a process in KiB (`VmRSS` of /proc).
fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines().find(|l| l.starts_with("VmRSS:"))?.split_whitespace().nth(1)?.parse().ok()
}

/// Wait until `f` holds (or panic after `limit`).
fn wait_for(limit: Duration, what: &str, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn a_long_lockstep_run_streams_a_trace_equal_to_the_in_memory_simulation() {
    let _s = serial();
    let dir = common::tmpdir("stream", "long");
    // 200 001 samples
    let lf = two_lags_lasting(&dir, "20000.0");
    let lf = lf.to_str().unwrap();
    sim(lf, &dir.join("sim"));
    let l = common::loop_name("strm", "long");
    let mut c = run(&["--scenario", lf, "--mode", "lockstep", "--loop", &l, "--quiet"], &dir.join("run"));
    let (code, out, err) = wait_exit(&mut c, Duration::from_secs(900));
    assert_eq!(code, 0, "{out}\n{err}");
    let a = std::fs::read(dir.join("sim/trace.csv")).unwrap();
    let b = std::fs::read(dir.join("run/trace.csv")).unwrap();
    assert_eq!(a.len(), b.len(), "the streamed trace has another length");
    assert!(a == b, "the streamed trace differs from the simulation's");
    let lat = json(&dir.join("run/latency.json"));
    assert_eq!(lat["faults"]["trace"]["rows_written"], 200_001);
    assert_eq!(lat["faults"]["trace"]["rows_dropped"], 0);
    assert_eq!(lat["faults"]["counters"]["trace_dropped"], 0);
    // The online metrics equal the batch metrics of the simulation.
    let (ms, mr) = (json(&dir.join("sim/metrics.json")), json(&dir.join("run/metrics.json")));
    assert_eq!(ms["segments"], mr["segments"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn rotated_and_binary_traces_hold_the_same_rows() {
    let _s = serial();
    let dir = common::tmpdir("stream", "rot");
    sim("dcmotor", &dir.join("sim"));
    let want = rows_of(&[dir.join("sim/trace.csv")]);
    for format in ["csv", "bin"] {
        let l = common::loop_name("strm", format);
        let out = dir.join(format);
        // 0.008 MB: a part holds about 50 rows of the 301
        let mut c = run(&["--mode", "lockstep", "--loop", &l, "--quiet", "--trace-max-mb", "0.008", "--trace-format", format], &out);
        let (code, o, e) = wait_exit(&mut c, Duration::from_secs(300));
        assert_eq!(code, 0, "{o}\n{e}");
        let ps = parts(&out, format);
        assert!(ps.len() >= 4, "{format}: {} part(s)", ps.len());
        for p in &ps {
            let len = std::fs::metadata(p).unwrap().len();
            assert!(len <= 8000, "{}: {len} bytes, above --trace-max-mb", p.display());
        }
        let csvs: Vec<PathBuf> = if format == "csv" {
            ps
        } else {
            ps.iter()
                .map(|p| {
                    let to = p.with_extension("csv");
                    let o = Command::new(madrpc_exe()).arg("trace-convert").arg(p).arg(&to).output().unwrap();
                    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
                    to
                })
                .collect()
        };
        assert!(rows_of(&csvs) == want, "{format}: the parts' rows differ from the simulation's trace");
        let lat = json(&out.join("latency.json"));
        assert_eq!(lat["faults"]["trace"]["files"].as_array().unwrap().len(), csvs.len());
    }
    // --trace-keep 2: the newest two parts are left, holding the trace's last rows; what was
    // deleted is counted, and the counts add up to the whole run.
    let l = common::loop_name("strm", "keep");
    let out = dir.join("keep");
    let mut c = run(&["--mode", "lockstep", "--loop", &l, "--quiet", "--trace-max-mb", "0.008", "--trace-keep", "2"], &out);
    let (code, o, e) = wait_exit(&mut c, Duration::from_secs(300));
    assert_eq!(code, 0, "{o}\n{e}");
    assert!(!out.join("trace.csv").exists(), "the first part was deleted");
    let left: Vec<PathBuf> = (1..1000).map(|i| out.join(format!("trace.{i}.csv"))).filter(|p| p.exists()).collect();
    assert_eq!(left.len(), 2, "{left:?}");
    let lat = json(&out.join("latency.json"));
    let t = &lat["faults"]["trace"];
    let rows_left = rows_of(&left);
    assert!(want.ends_with(&rows_left), "the parts left are the trace's last rows");
    let deleted = t["rows_deleted"].as_u64().unwrap();
    assert_eq!(deleted + rows_left.lines().count() as u64, t["rows_written"].as_u64().unwrap(), "{t}");
    assert_eq!(t["rows_written"].as_u64().unwrap(), want.lines().count() as u64, "{t}");
    let highest: u64 = left.last().unwrap().to_string_lossy().rsplit('.').nth(1).unwrap().parse().unwrap();
    assert_eq!(t["parts_deleted"].as_u64().unwrap(), highest + 1 - 2, "{t}");
    assert!(o.contains("(--trace-keep)"), "{o}");
    // refused at start, naming the flag and the rule
    for (args, says) in [
        (&["--trace-keep", "0", "--trace-max-mb", "1"][..], "--trace-keep = 0: must be >= 1"),
        (&["--trace-keep", "3"][..], "needs --trace-max-mb"),
    ] {
        let mut c = run(&[&["--mode", "lockstep", "--loop", &common::loop_name("strm", "bad")][..], args].concat(), &dir.join("bad-keep"));
        let (code, _o, e) = wait_exit(&mut c, Duration::from_secs(60));
        assert_ne!(code, 0);
        assert!(e.contains(says), "{e}");
    }
    // A damaged binary trace is refused with what is wrong.
    let bad = dir.join("bad.bin");
    std::fs::write(&bad, b"MADRPCTX-not-a-trace").unwrap();
    let o = Command::new(madrpc_exe()).arg("trace-convert").arg(&bad).arg(dir.join("bad.csv")).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a binary trace"), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_unbounded_run_stopped_by_sigterm_ends_cleanly_with_a_complete_trace() {
    let _s = serial();
    let dir = common::tmpdir("stream", "unb");
    let out = dir.join("run");
    let l = common::loop_name("strm", "unb");
    let mut c = run(&["--mode", "lockstep", "--loop", &l, "--duration", "unbounded", "--report-every", "1s"], &out);
    // Beyond the loop file's 301 samples, and at least two snapshots.
    wait_for(Duration::from_secs(120), "3 interval-log entries", || {
        std::fs::read_to_string(out.join("latency.hlog")).is_ok_and(|t| t.lines().filter(|l| l.starts_with("Tag=answer,")).count() >= 3)
    });
    let snap = json(&out.join("latency.json"));
    assert_eq!(snap["running"], true, "{snap}");
    terminate(&c);
    let (code, o, e) = wait_exit(&mut c, Duration::from_secs(60));
    assert_eq!(code, 0, "{o}\n{e}");
    assert!(e.contains("madrpc: ") && e.contains("samples (k = "), "no status line on stderr:\n{e}");
    let lat = json(&out.join("latency.json"));
    assert_eq!(lat["faults"]["end"], "signal");
    let written = lat["faults"]["trace"]["rows_written"].as_u64().unwrap();
    assert!(written > 301, "{written} rows: the run stopped at the loop file's duration");
    assert_eq!(lat["faults"]["trace"]["rows_dropped"], 0);
    assert_eq!(lat["faults"]["every_sample_counted"], true);
    assert_eq!(lat["faults"]["plant_exit_status"], "exit status: 0", "{lat}");
    // The trace is complete: one row per sample, k = 0, 1, 2, … (t = k Ts).
    let text = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let rows: Vec<&str> = text.lines().skip(1).collect();
    assert_eq!(rows.len() as u64, written);
    for (k, r) in rows.iter().enumerate() {
        let t: f64 = r.split(',').next().unwrap().parse().unwrap();
        assert!((t - k as f64 * 0.05).abs() < 1e-6, "row {k}: t = {t}");
    }
    let metrics = json(&out.join("metrics.json"));
    assert!(!metrics["segments"].as_array().unwrap().is_empty());
    // The interval log is readable by hdrhistogram's interval-log reader, every histogram decodes.
    let log = std::fs::read(out.join("latency.hlog")).unwrap();
    let mut decoder = hdrhistogram::serialization::Deserializer::new();
    let mut answers = 0u64;
    for entry in hdrhistogram::serialization::interval_log::IntervalLogIterator::new(&log) {
        if let hdrhistogram::serialization::interval_log::LogEntry::Interval(i) = entry.unwrap() {
            let bytes = base64_decode(i.encoded_histogram());
            let h: hdrhistogram::Histogram<u64> = decoder.deserialize(&mut bytes.as_slice()).unwrap();
            if i.tag().map(|t| t.as_str()) == Some("answer") {
                answers += h.len();
            }
        }
    }
    assert_eq!(answers, written, "the intervals' answer histograms count every answered sample");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Standard base64 (the interval log's encoding of a compressed histogram).
fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let bytes: Vec<u8> = s.bytes().filter(|c| *c != b'=').collect();
    let mut out = Vec::new();
    for chunk in bytes.chunks(4) {
        let mut acc = 0u32;
        for (i, c) in chunk.iter().enumerate() {
            acc |= (val(*c) as u32) << (18 - 6 * i);
        }
        let n = chunk.len() * 6 / 8;
        for i in 0..n {
            out.push((acc >> (16 - 8 * i)) as u8);
        }
    }
    out
}

#[test]
fn a_loop_file_of_1e8_samples_runs_with_flat_memory() {
    let _s = serial();
    let dir = common::tmpdir("stream", "1e8");
    // ts = 0.1, 1e7 s: 1e8 + 1 samples (the most a loop file may have).
    let lf = two_lags_lasting(&dir, "1e7");
    let lf = lf.to_str().unwrap();
    // `sim` keeps the whole trace in memory: refused before anything is allocated, naming the key.
    let o = Command::new(madrpc_exe()).args(["sim", "--scenario", lf, "--out"]).arg(dir.join("sim")).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("duration"), "{}", String::from_utf8_lossy(&o.stderr));
    // `run` streams it.
    let out = dir.join("run");
    let l = common::loop_name("strm", "1e8");
    let mut c = run(&["--scenario", lf, "--mode", "lockstep", "--loop", &l, "--quiet", "--report-every", "1s"], &out);
    wait_for(Duration::from_secs(120), "the first snapshot", || {
        std::fs::read_to_string(out.join("latency.json")).is_ok_and(|t| t.contains("\"running\""))
    });
    let rss = rss_kib(c.id()).unwrap();
    eprintln!("controller VmRSS {rss} KiB while running a 1e8-sample loop file");
    assert!(rss < 512 * 1024, "the controller holds {rss} KiB: its memory follows the run's length");
    terminate(&c);
    let (code, o, e) = wait_exit(&mut c, Duration::from_secs(60));
    assert_eq!(code, 0, "{o}\n{e}");
    let lat = json(&out.join("latency.json"));
    assert_eq!(lat["faults"]["end"], "signal");
    assert_eq!(lat["faults"]["plant_exit_status"], "exit status: 0", "the plant child must end with the run: {lat}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_open_ended_plant_is_refused_by_a_controller_not_told_so() {
    let _s = serial();
    let dir = common::tmpdir("stream", "refuse");
    let l = common::loop_name("strm", "refuse");
    let mut plant = Command::new(common::plant_exe())
        .args(["--scenario", "dcmotor", "--loop", &l, "--duration", "unbounded", "--start-timeout", "20s"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut c = run(&["--external-plant", "--mode", "lockstep", "--loop", &l, "--quiet", "--connect-timeout", "20s"], &dir.join("run"));
    let (code, o, e) = wait_exit(&mut c, Duration::from_secs(60));
    assert_eq!(code, 3, "{o}\n{e}");
    assert!(e.contains("n_samples = unbounded") && e.contains("--duration unbounded"), "{e}");
    terminate(&plant);
    let (pc, _, pe) = wait_exit(&mut plant, Duration::from_secs(60));
    assert_eq!(pc, 0, "{pe}");
    std::fs::remove_dir_all(&dir).unwrap();
}
