//! The loop over Zenoh between two network namespaces (issue 14, "Done when"): the plant
//! (`plant-process`) runs in one namespace, the controller (`madrpc run --external-plant`) in the
//! other, and the only way between them is the veth link through the fault-injecting forwarder of
//! `madrpc_tests::fault_forwarder` (zenoh's UDP link: a dropped datagram is a lost sample; see
//! that module for why not TCP).
//!
//! - 10 ms real time with 1 ms added delay each way and 1 % loss each way: the run completes
//!   within its limits, every missing answer is accounted for by a datagram the forwarder dropped
//!   or an answer that came too late, and the round trip and the misses agree with the profile
//!   (bounds derived from the profile, never from this machine's speed).
//! - A 2 s cut of the link (`ip link set … down`) and its restoration: the plant's watchdog
//!   engages and is released, the controller re-synchronises (docs/protocol.md §8), the loop ends
//!   in control, and the plant never had to clamp an input (no jump beyond the rate limit).
//!
//! Real processes, serialised with every other real-process test (`process_test_lock`), unique
//! loop names; skipped with a message where namespaces cannot be created. The binaries must be
//! built with the `zenoh` feature: `cargo build -p madrpc-cli -p plant-process --features zenoh`
//! (`cargo test --workspace --features zenoh` does it).
#![cfg(feature = "zenoh")]

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use madrpc_tests::fault_forwarder::{FaultForwarder, FaultProfile};
use madrpc_tests::netns::{pair_or_skip, NetnsPair, Side};
use shared_types::testing::{process_test_lock, wait_exit};

