//! Where the time of an active-set step goes: the whole step vs the QP solve alone, on the
//! recorded QPs of a scenario. `cargo run --release -p madrpc --example profile_step -- gr`
use madrpc::config::BackendKind;
use madrpc::control::Controller;
use madrpc::predictive::{ActiveSetSettings, DenseActiveSet, QpBackend, QpBudget};
use madrpc_cli::bench::step::{controller, record};
use std::time::Instant;

fn main() {
    let name = std::env::args().nth(1).unwrap_or_else(|| "gr".into());
    let reps: usize = std::env::args().nth(2).map_or(20, |s| s.parse().unwrap());
    let sc = madrpc_cli::loops::builtin(&name).unwrap();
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
        let (mut tf, mut tc, mut ta) = (Vec::new(), Vec::new(), Vec::new());
        let gamma = ctl.config().gamma;
        // q = -2 gamma G'(r 1 - P x - V u0): precompute M = -2 gamma G' [1, -P, -V] (c x 4).
        let ones = nalgebra::DMatrix::from_element(pred.p, 1, 1.0);
        let mut basis = nalgebra::DMatrix::zeros(pred.p, 4);
        basis.set_column(0, &ones.column(0));
        basis.set_column(1, &(-pred.p_mat.column(0)));
        basis.set_column(2, &(-pred.p_mat.column(1)));
        basis.set_column(3, &(-&pred.v));
        let m_aff = pred.g.transpose() * basis * (-2.0 * gamma);
        let mut taff = Vec::new();
        let mut worst_aff = 0.0f64;
        let g = pred.g.clone(); // p x c, column-major: column j contiguous
        let (p, c) = (pred.p, pred.c);
        let mut w = vec![0.0; p];
        let mut q_alt = vec![0.0; s.n()];
        let mut u_prev = sc.u_ss;
        let mut u0_last = 0.0; // u0_{-1} = 0 (docs/method.md §7)
        for inp in &rec.inputs {
            let u0_prev = u0_last;
            u0_last = ctl.step(inp).u0;
            let xh = ctl.rejector().eso().state();
            let ur = ctl.rejector().compensation();
            let y_free = ctl.last_free_response().to_vec();
            let yt = [0, 1].map(|i| pred.pt[(i, 0)] * xh[0] + pred.pt[(i, 1)] * xh[1] + pred.vt[i] * u0_prev);
            let sv = madrpc::predictive::StepVectors {
                y_free: &y_free,
                yt_free: &yt,
                r: inp.r,
                u0_prev,
                u_applied_prev: u_prev,
                ur,
                state: None,
            };
            let du0 = ctl.planned_moves().to_vec();
            for _ in 0..reps {
                let t0 = Instant::now();
                qp.fill_vectors(&sv, &mut q, &mut b, &mut e);
                std::hint::black_box(qp.cost_offset(&sv));
                let t1 = Instant::now();
                qp.complete_slacks(&du0, &b, &e, &mut warm);
                std::hint::black_box(&warm);
                let t2 = Instant::now();
                // Alternative q: w = r - y_free once, q_j = -2 gamma dot(G[:, j], w) over
                // contiguous columns (what fill_vectors computes with strided rows).
                let t3 = Instant::now();
                for (wi, yi) in w.iter_mut().zip(&y_free) {
                    *wi = inp.r - yi;
                }
                for (j, qa) in q_alt.iter_mut().enumerate().take(c) {
                    let col = &g.as_slice()[j * p..(j + 1) * p];
                    // Four independent accumulators (a serial sum is add-latency bound).
                    let mut acc = [0.0f64; 4];
                    for (a, b) in col.chunks_exact(4).zip(w.chunks_exact(4)) {
                        for ((acc, a), b) in acc.iter_mut().zip(a).zip(b) {
                            *acc += a * b;
                        }
                    }
                    let tail: f64 = col.chunks_exact(4).remainder().iter().zip(w.chunks_exact(4).remainder()).map(|(a, b)| a * b).sum();
                    *qa = -2.0 * gamma * ((acc[0] + acc[1]) + (acc[2] + acc[3]) + tail);
                }
                std::hint::black_box(&q_alt);
                ta.push(t3.elapsed().as_nanos() as u64);
                // Affine q: O(4c).
                let t4 = Instant::now();
                let th = [inp.r, xh[0], xh[1], u0_prev];
                for (j, qa) in q_alt.iter_mut().enumerate().take(c) {
                    *qa = m_aff[(j, 0)] * th[0] + m_aff[(j, 1)] * th[1] + m_aff[(j, 2)] * th[2] + m_aff[(j, 3)] * th[3];
                }
                std::hint::black_box(&q_alt);
                taff.push(t4.elapsed().as_nanos() as u64);
                for j in 0..c {
                    worst_aff = worst_aff.max((q_alt[j] - q[j]).abs() / (1.0 + q[j].abs()));
                }
                tf.push((t1 - t0).as_nanos() as u64);
                tc.push((t2 - t1).as_nanos() as u64);
            }
            u_prev = inp.u_applied_prev;
        }
        tf.sort();
        tc.sort();
        ta.sort();
        taff.sort();
        println!(
            "{name}: affine q (c x 4 map of r, x1, x2, u0_prev) p50 {} ns, max rel diff to fill_vectors' q {worst_aff:.1e}",
            taff[taff.len() / 2]
        );
        println!(
            "{name}: fill_vectors+cost_offset p50 {} ns, complete_slacks p50 {} ns, q over contiguous G columns p50 {} ns",
            tf[tf.len() / 2],
            tc[tc.len() / 2],
            ta[ta.len() / 2]
        );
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
