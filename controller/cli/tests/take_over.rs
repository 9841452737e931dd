//! Take-over of a running plant (docs/protocol.md §5) with the real `madrpc` and `plant-process`
//! binaries over real iceoryx2 services: a controller SIGKILLed ten times in a row on one
//! real-time plant run, each time replaced by a new `madrpc run --external-plant`; and
//! `--take-over` while the controller in charge still runs (a newcomer without it is refused).
//! A spy subscribes to the plant's hellos and measurements: the assertions are on sample numbers
//! and flags, never on wall time.

use shared_types::clock::mono_ns;
use shared_types::testing::{process_test_lock as serial, wait_exit};
use shared_types::transport::{open_node, NodeHandle, Receiver, WaitStrategy, DATA_QOS, HELLO_QOS};
use shared_types::{measurement_flags, Announce, InputSource, LoopName, Measurement, PlantHello};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

mod common;
use common::{json, madrpc_exe, plant_exe};

/// Real-time period of the plant in these tests.
const TS_WALL: &str = "10ms";
/// Samples of the plant's real-time rate in 1 s.
const ONE_SECOND: u64 = 100;
/// The dcmotor loop's rate limit (|du| <= 5 V).
const DU_MAX: f64 = 5.0;

/// The built-in dcmotor loop, run long enough for many take-overs (its setpoints end at 10 s).
fn long_loop_file(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../plant-process/scenarios/dcmotor.toml")).unwrap();
    assert!(text.contains("duration = 15.0"));
    let p = dir.join("dcmotor-long.toml");
    std::fs::write(&p, text.replace("duration = 15.0", "duration = 900.0").replace("name = \"dcmotor\"", "name = \"dcmotor-long\""))
        .unwrap();
    p
}

fn plant(file: &Path, l: &str, dir: &Path) -> Child {
    Command::new(plant_exe())
        .args(["--scenario", file.to_str().unwrap(), "--loop", l, "--mode", "realtime", "--ts-wall", TS_WALL, "--report"])
        .arg(dir.join("plant.json"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("plant.stderr")).unwrap())
        .spawn()
        .unwrap()
}

fn controller(file: &Path, l: &str, out: &Path, take_over: bool) -> Child {
    let mut c = Command::new(madrpc_exe());
    c.args(["run", "--scenario", file.to_str().unwrap(), "--mode", "realtime", "--ts-wall", TS_WALL, "--external-plant", "--loop", l]);
    if take_over {
        c.arg("--take-over");
    }
    c.arg("--out").arg(out).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) of a process this test started.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, sig) }, 0);
}

/// What the spy saw of one measurement.
#[derive(Debug, Clone, Copy)]
struct Seen {
    k: u64,
    u_applied: f64,
    source: u32,
    flags: u32,
}

/// A process that watches the loop: every hello and measurement the plant publishes.
struct Spy {
    hellos: Receiver<PlantHello>,
    measurements: Receiver<Measurement>,
    seen: Vec<Seen>,
    announced: Vec<PlantHello>,
    _node: NodeHandle,
}

impl Spy {
    fn open(l: &str) -> Spy {
        let name = LoopName::new(l).unwrap();
        let node = open_node(&format!("spy-{}-{}", std::process::id(), mono_ns() % 1_000_000)).unwrap();
        let s = name.services();
        let measurements = Receiver::open(&node.node, &s.measurement, &DATA_QOS, "", WaitStrategy::Spin).unwrap();
        let hellos = Receiver::open(&node.node, &s.plant_hello, &HELLO_QOS, "", WaitStrategy::Spin).unwrap();
        Spy { hellos, measurements, seen: Vec::new(), announced: Vec::new(), _node: node }
    }

