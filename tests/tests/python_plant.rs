//! The external Python plant (`plant-process/python/madrpc_plant.py`, iceoryx2's PyPI bindings,
//! ctypes structs) speaks the protocol of `docs/protocol.md`: a minimal Rust controller
//! (`shared_types::transport::ControllerPorts`) drives it in lockstep, and its outputs equal the
//! Rust plant's (`Scenario::plant()`) under the same inputs and events.
//!
//! The virtual environment comes from `plant-process/python/setup_venv.sh` (default
//! `<repo>/.venv-plant`, or `$MADRPC_PLANT_VENV`). The tests are skipped, with a message, only when
//! `python3 -m venv` is unavailable. They take the same file lock as
//! `plant-process/tests/plant_process.rs` (two busy processes per test on a 2-core machine), so
//! they run one at a time, also across test binaries.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use shared_types::clock::mono_ns;
use shared_types::transport::WaitStrategy;
use shared_types::{measurement_flags as mf, InputSource, LoopName, LAYOUT_FINGERPRINT};

use shared_types::testing::process_test_lock as serial;

/// Exit code and stderr of a plant process (the shared helper, stdout not needed here).
fn wait_exit(child: &mut Child, within: Duration) -> (i32, String) {
    let (code, _, err) = shared_types::testing::wait_exit(child, within);
    (code, err)
}

use madrpc_tests::python::{python_dir, venv_python};

fn unique_loop(tag: &str) -> LoopName {
    LoopName::new(&format!("py-{tag}-{}-{}", std::process::id(), mono_ns() % 1_000_000_000)).unwrap()
}

fn spawn_python_plant(py: &Path, scenario: &str, loop_name: &LoopName, extra: &[&str]) -> Child {
    Command::new(py)
        .arg(python_dir().join("madrpc_plant.py"))
        .args(["--scenario", scenario, "--loop", loop_name.as_str(), "--start-timeout", "20s"])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the Python plant")
}

/// A minimal controller in this process (shared with `plant-process/tests/plant_process.rs`).
use shared_types::testing::MinimalController as TestController;

/// The deterministic input of sample `k`: a sine beyond the magnitude limit plus a square wave
/// whose steps exceed the rate limit, scaled to the scenario's input range.
fn input(k: u64, u_max: f64) -> f64 {
    let k = k as f64;
    let square = if (k / 37.0).floor() as i64 % 2 == 0 { 0.5 } else { -0.5 };
    u_max * (1.15 * (0.05 * k).sin() + square)
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1e-3)
}

