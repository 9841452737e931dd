//! The `hybrid` wake-up (docs/protocol.md §4) end to end: `madrpc run --wait hybrid` with its
//! `plant-process` child over real iceoryx2 services, in lockstep (the trace equals the
//! in-process simulation) and in real time (the run completes within the limits, every sample is
//! answered or counted as missed), and the command lines that take the new lists. Counts only:
//! no timing is asserted.

use shared_types::testing::{process_test_lock as serial, wait_exit};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

mod common;
use common::{json, madrpc_exe, plant_exe};

fn run(args: &[&str], out: &Path) -> (i32, String, String) {
    let mut c = Command::new(madrpc_exe());
    c.arg("run").args(args).arg("--out").arg(out).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    let mut child = c.spawn().unwrap();
    wait_exit(&mut child, Duration::from_secs(300))
}

/// What the controller's hybrid waits did, from `latency.json`.
fn hybrid_counts(lat: &serde_json::Value) -> (u64, u64, u64) {
    let h = &lat["faults"]["controller_hybrid"];
    assert!(h.is_object(), "latency.json lacks faults.controller_hybrid: {lat}");
    let n = |k: &str| h[k].as_u64().unwrap_or_else(|| panic!("controller_hybrid.{k}: {h}"));
    assert!(n("margin_ns") >= shared_types::wake::HYBRID_MARGIN_MIN_NS && n("margin_ns") <= shared_types::wake::HYBRID_MARGIN_MAX_NS);
    (n("sleeps"), n("polled"), n("fallbacks"))
}

#[test]
fn a_hybrid_lockstep_run_equals_the_in_process_simulation() {
    let _s = serial();
    let dir = common::tmpdir("hybrid", "lock");
    let sim = Command::new(madrpc_exe()).args(["sim", "--scenario", "dcmotor", "--out"]).arg(dir.join("sim")).output().unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    let l = common::loop_name("hyb", "lock");
    let (code, out, err) = run(&["--scenario", "dcmotor", "--mode", "lockstep", "--wait", "hybrid", "--loop", &l], &dir.join("run"));
    assert_eq!(code, 0, "{out}\n{err}");
    let a = std::fs::read_to_string(dir.join("sim/trace.csv")).unwrap();
    let b = std::fs::read_to_string(dir.join("run/trace.csv")).unwrap();
    assert_eq!(a, b, "the hybrid lockstep trace differs from the simulation");
    let lat = json(&dir.join("run/latency.json"));
    assert_eq!(lat["wait"], "hybrid");
    assert_eq!(lat["faults"]["end"], "completed");
    // No schedule in lockstep: no sleeps; every measurement taken by the poll or the event
    // fallback (the end-of-run message included).
    let (sleeps, polled, fallbacks) = hybrid_counts(&lat);
    let rows = b.lines().count() as u64 - 1;
    assert_eq!(sleeps, 0);
    assert!(polled + fallbacks > rows, "{polled} + {fallbacks} waits for {rows} samples");
    assert_eq!(json(&dir.join("run/plant.json"))["wait"], "hybrid");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_hybrid_realtime_run_completes_within_the_limits_with_every_sample_accounted_for() {
    let _s = serial();
    let dir = common::tmpdir("hybrid", "rt");
    let l = common::loop_name("hyb", "rt");
    let (code, out, err) =
        run(&["--scenario", "dcmotor", "--mode", "realtime", "--ts-wall", "2ms", "--wait", "hybrid", "--loop", &l], &dir);
    assert_eq!(code, 0, "{out}\n{err}");
    // SCHED_FIFO is asked for (granted or refused, it is reported, never fatal).
    assert!(err.contains("SCHED_FIFO"), "{err}");
    let plant = json(&dir.join("plant.json"));
    assert_eq!(plant["completed"], true);
    assert_eq!(plant["wait"], "hybrid");
    assert_eq!(plant["clamps"]["count"], 0, "the plant had to clamp the controller's input");
    let n = plant["n_samples"].as_u64().unwrap();
    let accepted = plant["actuations"]["accepted"].as_u64().unwrap();
    let missed = plant["actuations"]["missed"].as_u64().unwrap();
    assert_eq!(accepted + missed, n, "every sample answered or counted as missed: {plant}");
    let lat = json(&dir.join("latency.json"));
    assert_eq!(lat["wait"], "hybrid");
    assert_eq!(lat["faults"]["end"], "completed");
    assert_eq!(lat["faults"]["every_sample_counted"], true);
    let handled = lat["faults"]["counters"]["handled"].as_u64().unwrap();
    let (_, polled, fallbacks) = hybrid_counts(&lat);
    assert!(polled + fallbacks >= handled, "{polled} + {fallbacks} waits for {handled} samples");
    let m = json(&dir.join("metrics.json"));
    assert!(m["audit"]["u_violation_max"].as_f64().unwrap() <= 1e-9);
    // The audit's rate is between the controller's consecutive outputs; each step's rate rows are
    // relative to the input the plant really applied (docs/method.md §5). After a missed answer
    // (the plant held) the two differ, and the applied input's rate is what the plant's clamp
    // count above (magnitude and rate, against what it applied) already checks.
    if missed == 0 {
        assert!(m["audit"]["du_violation_max"].as_f64().unwrap() <= 1e-9, "{}", m["audit"]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_wait_lists_accept_hybrid_and_refuse_unknown_strategies() {
    // plant-process and madrpc run / bench loop parse `hybrid`; an unknown name is a usage error
    // naming the three.
    let o = Command::new(plant_exe()).args(["--scenario", "dcmotor", "--wait", "bogus"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("hybrid"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new(madrpc_exe()).args(["run", "--wait", "bogus"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("`spin`, `event` or `hybrid`"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new(madrpc_exe()).args(["bench", "loop", "--wait", "spin,hybrid,nope"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    let o = Command::new(madrpc_exe()).args(["bench", "loop", "--placement", "separate,elsewhere"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("same"), "{}", String::from_utf8_lossy(&o.stderr));
}
