//! In-process tests of the server loop: the plant runs in the test thread, a minimal controller
//! in another thread, over real iceoryx2 services (two nodes).

use std::sync::Mutex;
use std::thread;
use std::time::Duration;

use shared_types::clock::mono_ns;
use shared_types::transport::{ControllerPorts, Received, WaitStrategy};
use shared_types::{
    encode_name, measurement_flags as mf, Actuation, ControllerHello, Header, InputSource, LoopName, Measurement, MessageKind, Mode,
    PlantHello,
};

use super::report::StopReason;
use super::run::{serve, RunSpec, ServerConfig};
use shared_types::Limits;
use shared_types::{Plant, PlantError, PlantEvent};

/// Discrete first-order lag `y+ = a y + (1-a) K (u + d)`.
struct Lag {
    a: f64,
    k: f64,
    d: f64,
    x: [f64; 1],
}

impl Lag {
    fn new(u_ss: f64) -> Lag {
        Lag { a: 0.8, k: 2.0, d: 0.0, x: [2.0 * u_ss] }
    }
}

impl Plant for Lag {
    fn model(&self) -> &'static str {
        "lag"
    }
    fn ts(&self) -> f64 {
        0.1
    }
    fn output(&self) -> f64 {
        self.x[0]
    }
    fn advance(&mut self, u: f64) {
        self.x[0] = self.a * self.x[0] + (1.0 - self.a) * self.k * (u + self.d);
    }
    fn apply(&mut self, event: &PlantEvent) -> Result<(), PlantError> {
        match event {
            PlantEvent::InputDisturbance { value } => {
                self.d = *value;
                Ok(())
            }
            PlantEvent::SetParam { param, .. } | PlantEvent::ScaleParam { param, .. } => {
                Err(PlantError::UnknownParam { model: "lag", param: param.clone(), known: "none".into() })
            }
            PlantEvent::Marker { .. } => Ok(()),
        }
    }
    fn state(&self) -> &[f64] {
        &self.x
    }
}

// One loop at a time in this test binary (2 cores).
static SERIAL: Mutex<()> = Mutex::new(());

fn unique_loop(tag: &str) -> LoopName {
    LoopName::new(&format!("ut-{tag}-{}-{}", std::process::id(), mono_ns() % 1_000_000_000)).unwrap()
}

fn spec(n_samples: u64, limits: Limits) -> RunSpec {
    RunSpec {
        scenario: "lag-test".into(),
        ts: 0.1,
        n_samples,
        u_ss: 0.0,
        limits,
        events: vec![(5, PlantEvent::InputDisturbance { value: 1.0 })],
        time_unit: "s".into(),
    }
}

/// A minimal controller: says hello, answers every measurement with `law(m)` (None = stay
/// silent), returns every measurement received (in order) and the hello.
fn controller(
    name: LoopName,
    mut law: impl FnMut(&Measurement) -> Option<f64> + Send + 'static,
) -> thread::JoinHandle<(PlantHello, Vec<Measurement>)> {
    thread::spawn(move || {
        let ports = ControllerPorts::open_named(&name, &format!("ut-ctrl-{}", std::process::id()), WaitStrategy::Event).unwrap();
        let hello = ports.plant_hello.poll_until(mono_ns() + 10_000_000_000, |_| true, || false).unwrap().sample().expect("plant hello");
        hello.check().unwrap();
        let ch = ControllerHello {
            header: Header::new(MessageKind::ControllerHello, hello.header.session, 0, mono_ns()),
            pid: std::process::id(),
            wait: WaitStrategy::Event.code(),
            controller: encode_name("test"),
            flags: 0,
            _reserved0: 0,
        };
        ports.controller_hello.send(&ch).unwrap();
        let mut got = Vec::new();
        let mut seq = 0;
        loop {
            let m = match ports.measurement.receive_until_with(mono_ns() + 10_000_000_000, |_, _| true).unwrap() {
                Received::Sample { value, .. } => value,
                Received::TimedOut => panic!("controller: no measurement for 10 s"),
            };
            m.check().unwrap();
            got.push(m);
            if m.is_end_of_run() {
                break;
            }
            if let Some(u) = law(&m) {
                let a = Actuation {
                    header: Header::new(MessageKind::Actuation, hello.header.session, seq, mono_ns()),
                    answers_seq: m.header.seq,
                    u,
                    recv_ns: mono_ns(),
                    compute_ns: 0,
                    path: 4,
                    _reserved0: [0; 3],
                    flags: 0,
                };
                seq += 1;
                ports.actuation.send(&a).unwrap();
            }
        }
        (hello, got)
    })
}

