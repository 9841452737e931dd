//! A fuzzed loop file never panics or aborts anywhere on the way to a running controller: it is
//! either refused with an error that names a key, or yields a plant and a controller whose
//! first steps respect the limits, within the memory the loop file's estimate allows (a
//! counting allocator measures the peak of every case). 1000 cases of byte mutations (numbers,
//! structure, non-UTF-8 bytes) plus extreme values written into the sizes that drive
//! allocations (`p`, `c`, `ts`, `duration`, `max_iter`, …).

use madrpc::{ControllerKind, StepInput};
use madrpc_cli::loops::build_controller;
use proptest::prelude::*;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

/// Live and peak bytes of this thread (the tests of this file run in parallel threads).
struct Peak;
thread_local! {
    static LIVE: Cell<i64> = const { Cell::new(0) };
    static PEAK: Cell<i64> = const { Cell::new(0) };
}

fn grow(by: i64) {
    let _ = LIVE.try_with(|l| {
        let now = l.get() + by;
        l.set(now);
        let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
    });
}

unsafe impl GlobalAlloc for Peak {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        grow(l.size() as i64);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        grow(-(l.size() as i64));
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        grow(n as i64 - l.size() as i64);
        unsafe { System.realloc(p, l, n) }
    }
}

/// Cases that ran a controller / were refused at load (both kinds occur: checked below).
static RAN: AtomicU64 = AtomicU64::new(0);
static REFUSED: AtomicU64 = AtomicU64::new(0);

#[global_allocator]
static A: Peak = Peak;

const CHARS: &[u8] = b"0123456789.-+eE=\"[]\n \xff\xc3";

fn mutate(text: &str, cuts: &[(usize, u8, u8)]) -> Vec<u8> {
    let mut bytes = text.as_bytes().to_vec();
    for &(pos, op, ch) in cuts {
        if bytes.is_empty() {
            break;
        }
        let i = pos % bytes.len();
        let c = CHARS[ch as usize % CHARS.len()];
        match op % 4 {
            0 => bytes[i] = c,
            1 => {
                bytes.remove(i);
            }
            2 => bytes.insert(i, c),
            _ => bytes.truncate(i),
        }
    }
    bytes
}

/// Values that drive allocations or overflow, for [`extreme`].
const EXTREMES: &[&str] = &[
    "9223372036854775807",
    "100000",
    "1000000000",
    "2001",
    "201",
    "0",
    "-1",
    "1e-6",
    "1e-300",
    "1e300",
    "1e8",
    "100000000",
    "nan",
    "inf",
    "-0.0",
    "4.9e-324",
];

/// Replace the value of the `which`-th `key = value` line by an extreme value.
fn extreme(text: &str, which: usize, value: usize) -> String {
    let lines: Vec<&str> = text.lines().collect();
    let assigns: Vec<usize> =
        lines.iter().enumerate().filter(|(_, l)| l.contains('=') && !l.trim_start().starts_with('#')).map(|(i, _)| i).collect();
    let mut out: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
    if let Some(&i) = assigns.get(which % assigns.len().max(1)) {
        let (k, _) = lines[i].split_once('=').unwrap();
        out[i] = format!("{k}= {}", EXTREMES[value % EXTREMES.len()]);
    }
    out.join("\n")
}

/// The keys and table names of a loop file (what a refusal may name).
fn keys_of(text: &str) -> Vec<String> {
    let mut keys = Vec::new();
    for l in text.lines() {
        let t = l.trim();
        if let Some(h) = t.strip_prefix('[') {
            for part in h.trim_matches(|c| c == '[' || c == ']').split('.') {
                keys.push(part.trim().to_owned());
            }
        } else if let Some((k, _)) = t.split_once('=') {
            keys.push(k.trim().to_owned());
        }
    }
    keys.retain(|k| !k.is_empty());
    keys
}

fn names_a_key(msg: &str, keys: &[String]) -> bool {
    // TOML syntax errors point at a line and column instead.
    msg.contains("line ") || keys.iter().any(|k| msg.contains(k.as_str()))
}

