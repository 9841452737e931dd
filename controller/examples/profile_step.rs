//! Where the time of an active-set step goes: the whole step vs the QP solve alone, on the
//! recorded QPs of a scenario. `cargo run --release -p madrpc --example profile_step -- gr`
use madrpc::bench::step::{controller, record};
use madrpc::config::BackendKind;
use madrpc::control::Controller;
use madrpc::predictive::{ActiveSetSettings, DenseActiveSet, QpBackend, QpBudget};
use std::time::Instant;

fn main() {
    let name = std::env::args().nth(1).unwrap_or_else(|| "gr".into());
    let reps: usize = std::env::args().nth(2).map_or(20, |s| s.parse().unwrap());
    let sc = plant_process::Scenario::builtin(&name).unwrap();
    let rec = record(&sc).unwrap();
    // Record the nominal QPs.
    let mut ctl = controller(&rec, BackendKind::ActiveSet).unwrap();
    let mut qps = Vec::new();
    for inp in &rec.inputs {
        ctl.step(inp);
        let (q, b, e) = ctl.last_nominal_vectors();
        qps.push((q.to_vec(), b.to_vec(), e.to_vec()));
    }
    let s = ctl.nominal_qp().structure.clone();
    let budget = QpBudget { max_iter: u32::MAX, deadline: None };
    let mut z = vec![0.0; s.n()];
    let mut solver = DenseActiveSet::new(&s, ActiveSetSettings::default()).unwrap();
    let mut times = Vec::new();
    let mut iters = 0u64;
    let mut active = 0usize;
    for _ in 0..reps {
        solver.reset_warm_start();
        for (q, b, e) in &qps {
            let t0 = Instant::now();
            let r = solver.solve(q, b, e, None, budget, &mut z);
            times.push(t0.elapsed().as_nanos() as u64);
            iters += r.iterations as u64;
            active += solver.active_set().len();
        }
    }
    times.sort();
    let n = times.len();
    println!(
        "{name}: n={} mi={} solve only: p50 {} ns p90 {} p99 {} mean iters {:.2} mean active {:.2}",
        s.n(),
        s.m_ineq(),
        times[n / 2],
        times[n * 9 / 10],
        times[n * 99 / 100],
        iters as f64 / n as f64,
        active as f64 / n as f64
    );
    // The vector work of the step outside the solver (qp.rs): fill_vectors, cost_offset,
    // complete_slacks, on the recorded states.
    {
        let mut ctl = controller(&rec, BackendKind::ActiveSet).unwrap();
        let qp = ctl.nominal_qp().clone();
        let pred = ctl.prediction().clone();
        let (mut q, mut b, mut e) = (vec![0.0; s.n()], vec![0.0; s.m_ineq()], vec![0.0; 2]);
        let mut warm = vec![0.0; s.n()];
        let (mut tf, mut tc) = (Vec::new(), Vec::new());
        let mut u_prev = sc.u_ss;
        for inp in &rec.inputs {
            let u0_prev = ctl.step(inp).u0;
            let xh = ctl.rejector().eso().state();
            let ur = ctl.rejector().compensation();
            let y_free = ctl.last_free_response().to_vec();
            let yt = [0, 1].map(|i| pred.pt[(i, 0)] * xh[0] + pred.pt[(i, 1)] * xh[1] + pred.vt[i] * u0_prev);
            let sv = madrpc::predictive::StepVectors { y_free: &y_free, yt_free: yt, r: inp.r, u0_prev, u_applied_prev: u_prev, ur };
            let du0 = ctl.planned_moves().to_vec();
            for _ in 0..reps {
                let t0 = Instant::now();
                qp.fill_vectors(&sv, &mut q, &mut b, &mut e);
                std::hint::black_box(qp.cost_offset(&sv));
                let t1 = Instant::now();
                qp.complete_slacks(&du0, &b, &e, &mut warm);
                std::hint::black_box(&warm);
                let t2 = Instant::now();
                tf.push((t1 - t0).as_nanos() as u64);
                tc.push((t2 - t1).as_nanos() as u64);
            }
            u_prev = inp.u_applied_prev;
        }
        tf.sort();
        tc.sort();
        println!("{name}: fill_vectors+cost_offset p50 {} ns, complete_slacks p50 {} ns", tf[tf.len() / 2], tc[tc.len() / 2]);
    }
    // Whole step.
    let mut st = Vec::new();
    for _ in 0..reps {
        let mut ctl = controller(&rec, BackendKind::ActiveSet).unwrap();
        for inp in &rec.inputs {
            let t0 = Instant::now();
            std::hint::black_box(ctl.step(inp));
            st.push(t0.elapsed().as_nanos() as u64);
        }
    }
    st.sort();
    let n = st.len();
    println!("{name}: whole step: p50 {} ns p90 {} p99 {}", st[n / 2], st[n * 9 / 10], st[n * 99 / 100]);
}
