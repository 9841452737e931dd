//! Hostile input and hostile processes against the real `madrpc` and `plant-process` binaries
//! over real iceoryx2 services: a hostile plant mixing valid samples with every kind of bad one
//! (exact counters, bounded work per sample by iteration counts, completion, limits), a
//! notification flood, SIGTERM while flooded, an intruder that takes the actuation publisher
//! after the controller died, and a run that must not control a plant it did not start. No
//! timing is asserted (waits only have generous time-outs).

use shared_types::clock::mono_ns;
use shared_types::testing::{process_test_lock as serial, wait_exit};
use shared_types::transport::{open_event, open_node, ControllerPorts, PlantPorts, EVENT_QOS};
use shared_types::{
    encode_name, measurement_flags, Actuation, ControllerHello, Header, LoopName, Measurement, MessageKind, Mode, PlantHello, WaitStrategy,
};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{json, plant_exe};

fn tmpdir(tag: &str) -> PathBuf {
    common::tmpdir("hostile", tag)
}

fn loop_name(tag: &str) -> String {
    common::loop_name("thost", tag)
}

fn madrpc_run(args: &[&str], out: &Path) -> Child {
    common::spawn_run(args, out)
}

fn sigterm(child: &Child) {
    // SAFETY: kill(2) of a process this test started.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) }, 0);
}

/// A hand-written plant: announces the `gf` run in lockstep and waits for the controller.
struct HostilePlant {
    ports: PlantPorts,
    session: u64,
    n: u64,
}

impl HostilePlant {
    fn open(l: &str) -> HostilePlant {
        let s = madrpc_cli::loops::builtin("gf").unwrap();
        let ports = PlantPorts::open(&LoopName::new(l).unwrap(), WaitStrategy::Event).unwrap();
        let session = 0x0bad_5eed_u64 ^ mono_ns();
        let inf = |v: Option<f64>, d: f64| v.unwrap_or(d);
        let hello = PlantHello {
            header: Header::new(MessageKind::PlantHello, session, 0, mono_ns()),
            ts: s.ts,
            ts_wall_ns: 0,
            n_samples: s.n_samples() as u64,
            u_min: inf(s.limits.u_min, f64::NEG_INFINITY),
            u_max: inf(s.limits.u_max, f64::INFINITY),
            du_min: inf(s.limits.du_min, f64::NEG_INFINITY),
            du_max: inf(s.limits.du_max, f64::INFINITY),
            u_ss: s.u_ss,
            y0: 0.0,
            safe_input: s.u_ss,
            mode: Mode::Lockstep as u32,
            watchdog_misses: 0,
            model: encode_name("gf"),
            scenario: encode_name("gf"),
            k: 0,
            y: 0.0,
            u_applied: s.u_ss,
            controller_pid: 0,
            announce: 0,
        };
        ports.hello.send(&hello).unwrap();
        HostilePlant { ports, session, n: s.n_samples() as u64 }
    }

