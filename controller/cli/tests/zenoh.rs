//! The loop over Zenoh (docs/protocol.md §12), real processes on loopback only: the lockstep trace
//! equals the iceoryx2 run's and the in-process simulation's sample by sample, a real-time run
//! keeps the limits, wrong-size and bad-fingerprint payloads are rejected and counted, and a
//! killed plant is detected and restarted. Serialised with the other real-process tests; no
//! timing is asserted. Built with `--features zenoh` (the plant binary too: `cargo build -p
//! plant-process --features zenoh`, which `cargo test --workspace --features zenoh` does).
#![cfg(feature = "zenoh")]

use shared_types::clock::mono_ns;
use shared_types::testing::{process_test_lock as serial, wait_exit};
use shared_types::transport::{zenoh::key, Link, PlantPorts, TransportKind, ZenohEndpoints};
use shared_types::{
    encode_name, measurement_flags, ControllerHello, Header, LoopName, Measurement, MessageKind, Mode, PlantHello, WaitStrategy,
};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

mod common;
use common::{json, madrpc_exe, spawn_run};

fn tmpdir(tag: &str) -> std::path::PathBuf {
    common::tmpdir("zenoh", tag)
}

fn loop_name(tag: &str) -> String {
    common::loop_name("tz", tag)
}

/// A loopback endpoint on a port that was free a moment ago.
fn free_endpoint() -> String {
    let port = std::net::TcpListener::bind(("127.0.0.1", 0)).unwrap().local_addr().unwrap().port();
    format!("tcp/127.0.0.1:{port}")
}

fn csv_rows(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).lines().map(str::to_owned).collect()
}

fn kill9(pid: u32) {
    // SAFETY: kill(2) of a process this test started (or its child).
    assert_eq!(unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) }, 0);
}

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

fn assert_within_limits(path: &Path, scenario: &str) {
    let s = madrpc_cli::loops::load(scenario).unwrap();
    let rows = csv_rows(path);
    let header: Vec<&str> = rows[0].split(',').collect();
    let ui = header.iter().position(|c| *c == "u").unwrap();
    for r in &rows[1..] {
        let u: f64 = r.split(',').nth(ui).unwrap().parse().unwrap();
        assert!(s.limits.u_max.is_none_or(|v| u <= v + 1e-9) && s.limits.u_min.is_none_or(|v| u >= v - 1e-9), "u = {u}");
    }
}

#[test]
fn lockstep_over_zenoh_equals_the_iceoryx2_run_and_the_simulation() {
    let _s = serial();
    for scenario in ["dcmotor", "gf"] {
        let dir = tmpdir(&format!("lock-{scenario}"));
        let sim = Command::new(madrpc_exe()).args(["sim", "--scenario", scenario, "--out"]).arg(dir.join("sim")).output().unwrap();
        assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
        for transport in ["iceoryx2", "zenoh"] {
            let l = loop_name(&format!("lock-{transport}"));
            let mut run =
                spawn_run(&["--scenario", scenario, "--mode", "lockstep", "--loop", &l, "--transport", transport], &dir.join(transport));
            let (code, out, err) = wait_exit(&mut run, Duration::from_secs(300));
            assert_eq!(code, 0, "{transport}: {out}\n{err}");
            assert_eq!(json(&dir.join(transport).join("latency.json"))["faults"]["transport"], transport);
        }
        let sim_rows = csv_rows(&dir.join("sim/trace.csv"));
        for transport in ["iceoryx2", "zenoh"] {
            let rows = csv_rows(&dir.join(transport).join("trace.csv"));
            assert_eq!(rows.len(), sim_rows.len(), "{scenario} over {transport}: sample count");
            for (k, (a, b)) in sim_rows.iter().zip(&rows).enumerate() {
                assert_eq!(a, b, "{scenario} over {transport}: row {k} differs from the simulation");
            }
        }
    }
}

