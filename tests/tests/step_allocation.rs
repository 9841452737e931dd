//! `Madrpc::step` with the active-set backend, and the comparison controllers' steps, do not allocate after construction.
//!
//! A counting global allocator counts the allocations made on the test's own thread while
//! `step` runs (construction, the plant and the bookkeeping of the test are not counted). Each
//! closed loop warms up for a few steps, then counts over hundreds of steps that include the
//! optimal path, the slack-variable fallback QP, the warm point (iteration budget exhausted)
//! and rejected samples. Clarabel's step is measured too and reported, not asserted (see
//! `clarabel_step_allocations_are_reported`).

use madrpc::config::{BackendKind, MadrpcConfig};
use madrpc::control::{Controller, StepInput, StepPath};
use madrpc::factory::{loop_setup, tuning};
use madrpc::predictive::QpBudget;
use madrpc::Madrpc;
use plant_process::{PlantEvent, Scenario, ScheduledEvent};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
    static BYTES: Cell<u64> = const { Cell::new(0) };
}

fn note(size: usize) {
    // `try_with`: never panic inside the allocator (e.g. during thread teardown).
    if COUNTING.try_with(|c| c.get()).unwrap_or(false) {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        let _ = BYTES.try_with(|c| c.set(c.get() + size as u64));
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const FREE: QpBudget = QpBudget { max_iter: u32::MAX, deadline: None };
const WARM_UP: usize = 5;

/// What one counted closed loop saw.
#[derive(Debug, Default)]
struct Counted {
    steps: u64,
    allocations: u64,
    bytes: u64,
    paths: BTreeMap<&'static str, u64>,
}

/// Run the scenario's closed loop with `backend`; `disturb(k)` may replace the step's
/// measurement (None = rejected sample) and budget. Counts allocations inside `step` only,
/// after `WARM_UP` steps.
fn closed_loop(scenario: &Scenario, backend: BackendKind, steps: usize, disturb: impl Fn(usize) -> (bool, QpBudget)) -> Counted {
    let mut plant = madrpc_cli::loops::build_plant(scenario).unwrap();
    let mut cfg = MadrpcConfig::from_table(tuning(scenario, "madrpc").unwrap()).unwrap();
    cfg.backend = backend;
    let y0 = plant.output();
    let mut ctl = Madrpc::new(cfg, loop_setup(scenario, y0)).unwrap();
    let schedule = scenario.event_schedule();
    let mut next_event = 0;
    let mut u_prev = scenario.u_ss;
    let mut counted = Counted::default();
    for k in 0..steps.min(scenario.n_samples()) {
        while next_event < schedule.len() && schedule[next_event].0 <= k {
            plant.apply(&schedule[next_event].1).unwrap();
            next_event += 1;
        }
        let y = plant.output();
        let r = scenario.reference_at(k, y0);
        let (measured, budget) = disturb(k);
        let input = StepInput { y: measured.then_some(y), r, u_applied_prev: u_prev, budget };
        let count = k >= WARM_UP;
        COUNT.with(|c| c.set(0));
        BYTES.with(|c| c.set(0));
        COUNTING.with(|c| c.set(count));
        let out = ctl.step(&input);
        COUNTING.with(|c| c.set(false));
        if count {
            counted.steps += 1;
            counted.allocations += COUNT.with(|c| c.get());
            counted.bytes += BYTES.with(|c| c.get());
            *counted.paths.entry(out.path.as_str()).or_default() += 1;
        }
        plant.advance(out.u);
        u_prev = out.u;
    }
    counted
}

/// DC motor with `|u| <= 1` and a 3 V input disturbance from t = 2 s: the shared-slack QP
/// becomes infeasible and the slack-variable fallback answers (see `backend_agreement.rs`).
fn tight_dcmotor() -> Scenario {
    let mut s = madrpc_cli::loops::builtin("dcmotor").unwrap();
    s.limits.u_min = Some(-1.0);
    s.limits.u_max = Some(1.0);
    s.events.push(ScheduledEvent { t: 2.0, event: PlantEvent::InputDisturbance { value: 3.0 } });
    s
}

/// Every 7th step the budget is one iteration (the warm point answers), every 11th sample is
/// rejected.
fn mixed(k: usize) -> (bool, QpBudget) {
    let budget = if k % 7 == 3 { QpBudget { max_iter: 1, deadline: None } } else { FREE };
    (k % 11 != 5, budget)
}

#[test]
fn active_set_step_does_not_allocate() {
    let mut seen: BTreeMap<&'static str, u64> = BTreeMap::new();
    let runs: Vec<(String, Counted)> = vec![
        ("dcmotor".into(), closed_loop(&madrpc_cli::loops::builtin("dcmotor").unwrap(), BackendKind::ActiveSet, 301, |_| (true, FREE))),
        ("dcmotor mixed".into(), closed_loop(&madrpc_cli::loops::builtin("dcmotor").unwrap(), BackendKind::ActiveSet, 301, mixed)),
        ("dcmotor tight".into(), closed_loop(&tight_dcmotor(), BackendKind::ActiveSet, 301, |_| (true, FREE))),
        ("dcmotor tight mixed".into(), closed_loop(&tight_dcmotor(), BackendKind::ActiveSet, 301, mixed)),
        ("gr".into(), closed_loop(&madrpc_cli::loops::builtin("gr").unwrap(), BackendKind::ActiveSet, 501, mixed)),
        ("cstr".into(), closed_loop(&madrpc_cli::loops::builtin("cstr").unwrap(), BackendKind::ActiveSet, 800, mixed)),
    ];
    for (name, c) in &runs {
        eprintln!("active_set {name}: {} steps, {} allocations ({} bytes), paths {:?}", c.steps, c.allocations, c.bytes, c.paths);
        assert_eq!(c.allocations, 0, "{name}: `step` allocated {} times ({} bytes); paths {:?}", c.allocations, c.bytes, c.paths);
        for (p, n) in &c.paths {
            *seen.entry(p).or_default() += n;
        }
    }
    for p in [StepPath::Optimal, StepPath::SlackFallback, StepPath::WarmPoint, StepPath::RejectedSample] {
        assert!(seen.get(p.as_str()).copied().unwrap_or(0) > 0, "path {} was never exercised: {seen:?}", p.as_str());
    }
}

/// Clarabel's step allocates (its solve builds temporaries); reported for the record, not
/// asserted.
#[test]
fn clarabel_step_allocations_are_reported() {
    for (name, s) in [("dcmotor", madrpc_cli::loops::builtin("dcmotor").unwrap()), ("dcmotor tight", tight_dcmotor())] {
        let c = closed_loop(&s, BackendKind::Clarabel, 120, |_| (true, FREE));
        eprintln!(
            "clarabel {name}: {} steps, {} allocations ({:.1} per step, {} bytes), paths {:?}",
            c.steps,
            c.allocations,
            c.allocations as f64 / c.steps.max(1) as f64,
            c.bytes,
            c.paths
        );
    }
}

/// The comparison controllers (OF-MPC on the default backend, LADRC, PID) are allocation-free
/// per step too: their closed loops of every scenario they run on, counted after warm-up.
#[test]
fn comparison_controllers_step_does_not_allocate() {
    use madrpc::factory::ControllerKind;
    use madrpc_cli::loops::build_controller;
    let cases: &[(&str, ControllerKind)] = &[
        ("dcmotor", ControllerKind::Ofmpc),
        ("dcmotor", ControllerKind::Pid),
        ("gf", ControllerKind::Ofmpc),
        ("gf", ControllerKind::Ladrc),
        ("gr", ControllerKind::Ofmpc),
        ("gr", ControllerKind::Ladrc),
        ("cstr", ControllerKind::Ofmpc),
        ("cstr", ControllerKind::Ladrc),
    ];
    for &(name, kind) in cases {
        let s = madrpc_cli::loops::builtin(name).unwrap();
        let mut plant = madrpc_cli::loops::build_plant(&s).unwrap();
        let y0 = plant.output();
        let (mut ctl, _) = build_controller(kind, &s, y0).unwrap();
        let schedule = s.event_schedule();
        let mut u = s.u_ss;
        let mut counted = Counted::default();
        for k in 0..s.n_samples().min(1500) {
            for (_, e) in schedule.iter().filter(|(ke, _)| *ke == k) {
                plant.apply(e).unwrap();
            }
            if ctl.wants_plant_state() {
                ctl.set_plant_state(plant.state());
            }
            let input = StepInput { y: Some(plant.output()), r: s.reference_at(k, y0), u_applied_prev: u, budget: FREE };
            let before = COUNT.with(|c| c.get());
            COUNTING.with(|c| c.set(k >= WARM_UP));
            let out = ctl.step(&input);
            COUNTING.with(|c| c.set(false));
            if k >= WARM_UP {
                counted.steps += 1;
                counted.allocations += COUNT.with(|c| c.get()) - before;
            }
            plant.advance(out.u);
            u = out.u;
        }
        assert!(counted.steps > 100, "{name}/{kind:?}");
        assert_eq!(counted.allocations, 0, "{name}/{}: {} allocations over {} steps", kind.as_str(), counted.allocations, counted.steps);
    }
}
