//! Real iceoryx2 transport in one process (two nodes), the three wake-up strategies, and the
//! allocation check of the per-sample path with a counting global allocator.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use shared_types::clock::mono_ns;
use shared_types::transport::{ControllerPorts, PlantPorts, Received, WaitStrategy};
use shared_types::*;

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

// The allocation counter is global: run the tests of this file one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn unique_loop(tag: &str) -> LoopName {
    LoopName::new(&format!("t-{tag}-{}-{}", std::process::id(), mono_ns() % 1_000_000)).unwrap()
}

fn measurement(session: u64, k: u64) -> Measurement {
    Measurement {
        header: Header::new(MessageKind::Measurement, session, k, mono_ns()),
        y: k as f64,
        u_applied: 0.0,
        deadline_ns: 0,
        u_applied_source: InputSource::Controller as u32,
        flags: 0,
    }
}

fn actuation(session: u64, k: u64) -> Actuation {
    Actuation {
        header: Header::new(MessageKind::Actuation, session, k, mono_ns()),
        answers_seq: k,
        u: -(k as f64),
        recv_ns: 0,
        compute_ns: 0,
        path: 0,
        _reserved0: [0; 3],
        flags: 0,
    }
}

/// Allocations counted in a ping-pong of `n` round trips, split by operation.
#[derive(Debug, Default)]
struct Allocs {
    send: u64,
    receive: u64,
    sends: u64,
}

fn ping_pong(strategy: WaitStrategy, n: u64) -> Allocs {
    let name = unique_loop(strategy.as_str());
    let plant = PlantPorts::open(&name, strategy).unwrap();
    let ctrl = ControllerPorts::open(&name, strategy).unwrap();
    let session = 42;
    // warm-up: first sends establish the connections (allocations allowed there)
    for k in 0..4 {
        plant.measurement.send(&measurement(session, k)).unwrap();
        let m = ctrl.measurement.receive_until(mono_ns() + 1_000_000_000).unwrap().sample().unwrap();
        ctrl.actuation.send(&actuation(session, m.header.seq)).unwrap();
        plant.actuation.receive_until(mono_ns() + 1_000_000_000).unwrap().sample().unwrap();
    }
    let mut a = Allocs::default();
    let count = |acc: &mut u64, f: &mut dyn FnMut()| {
        let before = ALLOCS.load(Ordering::SeqCst);
        f();
        *acc += ALLOCS.load(Ordering::SeqCst) - before;
    };
    for k in 4..4 + n {
        let m_out = measurement(session, k);
        count(&mut a.send, &mut || {
            plant.measurement.send(&m_out).unwrap();
        });
        let mut got_m = None;
        count(&mut a.receive, &mut || {
            got_m = if strategy == WaitStrategy::Hybrid {
                // On a schedule: the sleep, its lateness fed to the margin, the poll.
                let expected = mono_ns() + 300_000;
                ctrl.measurement.receive_hybrid_from(Some(expected), 1_000_000, mono_ns() + 1_000_000_000, |_, _, _| true).unwrap().sample()
            } else {
                ctrl.measurement.receive_until(mono_ns() + 1_000_000_000).unwrap().sample()
            };
        });
        let m = got_m.unwrap_or_else(|| panic!("measurement {k} not received"));
        assert_eq!(m.header.seq, k);
        assert_eq!(m.check(), Ok(()));
        let a_out = actuation(session, k);
        count(&mut a.send, &mut || {
            ctrl.actuation.send(&a_out).unwrap();
        });
        let mut got = None;
        count(&mut a.receive, &mut || {
            got = if strategy == WaitStrategy::Hybrid {
                // Without a schedule: the poll at once.
                plant.actuation.receive_hybrid_from(None, 0, mono_ns() + 1_000_000_000, |a, _, _| a.answers_seq == k).unwrap().sample()
            } else {
                plant.actuation.receive_until_with(mono_ns() + 1_000_000_000, |a, _| a.answers_seq == k).unwrap().sample()
            };
        });
        assert_eq!(got.map(|a| a.u), Some(-(k as f64)));
        a.sends += 2;
    }
    a
}

