//! The hot loop does not allocate, lock or print after start-up: a counting global allocator
//! watches the controller thread while it runs a real session against a plant thread over real
//! iceoryx2 services — busy-polling in lockstep, and the hybrid wake-up (docs/protocol.md §4) in
//! lockstep and on a real-time schedule (its timed sleep, margin and poll).
//!
//! What it pins down: the control step, the latency histograms, the push into the streamed
//! trace's ring (a writer thread turns the rows into trace.csv meanwhile), the online metrics
//! and the fault bookkeeping allocate nothing; in the steady state the only allocations are iceoryx2 0.10's own, one small block
//! per sample sent (its sample's shared state, freed at send; the public API offers no way
//! around it), so the count must equal the number of actuations sent and every block must be
//! freed.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

struct Counting;
/// Per-thread counts (the two tests of this file run in parallel).
#[derive(Clone, Copy, Default)]
struct Counts {
    allocs: u64,
    frees: u64,
    max_size: u64,
}
thread_local! { static COUNTS: Cell<Counts> = const { Cell::new(Counts { allocs: 0, frees: 0, max_size: 0 }) }; }

fn count(f: impl FnOnce(&mut Counts)) {
    let _ = COUNTS.try_with(|c| {
        let mut v = c.get();
        f(&mut v);
        c.set(v);
    });
}
/// What the allocator counts on this thread.
#[derive(Clone, Copy, PartialEq)]
enum Watch {
    Off,
    /// Every allocation.
    Always,
    /// Only while [`ARMED`] is set.
    WhileArmed,
}
thread_local! { static WATCH: Cell<Watch> = const { Cell::new(Watch::Off) }; }
/// Set by the plant thread while the loop is in its steady state (after the first samples, in
/// which iceoryx2 connects the new publisher's port; before the end of the run). Off until the
/// plant arms it: the session may start receiving (and connect) before the plant has seen the
/// controller's hello.
static ARMED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
static SENDS: AtomicU64 = AtomicU64::new(0);