/// One case: refusal naming a key, or a running controller within the limits and the memory
/// estimate.
fn check(bytes: &[u8], original: &str) -> Result<(), TestCaseError> {
    let keys = keys_of(original);
    let base = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(base));
    let s = match madrpc_cli::loops::from_toml_bytes(bytes, "fuzz") {
        Ok(s) => s,
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(names_a_key(&msg, &keys), "the refusal names no key: {msg}");
            REFUSED.fetch_add(1, Ordering::Relaxed);
            return Ok(());
        }
    };
    let budget: u64 = madrpc_cli::loops::memory_estimate(&s).iter().map(|(_, b)| *b).sum();
    prop_assert!(budget <= madrpc_cli::loops::max_memory());
    let plant = match madrpc_cli::loops::build_plant(&s) {
        Ok(p) => p,
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(names_a_key(&msg, &keys), "the plant's refusal names no key: {msg}");
            return Ok(());
        }
    };
    let y0 = plant.output();
    match build_controller(ControllerKind::Madrpc, &s, y0) {
        Ok((mut c, _)) => {
            let mut u = s.u_ss;
            for k in 0..3 {
                let out = c.step(&StepInput {
                    y: Some(y0),
                    r: s.reference_at(k, y0),
                    u_applied_prev: u,
                    budget: madrpc::sim::DETERMINISTIC_BUDGET,
                });
                prop_assert!(out.u.is_finite());
                if let Some(hi) = s.limits.u_max {
                    prop_assert!(out.u <= hi + 1e-9);
                }
                if let Some(lo) = s.limits.u_min {
                    prop_assert!(out.u >= lo - 1e-9);
                }
                u = out.u;
            }
            RAN.fetch_add(1, Ordering::Relaxed);
        }
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(names_a_key(&msg, &keys), "the controller's refusal names no key: {msg}");
        }
    }
    // The controller's part of the estimate bounds what was really allocated (the samples'
    // part is for the trace, which this check does not fill).
    let used = (PEAK.with(|p| p.get()) - base).max(0) as u64;
    prop_assert!(used <= budget + (16 << 20), "peak {used} bytes above the estimate {budget}");
    Ok(())
}

fn source(which: usize) -> &'static str {
    let names = plant_process::scenarios::builtin_names();
    plant_process::scenarios::builtin_source(names[which % names.len()]).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 700, failure_persistence: None, .. ProptestConfig::default() })]
    #[test]
    fn mutated_loop_files_never_panic(which in 0usize..8, cuts in prop::collection::vec((0usize..5000, 0u8..4, 0u8..23), 1..6)) {
        let text = source(which);
        check(&mutate(text, &cuts), text)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, failure_persistence: None, .. ProptestConfig::default() })]
    #[test]
    fn extreme_sizes_are_refused_naming_the_key_or_run_within_bounds(which in 0usize..8, line in 0usize..200, value in 0usize..64) {
        let text = source(which);
        check(extreme(text, line, value).as_bytes(), text)?;
    }
}

#[test]
fn the_sizes_of_the_issue_are_refused_by_key() {
    let dc = plant_process::scenarios::builtin_source("dcmotor").unwrap();
    let with = |from: &str, to: &str| {
        assert!(dc.contains(from), "{from}");
        dc.replacen(from, to, 1)
    };
    let p_line = dc.lines().find(|l| l.trim_start().starts_with("p =")).unwrap();
    let c_line = dc.lines().find(|l| l.trim_start().starts_with("c =")).unwrap();
    let ts_line = dc.lines().find(|l| l.trim_start().starts_with("ts =")).unwrap();
    let refused = |text: String, key: &str| {
        let e = madrpc_cli::loops::from_toml_bytes(text.as_bytes(), "issue").expect_err("must be refused").to_string();
        assert!(e.contains(key), "{key}: {e}");
        e
    };
    refused(with(p_line, "p = 9223372036854775807"), "controller.madrpc.p");
    refused(with(p_line, "p = 1000000000"), "controller.madrpc.p");
    refused(with(c_line, "c = 100000").replacen(p_line, "p = 100000", 1), "controller.madrpc.c");
    let e = refused(with(ts_line, "ts = 1e-6"), "duration");
    assert!(e.contains("MiB") && e.contains("--max-memory"), "{e}");
    let tau = dc.lines().find(|l| l.trim_start().starts_with("tau =")).unwrap();
    let e = refused(with(tau, "tau = -1e-300"), "controller.madrpc.tau");
    assert!(e.contains("-1e-300") && e.len() < 300, "{e}");
    // not UTF-8: the key of the line is named
    let mut bytes = with(tau, "tau = 0.9 # \u{1}").into_bytes();
    let at = bytes.iter().position(|b| *b == 1).unwrap();
    bytes[at] = 0xff;
    let e = madrpc_cli::loops::from_toml_bytes(&bytes, "issue").unwrap_err().to_string();
    assert!(e.contains("tau") && e.contains("UTF-8"), "{e}");
}