/// What we found in iceoryx2 0.10: `Publisher::loan_uninit` (and so every send path, `send_copy`
/// included) heap-allocates one small block per sample: the `Rc` of the sample's shared state
/// (`ChunkMutSharedState::new` → `SingleThreaded::new`, 48 bytes), freed again when the sample
/// is sent. Receiving, notifying and waiting allocate nothing. This test pins that down so a
/// change in iceoryx2 (better or worse) is noticed.
fn check_allocs(strategy: WaitStrategy) {
    let a = ping_pong(strategy, 500);
    println!("{strategy}: {a:?} (allocations in {} sends / receives)", a.sends);
    assert_eq!(a.receive, 0, "{strategy}: receive path allocated");
    assert!(a.send <= a.sends, "{strategy}: more than one allocation per send: {a:?}");
}

#[test]
fn spin_ping_pong_allocates_only_in_iceoryx2_loan() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    check_allocs(WaitStrategy::Spin);
}

#[test]
fn event_ping_pong_allocates_only_in_iceoryx2_loan() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    check_allocs(WaitStrategy::Event);
}

#[test]
fn hybrid_ping_pong_allocates_only_in_iceoryx2_loan() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let _p = shared_types::testing::process_test_lock();
    check_allocs(WaitStrategy::Hybrid);
}

#[test]
fn hybrid_wait_polls_on_schedule_and_falls_back_to_the_event_wait() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let _p = shared_types::testing::process_test_lock();
    let name = unique_loop("hybrid");
    // The plant's ports live in their own thread (iceoryx2 ports are not `Send`): it sends
    // measurement `seq` after `delay` when told to.
    let (order, orders) = std::sync::mpsc::channel::<(u64, std::time::Duration)>();
    let (ready, is_ready) = std::sync::mpsc::channel::<()>();
    let plant_name = name.clone();
    let plant = std::thread::spawn(move || {
        let plant = PlantPorts::open(&plant_name, WaitStrategy::Hybrid).unwrap();
        ready.send(()).unwrap();
        for (seq, delay) in orders {
            std::thread::sleep(delay);
            plant.measurement.send(&measurement(7, seq)).unwrap();
            ready.send(()).unwrap();
        }
    });
    is_ready.recv().unwrap();
    let ctrl = ControllerPorts::open(&name, WaitStrategy::Hybrid).unwrap();
    let rx = &ctrl.measurement;
    // Nothing arrives: sleep, poll, fall back, time out at the deadline.
    let t0 = mono_ns();
    let r = rx.receive_hybrid_from(Some(t0 + 1_000_000), 1_000_000, t0 + 5_000_000, |_, _, _| true).unwrap();
    assert_eq!(r, Received::TimedOut);
    assert!(mono_ns() >= t0 + 5_000_000, "returned before its deadline");
    let s = rx.hybrid_stats();
    assert_eq!((s.sleeps, s.polled, s.fallbacks, s.margin.observations), (1, 0, 1, 1));
    // Sent well after the poll window: the event fallback delivers it.
    order.send((3, std::time::Duration::from_millis(20))).unwrap();
    let t0 = mono_ns();
    let r = rx.receive_hybrid_from(Some(t0 + 1_000_000), 1_000_000, t0 + 10_000_000_000, |_, _, _| true).unwrap();
    assert_eq!(r.sample().map(|m| m.header.seq), Some(3));
    is_ready.recv().unwrap();
    let s = rx.hybrid_stats();
    assert_eq!((s.polled, s.fallbacks), (0, 2));
    // Sent before the expected arrival: taken by the poll; every sample is shown once, in order.
    for k in 10..13 {
        order.send((k, std::time::Duration::ZERO)).unwrap();
        is_ready.recv().unwrap();
    }
    let mut shown = Vec::new();
    let t0 = mono_ns();
    let r = rx
        .receive_hybrid_from(Some(t0 + 500_000), 1_000_000, t0 + 1_000_000_000, |m, _, _| {
            shown.push(m.header.seq);
            m.header.seq == 12
        })
        .unwrap();
    assert_eq!(r.sample().map(|m| m.header.seq), Some(12));
    assert_eq!(shown, vec![10, 11, 12]);
    let s = rx.hybrid_stats();
    assert_eq!((s.polled, s.fallbacks), (1, 2));
    assert!(s.margin_ns >= shared_types::wake::HYBRID_MARGIN_MIN_NS && s.margin_ns <= shared_types::wake::HYBRID_MARGIN_MAX_NS);
    // No schedule: polls at once, then the event wait until the deadline.
    let t0 = mono_ns();
    assert_eq!(rx.receive_hybrid_from(None, 0, t0 + 2_000_000, |_, _, _| true).unwrap(), Received::TimedOut);
    assert_eq!(rx.hybrid_stats().fallbacks, 3);
    drop(order);
    plant.join().unwrap();
}