fn counting() -> bool {
    match WATCH.try_with(|w| w.get()).unwrap_or(Watch::Off) {
        Watch::Off => false,
        Watch::Always => true,
        Watch::WhileArmed => ARMED.load(Ordering::Relaxed),
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if counting() {
            count(|c| {
                c.allocs += 1;
                c.max_size = c.max_size.max(l.size() as u64);
            });
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        if counting() {
            count(|c| c.frees += 1);
        }
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if counting() {
            count(|c| {
                c.allocs += 1;
                c.max_size = c.max_size.max(n as u64);
            });
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

use madrpc::metrics::OnlineMetrics;
use madrpc::{Controller, ControllerKind, StepInput};
use madrpc_cli::loops::build_controller;
use madrpc_cli::runtime::latency::LatencySet;
use madrpc_cli::runtime::session::{EventLog, FaultCounters, LoopSettings, Session, SessionEnd};
use madrpc_cli::runtime::stream::{StreamOptions, TraceWriter};
use shared_types::clock::mono_ns;
use shared_types::transport::{ControllerPorts, PlantPorts};
use shared_types::{
    encode_name, measurement_flags, ControllerHello, Header, LoopName, Measurement, MessageKind, Mode, PlantHello, WaitStrategy,
};

/// Count the allocations of this thread (only) while `f` runs.
fn watch<R>(mode: Watch, f: impl FnOnce() -> R) -> (R, u64, u64, u64) {
    COUNTS.with(|c| c.set(Counts::default()));
    WATCH.with(|w| w.set(mode));
    let r = f();
    WATCH.with(|w| w.set(Watch::Off));
    let c = COUNTS.with(|c| c.get());
    (r, c.allocs, c.frees, c.max_size)
}

/// The scenario the loop runs (default backend: the dense active set).
const SCENARIO: &str = "gf";

#[test]
fn the_control_step_allocates_nothing() {
    let s = madrpc_cli::loops::builtin(SCENARIO).unwrap();
    let mut plant = madrpc_cli::loops::build_plant(&s).unwrap();
    let (mut c, _) = build_controller(ControllerKind::Madrpc, &s, plant.output()).unwrap();
    // As `madrpc run`: the step reads the clock for its observer/QP split.
    assert!(c.set_step_timing(true));
    let mut u = s.u_ss;
    let mut hist = LatencySet::default();
    let mut step = |k: usize, c: &mut Box<dyn Controller>, plant: &mut Box<dyn plant_process::Plant>, u: &mut f64| {
        let out = c.step(&StepInput {
            y: Some(plant.output()),
            r: s.reference_at(k, 0.0),
            u_applied_prev: *u,
            budget: madrpc::sim::DETERMINISTIC_BUDGET,
        });
        hist.compute.saturating_record(c.last_timing().qp_ns.max(1));
        plant.advance(out.u);
        *u = out.u;
    };
    for k in 0..20 {
        step(k, &mut c, &mut plant, &mut u);
    }
    let (_, allocs, _, _) = watch(Watch::Always, || {
        for k in 20..s.n_samples() {
            step(k, &mut c, &mut plant, &mut u);
        }
    });
    // The default backend (the dense active set) is allocation-free; clarabel is not (see
    // tests/tests/step_allocation.rs).
    assert_eq!(allocs, 0, "the control step allocated");
}

#[test]
fn the_session_loop_allocates_only_iceoryx2_send_blocks() {
    session_allocations(WaitStrategy::Spin, false, false);
}

#[test]
fn the_hybrid_session_loop_allocates_only_iceoryx2_send_blocks_in_lockstep_and_real_time() {
    session_allocations(WaitStrategy::Hybrid, false, false);
    session_allocations(WaitStrategy::Hybrid, true, false);
}

/// Real time: the plant thread publishes on the schedule `t_k = t0 + k Ts_wall` with
/// `deadline_ns = t_{k+1}` (docs/protocol.md §7), still waiting for each answer.
const TS_WALL_NS: u64 = 1_000_000;

/// The same with the live-command server polled after every sample and a client asking
/// `status` all the time: the commands add only iceoryx2 0.10's own blocks, at most two per
/// command (the `Arc` loan counter of each received request, `Server::create_active_request`,
/// and the block of the reply sent), all freed in the loop; nothing of ours.
#[test]
fn the_command_server_allocates_only_iceoryx2_send_blocks() {
    session_allocations(WaitStrategy::Spin, false, true);
}

fn session_allocations(strategy: WaitStrategy, realtime: bool, with_commands: bool) {
    // Real iceoryx2 services: serialised with the other real-process tests, whose nodes coming
    // and going make iceoryx2 update its connections (and allocate) inside our counted window.
    let _s = shared_types::testing::process_test_lock();
    ARMED.store(false, Ordering::SeqCst);
    SENDS.store(0, Ordering::SeqCst);
    let s = madrpc_cli::loops::builtin(SCENARIO).unwrap();
    let name = LoopName::new(&format!("alloc-{}-{}-{}", strategy, std::process::id(), mono_ns() % 1_000_000)).unwrap();
    let n = s.n_samples() as u64;
    let plant_name = name.clone();
    let scen = s.clone();
    let plant_thread = std::thread::spawn(move || {
        let ports = PlantPorts::open(&plant_name, strategy).unwrap();
        let mut plant = madrpc_cli::loops::build_plant(&scen).unwrap();
        let session = 0xa110c_u64;
        let inf = |v: Option<f64>, d: f64| v.unwrap_or(d);
        let l = scen.limits;
        let hello = PlantHello {
            header: Header::new(MessageKind::PlantHello, session, 0, mono_ns()),
            ts: scen.ts,
            ts_wall_ns: if realtime { TS_WALL_NS } else { 0 },
            n_samples: n,
            u_min: inf(l.u_min, f64::NEG_INFINITY),
            u_max: inf(l.u_max, f64::INFINITY),
            du_min: inf(l.du_min, f64::NEG_INFINITY),
            du_max: inf(l.du_max, f64::INFINITY),
            u_ss: scen.u_ss,
            y0: plant.output(),
            safe_input: scen.u_ss,
            mode: if realtime { Mode::Realtime } else { Mode::Lockstep } as u32,
            watchdog_misses: 0,
            model: encode_name("gf"),
            scenario: encode_name("gf"),
            k: 0,
            y: plant.output(),
            u_applied: scen.u_ss,
            controller_pid: 0,
            announce: 0,
        };
        ports.hello.send(&hello).unwrap();
        loop {
            ports.hello.update_connections().unwrap();
            if ports.controller_hello.try_receive().unwrap().is_some_and(|h| h.header.session == session) {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        let mut u = scen.u_ss;
        const STEADY: std::ops::Range<u64> = 20..280;
        let t0 = mono_ns() + 2 * TS_WALL_NS;
        for k in 0..=n {
            let t_k = t0 + k * TS_WALL_NS;
            if realtime {
                shared_types::clock::sleep_until_ns(t_k);
            }
            // Arm the count for the answers to samples STEADY (the plant waits for each answer,
            // so the controller is idle when the flag flips).
            ARMED.store(STEADY.contains(&k), Ordering::SeqCst);
            if STEADY.contains(&k) {
                SENDS.fetch_add(1, Ordering::SeqCst);
            }
            let mut m = Measurement {
                header: Header::new(MessageKind::Measurement, session, k, mono_ns()),
                y: plant.output(),
                u_applied: u,
                deadline_ns: if realtime { t_k + TS_WALL_NS } else { 0 },
                u_applied_source: if k == 0 { 0 } else { 1 },
                flags: 0,
            };
            if k == n {
                m.flags = measurement_flags::END_OF_RUN;
                ports.measurement.send(&m).unwrap();
                break;
            }
            ports.measurement.send(&m).unwrap();
            if with_commands {
                // Slow enough for the client to ask many times within the steady state.
                std::thread::sleep(std::time::Duration::from_micros(500));
            }
            let a = ports.actuation.receive_until(mono_ns() + 10_000_000_000).unwrap().sample().expect("no answer");
            u = a.u;
            plant.advance(u);
        }
    });

    let ports = ControllerPorts::open(&name, strategy).unwrap();
    let hello = ports.plant_hello.poll_until(mono_ns() + 20_000_000_000, |_| true, || false).unwrap().sample().unwrap();
    ports
        .controller_hello
        .send(&ControllerHello {
            header: Header::new(MessageKind::ControllerHello, hello.header.session, 0, mono_ns()),
            pid: std::process::id(),
            wait: strategy.code(),
            controller: encode_name("madrpc"),
            flags: 0,
            _reserved0: 0,
        })
        .unwrap();
    let (mut controller, _) = build_controller(ControllerKind::Madrpc, &s, hello.y0).unwrap();
    // The hybrid warm-up's twin in real time, as `madrpc run` gives it (docs/protocol.md §4).
    let mut twin =
        (strategy == WaitStrategy::Hybrid && realtime).then(|| build_controller(ControllerKind::Madrpc, &s, hello.y0).unwrap().0);
    // Everything the loop needs is allocated here, before it starts.
    let dir = std::env::temp_dir().join(format!("madrpc-alloc-{}-{}", std::process::id(), mono_ns()));
    std::fs::create_dir_all(&dir).unwrap();
    let (mut trace, writer) = TraceWriter::start(&dir, StreamOptions { keep_rows: true, ..Default::default() }).unwrap();
    let mut metrics = OnlineMetrics::new(&s, "madrpc");
    let mut latency = LatencySet::default();
    let mut faults = FaultCounters::default();
    let mut events = EventLog::with_capacity(16);
    let mut late = 0;
    let mut alive = || true;
    let mut live = with_commands.then(|| {
        madrpc_cli::runtime::command::LiveCommands::open(&ports.link, &ports.names.command, &s, ControllerKind::Madrpc, true).unwrap()
    });
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let client_thread = with_commands.then(|| {
        let (name, done) = (name.clone(), done.clone());
        let (ready_tx, ready) = std::sync::mpsc::channel();
        let t = std::thread::spawn(move || {
            let node = shared_types::transport::open_node(&format!("alloc-ctl-{}", std::process::id())).unwrap();
            let client = shared_types::transport::CommandClient::open(&node.node, &name.services().command).unwrap();
            ready_tx.send(()).unwrap();
            let mut replies = 0u64;
            while !done.load(Ordering::SeqCst) {
                let req = shared_types::CommandRequest::new(shared_types::CommandKind::Status, replies, mono_ns());
                if client.request(&req, mono_ns() + 2_000_000_000).unwrap().is_some_and(|r| r.status == 0 && r.k != u64::MAX) {
                    replies += 1;
                }
            }
            replies
        });
        // The client exists before the loop starts (its connection is set up outside the count).
        ready.recv().unwrap();
        t
    });
    let mut session = Session {
        ports: &ports,
        hello,
        plant_origin: None,
        resume: None,
        hello_sent_ns: 0,
        scenario: &s,
        settings: LoopSettings::default(),
        controller: &mut controller,
        rehearsal: twin.as_mut(),
        trace: &mut trace,
        metrics: &mut metrics,
        latency: &mut latency,
        faults: &mut faults,
        events: &mut events,
        late_answers: &mut late,
        plant_alive: &mut alive,
        commands: live.as_mut(),
    };
    let (end, allocs, frees, max_size) = watch(Watch::WhileArmed, || session.run().unwrap());
    plant_thread.join().unwrap();
    // SENDS is shared by the two tests of this binary; they take the process lock in turn.
    let sends = SENDS.swap(0, Ordering::SeqCst);
    done.store(true, Ordering::SeqCst);
    let replies = client_thread.map_or(0, |t| t.join().unwrap());
    let commands = live.as_ref().map_or(0, |l| l.counters.received);
    if with_commands {
        assert!(replies > 10, "the client got {replies} status replies: the server was not polled");
        assert_eq!(live.as_ref().unwrap().counters.accepted, commands, "every status accepted");
    }
    assert_eq!(end, SessionEnd::Completed);
    assert_eq!(faults.trace_dropped, 0);
    let outcome = writer.finish(trace);
    assert_eq!(outcome.rows_written, n);
    assert_eq!(metrics.rows() as u64, n);
    let csv = std::fs::read_to_string(dir.join("trace.csv")).unwrap();
    assert_eq!(csv, madrpc::trace::Trace { rows: outcome.kept }.to_csv(), "the streamed trace.csv is the in-memory trace's CSV");
    assert_eq!(csv.lines().count() as u64, n + 1);
    std::fs::remove_dir_all(&dir).unwrap();
    let hybrid = ports.measurement.hybrid_stats();
    eprintln!(
        "session loop ({strategy}, realtime {realtime}, commands: {with_commands}), steady state: {allocs} allocations, {frees} frees, largest {max_size} bytes, over {sends} samples and {commands} commands; hybrid {hybrid:?}"
    );
    if strategy == WaitStrategy::Hybrid {
        // Every sample stepped came through a hybrid wait: taken by its poll or by its fallback.
        assert!(hybrid.polled + hybrid.fallbacks > n, "{hybrid:?}");
        // In real time the twin was rehearsed after the sleeps (inside the counted window), in
        // lockstep never (no schedule: nothing is expected).
        if realtime {
            assert!(hybrid.warm_ups > 0 && hybrid.warm_ups <= hybrid.sleeps, "{hybrid:?}");
        } else {
            assert_eq!(hybrid.warm_ups, 0, "{hybrid:?}");
        }
    }
    assert!(
        allocs <= sends + 2 * commands,
        "{allocs} allocations over {sends} samples and {commands} commands: more than iceoryx2's blocks per send, request and reply"
    );
    assert!(max_size <= 64, "an allocation of {max_size} bytes is not iceoryx2's per-send block");
    assert_eq!(allocs, frees, "every block allocated in the loop must be freed in the loop");
}
