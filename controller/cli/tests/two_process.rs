//! Controller and plant as separate processes over real iceoryx2 services (no mocks): the
//! lockstep trace equals the in-process simulation, real-time runs keep the limits, and every
//! fault of the issue has its defined behaviour — a plant killed mid-run (restarted child and
//! restarted external plant), bad samples from a misbehaving plant, and a controller killed
//! under the plant's watchdog. Tests that run two busy processes are serialised with a file
//! lock shared with the plant-process tests (the machines have 2 cores). No timing is asserted.

use shared_types::clock::mono_ns;
use shared_types::testing::wait_exit;
use shared_types::transport::PlantPorts;
use shared_types::{
    actuation_flags, encode_name, measurement_flags, Header, LoopName, Measurement, MessageKind, Mode, PlantHello, WaitStrategy,
};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use shared_types::testing::process_test_lock as serial;

mod common;
use common::{json, madrpc_exe, plant_exe};

fn tmpdir(tag: &str) -> PathBuf {
    common::tmpdir("2p", tag)
}

fn loop_name(tag: &str) -> String {
    common::loop_name("t2p", tag)
}

fn madrpc(args: &[&str], out: &Path) -> Command {
    let mut c = Command::new(madrpc_exe());
    c.arg("run").args(args).arg("--out").arg(out).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

/// Rows of a trace.csv as (header, rows of fields).
fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(str::to_owned).collect();
    (header, lines.map(|l| l.split(',').map(str::to_owned).collect()).collect())
}

fn col(header: &[String], name: &str) -> usize {
    header.iter().position(|c| c == name).unwrap()
}

/// The applied inputs of a trace respect the scenario's magnitude limits (to 1e-9). (The rate
/// rows are relative to the *echoed* applied input, which after a miss is the plant's held one;
/// the plant's own clamp count, checked where it matters, covers the rate.)
fn assert_trace_within_limits(path: &Path, scenario: &str) {
    let s = madrpc_cli::loops::load(scenario).unwrap();
    let (h, rows) = csv(path);
    let ui = col(&h, "u");
    for r in &rows {
        let u: f64 = r[ui].parse().unwrap();
        assert!(s.limits.u_max.is_none_or(|v| u <= v + 1e-9) && s.limits.u_min.is_none_or(|v| u >= v - 1e-9), "u = {u}");
    }
}

#[test]
fn lockstep_trace_equals_the_in_process_simulation() {
    let _s = serial();
    // The built-in plants, and a transfer_function plant of one's own served by plant-process.
    let two_lags = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/two_lags.toml");
    for scenario in ["dcmotor", "gf", "gr-uncertain", two_lags] {
        let dir = tmpdir(&format!("lock-{}", scenario.rsplit('/').next().unwrap().replace('.', "_")));
        let sim = Command::new(madrpc_exe()).args(["sim", "--scenario", scenario, "--out"]).arg(dir.join("sim")).output().unwrap();
        assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
        let l = loop_name("lock");
        let mut run = madrpc(&["--scenario", scenario, "--mode", "lockstep", "--loop", &l], &dir.join("run")).spawn().unwrap();
        let (code, out, err) = wait_exit(&mut run, Duration::from_secs(300));
        assert_eq!(code, 0, "{out}\n{err}");
        let (h1, a) = csv(&dir.join("sim/trace.csv"));
        let (h2, b) = csv(&dir.join("run/trace.csv"));
        assert_eq!(h1, h2);
        assert_eq!(a.len(), b.len(), "{scenario}: sample count");
        for (k, (ra, rb)) in a.iter().zip(&b).enumerate() {
            assert_eq!(ra, rb, "{scenario}: sample {k} differs");
        }
        let lat = json(&dir.join("run/latency.json"));
        assert_eq!(lat["faults"]["end"], "completed");
        assert_eq!(lat["paths"]["optimal"].as_u64().unwrap() as usize, b.len());
    }
}

