//! Replays a scenario's recorded inputs `reps` times through ONE controller (no rebuild), for
//! instruction counting under `valgrind --tool=cachegrind --cache-sim=no` (the timings on a
//! shared VM are too noisy to compare versions). `count_step SCENARIO REPS [clarabel]`
//! (SCENARIO: a built-in scenario or a constrained sequence of `madrpc bench step`).
use madrpc::config::BackendKind;
use madrpc::control::Controller;
use madrpc_cli::bench::step::{controller, record, sequence};

fn main() {
    let mut args = std::env::args().skip(1);
    let name = args.next().unwrap_or_else(|| "gr".into());
    let reps: usize = args.next().map_or(1, |s| s.parse().unwrap());
    let backend = if args.next().as_deref() == Some("clarabel") { BackendKind::Clarabel } else { BackendKind::ActiveSet };
    let rec = record(&sequence(&name).unwrap()).unwrap();
    let mut ctl = controller(&rec, backend).unwrap();
    for _ in 0..reps {
        for input in &rec.inputs {
            std::hint::black_box(ctl.step(std::hint::black_box(input)));
        }
    }
    println!("{} steps", reps * rec.inputs.len());
}