#[test]
fn a_realtime_run_over_zenoh_completes_within_the_limits() {
    let _s = serial();
    let dir = tmpdir("rt");
    let l = loop_name("rt");
    let mut run =
        spawn_run(&["--scenario", "dcmotor", "--mode", "realtime", "--ts-wall", "10ms", "--loop", &l, "--transport", "zenoh"], &dir);
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(120));
    assert_eq!(code, 0, "{out}\n{err}");
    let plant = json(&dir.join("plant.json"));
    assert_eq!(plant["completed"], true, "{plant}");
    assert_eq!(plant["clamps"]["count"], 0, "the plant had to clamp the controller's input");
    assert_eq!(plant["every_actuation_counted"], true, "{plant}");
    let lat = json(&dir.join("latency.json"));
    assert_eq!(lat["faults"]["transport"], "zenoh");
    assert_eq!(lat["faults"]["every_sample_counted"], true, "{}", lat["faults"]);
    assert!(lat["histograms"]["round_trip"]["count"].as_u64().unwrap() > 0);
    assert_within_limits(&dir.join("trace.csv"), "dcmotor");
    let m = json(&dir.join("metrics.json"));
    assert!(m["audit"]["u_violation_max"].as_f64().unwrap() <= 1e-9);
}

/// A plant written with the transport directly, over Zenoh: a payload of the wrong size (a
/// ControllerHello on the measurement key) is dropped and counted `malformed`; a bad fingerprint
/// on the expected sample is rejected, counted, and answered with the input held.
#[test]
fn wrong_size_and_bad_fingerprint_payloads_are_rejected_and_counted() {
    let _s = serial();
    let dir = tmpdir("bad");
    let l = loop_name("bad");
    let endpoint = free_endpoint();
    let name = LoopName::new(&l).unwrap();
    let transport = TransportKind::Zenoh(ZenohEndpoints { listen: vec![endpoint.clone()], ..Default::default() });
    let ports = PlantPorts::open_with(&name, WaitStrategy::Event, &transport).unwrap();
    let Link::Zenoh(link) = &ports.link else { panic!("not a Zenoh link") };
    // Same session, so same identity as the plant: the size alone makes it malformed.
    let wrong_size = link.sender::<ControllerHello>(&key(&name, "measurement")).unwrap();
    let scenario = madrpc_cli::loops::builtin("gf").unwrap();
    let session = 0x5eed_0002_u64;
    let b = scenario.limits.bounds();
    let hello = PlantHello {
        header: Header::new(MessageKind::PlantHello, session, 0, mono_ns()),
        ts: scenario.ts,
        ts_wall_ns: 0,
        n_samples: scenario.n_samples() as u64,
        u_min: b.u_min,
        u_max: b.u_max,
        du_min: b.du_min,
        du_max: b.du_max,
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
    let mut run = spawn_run(
        &["--scenario", "gf", "--mode", "lockstep", "--external-plant", "--loop", &l, "--transport", "zenoh", "--connect", &endpoint],
        &dir,
    );
    let t0 = Instant::now();
    loop {
        ports.hello.update_connections().unwrap(); // the hello again (Zenoh keeps no history)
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
    let answer = || ports.actuation.receive_until(mono_ns() + 10_000_000_000).unwrap().sample().expect("the controller did not answer");
    ports.measurement.send(&meas(0, 0.0, 0.0)).unwrap();
    let a0 = answer();
    assert_eq!((a0.answers_seq, a0.path), (0, 0));
    // wrong size: never read; then a bad fingerprint on the expected sample 1
    let not_a_measurement = ControllerHello {
        header: Header::new(MessageKind::ControllerHello, session, 1, mono_ns()),
        pid: 0,
        wait: 0,
        controller: encode_name("x"),
        flags: 0,
        _reserved0: 0,
    };
    wrong_size.send(&not_a_measurement).unwrap();
    let mut bad = meas(1, 0.01, a0.u);
    bad.header.fingerprint ^= 1;
    ports.measurement.send(&bad).unwrap();
    let a1 = answer();
    assert_eq!(a1.answers_seq, 1, "the bad fingerprint names sample 1: answered with the input held");
    assert_eq!(a1.u, a0.u);
    ports.measurement.send(&meas(2, 0.01, a1.u)).unwrap();
    assert_eq!(answer().answers_seq, 2);
    let mut end = meas(3, 0.01, a1.u);
    end.flags = measurement_flags::END_OF_RUN | measurement_flags::INTERRUPTED;
    ports.measurement.send(&end).unwrap();
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(30));
    assert_eq!(code, 5, "{out}\n{err}");
    let f = &json(&dir.join("latency.json"))["faults"];
    let c = &f["counters"];
    assert_eq!(c["malformed"], 1, "{c}");
    assert_eq!(c["bad_fingerprint"], 1, "{c}");
    assert_eq!(c["rejected_header"], 1, "{c}");
    assert_eq!(c["foreign"], 0, "{c}");
    assert_eq!(f["every_sample_counted"], true, "{f}");
    assert_eq!(f["transport"], "zenoh");
}

#[test]
fn a_plant_killed_mid_run_over_zenoh_is_detected_and_restarted() {
    let _s = serial();
    let dir = tmpdir("kill");
    let l = loop_name("kill");
    let mut run = spawn_run(&["--scenario", "gf", "--mode", "realtime", "--ts-wall", "10ms", "--loop", &l, "--transport", "zenoh"], &dir);
    let t0 = Instant::now();
    let child = loop {
        if let Some(&c) = children_of(run.id()).first() {
            break c;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "no plant child");
        std::thread::sleep(Duration::from_millis(10));
    };
    std::thread::sleep(Duration::from_millis(1500));
    kill9(child);
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(120));
    assert_eq!(code, 0, "{out}\n{err}");
    let f = &json(&dir.join("latency.json"))["faults"];
    assert_eq!(f["sessions"], 2, "{f}");
    assert_eq!(f["plant_restarts"], 1, "{f}");
    assert_eq!(f["end"], "completed", "{f}");
    assert!(f["plant_exits"][0].as_str().unwrap().contains("signal 9"), "{f}");
    assert!(f["counters"]["timeouts"].as_u64().unwrap() >= 1, "the silence must have been noticed: {f}");
    assert_within_limits(&dir.join("trace-session1.csv"), "gf");
    assert_within_limits(&dir.join("trace.csv"), "gf");
}