#[test]
fn realtime_run_completes_within_the_limits_and_reports_latency() {
    let _s = serial();
    let dir = tmpdir("rt");
    let l = loop_name("rt");
    let mut run = madrpc(&["--scenario", "dcmotor", "--mode", "realtime", "--ts-wall", "5ms", "--loop", &l], &dir).spawn().unwrap();
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(120));
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(out.contains("p99.9") && out.contains("deadline misses"), "{out}");
    assert_trace_within_limits(&dir.join("trace.csv"), "dcmotor");
    let plant = json(&dir.join("plant.json"));
    assert_eq!(plant["completed"], true);
    assert_eq!(plant["clamps"]["count"], 0, "the plant had to clamp the controller's input");
    let lat = json(&dir.join("latency.json"));
    assert_eq!(lat["ts_wall_ns"], 5_000_000);
    for h in ["read", "observer", "qp", "compute", "answer", "round_trip"] {
        for k in ["p50_ns", "p90_ns", "p99_ns", "p999_ns", "p9999_ns", "max_ns", "count"] {
            assert!(lat["histograms"][h][k].is_u64(), "latency.json lacks {h}.{k}");
        }
    }
    assert!(lat["deadline_misses"].is_u64() && lat["paths"].is_object());
    for f in ["read.hgrm", "observer.hgrm", "qp.hgrm", "compute.hgrm", "answer.hgrm", "metrics.json"] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let m = json(&dir.join("metrics.json"));
    assert!(m["audit"]["u_violation_max"].as_f64().unwrap() <= 1e-9);
}

/// Children of a process, from /proc.
fn children_of(pid: u32) -> Vec<u32> {
    let mut v = Vec::new();
    if let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) {
        for t in tasks.flatten() {
            if let Ok(s) = std::fs::read_to_string(t.path().join("children")) {
                v.extend(s.split_whitespace().filter_map(|x| x.parse::<u32>().ok()));
            }
        }
    }
    v
}

/// The plant child that `madrpc run` (process `pid`) started, once it exists (30 s at most).
fn plant_child_of(pid: u32) -> u32 {
    let t0 = Instant::now();
    loop {
        if let Some(&c) = children_of(pid).first() {
            return c;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "no plant child");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn kill9(pid: u32) {
    // SAFETY: kill(2) of a process this test started (or its child).
    assert_eq!(unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) }, 0);
}

#[test]
fn a_plant_child_killed_mid_run_is_detected_restarted_and_the_run_resumes() {
    let _s = serial();
    let dir = tmpdir("kill");
    let l = loop_name("kill");
    let mut run = madrpc(&["--scenario", "gf", "--mode", "realtime", "--ts-wall", "10ms", "--loop", &l], &dir).spawn().unwrap();
    // Wait until the plant child runs and has served some samples, then SIGKILL it.
    let child = plant_child_of(run.id());
    std::thread::sleep(Duration::from_millis(1000));
    kill9(child);
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(120));
    assert_eq!(code, 0, "{out}\n{err}");
    let lat = json(&dir.join("latency.json"));
    let f = &lat["faults"];
    assert_eq!(f["sessions"], 2, "{f}");
    assert_eq!(f["plant_restarts"], 1, "{f}");
    assert_eq!(f["end"], "completed", "{f}");
    assert!(f["plant_exits"][0].as_str().unwrap().contains("signal 9"), "{f}");
    assert!(f["counters"]["timeouts"].as_u64().unwrap() >= 1, "the silence must have been noticed: {f}");
    assert!(dir.join("trace-session1.csv").is_file());
    assert_trace_within_limits(&dir.join("trace-session1.csv"), "gf");
    assert_trace_within_limits(&dir.join("trace.csv"), "gf");
    // The second session is a whole run of its own (a sample lost just before the end of the
    // run on a loaded machine is not stepped, hence the margin).
    let (_, rows) = csv(&dir.join("trace.csv"));
    let n = madrpc_cli::loops::builtin("gf").unwrap().n_samples();
    assert!(rows.len() + 5 >= n && rows.len() <= n, "{} rows of {n}", rows.len());
}

#[test]
fn an_external_plant_killed_and_started_again_is_picked_up() {
    let _s = serial();
    let dir = tmpdir("ext");
    let l = loop_name("ext");
    let spawn_plant = |report: &str| {
        Command::new(plant_exe())
            .args(["--scenario", "gf", "--loop", &l, "--mode", "realtime", "--ts-wall", "10ms", "--report"])
            .arg(dir.join(report))
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let mut plant = spawn_plant("plant1.json");
    let mut run =
        madrpc(&["--scenario", "gf", "--mode", "realtime", "--external-plant", "--loop", &l, "--connect-timeout", "30s"], &dir.join("run"))
            .spawn()
            .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    kill9(plant.id());
    let _ = plant.wait();
    std::thread::sleep(Duration::from_millis(300));
    let mut plant2 = spawn_plant("plant2.json");
    let (code, _, err2) = wait_exit(&mut plant2, Duration::from_secs(120));
    assert_eq!(code, 0, "restarted plant: {err2}");
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(60));
    assert_eq!(code, 0, "{out}\n{err}");
    let lat = json(&dir.join("run/latency.json"));
    assert_eq!(lat["faults"]["sessions"], 2, "{}", lat["faults"]);
    assert_eq!(lat["faults"]["end"], "completed");
    assert!(lat["faults"]["counters"]["plant_lost_events"].as_u64().unwrap() >= 1, "{}", lat["faults"]);
    let p2 = json(&dir.join("plant2.json"));
    assert_eq!(p2["completed"], true);
    assert_trace_within_limits(&dir.join("run/trace.csv"), "gf");
}