#[test]
fn lockstep_run_echoes_inputs_in_sequence() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let name = unique_loop("lock");
    let limits = Limits { u_min: Some(-1.0), u_max: Some(1.0), du_min: Some(-0.5), du_max: Some(0.5), ..Default::default() };
    let ctrl = controller(name.clone(), |m| Some(0.1 * m.header.seq as f64 * if m.header.seq == 12 { 100.0 } else { 1.0 }));
    let mut cfg = ServerConfig::new(name, Mode::Lockstep);
    cfg.session = 0xabc;
    let mut plant = Lag::new(0.0);
    let out = serve(&mut plant, &spec(21, limits), &cfg).unwrap();
    let (hello, ms) = ctrl.join().unwrap();
    assert_eq!(hello.header.session, 0xabc);
    assert_eq!(hello.n_samples, 21);
    assert_eq!(hello.model_name(), "lag");
    assert_eq!((hello.u_min, hello.du_max, hello.du_min), (-1.0, 0.5, -0.5));
    assert_eq!(ms.len(), 22);
    // replay the plant to check every echo and output
    let mut sim = Lag::new(0.0);
    let mut u_prev = 0.0;
    for (k, m) in ms.iter().enumerate().take(21) {
        assert_eq!(m.header.seq, k as u64);
        assert_eq!(m.header.session, 0xabc);
        if k == 5 {
            sim.apply(&PlantEvent::InputDisturbance { value: 1.0 }).unwrap();
            assert!(m.flags & mf::EVENT_APPLIED != 0);
        }
        assert_eq!(m.y, sim.output(), "y at {k}");
        assert_eq!(m.u_applied, u_prev, "u_applied at {k}");
        if k == 0 {
            assert_eq!(m.u_applied_source, InputSource::Initial as u32);
        } else {
            assert_eq!(m.u_applied_source, InputSource::Controller as u32);
        }
        // the law's answer, clamped as the plant does: k = 12 asks 120 → rate limited
        let want = 0.1 * k as f64 * if k == 12 { 100.0 } else { 1.0 };
        let u = want.clamp(-1.0f64.max(u_prev - 0.5), 1.0f64.min(u_prev + 0.5));
        if k == 13 {
            assert!(m.flags & mf::CLAMPED != 0, "clamp of sample 12 flagged on 13");
        }
        sim.advance(u);
        u_prev = u;
    }
    let end = ms[21];
    assert!(end.is_end_of_run());
    assert_eq!(end.flags & mf::INTERRUPTED, 0);
    assert_eq!(end.header.seq, 21);
    assert_eq!(end.y, sim.output());
    let r = &out.report;
    assert_eq!(r.stop, StopReason::Completed);
    assert_eq!(r.actuations_accepted, 21);
    assert!(r.actuator.clamps >= 1);
    assert_eq!(r.rejections.total(), 0);
    assert_eq!(r.round_trip.len(), 21);
    assert_eq!(out.exit_code(), 0);
}