/// `madrpc ctl --transport zenoh`: a query to the controller's queryable, over an explicit
/// loopback endpoint the controller listens on (and its spawned plant connects to).
#[test]
fn live_commands_over_zenoh_are_answered() {
    let _s = serial();
    let dir = tmpdir("ctl");
    let l = loop_name("ctl");
    let endpoint = free_endpoint();
    let mut run = spawn_run(
        &["--scenario", "gf", "--mode", "realtime", "--ts-wall", "10ms", "--loop", &l, "--transport", "zenoh", "--listen", &endpoint],
        &dir,
    );
    let ctl = |args: &[&str]| {
        let out = Command::new(madrpc_exe())
            .args(["ctl", "--loop", &l, "--timeout", "20s", "--transport", "zenoh", "--connect", &endpoint])
            .args(args)
            .output()
            .unwrap();
        let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or(serde_json::Value::Null);
        (out.status.code().unwrap_or(-1), j, String::from_utf8_lossy(&out.stderr).into_owned())
    };
    // The controller answers once its session runs (k known).
    let t0 = Instant::now();
    loop {
        let (code, j, err) = ctl(&["status"]);
        assert!(code == 0 || code == 4, "status: exit {code}: {err}");
        if code == 0 && j["k"].is_u64() {
            assert_eq!(j["status"], "accepted", "{j}");
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "no status with a sample: {j} {err}");
        std::thread::sleep(Duration::from_millis(200));
    }
    let (code, j, err) = ctl(&["stop"]);
    assert_eq!(code, 0, "stop: {j} {err}");
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(60));
    assert_eq!(code, 0, "{out}\n{err}");
    let f = &json(&dir.join("latency.json"))["faults"];
    assert_eq!(f["end"], "stopped", "{f}");
    assert_eq!(f["every_command_counted"], true, "{f}");
}

