//! Criterion benches of `Madrpc::step` per scenario and QP backend, on the recorded
//! closed-loop inputs of each built-in scenario (the same replay as `madrpc bench step`: the
//! inputs of one `sim` run, replayed through a fresh controller per pass, so active sets change
//! as in the closed loop), and on the constrained sequences of `madrpc bench step`
//! (`bench::step::CONSTRAINED`: loops in which rate, magnitude or output rows bind in a large share
//! of the steps). Plus the unconstrained optimum `-H^{-1} q` as the lower bound.
//!
//! `cargo bench -p madrpc-benches --bench predictive_step [-- FILTER]`, e.g. `-- active_set/gr`.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use madrpc::config::BackendKind;
use madrpc::control::Controller;
use madrpc::Madrpc;
use madrpc_cli::bench::step::{controller, record, sequence, Recording, UnconstrainedOptimum, CONSTRAINED};
use std::hint::black_box;
use std::time::{Duration, Instant};

/// Replays a recording step by step, rebuilding the controller (untimed) at the end of a pass.
struct Replay<'a> {
    rec: &'a Recording,
    backend: BackendKind,
    ctl: Madrpc,
    pos: usize,
}

impl<'a> Replay<'a> {
    fn new(rec: &'a Recording, backend: BackendKind) -> Self {
        Replay { rec, backend, ctl: controller(rec, backend).unwrap(), pos: 0 }
    }

    /// Advance one step; the closure times what it is given.
    fn next(&mut self) -> &madrpc::control::StepInput {
        if self.pos == self.rec.inputs.len() {
            self.ctl = controller(self.rec, self.backend).unwrap();
            self.pos = 0;
        }
        self.pos += 1;
        &self.rec.inputs[self.pos - 1]
    }
}

fn bench_steps(c: &mut Criterion) {
    let names = plant_process::scenarios::builtin_names().iter().copied().chain(CONSTRAINED.iter().map(|c| c.0));
    let recordings: Vec<Recording> = names.map(|n| record(&sequence(n).unwrap()).unwrap()).collect();
    let mut group = c.benchmark_group("step");
    group.sample_size(20).warm_up_time(Duration::from_millis(300)).measurement_time(Duration::from_secs(2));
    for rec in &recordings {
        let name = rec.scenario.name.as_str();
        for backend in BackendKind::ALL {
            let mut replay = Replay::new(rec, backend);
            group.bench_function(BenchmarkId::new(backend.as_str(), name), |b| {
                b.iter_custom(|iters| {
                    let mut total = Duration::ZERO;
                    for _ in 0..iters {
                        let input = *replay.next();
                        let t0 = Instant::now();
                        black_box(replay.ctl.step(black_box(&input)));
                        total += t0.elapsed();
                    }
                    total
                })
            });
        }
        // Lower bound: the unconstrained optimum on the q of the replayed steps.
        let mut replay = Replay::new(rec, BackendKind::ActiveSet);
        let mut unc = UnconstrainedOptimum::new(&replay.ctl.nominal_qp().structure.h).unwrap();
        group.bench_function(BenchmarkId::new("unconstrained", name), |b| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    let input = *replay.next();
                    replay.ctl.step(&input);
                    let q = replay.ctl.last_nominal_vectors().0;
                    let t0 = Instant::now();
                    black_box(unc.solve(black_box(q)));
                    total += t0.elapsed();
                }
                total
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_steps);
criterion_main!(benches);
