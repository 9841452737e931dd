//! Real processes: the `plant-process` binary against a minimal controller in this test (real
//! iceoryx2 ports). The tests of this file run one at a time (a file lock, so also across test
//! binaries), because two busy processes per test on 2 cores is enough.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use shared_types::clock::mono_ns;
use shared_types::transport::WaitStrategy;
use shared_types::{measurement_flags as mf, Actuation, Header, InputSource, LoopName, Measurement, MessageKind};

/// Exclusive lock on a file shared by every real-process test.
use shared_types::testing::process_test_lock as serial;

/// Exit code and stderr of a plant process (the shared helper, stdout not needed here).
fn wait_exit(child: &mut Child, within: Duration) -> (i32, String) {
    let (code, _, err) = shared_types::testing::wait_exit(child, within);
    (code, err)
}
use shared_types::testing::MinimalController;

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("madrpc-pp-{tag}-{}-{}", std::process::id(), mono_ns()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn unique_loop(tag: &str) -> LoopName {
    LoopName::new(&format!("it-{tag}-{}-{}", std::process::id(), mono_ns() % 1_000_000_000)).unwrap()
}

/// A tiny, fast scenario: G_F, Ts = 0.1, 2 s → 21 samples, |u| <= 1.2, |du| <= 0.25,
/// a disturbance at t = 1.0 (sample 10).
fn write_scenario(dir: &Path, duration: f64) -> PathBuf {
    let p = dir.join("tiny.toml");
    // Events must lie within the run (scenario validation).
    let event_t = duration.min(1.0);
    std::fs::write(
        &p,
        format!(
            r#"
name = "tiny_gf"
ts = 0.1
duration = {duration}
u_ss = 0.0

[plant]
model = "gf"
k = 1.0
b = 0.5

[limits]
u_min = -1.2
u_max = 1.2
du_min = -0.25
du_max = 0.25

[[events]]
t = {event_t}
kind = "input_disturbance"
value = 0.5
"#
        ),
    )
    .unwrap();
    p
}

fn spawn_plant(scenario: &Path, loop_name: &LoopName, extra: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_plant-process"))
        .arg("--scenario")
        .arg(scenario)
        .arg("--loop")
        .arg(loop_name.as_str())
        .args(["--start-timeout", "20s"])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start plant-process")
}

/// A minimal controller in this process (shared with the Python plant's tests).
struct TestController;

impl TestController {
    fn connect(loop_name: &LoopName) -> MinimalController {
        MinimalController::connect(loop_name, WaitStrategy::Event)
    }
}

#[test]

fn lockstep_run_completes_with_right_sequence_and_echo() {
    let _s = serial();
    let dir = tmpdir("lockstep");
    let sc = write_scenario(&dir, 2.0);
    let name = unique_loop("lock");
    let report = dir.join("report.json");
    let mut plant = spawn_plant(&sc, &name, &["--mode", "lockstep", "--session", "0x1234", "--report", report.to_str().unwrap()]);
    let mut c = TestController::connect(&name);
    assert_eq!(c.hello.header.session, 0x1234);
    assert_eq!(c.hello.n_samples, 21);
    assert_eq!(c.hello.model_name(), "gf");
    assert_eq!(c.hello.scenario_name(), "tiny_gf");
    assert_eq!((c.hello.u_min, c.hello.u_max, c.hello.du_min, c.hello.du_max), (-1.2, 1.2, -0.25, 0.25));
    c.say_hello(|_| {});
    // ask for more than the rate limit allows from sample 3 on
    let law = |m: &Measurement| Some(if m.header.seq < 3 { 0.1 * m.header.seq as f64 } else { 1.0 });
    let ms = c.run(law);
    let (code, err) = wait_exit(&mut plant, Duration::from_secs(20));
    assert_eq!(code, 0, "stderr:\n{err}");
    println!("{err}");
    assert_eq!(ms.len(), 22);
    let mut u_prev = 0.0f64;
    for (k, m) in ms.iter().take(21).enumerate() {
        assert_eq!(m.header.seq, k as u64, "seq");
        assert_eq!(m.header.session, 0x1234);
        assert_eq!(m.deadline_ns, 0);
        assert_eq!(m.u_applied, u_prev, "echo of the input applied over [{}, {k})", k as i64 - 1);
        assert_eq!(m.u_applied_source, if k == 0 { InputSource::Initial as u32 } else { InputSource::Controller as u32 });
        assert_eq!(m.flags & mf::EVENT_APPLIED != 0, k == 10, "event flag at {k}");
        let want: f64 = if k < 3 { 0.1 * k as f64 } else { 1.0 };
        let u = want.clamp(u_prev - 0.25, u_prev + 0.25).clamp(-1.2, 1.2);
        u_prev = u;
    }
    assert_eq!(ms[4].u_applied, 0.45); // 0.2 + 0.25
    assert!(ms[4].flags & mf::CLAMPED != 0);
    let end = ms[21];
    assert!(end.is_end_of_run());
    assert_eq!(end.flags & mf::INTERRUPTED, 0);
    assert_eq!(end.header.seq, 21);
    assert_eq!(end.u_applied, u_prev);
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(j["completed"], true);
    assert_eq!(j["actuations"]["accepted"], 21);
    assert_eq!(j["round_trip_ns"]["count"], 21);
    assert!(j["clamps"]["count"].as_u64().unwrap() >= 1);
    let hgrm = std::fs::read_to_string(dir.join("report.hgrm")).unwrap();
    assert!(hgrm.contains("Total count    =           21]"), "{hgrm}");
    assert!(err.contains("21 / 21 samples, completed"), "{err}");
}

#[test]

fn fingerprint_mismatch_is_refused_with_a_clear_message() {
    let _s = serial();
    let dir = tmpdir("fp");
    let sc = write_scenario(&dir, 2.0);
    let name = unique_loop("fp");
    let mut plant = spawn_plant(&sc, &name, &[]);
    let c = TestController::connect(&name);
    c.say_hello(|h| h.header.fingerprint = 0xdead_beef);
    let (code, err) = wait_exit(&mut plant, Duration::from_secs(20));
    assert_eq!(code, 3, "stderr:\n{err}");
    assert!(err.contains("madrpc::ControllerHello::v1: layout fingerprint mismatch"), "{err}");
    assert!(err.contains(&format!("expected {:#018x}", shared_types::LAYOUT_FINGERPRINT)), "{err}");
    assert!(err.contains("got 0x00000000deadbeef"), "{err}");
}

#[test]

fn actuations_with_a_wrong_fingerprint_are_counted_and_ignored() {
    let _s = serial();
    let dir = tmpdir("fpact");
    let sc = write_scenario(&dir, 0.5);
    let name = unique_loop("fpact");
    let report = dir.join("r.json");
    let mut plant = spawn_plant(&sc, &name, &["--report", report.to_str().unwrap()]);
    let mut c = TestController::connect(&name);
    c.say_hello(|_| {});
    let m0 = c.next();
    // a bad one first, then a good one, for every sample
    let mut m = m0;
    loop {
        let mut bad = Actuation {
            header: Header::new(MessageKind::Actuation, c.hello.header.session, 999, mono_ns()),
            answers_seq: m.header.seq,
            u: 0.2,
            recv_ns: 0,
            compute_ns: 0,
            path: 0,
            _reserved0: [0; 3],
            flags: 0,
        };
        bad.header.fingerprint ^= 1;
        c.ports.actuation.send(&bad).unwrap();
        c.answer(&m, 0.1);
        m = c.next();
        if m.is_end_of_run() {
            break;
        }
        assert_eq!(m.u_applied, 0.1);
    }
    let (code, err) = wait_exit(&mut plant, Duration::from_secs(20));
    assert_eq!(code, 0, "{err}");
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(j["rejected"]["bad_fingerprint"], 6);
    assert!(j["rejected"]["first_error"].as_str().unwrap().contains("layout fingerprint mismatch"));
    assert!(err.contains("bad fingerprint 6"), "{err}");
}

#[test]

fn realtime_watchdog_ramps_to_the_safe_input_at_the_rate_limit() {
    let _s = serial();
    let dir = tmpdir("wd");
    let sc = write_scenario(&dir, 4.0); // 41 samples
    let name = unique_loop("wd");
    let mut plant = spawn_plant(&sc, &name, &["--mode", "realtime", "--ts-wall", "10ms", "--watchdog-misses", "3", "--safe-input", "-1.0"]);
    let mut c = TestController::connect(&name);
    assert_eq!(c.hello.ts_wall_ns, 10_000_000);
    assert_eq!(c.hello.safe_input, -1.0);
    c.say_hello(|_| {});
    // drive the input to 1.0, then stop answering from sample 15 on
    let ms = c.run(|m| if m.header.seq < 15 { Some(1.0) } else { None });
    let (code, err) = wait_exit(&mut plant, Duration::from_secs(20));
    assert_eq!(code, 0, "{err}");
    println!("{err}");
    assert_eq!(ms.len(), 42);
    let u = |k: usize| ms[k].u_applied;
    assert_eq!(u(15), 1.0, "reached 1.0 by the rate limit");
    // intervals 15, 16 held (misses 1, 2), from 17 on the watchdog: -0.25 per sample to -1.0
    assert_eq!(ms[16].u_applied_source, InputSource::Held as u32);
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

#[test]

fn restart_after_sigkill_works_and_sigterm_stops_cleanly() {
    let _s = serial();
    let dir = tmpdir("kill");
    let sc = write_scenario(&dir, 2.0);
    let name = unique_loop("kill");
    let mut first = spawn_plant(&sc, &name, &["--session", "11"]);
    {
        let c = TestController::connect(&name);
        assert_eq!(c.hello.header.session, 11);
    }
    first.kill().unwrap(); // SIGKILL: stale node, ports and shared memory left behind
    let _ = first.wait();
    let mut second = spawn_plant(&sc, &name, &["--session", "22"]);
    let mut c = TestController::connect(&name);
    // the dead plant's hello may still be in a stale history: wait for the new one
    let t0 = std::time::Instant::now();
    while c.hello.header.session != 22 {
        assert!(t0.elapsed() < Duration::from_secs(20), "no hello of the restarted plant");
        drop(c);
        std::thread::sleep(Duration::from_millis(50));
        c = TestController::connect(&name);
    }
    c.say_hello(|_| {});
    let m0 = c.next();
    assert_eq!(m0.header.seq, 0);
    c.answer(&m0, 0.0);
    let _m1 = c.next();
    // SIGTERM while the plant waits for the answer to sample 1
    // SAFETY: plain kill(2) on our child.
    assert_eq!(unsafe { libc::kill(second.id() as i32, libc::SIGTERM) }, 0);
    let end = c.next();
    assert!(end.is_end_of_run());
    assert!(end.flags & mf::INTERRUPTED != 0);
    assert_eq!(end.header.seq, 2);
    let (code, err) = wait_exit(&mut second, Duration::from_secs(20));
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("signal"), "{err}");
}

/// Entries under iceoryx2's node folder whose node id names one of `pids`.
fn node_dirs_of(pids: &[u32]) -> usize {
    std::fs::read_dir(shared_types::transport::node_directory())
        .map(|rd| {
            rd.flatten()
                .filter(|e| {
                    // `<id>` directories and `iox2_<id>.node_monitor*` files
                    e.file_name()
                        .to_str()
                        .map(|n| n.strip_prefix("iox2_").and_then(|r| r.split_once(".node_monitor")).map_or(n, |(id, _)| id))
                        .and_then(|n| n.parse::<u128>().ok())
                        .is_some_and(|id| pids.contains(&shared_types::transport::pid_of_node_id(id)))
                })
                .count()
        })
        .unwrap_or(0)
}

/// Plants killed 0–30 ms after they were spawned (while iceoryx2 creates their node) leave
/// half-created node directories; the next process that opens a node removes every one of them.
///
/// Ignored by default (run it with `--ignored`): in about one run of four the next start after
/// the kills hung inside iceoryx2 (not yet located), and the kills' debris may stall other
/// loops' processes of the machine meanwhile.
#[test]
#[ignore = "the kills can make a later node creation hang inside iceoryx2 (see the doc comment)"]
fn start_up_kills_leave_no_node_directories_behind() {
    let _s = serial();
    let own = shared_types::transport::open_node(&format!("pid-check-{}", std::process::id())).unwrap();
    assert_eq!(shared_types::transport::pid_of_node_id(own.node.id().value()), std::process::id(), "node id layout");
    drop(own);
    let l = unique_loop("kills");
    let mut pids = Vec::new();
    for i in 0..20u64 {
        let mut c = Command::new(env!("CARGO_BIN_EXE_plant-process"))
            .args(["--scenario", "gf", "--loop", l.as_str()])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_micros(1500 * i));
        pids.push(c.id());
        let _ = c.kill();
        let _ = c.wait();
    }
    let left = node_dirs_of(&pids);
    eprintln!("{left} node entries of 20 killed plants before the next start");
    // The next start (a plant of its own, so that a hang would end in wait_exit's panic).
    let mut next = Command::new(env!("CARGO_BIN_EXE_plant-process"))
        .args(["--scenario", "gf", "--loop", unique_loop("after-kills").as_str(), "--start-timeout", "100ms"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (code, err) = wait_exit(&mut next, Duration::from_secs(30));
    assert_eq!(code, 4, "no controller: {err}");
    assert_eq!(node_dirs_of(&pids), 0, "debris of killed plants remains after the next start-up cleanup");
}
