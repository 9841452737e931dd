//! The active set's start-point shortcut (`ActiveSetSettings::start_point_shortcut`): a solve
//! from `theta` whose start point satisfies every inequality row is answered without the general
//! iteration. Against the same solver with the shortcut off, on sequences of MPC steps (so the
//! warm start and the scan's reference carry over) with and without output limits, and on
//! adversarial right-hand sides: the same status, iterations, bits of `z`, objective and
//! multipliers, and the same active set; and the shortcut must actually answer most steps.

use madrpc::predictive::active_set::{ActiveSetSettings, DenseActiveSet};
use madrpc::predictive::backend::{QpBackend, QpBudget};
use madrpc::predictive::qp::{free_response, MpcQp, StepVectors, TerminalSlack, Weights};
use madrpc::predictive::PredictionMatrices;
use madrpc::rejector::ModifiedPlant;
use proptest::prelude::*;
use shared_types::Limits;

const FREE: QpBudget = QpBudget { max_iter: u32::MAX, deadline: None };

struct Pair {
    pred: PredictionMatrices,
    qp: MpcQp,
    general: DenseActiveSet,
    shortcut: DenseActiveSet,
}

fn pair(p: usize, c: usize, limits: Limits) -> Pair {
    let pred = PredictionMatrices::new(&ModifiedPlant::new(0.05, 0.9, 2.8), p, c);
    let w = Weights { gamma: 1.0, lambda: 0.1, eps1: 1e5, eps2: 1e5 };
    let qp = MpcQp::new(&pred, &w, &limits, TerminalSlack::Shared);
    let build = |on: bool| {
        let mut s = DenseActiveSet::new(&qp.structure, ActiveSetSettings::default().with_start_point_shortcut(on)).unwrap();
        s.set_parametrisation(qp.parametric());
        s
    };
    let (general, shortcut) = (build(false), build(true));
    Pair { pred, qp, general, shortcut }
}

/// The vectors of one step and its `theta`, as `MpcCore` forms them.
fn vectors(pr: &Pair, r: f64, x: [f64; 2], u_in: f64, u_prev: f64, ur: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>, [f64; 4]) {
    let (mut y_free, mut yt_free) = (vec![0.0; pr.pred.p], vec![0.0; pr.pred.n_terminal]);
    free_response(&pr.pred.p_mat, &pr.pred.v, &x, u_in, &mut y_free);
    free_response(&pr.pred.pt, &pr.pred.vt, &x, u_in, &mut yt_free);
    let sv = StepVectors { y_free: &y_free, yt_free: &yt_free, r, u0_prev: u_in, u_applied_prev: u_prev, ur, state: Some((&x, u_in)) };
    let s = &pr.qp.structure;
    let (mut q, mut b, mut e) = (vec![0.0; s.n()], vec![0.0; s.m_ineq()], vec![0.0; s.m_eq()]);
    pr.qp.fill_vectors(&sv, &mut q, &mut b, &mut e);
    let mut theta = [0.0; 4];
    assert!(pr.qp.theta(&sv, &mut theta));
    (q, b, e, theta)
}

/// Both solvers on the same data: everything equal bit for bit. Returns whether no inequality
/// was active (the case the shortcut may answer).
fn assert_same(pr: &mut Pair, q: &[f64], b: &[f64], e: &[f64], theta: &[f64]) -> bool {
    let n = pr.qp.structure.n();
    let (mut z1, mut z2) = (vec![f64::NAN; n], vec![f64::NAN; n]);
    let g = pr.general.solve_parametric(theta, q, b, e, None, FREE, &mut z1);
    let s = pr.shortcut.solve_parametric(theta, q, b, e, None, FREE, &mut z2);
    assert_eq!(g.status, s.status);
    assert_eq!(g.iterations, s.iterations);
    assert_eq!(g.objective.to_bits(), s.objective.to_bits(), "objective {} vs {}", g.objective, s.objective);
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&z1), bits(&z2));
    assert_eq!(bits(pr.general.multipliers_eq()), bits(pr.shortcut.multipliers_eq()));
    assert_eq!(bits(pr.general.multipliers_ineq()), bits(pr.shortcut.multipliers_ineq()));
    assert_eq!(pr.general.active_set(), pr.shortcut.active_set());
    assert_eq!(pr.general.last_evaluated_rows(), pr.shortcut.last_evaluated_rows());
    g.status.has_solution() && pr.general.active_set().is_empty()
}

fn limits(y_max: Option<f64>) -> Limits {
    Limits { u_min: Some(-24.0), u_max: Some(24.0), du_min: Some(-5.0), du_max: Some(5.0), y_min: None, y_max }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, failure_persistence: None, .. ProptestConfig::default() })]
    /// Sequences of steps around a moving state (the warm start and the scan's reference carry
    /// over between the solves), rate and magnitude rows, with and without output rows.
    #[test]
    fn the_shortcut_answers_as_the_general_path(
        c in 2usize..10, extra in 0usize..40, with_y in any::<bool>(),
        steps in prop::collection::vec((-40.0f64..40.0, -20.0f64..20.0, -30.0f64..30.0, -5.0f64..5.0, -24.0f64..24.0, -3.0f64..3.0), 1..30),
    ) {
        let mut pr = pair(c + extra, c, limits(with_y.then_some(35.0)));
        for (r, x1, x2, u_in, u_prev, ur) in steps {
            // Half of the steps near rest at the reference: no row active (the shortcut's case).
            let (x, u_in) = if u_in > 0.0 { ([r - 0.01 * x1, 0.01 * x2], 0.01 * u_in) } else { ([x1, x2], u_in) };
            let (q, b, e, theta) = vectors(&pr, r, x, u_in, u_prev.clamp(-24.0, 24.0), ur);
            assert_same(&mut pr, &q, &b, &e, &theta);
        }
    }
}

#[test]
fn the_shortcut_answers_most_unconstrained_steps_and_refuses_bad_right_hand_sides() {
    for y_max in [None, Some(35.0)] {
        let mut pr = pair(40, 9, limits(y_max));
        let mut unconstrained = 0;
        for k in 0..200 {
            let x = [15.0 + 0.01 * (k as f64).sin(), 0.001 * (k as f64).cos()];
            let (q, b, e, theta) = vectors(&pr, 15.0, x, 0.0, 0.1, 0.2);
            unconstrained += usize::from(assert_same(&mut pr, &q, &b, &e, &theta));
        }
        // Steps with no active row exist (else the shortcut was never exercised) ...
        assert!(unconstrained > 150, "{unconstrained} of 200 steps without an active row");
        // ... and NaN, -inf and +inf right-hand sides in a structured row, the xi1 row and an
        // output row (when present) give the general path's answers.
        let (q, b, e, theta) = vectors(&pr, 15.0, [15.0, 0.0], 0.0, 0.1, 0.2);
        let rows = [0, 2 * 9, 4 * 9 + y_max.map_or(0, |_| 40)].into_iter().chain(y_max.map(|_| 4 * 9 + 3));
        for row in rows {
            for bad in [f64::NAN, f64::NEG_INFINITY, f64::INFINITY] {
                let mut b = b.clone();
                b[row] = bad;
                assert_same(&mut pr, &q, &b, &e, &theta);
            }
        }
    }
}