/// `target/<profile>/NAME`: the test binary lives in `target/<profile>/deps/`.
fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let p = exe.parent().unwrap().parent().unwrap().join(name);
    assert!(p.is_file(), "{} is missing: build it with `cargo build -p madrpc-cli -p plant-process --features zenoh`", p.display());
    p
}

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("madrpc-znet-{tag}-{}-{}", std::process::id(), shared_types::clock::mono_ns()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

/// The dcmotor loop file with another duration (`Ts` = 0.05 s: `duration / 0.05` samples).
fn loop_file(dir: &Path, duration_s: f64) -> PathBuf {
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../plant-process/scenarios/dcmotor.toml")).unwrap();
    let text = text.replace("duration = 15.0", &format!("duration = {duration_s}"));
    assert!(text.contains(&format!("duration = {duration_s}")));
    let p = dir.join("dcmotor-net.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// The plant's Zenoh endpoint on its namespace's loopback, and the forwarder's on its veth address.
const PLANT_PORT: u16 = 7447;
const FORWARDER_PORT: u16 = 7448;

struct Loop {
    plant: Child,
    controller: Child,
    forwarder: FaultForwarder,
    dir: PathBuf,
}

/// Start the forwarder (plant namespace), the plant (plant namespace, listening on loopback) and
/// the controller (controller namespace, connecting to the forwarder) of a 10 ms real-time run.
fn start(pair: &NetnsPair, tag: &str, duration_s: f64, profile: FaultProfile) -> Loop {
    let dir = tmpdir(tag);
    let scenario = loop_file(&dir, duration_s);
    let loop_name = format!("znet-{tag}-{}", std::process::id());
    let listen: SocketAddr = (NetnsPair::PLANT_ADDR, FORWARDER_PORT).into();
    let upstream: SocketAddr = ([127, 0, 0, 1], PLANT_PORT).into();
    let forwarder =
        FaultForwarder::start(listen, upstream, profile, Some(pair.name(Side::Plant).to_string())).expect("start the forwarder");
    let plant = pair
        .command(Side::Plant, binary("plant-process"))
        .arg("--scenario")
        .arg(&scenario)
        .args(["--loop", &loop_name, "--mode", "realtime", "--ts-wall", "10ms", "--start-timeout", "60s"])
        .args(["--transport", "zenoh", "--listen", &format!("udp/127.0.0.1:{PLANT_PORT}")])
        .arg("--report")
        .arg(dir.join("plant.json"))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start plant-process in the plant's namespace");
    let controller = pair
        .command(Side::Controller, binary("madrpc"))
        .arg("run")
        .arg("--scenario")
        .arg(&scenario)
        .args(["--loop", &loop_name, "--mode", "realtime", "--ts-wall", "10ms", "--external-plant", "--quiet"])
        .args(["--transport", "zenoh", "--connect", &format!("udp/{}:{FORWARDER_PORT}", NetnsPair::PLANT_ADDR)])
        .arg("--out")
        .arg(dir.join("run"))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start madrpc run in the controller's namespace");
    Loop { plant, controller, forwarder, dir }
}

impl Loop {
    /// Both exit codes and outputs (within `within` each).
    fn finish(&mut self, within: Duration) -> ((i32, String), (i32, String)) {
        let (pc, pout, perr) = wait_exit(&mut self.plant, within);
        let (cc, cout, cerr) = wait_exit(&mut self.controller, within);
        ((pc, format!("{pout}\n{perr}")), (cc, format!("{cout}\n{cerr}")))
    }
}

impl Drop for Loop {
    fn drop(&mut self) {
        // the processes keep the namespaces alive: end them before the pair goes
        for c in [&mut self.plant, &mut self.controller] {
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// The profile of the issue: 1 ms added delay and 1 % loss, in each direction.
fn delay_and_loss() -> FaultProfile {
    FaultProfile {
        delay: Duration::from_millis(1),
        jitter: Duration::ZERO,
        loss: 0.01,
        duplicate: 0.0,
        reorder: 0.0,
        reorder_extra: Duration::ZERO,
        seed: 14,
        queue_limit: 4096,
    }
}

fn u64_at(v: &serde_json::Value, path: &[&str]) -> u64 {
    let mut x = v;
    for p in path {
        x = &x[*p];
    }
    x.as_u64().unwrap_or_else(|| panic!("{} is not a count in {v}", path.join(".")))
}

#[test]
fn a_realtime_run_with_delay_and_loss_completes_and_counts_every_missing_answer() {
    let _lock = process_test_lock();
    let Some(pair) = pair_or_skip("zenoh_network delay and loss") else { return };
    // 400 samples of 10 ms
    let mut run = start(&pair, "loss", 20.0, delay_and_loss());
    let ((pc, pout), (cc, cout)) = run.finish(Duration::from_secs(120));
    let counts = run.forwarder.counts();
    assert_eq!(cc, 0, "controller:\n{cout}\nplant:\n{pout}");
    assert_eq!(pc, 0, "plant:\n{pout}\ncontroller:\n{cout}");
    let plant = json(&run.dir.join("plant.json"));
    let lat = json(&run.dir.join("run/latency.json"));
    let metrics = json(&run.dir.join("run/metrics.json"));
    eprintln!("forwarder: {counts:?}\nplant actuations: {}\nplant round trip: {}", plant["actuations"], plant["round_trip_ns"]);
    eprintln!("controller counters: {}", lat["faults"]["counters"]);

    // within its limits
    assert_eq!(plant["completed"], true, "{plant}");
    assert_eq!(u64_at(&plant, &["clamps", "count"]), 0, "the plant had to clamp an input: {plant}");
    assert!(metrics["audit"]["u_violation_max"].as_f64().unwrap() <= 1e-9, "{metrics}");
    assert_eq!(plant["every_actuation_counted"], true);
    assert_eq!(lat["faults"]["every_sample_counted"], true, "{}", lat["faults"]);

    // the forwarder did what the profile says (a seeded sequence, binomial bounds)
    for d in [counts.to_upstream, counts.to_client] {
        assert!(d.consistent(), "{d:?}");
        let (n, lost) = (d.received as f64, d.lost as f64);
        assert!((lost - 0.01 * n).abs() <= 6.0 * (0.01 * 0.99 * n).sqrt() + 1.0, "lost {lost} of {n}");
    }

    // every missing answer counted: each sample was answered in time or missed...
    let n = u64_at(&plant, &["n_samples"]);
    let accepted = u64_at(&plant, &["actuations", "accepted"]);
    let missed = u64_at(&plant, &["actuations", "missed"]);
    assert_eq!(accepted + missed, n, "{}", plant["actuations"]);
    // ...and every miss has a cause the test can see: a datagram lost on the way (a measurement
    // the controller never saw, or its answer), or an answer that arrived after its deadline
    // (`stale`); at most the last answer may still have been on its way when the plant ended
    let stale = u64_at(&plant, &["rejected", "stale"]);
    let lost_datagrams = counts.to_upstream.lost + counts.to_client.lost;
    assert!(missed <= lost_datagrams + stale + 1, "{missed} misses, {lost_datagrams} datagrams lost, {stale} stale answers");
    // a measurement the controller never saw is a miss, and it was lost on the way
    let lost_samples = u64_at(&lat, &["faults", "counters", "lost_samples"]);
    assert!(lost_samples <= missed, "the controller lost {lost_samples} samples, the plant missed only {missed}");
    assert!(lost_samples <= counts.to_client.lost, "{lost_samples} samples lost, the forwarder dropped {}", counts.to_client.lost);
    // with 1 % loss each way some samples were lost (seeded: 400 samples, ~8 expected)
    assert!(counts.to_upstream.lost_large + counts.to_client.lost_large > 0, "{counts:?}");
    assert!(missed > 0, "no miss although samples were dropped");

    // the round trip: every answer crossed the forwarder twice, so none came in less than the
    // added delay; and the median answer is within the deadline (Ts_wall)
    let rt_min = u64_at(&plant, &["round_trip_ns", "min"]);
    let rt_p50 = u64_at(&plant, &["round_trip_ns", "p50"]);
    assert!(rt_min >= 2_000_000, "round trip min {rt_min} ns below the 2 ms the forwarder adds");
    assert!(rt_p50 < 10_000_000, "round trip p50 {rt_p50} ns beyond Ts_wall");
}

#[test]
fn a_two_second_link_cut_ends_with_the_loop_back_in_control_without_a_jump() {
    let _lock = process_test_lock();
    let Some(pair) = pair_or_skip("zenoh_network link cut") else { return };
    // 800 samples of 10 ms: the cut comes once actuations flow and leaves ~4 s after it
    let mut run = start(&pair, "cut", 40.0, FaultProfile::none());
    let t0 = Instant::now();
    while run.forwarder.counts().to_upstream.received < 150 {
        assert!(t0.elapsed() < Duration::from_secs(60), "the loop did not start: {:?}", run.forwarder.counts());
        if let Ok(Some(s)) = run.controller.try_wait() {
            panic!("the controller ended before the cut: {s}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    pair.set_link(false).expect("cut the link");
    std::thread::sleep(Duration::from_secs(2));
    pair.set_link(true).expect("restore the link");
    let ((pc, pout), (cc, cout)) = run.finish(Duration::from_secs(120));
    assert_eq!(cc, 0, "controller:\n{cout}\nplant:\n{pout}");
    assert_eq!(pc, 0, "plant:\n{pout}\ncontroller:\n{cout}");
    let plant = json(&run.dir.join("plant.json"));
    let lat = json(&run.dir.join("run/latency.json"));
    eprintln!("plant: {}\nwatchdog: {}", plant["actuations"], plant["watchdog"]);
    eprintln!("controller counters: {}", lat["faults"]["counters"]);

    assert_eq!(plant["completed"], true, "{plant}");
    // the cut: ~200 samples without answers, the watchdog engaged and was released
    let missed = u64_at(&plant, &["actuations", "missed"]);
    assert!(missed >= 100, "only {missed} misses over a 2 s cut at 10 ms");
    assert!(u64_at(&plant, &["watchdog", "activations"]) >= 1, "{}", plant["watchdog"]);
    assert!(u64_at(&plant, &["watchdog", "recoveries"]) >= 1, "the watchdog was never released: {}", plant["watchdog"]);
    // the controller saw the silence and the gap, and re-synchronised instead of predicting
    // through 200 samples
    let c = &lat["faults"]["counters"];
    assert!(u64_at(c, &["timeouts"]) >= 1, "{c}");
    assert!(u64_at(c, &["resyncs"]) >= 1, "{c}");
    assert!(u64_at(c, &["max_steps_per_sample"]) <= 65, "{c}");
    // back in control: after the cut the plant applied the controller's answers again, and no
    // input had to be clamped (none jumped beyond the rate limit from the applied input)
    let n = u64_at(&plant, &["n_samples"]);
    let accepted = u64_at(&plant, &["actuations", "accepted"]);
    assert_eq!(accepted + missed, n);
    assert_eq!(u64_at(&plant, &["clamps", "count"]), 0, "an input jumped beyond the rate limit: {}", plant["clamps"]);
    assert!(u64_at(&plant, &["watchdog", "activations"]) == u64_at(&plant, &["watchdog", "recoveries"]), "{}", plant["watchdog"]);
    assert_eq!(plant["every_actuation_counted"], true);
    assert_eq!(lat["faults"]["every_sample_counted"], true);
    let m = json(&run.dir.join("run/metrics.json"));
    assert!(m["audit"]["u_violation_max"].as_f64().unwrap() <= 1e-9, "{m}");
}

/// The Python example plant, which speaks only the local protocol (iceoryx2 from PyPI), driven
/// from the other namespace: the plant and `madrpc bridge` in the plant's namespace, `madrpc run
/// --external-plant --transport zenoh` in the controller's, the veth link (TCP) the only way
/// between them. Lockstep: the run completes, its trace follows `madrpc sim` (the Python plant's
/// arithmetic equals the Rust plant's to rounding), and the bridge forwarded every sample both ways.
#[test]
fn the_bridge_makes_the_python_plant_controllable_from_another_namespace() {
    let _lock = process_test_lock();
    let Some(py) = madrpc_tests::python::venv_python() else { return };
    let Some(pair) = pair_or_skip("zenoh_network python plant through the bridge") else { return };
    let dir = tmpdir("bridge");
    let loop_name = format!("znet-bridge-{}", std::process::id());
    let endpoint = format!("tcp/{}:{PLANT_PORT}", NetnsPair::PLANT_ADDR);
    let sim =
        std::process::Command::new(binary("madrpc")).args(["sim", "--scenario", "gf", "--out"]).arg(dir.join("sim")).output().unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    let spawn = |mut c: std::process::Command, what: &str| {
        c.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap_or_else(|e| panic!("start {what}: {e}"))
    };
    let mut plant = pair.command(Side::Plant, &py);
    plant.arg(madrpc_tests::python::python_dir().join("madrpc_plant.py")).args([
        "--scenario",
        "gf",
        "--loop",
        &loop_name,
        "--mode",
        "lockstep",
        "--start-timeout",
        "60s",
    ]);
    let mut plant = spawn(plant, "the Python plant");
    let mut bridge = pair.command(Side::Plant, binary("madrpc"));
    bridge.args(["bridge", "--loop", &loop_name, "--listen", &endpoint, "--exit-after-run", "--report"]).arg(dir.join("bridge.json"));
    let mut bridge = spawn(bridge, "madrpc bridge");
    let mut controller = pair.command(Side::Controller, binary("madrpc"));
    controller
        .args(["run", "--scenario", "gf", "--mode", "lockstep", "--external-plant", "--quiet", "--loop", &loop_name])
        .args(["--transport", "zenoh", "--connect", &endpoint, "--out"])
        .arg(dir.join("run"));
    let mut controller = spawn(controller, "madrpc run");
    let (cc, cout, cerr) = wait_exit(&mut controller, Duration::from_secs(300));
    let (pc, _, perr) = wait_exit(&mut plant, Duration::from_secs(60));
    let (bc, _, berr) = wait_exit(&mut bridge, Duration::from_secs(60));
    assert_eq!(cc, 0, "controller:\n{cout}\n{cerr}\nplant:\n{perr}\nbridge:\n{berr}");
    assert_eq!(pc, 0, "python plant:\n{perr}");
    assert_eq!(bc, 0, "bridge:\n{berr}");

    let rows = |p: &Path| std::fs::read_to_string(p).unwrap().lines().map(str::to_owned).collect::<Vec<_>>();
    let (sim_rows, run_rows) = (rows(&dir.join("sim/trace.csv")), rows(&dir.join("run/trace.csv")));
    assert_eq!(run_rows.len(), sim_rows.len(), "sample count");
    assert_eq!(run_rows[0], sim_rows[0], "columns");
    let header: Vec<&str> = sim_rows[0].split(',').collect();
    // The Python plant integrates with its own matrix exponential: equal to rounding.
    for name in ["y", "u", "xh3"] {
        let i = header.iter().position(|c| *c == name).unwrap();
        for (k, (a, b)) in sim_rows.iter().zip(&run_rows).enumerate().skip(1) {
            let field = |row: &str| -> f64 { row.split(',').nth(i).unwrap().parse().unwrap() };
            let (x, y) = (field(a), field(b));
            assert!((x - y).abs() <= 1e-7 * (1.0 + x.abs()), "{name} at sample {k}: sim {x}, Python plant through the bridge {y}");
        }
    }
    let n = run_rows.len() as u64 - 1;
    let b = json(&dir.join("bridge.json"));
    // every measurement (and the end-of-run one after the last sample), every answer
    assert_eq!(b["up"]["forwarded"], n + 1, "{b}");
    assert_eq!(b["down"]["forwarded"], n, "{b}");
    assert_eq!(b["down"]["unknown_origin"], 0, "{b}");
    let m = json(&dir.join("run/metrics.json"));
    assert!(m["audit"]["u_violation_max"].as_f64().unwrap() <= 1e-9, "{m}");
    let _ = std::fs::remove_dir_all(&dir);
}