    fn await_controller(&self) {
        let t0 = Instant::now();
        loop {
            self.ports.hello.update_connections().unwrap();
            if let Some(ch) = self.ports.controller_hello.try_receive().unwrap() {
                if ch.header.session == self.session {
                    return;
                }
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "no controller hello");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn meas(&self, seq: u64, y: f64) -> Measurement {
        Measurement {
            header: Header::new(MessageKind::Measurement, self.session, seq, mono_ns()),
            y,
            u_applied: 0.0,
            deadline_ns: 0,
            u_applied_source: if seq == 0 { 0 } else { 1 },
            flags: 0,
        }
    }

    fn send(&self, m: &Measurement) {
        self.ports.measurement.send(m).unwrap();
    }

    /// The next actuation (none within 20 s: panic).
    fn answer(&self) -> Actuation {
        self.ports.actuation.receive_until(mono_ns() + 20_000_000_000).unwrap().sample().expect("the controller did not answer")
    }
}

/// Counts the test expects, by the controller's counter names.
#[derive(Default, Debug)]
struct Expect {
    handled: u64,
    rejected_nan: u64,
    rejected_inf: u64,
    rejected_absurd: u64,
    bad_magic: u64,
    bad_version: u64,
    bad_fingerprint: u64,
    wrong_kind: u64,
    wrong_session: u64,
    stale: u64,
    duplicate: u64,
    beyond_run: u64,
    resyncs: u64,
    predicted_steps: u64,
    bad_echo: u64,
}

/// Every category of the issue, in bursts around each valid sample (at most 6 buffered at a
/// time, below the buffer of 8, so iceoryx2 never overwrites one): the controller must count
/// every sample exactly once, answer every sample it steps exactly once and in order, do at
/// most `max_gap + 1` steps per received sample, and complete.
#[test]
fn a_hostile_plant_is_counted_exactly_answered_in_order_and_bounded() {
    let _s = serial();
    let dir = tmpdir("mix");
    let l = loop_name("mix");
    let p = HostilePlant::open(&l);
    let mut run = madrpc_run(&["--scenario", "gf", "--mode", "lockstep", "--external-plant", "--loop", &l], &dir);
    p.await_controller();
    // A foreign notifier floods the measurement event service meanwhile.
    let flood_node = open_node(&format!("flood-{}", std::process::id())).unwrap();
    let ev = open_event(&flood_node.node, &p.ports.names.measurement_event, &EVENT_QOS).unwrap();
    let notifier = ev.notifier_builder().create().unwrap();

    let mut rng = 0x2545_f491_4f6c_dd1d_u64;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let mut e = Expect::default();
    let mut k = 0u64;
    let mut round = 0u64;
    let mut answered = 0u64;
    while k < p.n {
        round += 1;
        // up to three ignorable samples before the valid one
        let mut before: Vec<Measurement> = Vec::new();
        for j in 0..3 {
            let c = (round * 3 + j) % 11;
            let mut m = p.meas(k + 7, 0.0);
            match c {
                0 => {
                    m.header.magic ^= 0x0100;
                    e.bad_magic += 1;
                }
                1 => {
                    m.header.version += 1;
                    e.bad_version += 1;
                }
                2 => {
                    m.header.fingerprint ^= 1 << 40;
                    e.bad_fingerprint += 1;
                }
                3 => {
                    m.header.kind = MessageKind::Actuation as u16;
                    e.wrong_kind += 1;
                }
                4 => {
                    m.header.session ^= 0xffff;
                    m.header.seq = k;
                    e.wrong_session += 1;
                }
                5 if k >= 2 => {
                    m.header.seq = k - 2;
                    e.stale += 1;
                }
                6 if k >= 1 => {
                    m.header.seq = k - 1;
                    e.duplicate += 1;
                }
                7 => {
                    m.header.seq = 1 << 40; // beyond the announced run: not 2^40 predictions
                    e.beyond_run += 1;
                }
                8 => {
                    m.header.seq = p.n + 3;
                    e.beyond_run += 1;
                }
                9 => {
                    // random bytes
                    let mut raw = [0u64; 9];
                    for w in raw.iter_mut() {
                        *w = next();
                    }
                    raw[0] = (raw[0] & !0xffff_ffff) | 0x1234_5678; // never the real magic
                                                                    // SAFETY: Measurement is a plain #[repr(C)] struct of integers and floats, 72 bytes.
                    m = unsafe { core::mem::transmute::<[u64; 9], Measurement>(raw) };
                    e.bad_magic += 1;
                }
                _ => continue,
            }
            before.push(m);
        }
        for m in &before {
            p.send(m);
        }
        // the valid (or at least well-formed) sample of this turn
        let kind = round % 9;
        let mut target = k;
        let mut m = p.meas(k, 0.01 * (k as f64).sin());
        let rejected = match kind {
            1 => {
                m.y = f64::NAN;
                e.rejected_nan += 1;
                true
            }
            2 => {
                m.y = f64::NEG_INFINITY;
                e.rejected_inf += 1;
                true
            }
            3 => {
                m.y = 1e300;
                e.rejected_absurd += 1;
                true
            }
            4 => {
                m.y = 5e-324; // subnormal: finite and plausible, a valid measurement
                e.handled += 1;
                false
            }
            5 if k + 3 < p.n => {
                target = k + 3; // three samples lost: predicted through
                e.predicted_steps += 3;
                e.handled += 1;
                false
            }
            6 if k + 100 < p.n && round % 4 == 2 => {
                target = k + 100; // a gap beyond max_gap: re-synchronised, no predictions
                e.resyncs += 1;
                e.handled += 1;
                false
            }
            7 => {
                m.u_applied = f64::NAN; // unusable echo: the controller's own last input instead
                e.bad_echo += 1;
                e.handled += 1;
                false
            }
            _ => {
                e.handled += 1;
                false
            }
        };
        m.header.seq = target;
        p.send(&m);
        // right behind it: a wrong-session sample (must not mask the valid one) and a duplicate
        let mut ws = p.meas(target, 0.0);
        ws.header.session ^= 1;
        p.send(&ws);
        e.wrong_session += 1;
        p.send(&p.meas(target, 0.0));
        e.duplicate += 1;
        for _ in 0..500 {
            notifier.notify().unwrap();
        }
        let a = p.answer();
        assert_eq!(a.answers_seq, target, "every stepped sample is answered, in order (round {round})");
        assert_eq!(a.header.session, p.session);
        assert_eq!(a.flags & shared_types::actuation_flags::MEASUREMENT_REJECTED != 0, rejected, "sample {target}");
        answered += 1;
        k = target + 1;
    }
    let mut end = p.meas(k, 0.0);
    end.flags = measurement_flags::END_OF_RUN;
    p.send(&end);
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(60));
    assert_eq!(code, 0, "{out}\n{err}");
    // nothing answered after the end, and no second answer to anything
    assert!(p.ports.actuation.try_receive().unwrap().is_none(), "an extra answer");

    let lat = json(&dir.join("latency.json"));
    let c = &lat["faults"]["counters"];
    eprintln!("counters: {c}");
    let get = |name: &str| c[name].as_u64().unwrap_or_else(|| panic!("no counter {name}: {c}"));
    for (name, want) in [
        ("handled", e.handled),
        ("rejected_nan", e.rejected_nan),
        ("rejected_inf", e.rejected_inf),
        ("rejected_absurd", e.rejected_absurd),
        ("bad_magic", e.bad_magic),
        ("bad_version", e.bad_version),
        ("bad_fingerprint", e.bad_fingerprint),
        ("wrong_kind", e.wrong_kind),
        ("wrong_session", e.wrong_session),
        ("stale", e.stale),
        ("duplicate", e.duplicate),
        ("beyond_run", e.beyond_run),
        ("resyncs", e.resyncs),
        ("predicted_steps", e.predicted_steps),
        ("bad_echo", e.bad_echo),
        ("foreign", 0),
        ("end_of_run", 1),
        ("rejected_header", 0),
    ] {
        assert_eq!(get(name), want, "counter {name} ({e:?})");
    }
    let sent = e.handled
        + e.rejected_nan
        + e.rejected_inf
        + e.rejected_absurd
        + e.bad_magic
        + e.bad_version
        + e.bad_fingerprint
        + e.wrong_kind
        + e.wrong_session
        + e.stale
        + e.duplicate
        + e.beyond_run
        + 1;
    assert_eq!(get("received"), sent, "every sample sent was received and counted");
    assert_eq!(lat["faults"]["every_sample_counted"], true);
    assert!(e.resyncs >= 1 && e.beyond_run >= 2 && e.predicted_steps >= 3, "the test covers every category: {e:?}");
    // bounded work: a jump of 100 samples or of 2^40 costs at most max_gap + 1 steps
    assert!(get("max_steps_per_sample") <= 65, "{c}");
    assert_eq!(get("max_steps_per_sample"), 4, "the largest predicted gap was 3 (+ its own step)");
    assert_eq!(answered, e.handled + e.rejected_nan + e.rejected_inf + e.rejected_absurd);
    // the flood was seen and reported
    assert_eq!(lat["faults"]["notification_flood"], true, "{}", lat["faults"]);
    assert!(err.contains("floods the event service"), "{err}");
    // the applied inputs stay within the limits
    let s = madrpc_cli::loops::builtin("gf").unwrap();
    let trace = std::fs::read_to_string(dir.join("trace.csv")).unwrap();
    let mut lines = trace.lines();
    let ui = lines.next().unwrap().split(',').position(|h| h == "u").unwrap();
    for row in lines {
        let u: f64 = row.split(',').nth(ui).unwrap().parse().unwrap();
        assert!(s.limits.u_min.is_none_or(|v| u >= v - 1e-9) && s.limits.u_max.is_none_or(|v| u <= v + 1e-9), "u = {u}");
    }
}

/// SIGTERM while a hostile plant floods the controller with samples it must ignore (a huge
/// sequence jump among them): the run ends by the signal, with its report.
#[test]
fn sigterm_ends_a_flooded_run() {
    let _s = serial();
    let dir = tmpdir("term");
    let l = loop_name("term");
    let p = HostilePlant::open(&l);
    let mut run = madrpc_run(&["--scenario", "gf", "--mode", "lockstep", "--external-plant", "--loop", &l], &dir);
    p.await_controller();
    p.send(&p.meas(0, 0.0));
    assert_eq!(p.answer().answers_seq, 0);
    let mut sent = 0u64;
    let mut termed = false;
    let mut termed_at = Instant::now();
    let t0 = Instant::now();
    while run.try_wait().unwrap().is_none() {
        for seq in [0u64, 1 << 40, u64::MAX, 0] {
            let mut m = p.meas(seq, 0.0);
            if seq == 0 && sent.is_multiple_of(2) {
                m.header.session ^= 7;
            }
            p.send(&m);
            sent += 1;
        }
        if sent > 20_000 && !termed {
            sigterm(&run);
            termed = true;
            termed_at = Instant::now();
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "the controller did not end after SIGTERM");
        std::thread::yield_now();
    }
    assert!(termed, "the controller ended before the signal");
    // measured, not asserted (tests never assert a timing)
    eprintln!("SIGTERM to exit under a flood of {sent} samples: {:?}", termed_at.elapsed());
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(30));
    assert_eq!(code, 0, "{out}\n{err}");
    let lat = json(&dir.join("latency.json"));
    assert_eq!(lat["faults"]["end"], "signal");
    assert_eq!(lat["faults"]["every_sample_counted"], true, "{}", lat["faults"]);
    assert!(lat["faults"]["counters"]["beyond_run"].as_u64().unwrap() > 0);
}