/// Drive the Python plant of `scenario` in lockstep and compare with the Rust plant.
fn lockstep_matches_rust(scenario: &str, wait: &str) {
    let Some(py) = venv_python() else { return };
    let _s = serial();
    let sc = madrpc_cli::loops::builtin(scenario).unwrap();
    let n = sc.n_samples() as u64;
    let mut rust = madrpc_cli::loops::build_plant(&sc).unwrap();
    let events = sc.event_schedule();
    let l = sc.limits;
    let (u_min, u_max) = (l.u_min.unwrap_or(f64::NEG_INFINITY), l.u_max.unwrap_or(f64::INFINITY));
    let (du_min, du_max) = (l.du_min.unwrap_or(f64::NEG_INFINITY), l.du_max.unwrap_or(f64::INFINITY));
    let amplitude = if u_max.is_finite() { u_max } else { 1.0 };

    let name = unique_loop(scenario);
    let report = std::env::temp_dir().join(format!("madrpc-py-{scenario}-{}.json", std::process::id()));
    let mut plant = spawn_python_plant(
        &py,
        scenario,
        &name,
        &["--mode", "lockstep", "--wait", wait, "--session", "0xc0ffee", "--report", report.to_str().unwrap()],
    );
    let mut c = TestController::connect(&name, WaitStrategy::Event);
    let h = c.hello;
    assert_eq!(h.header.session, 0xc0ffee);
    assert_eq!(h.n_samples, n);
    assert_eq!(h.ts, sc.ts);
    assert_eq!(h.ts_wall_ns, 0);
    assert_eq!(h.mode, 0);
    assert_eq!(h.model_name(), rust.model());
    assert_eq!(h.scenario_name(), sc.name);
    assert_eq!((h.u_min, h.u_max, h.du_min, h.du_max), (u_min, u_max, du_min, du_max));
    assert_eq!(h.u_ss, sc.u_ss);
    assert_eq!(h.safe_input, sc.u_ss);
    assert_eq!(h.watchdog_misses, 5);
    assert!(close(h.y0, rust.output()), "y0 {} vs {}", h.y0, rust.output());
    c.say_hello(|_| {});

    let mut u_prev = sc.u_ss;
    let mut clamped_prev = false;
    let mut clamps = 0u64;
    let mut next_event = 0;
    let mut max_rel = 0.0f64;
    for k in 0..n {
        let mut event_applied = false;
        while next_event < events.len() && events[next_event].0 as u64 == k {
            rust.apply(&events[next_event].1).unwrap();
            event_applied = true;
            next_event += 1;
        }
        let m = c.next();
        assert!(!m.is_end_of_run(), "{scenario}: END_OF_RUN at {k} of {n}");
        assert_eq!(m.header.seq, k);
        assert_eq!(m.header.session, 0xc0ffee);
        assert_eq!(m.deadline_ns, 0);
        let y = rust.output();
        assert!(close(m.y, y), "{scenario}: y_{k} = {} (Python) vs {y} (Rust)", m.y);
        max_rel = max_rel.max((m.y - y).abs() / y.abs().max(1e-3));
        // the echo: exactly what the plant applied over [k-1, k) (the clamped command)
        assert_eq!(m.u_applied, u_prev, "{scenario}: u_applied at {k}");
        let want_source = if k == 0 { InputSource::Initial } else { InputSource::Controller };
        assert_eq!(m.u_applied_source, want_source as u32, "{scenario}: source at {k}");
        assert_eq!(m.flags & mf::EVENT_APPLIED != 0, event_applied, "{scenario}: event flag at {k}");
        assert_eq!(m.flags & mf::CLAMPED != 0, clamped_prev, "{scenario}: CLAMPED flag at {k}");
        assert_eq!(m.flags & (mf::DEADLINE_MISS | mf::WATCHDOG_ACTIVE | mf::PLANT_LATE | mf::INTERRUPTED), 0, "flags at {k}");

        let cmd = input(k, amplitude);
        let applied = cmd.max(u_min.max(u_prev + du_min)).min(u_max.min(u_prev + du_max));
        c.answer(&m, cmd);
        clamped_prev = (applied - cmd).abs() > 1e-9;
        clamps += clamped_prev as u64;
        rust.advance(applied);
        u_prev = applied;
    }
    let end = c.next();
    assert!(end.is_end_of_run(), "{scenario}: no END_OF_RUN after {n} samples");
    assert_eq!(end.flags & mf::INTERRUPTED, 0);
    assert_eq!(end.header.seq, n);
    assert_eq!(end.u_applied, u_prev);
    assert!(close(end.y, rust.output()), "{scenario}: final y {} vs {}", end.y, rust.output());
    let (code, err) = wait_exit(&mut plant, Duration::from_secs(20));
    assert_eq!(code, 0, "stderr:\n{err}");
    assert!(clamps > 0, "{scenario}: the input sequence should exercise the clamp");
    assert!(err.contains(&format!("{n} / {n} samples, completed")), "{err}");
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let _ = std::fs::remove_file(&report);
    assert_eq!(j["completed"], true);
    assert_eq!(j["actuations"]["accepted"], n);
    assert_eq!(j["actuator"]["clamps"], clamps);
    let rt = &j["round_trip"];
    println!(
        "{scenario} ({wait}): {n} samples, max relative y difference {max_rel:.2e}, {clamps} clamps; plant-side round trip \
         p50 {} us, p99 {} us, max {} us",
        rt["p50_us"], rt["p99_us"], rt["max_us"]
    );
}

