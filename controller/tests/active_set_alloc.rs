//! `DenseActiveSet::solve` must not allocate: a counting global allocator counts allocations
//! made on the test's own thread while solves (cold, warm, infeasible, limited, bad input) run.

use madrpc::predictive::active_set::{ActiveSetSettings, DenseActiveSet};
use madrpc::predictive::backend::{QpBackend, QpBudget, QpStatus, QpStructure};
use nalgebra::DMatrix;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::{Duration, Instant};

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

fn note() {
    // `try_with`: never panic inside the allocator (e.g. during thread teardown).
    let on = COUNTING.try_with(|c| c.get()).unwrap_or(false);
    if on {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations performed by `f` on this thread.
fn count_allocs(f: impl FnOnce()) -> u64 {
    COUNT.with(|c| c.set(0));
    COUNTING.with(|c| c.set(true));
    f();
    COUNTING.with(|c| c.set(false));
    COUNT.with(|c| c.get())
}

/// MPC-shaped structure, `z = [du (c); xi1; xi2]` (see `active_set_qp.rs`).
fn mpc(c: usize) -> QpStructure {
    let g: Vec<f64> = (1..=c)
        .map(|k| {
            let t = 0.1 * k as f64;
            t - 1.0 + (-t).exp()
        })
        .collect();
    let gm = DMatrix::from_fn(c, c, |i, j| if j <= i { g[i - j] } else { 0.0 });
    let n = c + 2;
    let mut h = DMatrix::zeros(n, n);
    let hd = (gm.transpose() * &gm + DMatrix::identity(c, c) * 0.1) * 2.0;
    h.view_mut((0, 0), (c, c)).copy_from(&hd);
    h[(c, c)] = 2e5;
    h[(c + 1, c + 1)] = 4e5;
    let mut a = DMatrix::zeros(6 * c + 1, n);
    let mut r = 0;
    for sign in [1.0, -1.0] {
        for i in 0..c {
            for j in 0..=i {
                a[(r, j)] = sign;
            }
            r += 1;
        }
    }
    for sign in [1.0, -1.0] {
        for i in 0..c {
            a[(r, i)] = sign;
            r += 1;
        }
    }
    for sign in [1.0, -1.0] {
        for i in 0..c {
            for j in 0..c {
                a[(r, j)] = sign * gm[(i, j)];
            }
            a[(r, c)] = -1.0;
            r += 1;
        }
    }
    a[(r, c)] = -1.0;
    let mut aeq = DMatrix::zeros(2, n);
    for e in 0..2 {
        for j in 0..c {
            aeq[(e, j)] = gm[(c - 2 + e, j)];
        }
        aeq[(e, c + 1)] = -1.0;
    }
    QpStructure { h, a_ineq: a, a_eq: aeq }
}

fn vectors(c: usize, k: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let t = 0.1 * k as f64;
    let y0 = 1.2 * t.sin();
    let w = 1.0;
    let f: Vec<f64> = (0..c).map(|i| y0 + 0.05 * (i + 1) as f64).collect();
    let mut q = vec![0.0; c + 2];
    // q_du = 2 G'(f - w), G'(..) approximated by cumulative sums is fine for a data test.
    for (j, qj) in q.iter_mut().take(c).enumerate() {
        *qj = 2.0 * (j..c).map(|i| f[i] - w).sum::<f64>() * 0.05;
    }
    let u_prev = 0.5 * t.cos();
    let mut b = Vec::new();
    b.extend((0..c).map(|_| 1.0 - u_prev));
    b.extend((0..c).map(|_| 1.0 + u_prev));
    b.extend((0..2 * c).map(|_| 0.2));
    b.extend((0..c).map(|i| 1.5 - f[i]));
    b.extend((0..c).map(|i| 1.5 + f[i]));
    b.push(0.0);
    (q, b, vec![w - f[c - 1]; 2])
}

#[test]
fn solve_does_not_allocate() {
    let c = 20;
    let s = mpc(c);
    let n = c + 2;
    let mut solver = DenseActiveSet::new(&s, ActiveSetSettings::default()).unwrap();
    let mut cold = DenseActiveSet::new(&s, ActiveSetSettings::default().with_warm_start(false)).unwrap();
    let data: Vec<_> = (0..30).map(|k| vectors(c, k)).collect();
    let mut z = vec![0.0; n];
    let budget = QpBudget { max_iter: 10_000, deadline: Some(Instant::now() + Duration::from_secs(600)) };
    let infeasible_b = {
        let mut b = data[0].1.clone();
        b[0] = -5.0; // L du <= -5 with du_1 >= -0.2: infeasible
        b
    };
    let bad_q = vec![f64::NAN; n];
    let warm_point = vec![0.0; n];
    let mut statuses = Vec::with_capacity(200);
    let allocs = count_allocs(|| {
        for (q, b, beq) in &data {
            statuses.push(solver.solve(q, b, beq, None, budget, &mut z).status);
            statuses.push(cold.solve(q, b, beq, None, budget, &mut z).status);
        }
        statuses.push(solver.solve(&data[0].0, &infeasible_b, &data[0].2, None, budget, &mut z).status);
        let tight = QpBudget { max_iter: 2, deadline: None };
        statuses.push(cold.solve(&data[1].0, &data[1].1, &data[1].2, None, tight, &mut z).status);
        statuses.push(solver.solve(&bad_q, &data[1].1, &data[1].2, None, budget, &mut z).status);
        // warm point given (ignored by the dual method) and accessors
        let (q, b, beq) = &data[2];
        statuses.push(solver.solve(q, b, beq, Some(&warm_point), budget, &mut z).status);
        std::hint::black_box((solver.active_set(), solver.multipliers_ineq(), solver.multipliers_eq()));
    });
    assert_eq!(allocs, 0, "solve allocated {allocs} times");
    let optimal = statuses.iter().filter(|s| **s == QpStatus::Optimal).count();
    assert!(optimal >= 60, "statuses: {statuses:?}");
    assert!(statuses.contains(&QpStatus::Infeasible));
    assert!(statuses.contains(&QpStatus::IterationLimit));
    assert!(statuses.contains(&QpStatus::NumericalError));
    // The counter itself works.
    let n_alloc = count_allocs(|| {
        let v = vec![1u8; 10];
        std::hint::black_box(v);
    });
    assert!(n_alloc >= 1);
}