#[test]
fn a_killed_controller_leaves_the_plant_under_its_watchdog() {
    let _s = serial();
    let dir = tmpdir("wd");
    let l = loop_name("wd");
    let mut plant = Command::new(plant_exe())
        .args(["--scenario", "gf", "--loop", &l, "--mode", "realtime", "--ts-wall", "10ms", "--watchdog-misses", "3", "--report"])
        .arg(dir.join("plant.json"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut run = madrpc(&["--scenario", "gf", "--mode", "realtime", "--external-plant", "--loop", &l], &dir.join("run")).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(1200));
    kill9(run.id());
    let _ = run.wait();
    let (code, _, err) = wait_exit(&mut plant, Duration::from_secs(120));
    assert_eq!(code, 0, "{err}");
    let p = json(&dir.join("plant.json"));
    assert!(p["watchdog"]["activations"].as_u64().unwrap() >= 1, "{}", p["watchdog"]);
    assert!(p["watchdog"]["samples"].as_u64().unwrap() >= 1);
    assert_eq!(p["clamps"]["count"], 0);
    assert!(err.contains("watchdog"), "the plant must report the watchdog: {err}");
}

/// A misbehaving plant written with the transport directly: NaN, ±Inf, absurd values, stale and
/// duplicate sequence numbers, a wrong protocol version and magic, another session.
#[test]
fn bad_samples_are_rejected_counted_and_answered_with_the_input_held() {
    let _s = serial();
    let dir = tmpdir("bad");
    let l = loop_name("bad");
    let scenario = madrpc_cli::loops::builtin("gf").unwrap();
    let name = LoopName::new(&l).unwrap();
    let ports = PlantPorts::open(&name, WaitStrategy::Event).unwrap();
    let session = 0x5eed_0001_u64;
    let inf = |v: Option<f64>, d: f64| v.unwrap_or(d);
    let hello = PlantHello {
        header: Header::new(MessageKind::PlantHello, session, 0, mono_ns()),
        ts: scenario.ts,
        ts_wall_ns: 0,
        n_samples: scenario.n_samples() as u64,
        u_min: inf(scenario.limits.u_min, f64::NEG_INFINITY),
        u_max: inf(scenario.limits.u_max, f64::INFINITY),
        du_min: inf(scenario.limits.du_min, f64::NEG_INFINITY),
        du_max: inf(scenario.limits.du_max, f64::INFINITY),
        u_ss: scenario.u_ss,
        y0: 0.0,
        safe_input: scenario.u_ss,
        mode: Mode::Lockstep as u32,
        watchdog_misses: 0,
        model: encode_name("gf"),
        scenario: encode_name("gf"),
        k: 0,
        y: 0.0,
        u_applied: scenario.u_ss,
        controller_pid: 0,
        announce: 0,
    };
    ports.hello.send(&hello).unwrap();
    let mut run = madrpc(&["--scenario", "gf", "--mode", "lockstep", "--external-plant", "--loop", &l], &dir).spawn().unwrap();
    // Wait for the controller's hello (keep the hello history flowing to the late subscriber).
    let t0 = Instant::now();
    loop {
        ports.hello.update_connections().unwrap();
        if let Some(ch) = ports.controller_hello.try_receive().unwrap() {
            if ch.header.session == session {
                break;
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "no controller hello");
        std::thread::sleep(Duration::from_millis(1));
    }
    let meas = |seq: u64, y: f64, u_applied: f64| Measurement {
        header: Header::new(MessageKind::Measurement, session, seq, mono_ns()),
        y,
        u_applied,
        deadline_ns: 0,
        u_applied_source: if seq == 0 { 0 } else { 1 },
        flags: 0,
    };
    let answer = |expect: bool| {
        let deadline = mono_ns() + if expect { 10_000_000_000 } else { 300_000_000 };
        let got = ports.actuation.receive_until(deadline).unwrap().sample();
        if expect {
            Some(got.expect("the controller did not answer"))
        } else {
            assert!(got.is_none(), "the controller answered a message it must ignore: {got:?}");
            None
        }
    };
    // k = 0 good
    ports.measurement.send(&meas(0, 0.0, 0.0)).unwrap();
    let a0 = answer(true).unwrap();
    assert_eq!((a0.answers_seq, a0.path), (0, 0));
    let mut u = a0.u;
    // k = 1 NaN: rejected, answered, input held.
    for (k, y) in [(1u64, f64::NAN), (2, f64::INFINITY), (3, 1e12)] {
        ports.measurement.send(&meas(k, y, u)).unwrap();
        let a = answer(true).unwrap();
        assert_eq!(a.answers_seq, k);
        assert!(a.flags & actuation_flags::MEASUREMENT_REJECTED != 0);
        assert_eq!(a.u, u, "the input must be held on a rejected sample");
        let expected_path = if k >= 3 { 6 } else { 5 }; // plant_lost after 3 in a row
        assert_eq!(a.path, expected_path, "sample {k}");
        u = a.u;
    }
    // A valid sample ends the loss.
    ports.measurement.send(&meas(4, 0.01, u)).unwrap();
    let a4 = answer(true).unwrap();
    assert_eq!((a4.answers_seq, a4.path, a4.flags), (4, 0, 0));
    u = a4.u;
    // Stale and duplicate sequence numbers, another session, a wrong magic: ignored.
    // (Sent back to back, one check for all: ignored samples are no measurement, so a
    // 0.5 s silence of valid ones would count as a time-out.)
    ports.measurement.send(&meas(4, 0.01, u)).unwrap();
    ports.measurement.send(&meas(2, 0.01, u)).unwrap();
    let mut other = meas(5, 0.01, u);
    other.header.session = session + 1;
    ports.measurement.send(&other).unwrap();
    let mut magic = meas(9, 0.01, u);
    magic.header.magic ^= 0xff;
    ports.measurement.send(&magic).unwrap();
    answer(false);
    // A wrong version on the expected sample: rejected, but answered with the input held.
    let mut version = meas(5, 0.01, u);
    version.header.version += 1;
    ports.measurement.send(&version).unwrap();
    let a5 = answer(true).unwrap();
    assert_eq!((a5.answers_seq, a5.path), (5, 5));
    assert_eq!(a5.u, u);
    // The end.
    let mut end = meas(6, 0.01, u);
    end.flags = measurement_flags::END_OF_RUN | measurement_flags::INTERRUPTED;
    ports.measurement.send(&end).unwrap();
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(30));
    // The plant ended its run early (interrupted): the report is written, and the exit code
    // says that the run did not complete.
    assert_eq!(code, 5, "{out}\n{err}");
    assert!(out.contains("end: plant_interrupted"), "{out}");
    let c = &json(&dir.join("latency.json"))["faults"]["counters"];
    assert_eq!(c["rejected_nan"], 1, "{c}");
    assert_eq!(c["rejected_inf"], 1, "{c}");
    assert_eq!(c["rejected_absurd"], 1, "{c}");
    assert_eq!(c["duplicate"], 1, "{c}");
    assert_eq!(c["stale"], 1, "{c}");
    assert_eq!(c["wrong_session"], 1, "{c}");
    assert_eq!(c["bad_magic"], 1, "{c}");
    assert_eq!(c["bad_version"], 1, "{c}");
    assert_eq!(c["rejected_header"], 1, "{c}");
    assert_eq!(c["plant_lost_events"], 1, "{c}");
    assert_eq!(c["plant_recoveries"], 1, "{c}");
}

#[test]
fn ctrl_c_stops_controller_and_plant_cleanly_and_writes_the_report() {
    let _s = serial();
    let dir = tmpdir("sigint");
    let l = loop_name("sigint");
    let mut run = madrpc(&["--scenario", "gf", "--mode", "realtime", "--ts-wall", "20ms", "--loop", &l], &dir).spawn().unwrap();
    let child = plant_child_of(run.id());
    std::thread::sleep(Duration::from_millis(800));
    // SAFETY: kill(2) of the process this test started.
    assert_eq!(unsafe { libc::kill(run.id() as libc::pid_t, libc::SIGINT) }, 0);
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(30));
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(
        !std::path::Path::new(&format!("/proc/{child}")).exists()
            || std::fs::read_to_string(format!("/proc/{child}/stat")).map_or(true, |s| s.contains(") Z ")),
        "the plant child must be gone"
    );
    let lat = json(&dir.join("latency.json"));
    assert_eq!(lat["faults"]["end"], "signal");
    let plant = json(&dir.join("plant.json"));
    assert_eq!(plant["stop"], "signal", "{plant}");
    let (_, rows) = csv(&dir.join("trace.csv"));
    assert!(!rows.is_empty() && rows.len() < 301, "an interrupted run has a partial trace ({} rows)", rows.len());
}