#[test]
fn python_gf_plant_matches_the_rust_plant_in_lockstep() {
    lockstep_matches_rust("gf", "event");
}

#[test]
fn python_dcmotor_plant_matches_the_rust_plant_in_lockstep_spinning() {
    lockstep_matches_rust("dcmotor", "spin");
}

#[test]
fn python_gr_plant_matches_the_rust_plant_in_lockstep() {
    lockstep_matches_rust("gr", "event");
}

#[test]
fn python_plant_refuses_a_controller_hello_with_a_wrong_fingerprint() {
    let Some(py) = venv_python() else { return };
    let _s = serial();
    let name = unique_loop("fp");
    let mut plant = spawn_python_plant(&py, "gf", &name, &[]);
    let c = TestController::connect(&name, WaitStrategy::Event);
    c.say_hello(|h| h.header.fingerprint = 0xdead_beef);
    let (code, err) = wait_exit(&mut plant, Duration::from_secs(20));
    assert_eq!(code, 3, "stderr:\n{err}");
    assert!(err.contains("madrpc::ControllerHello::v1: layout fingerprint mismatch"), "{err}");
    assert!(err.contains(&format!("expected {LAYOUT_FINGERPRINT:#018x}")), "{err}");
    assert!(err.contains("got 0x00000000deadbeef"), "{err}");
}

#[test]
fn python_plant_stops_cleanly_on_sigterm_with_an_interrupted_end_of_run() {
    let Some(py) = venv_python() else { return };
    let _s = serial();
    let name = unique_loop("term");
    let mut plant = spawn_python_plant(&py, "gf", &name, &[]);
    let mut c = TestController::connect(&name, WaitStrategy::Event);
    c.say_hello(|_| {});
    let m0 = c.next();
    c.answer(&m0, 0.1);
    let m1 = c.next();
    assert_eq!((m1.header.seq, m1.u_applied), (1, 0.1));
    // SIGTERM while the plant waits for the answer to sample 1
    let st = Command::new("kill").args(["-TERM", &plant.id().to_string()]).status().unwrap();
    assert!(st.success());
    let end = c.next();
    assert!(end.is_end_of_run());
    assert!(end.flags & mf::INTERRUPTED != 0);
    assert_eq!(end.header.seq, 2);
    assert_eq!((end.y, end.u_applied), (m1.y, m1.u_applied), "an interrupted END_OF_RUN repeats the last measurement");
    let (code, err) = wait_exit(&mut plant, Duration::from_secs(20));
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("signal"), "{err}");
}