#[test]
fn receive_until_times_out_and_wakes_on_event() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    for strategy in [WaitStrategy::Event, WaitStrategy::Spin, WaitStrategy::Hybrid] {
        let name = unique_loop("timeout");
        let plant = PlantPorts::open(&name, strategy).unwrap();
        let ctrl = ControllerPorts::open(&name, strategy).unwrap();
        let t0 = mono_ns();
        let r = ctrl.measurement.receive_until(t0 + 20_000_000).unwrap();
        let waited = mono_ns() - t0;
        assert_eq!(r, Received::TimedOut);
        assert!(waited >= 20_000_000, "{strategy}: returned after {waited} ns");
        assert!(waited < 200_000_000, "{strategy}: returned after {waited} ns");

        // several buffered: each one is delivered, oldest first (none is dropped uncounted)
        for k in 0..3 {
            plant.measurement.send(&measurement(1, k)).unwrap();
        }
        for k in 0..3 {
            let m = ctrl.measurement.receive_until(mono_ns() + 1_000_000_000).unwrap().sample().unwrap();
            assert_eq!(m.header.seq, k);
        }

        ctrl.actuation.send(&actuation(1, 5)).unwrap();
        let a = plant.actuation.receive_until(mono_ns() + 1_000_000_000).unwrap().sample().unwrap();
        assert_eq!(a.answers_seq, 5);
    }
}

#[test]
fn hello_history_reaches_a_late_subscriber() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let name = unique_loop("hello");
    let plant = PlantPorts::open(&name, WaitStrategy::Event).unwrap();
    let hello = PlantHello {
        header: Header::new(MessageKind::PlantHello, 9, 0, mono_ns()),
        ts: 0.1,
        ts_wall_ns: 0,
        n_samples: 3,
        u_min: f64::NEG_INFINITY,
        u_max: f64::INFINITY,
        du_min: f64::NEG_INFINITY,
        du_max: f64::INFINITY,
        u_ss: 0.0,
        y0: 0.0,
        safe_input: 0.0,
        mode: Mode::Lockstep as u32,
        watchdog_misses: 5,
        model: encode_name("lag"),
        scenario: encode_name("test"),
        k: 0,
        y: 0.0,
        u_applied: 0.0,
        controller_pid: 0,
        announce: 0,
    };
    plant.hello.send(&hello).unwrap();
    // the controller starts after the hello was published
    let ctrl = ControllerPorts::open(&name, WaitStrategy::Event).unwrap();
    // the history reaches the new subscriber when the publisher next updates its connections
    // (the plant does that while it waits for the controller's hello)
    let got = ctrl
        .plant_hello
        .poll_until(
            mono_ns() + 1_000_000_000,
            |_| true,
            || {
                plant.hello.update_connections().unwrap();
                false
            },
        )
        .unwrap()
        .sample()
        .expect("late subscriber gets the hello from the history");
    assert_eq!(got, hello);
    assert_eq!(got.check(), Ok(()));
}

#[test]
fn a_second_plant_on_the_same_loop_is_refused() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let name = unique_loop("dup");
    let _plant = PlantPorts::open(&name, WaitStrategy::Event).unwrap();
    let e = PlantPorts::open(&name, WaitStrategy::Event).err().expect("second plant refused");
    let msg = e.to_string();
    assert!(msg.contains("publisher"), "{msg}");
}

#[test]
fn event_wait_times_out_precisely() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let name = unique_loop("precise");
    let plant = PlantPorts::open(&name, WaitStrategy::Event).unwrap();
    let _ctrl = ControllerPorts::open(&name, WaitStrategy::Event).unwrap();
    let mut late: Vec<u64> = (0..20)
        .map(|i| {
            let wait = 300_000 + i * 100_000;
            let t0 = mono_ns();
            assert_eq!(plant.actuation.receive_until(t0 + wait).unwrap(), Received::TimedOut);
            mono_ns() - t0 - wait
        })
        .collect();
    late.sort();
    println!("event wait overshoot (ns), sorted: {late:?}");
    // iceoryx2's own `timed_wait` (SO_RCVTIMEO) is several ms late; ppoll is not
    assert!(late[10] < 1_000_000, "median overshoot {} ns", late[10]);
}