    /// Read until `done` holds (panics after 60 s, naming `what`).
    fn until(&mut self, what: &str, mut done: impl FnMut(&Spy) -> bool) {
        let give_up = mono_ns() + 60_000_000_000;
        loop {
            while let Some(h) = self.hellos.try_receive().unwrap() {
                self.announced.push(h);
            }
            while let Some(m) = self.measurements.try_receive().unwrap() {
                assert!(!m.is_end_of_run(), "the plant ended its run while waiting for {what}");
                self.seen.push(Seen { k: m.header.seq, u_applied: m.u_applied, source: m.u_applied_source, flags: m.flags });
            }
            if done(self) {
                return;
            }
            assert!(mono_ns() < give_up, "no {what} within 60 s (last sample {:?})", self.seen.last());
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn last_k(&self) -> u64 {
        self.seen.last().map_or(0, |s| s.k)
    }

    /// The plant's announcement `why` naming `pid` as the controller in charge.
    fn announcement(&self, why: Announce, pid: u32) -> Option<PlantHello> {
        self.announced.iter().rev().find(|h| h.announce() == Some(why) && h.controller_pid == pid).copied()
    }

    /// The first sample after `k` whose applied input came from a controller.
    fn first_controlled_after(&self, k: u64) -> Option<Seen> {
        self.seen.iter().find(|s| s.k > k && s.source == InputSource::Controller as u32).copied()
    }

    /// The new controller `pid` took the loop: the plant accepted its hand-shake (announced),
    /// and its first actuation was applied within 1 s of samples after the plant's state hello
    /// `since`, not clamped by the plant (within the rate limit of the applied input).
    fn assert_in_control(&mut self, pid: u32, since: u64, round: usize) -> u64 {
        self.until("the hand-shake announcement", |s| s.announcement(Announce::Accepted, pid).is_some());
        let accepted = self.announcement(Announce::Accepted, pid).unwrap();
        self.until("the new controller's first applied actuation", |s| s.first_controlled_after(accepted.k).is_some());
        let first = self.first_controlled_after(accepted.k).unwrap();
        assert!(
            first.k - since <= ONE_SECOND,
            "round {round}: state announced at sample {since}, hand-shake at {}, first actuation applied at {}: more than {ONE_SECOND} samples",
            accepted.k,
            first.k
        );
        assert_eq!(first.flags & measurement_flags::CLAMPED, 0, "round {round}: the plant clamped the first actuation: {first:?}");
        let before = self.seen.iter().rev().find(|s| s.k + 1 == first.k).expect("the sample before the first actuation");
        assert!(
            (first.u_applied - before.u_applied).abs() <= DU_MAX + 1e-9,
            "round {round}: first input {} vs applied {}",
            first.u_applied,
            before.u_applied
        );
        eprintln!(
            "round {round}: state at sample {since}, accepted at {}, first actuation applied at {} (u {} after {})",
            accepted.k, first.k, first.u_applied, before.u_applied
        );
        first.k
    }
}

/// SIGKILL of the controller and a new `madrpc run --external-plant` on the same loop, ten times
/// on one plant run: each new controller is in control within 1 s of samples of the plant's
/// state hello, with a first input the plant did not have to clamp.
#[test]
fn ten_controllers_in_a_row_take_over_after_a_sigkill() {
    let _s = serial();
    let dir = common::tmpdir("takeover", "kill");
    let l = common::loop_name("ttake", "kill");
    let file = long_loop_file(&dir);
    let mut p = plant(&file, &l, &dir);
    let mut spy = Spy::open(&l);
    let mut since = 0u64;
    let mut last = None;
    for round in 0..10 {
        let out = dir.join(format!("c{round}"));
        let mut c = controller(&file, &l, &out, false);
        if round > 0 {
            spy.until("the state hello", |s| s.announced.iter().any(|h| h.announce() == Some(Announce::State) && h.k >= since));
            since = spy.announced.iter().rev().find(|h| h.announce() == Some(Announce::State)).unwrap().k;
        }
        let first = spy.assert_in_control(c.id(), since, round);
        // let it control a while, then kill it without warning
        spy.until("30 controlled samples", |s| s.last_k() >= first + 30);
        if round == 9 {
            last = Some(c);
            break;
        }
        signal(&c, libc::SIGKILL);
        let _ = wait_exit(&mut c, Duration::from_secs(10));
        since = spy.last_k();
        eprintln!("round {round}: controller SIGKILLed at about sample {since}");
    }
    let mut c = last.unwrap();
    signal(&c, libc::SIGTERM);
    let (code, out, err) = wait_exit(&mut c, Duration::from_secs(30));
    assert_eq!(code, 0, "the last controller ends on SIGTERM:\n{out}\n{err}");
    assert!(err.contains("taking over loop"), "{err}");
    signal(&p, libc::SIGTERM);
    let (code, _, _) = wait_exit(&mut p, Duration::from_secs(30));
    assert_eq!(code, 0, "{}", std::fs::read_to_string(dir.join("plant.stderr")).unwrap_or_default());
    let j = json(&dir.join("plant.json"));
    assert_eq!(j["controller_handshakes"], 10, "{j}");
    assert_eq!(j["refused_handshakes"], 0, "{j}");
    assert_eq!(j["take_overs"], 0, "the old controllers were dead: {j}");
    assert!(j["state_requests"].as_u64().unwrap() >= 9, "{j}");
    assert_eq!(j["every_actuation_counted"], true, "{j}");
    // the last controller's own view: its session started at the plant's state
    let lat = json(&dir.join("c9").join("latency.json"));
    assert_eq!(lat["faults"]["every_sample_counted"], true, "{lat}");
    assert_eq!(lat["faults"]["counters"]["resyncs"], 0, "{lat}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--take-over` while the controller in charge runs: without it a newcomer is refused (exit 6,
/// the old one keeps the loop); with it the newcomer takes the loop and the old controller
/// exits with code 6.
#[test]
fn take_over_replaces_a_running_controller_and_a_newcomer_without_it_is_refused() {
    let _s = serial();
    let dir = common::tmpdir("takeover", "live");
    let l = common::loop_name("ttake", "live");
    let file = long_loop_file(&dir);
    let mut p = plant(&file, &l, &dir);
    let mut spy = Spy::open(&l);
    let mut a = controller(&file, &l, &dir.join("a"), false);
    let first_a = spy.assert_in_control(a.id(), 0, 0);
    spy.until("30 samples of A", |s| s.last_k() >= first_a + 30);

    // B without --take-over: refused, A keeps control
    let mut b = controller(&file, &l, &dir.join("b"), false);
    let (code, out, err) = wait_exit(&mut b, Duration::from_secs(60));
    assert_eq!(code, 6, "a newcomer without --take-over is refused:\n{out}\n{err}");
    assert!(err.contains("refused this controller") && err.contains(&format!("pid {}", a.id())), "{err}");
    let k_b = spy.last_k();
    spy.until("20 more samples of A", |s| s.last_k() >= k_b + 20);
    let tail: Vec<Seen> = spy.seen.iter().filter(|s| s.k > k_b).copied().collect();
    assert!(tail.iter().all(|s| s.source == InputSource::Controller as u32), "A keeps the loop: {tail:?}");
    assert!(a.try_wait().unwrap().is_none(), "A still runs");

    // C with --take-over: A is replaced and exits with code 6
    let since = spy.last_k();
    let mut c = controller(&file, &l, &dir.join("c"), true);
    spy.assert_in_control(c.id(), since, 1);
    let (code, out, err) = wait_exit(&mut a, Duration::from_secs(60));
    assert_eq!(code, 6, "the replaced controller exits with code 6:\n{out}\n{err}");
    assert!(err.contains("was taken over by controller") && err.contains(&format!("pid {}", c.id())), "{err}");
    assert!(out.contains("end: taken_over"), "{out}");

    signal(&c, libc::SIGTERM);
    let (code, out, err) = wait_exit(&mut c, Duration::from_secs(30));
    assert_eq!(code, 0, "{out}\n{err}");
    signal(&p, libc::SIGTERM);
    let (code, _, _) = wait_exit(&mut p, Duration::from_secs(30));
    assert_eq!(code, 0);
    let j = json(&dir.join("plant.json"));
    assert_eq!(j["controller_handshakes"], 2, "{j}");
    assert_eq!(j["take_overs"], 1, "{j}");
    assert_eq!(j["refused_handshakes"], 1, "{j}");
    assert_eq!(j["every_actuation_counted"], true, "{j}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Lockstep: the plant waits for the answer to its current sample when the controller is
/// SIGKILLed; a new controller steps that sample from the plant's state hello and runs the loop
/// to its end (no give-up), from the state it found.
#[test]
fn a_lockstep_plant_is_taken_over_at_the_sample_it_waits_for() {
    let _s = serial();
    let dir = common::tmpdir("takeover", "lock");
    let l = common::loop_name("ttake", "lock");
    let file = long_loop_file(&dir);
    let mut p = Command::new(plant_exe())
        .args(["--scenario", file.to_str().unwrap(), "--loop", &l, "--mode", "lockstep", "--report"])
        .arg(dir.join("plant.json"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("plant.stderr")).unwrap())
        .spawn()
        .unwrap();
    let mut spy = Spy::open(&l);
    let lockstep = |out: &Path| {
        Command::new(madrpc_exe())
            .args(["run", "--scenario", file.to_str().unwrap(), "--mode", "lockstep", "--external-plant", "--loop", &l, "--out"])
            .arg(out)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let mut a = lockstep(&dir.join("a"));
    spy.until("sample 200", |s| s.last_k() >= 200);
    signal(&a, libc::SIGKILL);
    let _ = wait_exit(&mut a, Duration::from_secs(10));
    let mut b = lockstep(&dir.join("b"));
    let (code, out, err) = wait_exit(&mut b, Duration::from_secs(300));
    assert_eq!(code, 0, "the successor completes the run:\n{out}\n{err}");
    assert!(out.contains("end: completed"), "{out}");
    // "madrpc: taking over loop `…` at sample K (…)": the state hello's sample
    let state_k: u64 = err
        .split("taking over loop")
        .nth(1)
        .and_then(|t| t.split("at sample ").nth(1))
        .and_then(|t| t.split_whitespace().next())
        .and_then(|t| t.parse().ok())
        .unwrap_or_else(|| panic!("no take-over line: {err}"));
    assert!(state_k >= 200, "the state hello names the sample the plant waits for: {state_k}");
    let trace = std::fs::read_to_string(dir.join("b").join("trace.csv")).unwrap();
    // the first column is t = k Ts (dcmotor: Ts = 0.05 s)
    let t_first: f64 = trace.lines().nth(1).unwrap().split(',').next().unwrap().parse().unwrap();
    assert_eq!((t_first / 0.05).round() as u64, state_k, "the successor answers the sample the plant waits for");
    let (code, _, _) = wait_exit(&mut p, Duration::from_secs(60));
    assert_eq!(code, 0, "{}", std::fs::read_to_string(dir.join("plant.stderr")).unwrap_or_default());
    let j = json(&dir.join("plant.json"));
    assert_eq!(j["stop"], "completed", "{j}");
    assert_eq!(j["controller_handshakes"], 2, "{j}");
    assert_eq!(j["clamps"]["count"], 0, "no input of either controller needed the plant's clamp: {j}");
    assert_eq!(j["every_actuation_counted"], true, "{j}");
    let _ = std::fs::remove_dir_all(&dir);
}
