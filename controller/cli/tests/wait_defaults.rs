//! The choice of wake-up strategy as a user meets it: busy-polling with both
//! processes on one CPU is refused by `madrpc run` (before anything runs) and skipped with its
//! reason by `bench loop`; a real-time run that names no wake-up strategy runs `hybrid` (a
//! lockstep one `event`); the hybrid warm-up is counted and the plant's report cuts every round
//! trip in three segments (docs/protocol.md §4). Counts and records only: no timing is asserted.

use shared_types::testing::{process_test_lock as serial, wait_exit};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

mod common;
use common::{json, madrpc_exe};

fn run(args: &[&str], out: &Path) -> (i32, String, String) {
    let mut c = Command::new(madrpc_exe());
    c.arg("run").args(args).arg("--out").arg(out).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    let mut child = c.spawn().unwrap();
    wait_exit(&mut child, Duration::from_secs(300))
}

#[test]
fn spin_with_the_plant_pinned_to_the_controllers_cpu_is_refused_before_anything_runs() {
    let dir = common::tmpdir("wait", "refuse");
    let l = common::loop_name("h2", "refuse");
    let (code, out, err) = run(
        &[
            "--scenario",
            "dcmotor",
            "--mode",
            "realtime",
            "--ts-wall",
            "1ms",
            "--wait",
            "spin",
            "--cpu",
            "1",
            "--plant-cpu",
            "1",
            "--loop",
            &l,
        ],
        &dir,
    );
    assert_eq!(code, 1, "refused before anything ran (exit code 1)\n{out}\n{err}");
    assert!(err.contains("refusing the run") && err.contains("--wait spin") && err.contains("CPU 1"), "{err}");
    assert!(err.contains("hybrid"), "the message names the way out: {err}");
    assert!(!err.contains("plant-process:"), "no plant was started: {err}");
    assert!(!dir.join("latency.json").exists(), "nothing ran");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_realtime_run_without_wait_is_hybrid_warms_up_and_reports_the_round_trip_segments() {
    let _s = serial();
    let dir = common::tmpdir("wait", "default");
    let l = common::loop_name("h2", "default");
    let (code, out, err) = run(&["--scenario", "dcmotor", "--mode", "realtime", "--ts-wall", "2ms", "--loop", &l], &dir);
    assert_eq!(code, 0, "{out}\n{err}");
    let lat = json(&dir.join("latency.json"));
    assert_eq!(lat["wait"], "hybrid", "real time defaults to the hybrid wait");
    assert_eq!(lat["faults"]["end"], "completed");
    let plant = json(&dir.join("plant.json"));
    assert_eq!(plant["wait"], "hybrid", "the plant child runs the same strategy");
    // The warm-up ran only after a sleep (counted; at most one per wait that slept).
    let h = &lat["faults"]["controller_hybrid"];
    let (warm_ups, sleeps) = (h["warm_ups"].as_u64().unwrap(), h["sleeps"].as_u64().unwrap());
    assert!(warm_ups <= sleeps, "{h}");
    // Every accepted answer is cut in the three segments.
    let rtt = plant["round_trip_ns"]["count"].as_u64().unwrap();
    assert_eq!(rtt, plant["actuations"]["accepted"].as_u64().unwrap());
    for seg in ["to_controller", "in_controller", "to_plant"] {
        assert_eq!(plant["round_trip_segments_ns"][seg]["count"].as_u64(), Some(rtt), "{seg}: {plant}");
        assert!(lat["histograms"][format!("round_trip_{seg}")]["p50_ns"].is_u64(), "latency.json carries round_trip_{seg}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_lockstep_run_without_wait_uses_the_event_wait() {
    let _s = serial();
    let dir = common::tmpdir("wait", "lockstep");
    let l = common::loop_name("h2", "lockstep");
    let (code, out, err) = run(&["--scenario", "dcmotor", "--mode", "lockstep", "--loop", &l], &dir);
    assert_eq!(code, 0, "{out}\n{err}");
    assert_eq!(json(&dir.join("latency.json"))["wait"], "event");
    assert_eq!(json(&dir.join("plant.json"))["wait"], "event");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_loop_skips_spin_on_one_core_with_its_reason_and_runs_the_rest() {
    let _s = serial();
    let dir = common::tmpdir("wait", "bench");
    let records = common::bench_records(
        &["loop", "--steps", "100", "--ts-wall", "2ms", "--wait", "spin,hybrid", "--placement", "same", "--floor-share", "0.1"],
        &dir,
        "loop.json",
    );
    assert_eq!(records.len(), 2, "{records:?}");
    let spin = records.iter().find(|r| r["wait"] == "spin").expect("a record for the skipped configuration");
    assert_eq!(spin["placement"], "same");
    let why = spin["skipped"].as_str().expect("the reason it was skipped");
    assert!(why.contains("starve"), "{why}");
    assert!(spin.get("latency").is_none(), "nothing ran: {spin}");
    let hybrid = records.iter().find(|r| r["wait"] == "hybrid").unwrap();
    assert!(hybrid.get("skipped").is_none());
    assert_eq!(hybrid["latency"]["faults"]["end"], "completed");
    assert!(hybrid["latency"]["histograms"]["round_trip_to_plant"]["count"].is_u64());
    let summary = std::fs::read_to_string(dir.join("out/summary.md")).unwrap();
    assert!(summary.contains("| same | spin | skipped: "), "{summary}");
    assert!(summary.contains("Round trip in segments"), "{summary}");
    let _ = std::fs::remove_dir_all(&dir);
}