/// The controller is SIGKILLed mid-run; an intruder of the same user then takes the free
/// actuation publisher and answers every measurement with the session id it read from the
/// stream, without a hello: the plant refuses every such actuation, reports the intruder, and
/// stays under its watchdog. When the intruder then hand-shakes, it is a controller like any
/// other and the plant follows it (the take-over path).
#[test]
fn an_intruder_after_the_controller_died_is_refused_until_it_hand_shakes() {
    let _s = serial();
    let dir = tmpdir("intruder");
    let l = loop_name("intruder");
    let report = dir.join("plant.json");
    let mut plant = Command::new(plant_exe())
        .args(["--scenario", "gf", "--mode", "realtime", "--ts-wall", "10ms", "--watchdog-misses", "5", "--loop", &l, "--report"])
        .arg(&report)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut run = madrpc_run(&["--scenario", "gf", "--mode", "realtime", "--ts-wall", "10ms", "--external-plant", "--loop", &l], &dir);
    // The intruder listens to the measurements from the start (a foreign subscriber).
    let name = LoopName::new(&l).unwrap();
    let spy_node = open_node(&format!("spy-{}", std::process::id())).unwrap();
    let meas = shared_types::transport::Receiver::<Measurement>::open(
        &spy_node.node,
        &name.services().measurement,
        &shared_types::transport::DATA_QOS,
        "",
        WaitStrategy::Spin,
    )
    .unwrap();
    let next = || meas.receive_until(mono_ns() + 20_000_000_000).unwrap().sample().expect("no measurement");
    let mut m = next();
    while m.header.seq < 30 {
        m = next();
    }
    // SAFETY: kill(2) of a process this test started.
    assert_eq!(unsafe { libc::kill(run.id() as libc::pid_t, libc::SIGKILL) }, 0);
    let _ = wait_exit(&mut run, Duration::from_secs(10));
    let session = m.header.session;
    // The intruder: its own node (cleaning up the dead controller), the free actuation publisher.
    let intruder = ControllerPorts::open_named(&name, &format!("intruder-{}", std::process::id()), WaitStrategy::Spin)
        .expect("the dead controller's publisher is free after the cleanup");
    let mut seq = 0u64;
    let mut act = |m: &Measurement, u: f64| {
        let a = Actuation {
            header: Header::new(MessageKind::Actuation, session, seq, mono_ns()),
            answers_seq: m.header.seq,
            u,
            recv_ns: mono_ns(),
            compute_ns: 0,
            path: 0,
            _reserved0: [0; 3],
            flags: 0,
        };
        seq += 1;
        intruder.actuation.send(&a).unwrap();
    };
    let u_max = madrpc_cli::loops::builtin("gf").unwrap().limits.u_max.unwrap_or(1.0);
    let mut refused_phase = 0u64;
    let mut m = intruder.measurement.receive_until(mono_ns() + 20_000_000_000).unwrap().sample().unwrap();
    let hello_at;
    loop {
        if m.is_end_of_run() {
            panic!("the run ended before the intruder's hand-shake");
        }
        if refused_phase == 80 {
            // now a proper hand-shake for the session
            intruder
                .controller_hello
                .send(&ControllerHello {
                    header: Header::new(MessageKind::ControllerHello, session, 0, mono_ns()),
                    pid: std::process::id(),
                    wait: 0,
                    controller: encode_name("intruder"),
                    flags: 0,
                    _reserved0: 0,
                })
                .unwrap();
            hello_at = m.header.seq;
            break;
        }
        // the watchdog flag stays on: nothing of ours is applied
        if refused_phase > 10 {
            assert!(m.flags & measurement_flags::WATCHDOG_ACTIVE != 0, "sample {}: the plant left its watchdog", m.header.seq);
            assert_ne!(m.u_applied_source, 1, "sample {}: an actuation without hand-shake was applied", m.header.seq);
        }
        act(&m, u_max);
        refused_phase += 1;
        m = intruder.measurement.receive_until(mono_ns() + 20_000_000_000).unwrap().sample().unwrap();
    }
    // after the hello: followed
    let mut followed = 0u64;
    loop {
        let m = intruder.measurement.receive_until(mono_ns() + 20_000_000_000).unwrap().sample().unwrap();
        if m.is_end_of_run() {
            break;
        }
        if m.header.seq > hello_at + 2 && m.u_applied_source == 1 {
            followed += 1;
        }
        act(&m, 0.0);
    }
    let (code, out, err) = wait_exit(&mut plant, Duration::from_secs(30));
    assert_eq!(code, 0, "{out}\n{err}");
    let j = json(&report);
    eprintln!("plant: {}", j["rejected"]);
    let foreign = j["rejected"]["foreign"].as_u64().unwrap();
    assert!(foreign >= 70, "the intruder's actuations before its hello are refused as foreign: {}", j["rejected"]);
    assert_eq!(j["rejected"]["first_foreign_pid"], std::process::id());
    assert_eq!(j["controller_handshakes"], 2, "{j}");
    assert_eq!(j["every_actuation_counted"], true, "{j}");
    assert!(j["watchdog"]["activations"].as_u64().unwrap() >= 1 && j["watchdog"]["recoveries"].as_u64().unwrap() >= 1, "{j}");
    assert!(followed > 50, "after its hand-shake the new controller is followed ({followed} samples)");
    assert!(j["foreign_subscribers"].as_array().unwrap().contains(&serde_json::json!(std::process::id())), "{j}");
    assert!(err.contains("REFUSED") && err.contains("WATCHDOG engaged at sample") && err.contains("watchdog released"), "{err}");
}