#[test]
fn realtime_watchdog_ramps_to_the_safe_input_and_recovers() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let name = unique_loop("rt");
    let limits = Limits { u_min: Some(-2.0), u_max: Some(2.0), du_min: Some(-0.25), du_max: Some(0.25), ..Default::default() };
    // answer 1.0 (reached by the rate limit) until 20, silent 20..40, then 1.0 again
    let ctrl = controller(name.clone(), |m| {
        let k = m.header.seq;
        if (20..40).contains(&k) {
            None
        } else {
            Some(1.0)
        }
    });
    let mut cfg = ServerConfig::new(name, Mode::Realtime);
    cfg.ts_wall = Some(Duration::from_millis(20)); // generous: shared 2-core machine
    cfg.watchdog_misses = 3;
    cfg.safe_input = Some(-1.0);
    shared_types::clock::minimise_timer_slack();
    let mut plant = Lag::new(0.0);
    let mut sp = spec(60, limits);
    sp.events.clear();
    let out = serve(&mut plant, &sp, &cfg).unwrap();
    let (_, ms) = ctrl.join().unwrap();
    let r = &out.report;
    assert_eq!(r.stop, StopReason::Completed);
    assert_eq!(ms.len(), 61);
    assert_eq!(r.rejections.total(), 0, "{:?}", r.rejections);
    // intervals 20, 21 held; 22.. ramp at -0.25 per sample to -1.0, i.e. 1.0 → -1.0 in 8 steps
    let u = |k: usize| ms[k].u_applied; // input over [k-1, k)
    let src = |k: usize| InputSource::from_u32(ms[k].u_applied_source).unwrap();
    assert_eq!(u(20), 1.0);
    assert_eq!(src(21), InputSource::Held);
    assert_eq!(src(22), InputSource::Held);
    assert_eq!(u(22), 1.0);
    for j in 0..8 {
        let k = 23 + j;
        assert_eq!(src(k), InputSource::Watchdog, "source at {k}");
        assert!(ms[k].flags & mf::WATCHDOG_ACTIVE != 0);
        assert!((u(k) - (1.0 - 0.25 * (j as f64 + 1.0))).abs() < 1e-12, "u at {k}: {}", u(k));
    }
    for k in 31..=40 {
        assert_eq!(u(k), -1.0, "held at the safe input at {k}");
    }
    // back to the controller, rate-limited from -1.0
    assert_eq!(src(41), InputSource::Controller);
    assert_eq!(u(41), -0.75);
    assert!(ms[41].flags & mf::CLAMPED != 0);
    assert_eq!(u(60), 1.0);
    assert_eq!(r.actuator.watchdog_activations, 1);
    assert_eq!(r.actuator.first_watchdog_sample, Some(22));
    assert_eq!(r.actuator.watchdog_recoveries, 1);
    assert_eq!(r.actuator.misses, 20);
    assert_eq!(r.actuations_accepted, 40);
    let s = r.summary();
    assert!(s.contains("WATCHDOG engaged 1 time(s)"), "{s}");
    println!("{s}");
}

#[test]
fn incompatible_controller_is_refused() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let name = unique_loop("fp");
    let n2 = name.clone();
    let t = thread::spawn(move || {
        let ports = ControllerPorts::open_named(&n2, "ut-bad-ctrl", WaitStrategy::Event).unwrap();
        let hello = ports.plant_hello.poll_until(mono_ns() + 10_000_000_000, |_| true, || false).unwrap().sample().unwrap();
        let mut ch = ControllerHello {
            header: Header::new(MessageKind::ControllerHello, hello.header.session, 0, mono_ns()),
            pid: 1,
            wait: 1,
            controller: encode_name("bad"),
            flags: 0,
            _reserved0: 0,
        };
        ch.header.fingerprint ^= 0xff;
        ports.controller_hello.send(&ch).unwrap();
        thread::sleep(Duration::from_millis(300));
    });
    let cfg = ServerConfig::new(name, Mode::Lockstep);
    let mut plant = Lag::new(0.0);
    let e = serve(&mut plant, &spec(5, Limits::default()), &cfg).unwrap_err();
    t.join().unwrap();
    assert_eq!(e.exit_code(), 3);
    let msg = e.to_string();
    assert!(msg.contains("layout fingerprint mismatch"), "{msg}");
    assert!(msg.contains("madrpc::ControllerHello::v1"), "{msg}");
}