#[test]
fn python_plant_realtime_watchdog_ramps_to_the_safe_input_at_the_rate_limit() {
    let Some(py) = venv_python() else { return };
    let _s = serial();
    let dir = std::env::temp_dir().join(format!("madrpc-py-wd-{}-{}", std::process::id(), mono_ns()));
    std::fs::create_dir_all(&dir).unwrap();
    let sc = dir.join("tiny.toml");
    // G_F, Ts = 0.1, 4 s -> 41 samples, |du| <= 0.25
    std::fs::write(
        &sc,
        "name = \"tiny_gf\"\nts = 0.1\nduration = 4.0\nu_ss = 0.0\n[plant]\nmodel = \"gf\"\nk = 1.0\nb = 0.5\n\
         [limits]\nu_min = -1.2\nu_max = 1.2\ndu_min = -0.25\ndu_max = 0.25\n",
    )
    .unwrap();
    let name = unique_loop("wd");
    let mut plant = spawn_python_plant(
        &py,
        sc.to_str().unwrap(),
        &name,
        // 50 ms per sample: a loaded 2-core machine (a build beside the test) can delay a Python
        // process by tens of ms, and this test needs every answer before 15 to be on time.
        &["--mode", "realtime", "--ts-wall", "50ms", "--watchdog-misses", "3", "--safe-input", "-1.0"],
    );
    let mut c = TestController::connect(&name, WaitStrategy::Event);
    assert_eq!(c.hello.ts_wall_ns, 50_000_000);
    assert_eq!(c.hello.mode, 1);
    assert_eq!(c.hello.safe_input, -1.0);
    c.say_hello(|_| {});
    // drive the input to 1.0, then stop answering from sample 15 on
    let mut ms = Vec::new();
    loop {
        let m = c.next();
        ms.push(m);
        if m.is_end_of_run() {
            break;
        }
        assert!(m.deadline_ns > m.header.stamp_ns, "deadline after publication at {}", m.header.seq);
        if m.header.seq < 15 {
            c.answer(&m, 1.0);
        }
    }
    let (code, err) = wait_exit(&mut plant, Duration::from_secs(20));
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(code, 0, "{err}");
    assert_eq!(ms.len(), 42);
    let u = |k: usize| ms[k].u_applied;
    assert_eq!(u(15), 1.0, "reached 1.0 by the rate limit");
    // intervals 15, 16 held (misses 1, 2), from 17 on the watchdog: -0.25 per sample to -1.0
    assert_eq!(ms[16].u_applied_source, InputSource::Held as u32);
    assert!(ms[16].flags & mf::DEADLINE_MISS != 0);
    assert_eq!(ms[17].u_applied_source, InputSource::Held as u32);
    for j in 0..8usize {
        let k = 18 + j;
        assert_eq!(ms[k].u_applied_source, InputSource::Watchdog as u32, "at {k}");
        assert!(ms[k].flags & mf::WATCHDOG_ACTIVE != 0);
        assert!((u(k) - (0.75 - 0.25 * j as f64)).abs() < 1e-12, "u at {k} = {}", u(k));
    }
    for k in 26..=41 {
        assert_eq!(u(k), -1.0, "at the safe input at {k}");
    }
    assert!(err.contains("WATCHDOG engaged 1 time(s), first at sample 17"), "{err}");
}

/// Round-trip measurement (not part of the normal run): `cargo test -p madrpc-tests --test
/// python_plant -- --ignored --nocapture`. A long G_F run (5001 samples) per wait strategy of the
/// Python plant, against a spinning Rust controller that answers at once.
#[test]
#[ignore = "measurement; run explicitly"]
fn python_plant_round_trip() {
    let Some(py) = venv_python() else { return };
    let _s = serial();
    let dir = std::env::temp_dir().join(format!("madrpc-py-rtt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let sc = dir.join("long_gf.toml");
    std::fs::write(
        &sc,
        "name = \"long_gf\"\nts = 0.1\nduration = 500.0\nu_ss = 0.0\n[plant]\nmodel = \"gf\"\nk = 1.0\nb = 0.5\n\
         [limits]\nu_min = -1.2\nu_max = 1.2\ndu_min = -0.5\ndu_max = 0.5\n",
    )
    .unwrap();
    for wait in ["spin", "event"] {
        let name = unique_loop(&format!("rtt-{wait}"));
        let report = dir.join(format!("{wait}.json"));
        let mut plant = spawn_python_plant(&py, sc.to_str().unwrap(), &name, &["--wait", wait, "--report", report.to_str().unwrap()]);
        let mut c = TestController::connect(&name, WaitStrategy::Spin);
        c.say_hello(|_| {});
        loop {
            let m = c.next();
            if m.is_end_of_run() {
                break;
            }
            c.answer(&m, 0.3 * (m.header.seq as f64 * 0.01).sin());
        }
        let (code, err) = wait_exit(&mut plant, Duration::from_secs(60));
        assert_eq!(code, 0, "{err}");
        let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        println!("python plant --wait {wait}: round trip {}", j["round_trip"]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