/// An external plant already serves the loop: `madrpc run` without `--external-plant` refuses,
/// naming it, instead of controlling it.
#[test]
fn a_run_refuses_a_plant_it_did_not_start() {
    let _s = serial();
    let dir = tmpdir("foreign");
    let l = loop_name("foreign");
    let mut plant = Command::new(plant_exe())
        .args(["--scenario", "gf", "--mode", "lockstep", "--loop", &l])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // wait until it serves the loop (its hello can be read)
    let name = LoopName::new(&l).unwrap();
    let node = open_node(&format!("probe-{}", std::process::id())).unwrap();
    let hello = shared_types::transport::Receiver::<PlantHello>::open(
        &node.node,
        &name.services().plant_hello,
        &shared_types::transport::HELLO_QOS,
        "",
        WaitStrategy::Spin,
    )
    .unwrap();
    assert!(hello.poll_until(mono_ns() + 30_000_000_000, |_| true, || false).unwrap().sample().is_some(), "the plant did not start");
    drop(hello);
    drop(node);
    let mut run = madrpc_run(&["--scenario", "gf", "--mode", "lockstep", "--loop", &l], &dir);
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(60));
    sigterm(&plant);
    let _ = wait_exit(&mut plant, Duration::from_secs(30));
    assert_ne!(code, 0, "the run must be refused:\n{out}\n{err}");
    assert!(err.contains("already served by another plant process"), "{err}");
    assert!(err.contains(&format!("pid {}", plant.id())), "the message names the other process: {err}");
    assert!(!dir.join("trace.csv").exists(), "nothing was controlled");
}