/// `madrpc bridge`: a plant of this machine that speaks only iceoryx2 (`plant-process` without
/// `--transport`) driven by a controller over Zenoh through the bridge. In lockstep the trace
/// equals the simulation's sample by sample; the bridge forwarded every measurement and every
/// answer, gave the one remote controller one local node, dropped nothing, and measured what it
/// added in each direction.
#[test]
fn the_bridge_makes_a_local_plant_controllable_over_zenoh() {
    let _s = serial();
    let dir = tmpdir("bridge");
    let l = loop_name("bridge");
    let endpoint = free_endpoint();
    let sim = Command::new(madrpc_exe()).args(["sim", "--scenario", "gf", "--out"]).arg(dir.join("sim")).output().unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    let mut plant = Command::new(common::plant_exe())
        .args(["--scenario", "gf", "--loop", &l, "--mode", "lockstep", "--start-timeout", "60s", "--report"])
        .arg(dir.join("plant.json"))
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut bridge = Command::new(madrpc_exe())
        .args(["bridge", "--loop", &l, "--listen", &endpoint, "--exit-after-run", "--report"])
        .arg(dir.join("bridge.json"))
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut run = spawn_run(
        &["--scenario", "gf", "--mode", "lockstep", "--external-plant", "--loop", &l, "--transport", "zenoh", "--connect", &endpoint],
        &dir.join("run"),
    );
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(300));
    assert_eq!(code, 0, "controller: {out}\n{err}");
    let (pcode, _, perr) = wait_exit(&mut plant, Duration::from_secs(60));
    assert_eq!(pcode, 0, "plant: {perr}");
    let (bcode, _, berr) = wait_exit(&mut bridge, Duration::from_secs(60));
    assert_eq!(bcode, 0, "bridge: {berr}");

    let sim_rows = csv_rows(&dir.join("sim/trace.csv"));
    let rows = csv_rows(&dir.join("run/trace.csv"));
    assert_eq!(rows.len(), sim_rows.len(), "sample count");
    for (k, (a, b)) in sim_rows.iter().zip(&rows).enumerate() {
        assert_eq!(a, b, "row {k} through the bridge differs from the simulation");
    }
    let n = rows.len() as u64 - 1;
    let b = json(&dir.join("bridge.json"));
    assert_eq!(b["end"], "end of run", "{b}");
    // every measurement, and the plant's end-of-run measurement after the last sample
    assert_eq!(b["up"]["forwarded"], n + 1, "every measurement forwarded: {b}");
    assert_eq!(b["down"]["forwarded"], n, "every answer forwarded: {b}");
    assert_eq!(b["down"]["remotes"], 1, "{b}");
    for (dir_, what) in
        [("up", "malformed"), ("down", "malformed"), ("down", "unknown_origin"), ("up", "send_errors"), ("down", "send_errors")]
    {
        assert_eq!(b[dir_][what], 0, "{dir_}.{what}: {b}");
    }
    // every forward timed (hellos and their repeats too)
    assert!(b["up"]["forward_ns"]["count"].as_u64().unwrap() > n, "{b}"); // n measurements and the end of run
    assert!(b["up"]["from_plant_ns"]["p50"].as_u64().unwrap() >= b["up"]["forward_ns"]["p50"].as_u64().unwrap(), "{b}");
    let p = json(&dir.join("plant.json"));
    assert_eq!(p["completed"], true, "{p}");
    assert_eq!(p["clamps"]["count"], 0, "{p}");
    assert_eq!(p["controller_handshakes"], 1, "{p}");
    assert_eq!(json(&dir.join("run/latency.json"))["faults"]["transport"], "zenoh");
}
