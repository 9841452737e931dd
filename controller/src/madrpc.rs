//! The MADRPC controller: disturbance rejector (docs/method.md §4) + modified predictive controller
//! (docs/method.md §5) + the bounded-step rules of docs/method.md §5a, behind [`Controller::step`].
//!
//! The MPC step itself (warm point, solve, slack fallback, hold, guard, re-basing) is the
//! [`mpc_core`](crate::predictive::mpc_core) shared with the OF-MPC comparison controller.

use crate::config::{ConfigError, LoopSetup, MadrpcConfig};
use crate::control::{Controller, HandOver, StepInput, StepOutput, StepPath, StepTiming};
pub use crate::predictive::mpc_core::GUARD_TOLERANCE;
use crate::predictive::mpc_core::{MpcCore, SolverSettings};
use crate::predictive::{MpcQp, PredictionMatrices, TerminalSlack, Weights};
use crate::rejector::{DisturbanceRejector, ModifiedPlant};
use std::time::Instant;

/// The MADRPC controller: a [`DisturbanceRejector`] that makes the plant look like the
/// modified plant, and a constrained MPC of that modified plant (nominal QP with a shared
/// terminal slack, per-row slack-variable fallback), stepped by [`Controller::step`].
///
/// Built once by [`Madrpc::new`]; a step then only fills vectors and solves (no allocation).
/// The accessors below expose the constant data and the last step's vectors, for checks,
/// replay and benchmarks.
pub struct Madrpc {
    cfg: MadrpcConfig,
    rejector: DisturbanceRejector,
    core: MpcCore,
    warnings: Vec<String>,
    timing: StepClock,
    /// Read the clock in `step` and `hold` ([`Controller::set_step_timing`]; off by default).
    timed: bool,
}

/// The clock readings of the last step (start, after the observer, end), converted into a
/// [`StepTiming`] only when it is asked for ([`Controller::last_timing`]): the step itself only
/// reads the clock, and only when its timing is on ([`Controller::set_step_timing`]).
#[derive(Debug, Clone, Copy)]
struct StepClock {
    start: Instant,
    observed: Instant,
    end: Instant,
}

impl StepClock {
    fn new() -> Self {
        let now = Instant::now();
        StepClock { start: now, observed: now, end: now }
    }

    fn timing(&self) -> StepTiming {
        let ns = |d: std::time::Duration| d.as_nanos() as u64;
        StepTiming {
            observer_ns: ns(self.observed.saturating_duration_since(self.start)),
            qp_ns: ns(self.end.saturating_duration_since(self.observed)),
        }
    }
}

impl Madrpc {
    /// Validate the configuration (docs/method.md §2) and build everything the steps need: prediction
    /// matrices, both QP variants and their backends. Nothing is allocated after this.
    pub fn new(cfg: MadrpcConfig, setup: LoopSetup) -> Result<Self, ConfigError> {
        let warnings = cfg.validate(&setup)?;
        let model = ModifiedPlant::new(setup.ts, cfg.tau, cfg.b0);
        let mut rejector =
            DisturbanceRejector::new(model, cfg.wo).map_err(|e| ConfigError::new("controller.madrpc.wo", cfg.wo, e.to_string()))?;
        rejector.reset(setup.y0, setup.u_ss);
        let pred = PredictionMatrices::new(&model, cfg.p, cfg.c);
        let w = Weights { gamma: cfg.gamma, lambda: cfg.lambda, eps1: cfg.eps1, eps2: cfg.eps2 };
        let solver = SolverSettings {
            backend: cfg.backend,
            max_iter: cfg.max_iter,
            table: "controller.madrpc",
            nominal_slack: TerminalSlack::Shared,
            fallback_on_numerical_error: false,
            parametric_start: true,
            cost_from_state: true,
        };
        // docs/method.md §7 conventions: u0_{-1} = 0, u_{-1} = u_ss, and ur_{-1} = -u_ss.
        let core = MpcCore::new(pred, &w, setup.limits, solver, setup.u_ss, 0.0)?;
        Ok(Madrpc { rejector, core, warnings, cfg, timing: StepClock::new(), timed: false })
    }

    /// The validated configuration the controller was built from.
    pub fn config(&self) -> &MadrpcConfig {
        &self.cfg
    }
    /// Rules of thumb the configuration breaks (not errors).
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }
    /// The disturbance rejector (current ESO and compensation `ur = xh3/b0`, docs/method.md §4)
    /// in its state after the last step.
    pub fn rejector(&self) -> &DisturbanceRejector {
        &self.rejector
    }
    /// The constant prediction matrices `P, V, G, Pt, Vt, Gt` of the modified plant
    /// (docs/method.md §5), built at start-up.
    pub fn prediction(&self) -> &PredictionMatrices {
        &self.core.pred
    }
    /// The nominal QP (shared terminal slack).
    pub fn nominal_qp(&self) -> &MpcQp {
        &self.core.nominal.qp
    }
    /// The slack-variable fallback QP (one terminal slack per row).
    pub fn fallback_qp(&self) -> &MpcQp {
        &self.core.fallback.qp
    }
    /// Vectors `(q, b_ineq, b_eq)` of the last step's nominal QP (for tests and replay).
    pub fn last_nominal_vectors(&self) -> (&[f64], &[f64], &[f64]) {
        let v = &self.core.nominal;
        (&v.q, &v.b_ineq, &v.b_eq)
    }
    /// Vectors of the last step's fallback QP (filled only when the fallback ran).
    pub fn last_fallback_vectors(&self) -> (&[f64], &[f64], &[f64]) {
        let v = &self.core.fallback;
        (&v.q, &v.b_ineq, &v.b_eq)
    }
    /// Free response of the last step (length p; formed here when the step did not need it).
    pub fn last_free_response(&self) -> Vec<f64> {
        self.core.free_response_of_last_step()
    }
    /// Solve every QP from its vectors alone, without their parametrisation `theta` (the
    /// active set then starts from `X_q q + X_r b_eq` and scans unscreened: the computation
    /// before the parametric start, bit for bit). For the agreement tests of the two starts;
    /// the default (`q`, `b_eq` affine in `theta`, docs/method.md §5) is faster and agrees to
    /// rounding.
    pub fn without_parametrisation(mut self) -> Self {
        self.core.nominal.use_theta = false;
        self.core.fallback.use_theta = false;
        self.core.cost_from_state = false;
        self
    }
    /// Take the cost offset from the free response over the horizon (formed every step) instead
    /// of the tracking form of the state (`qp::TrackingForm`, the default; docs/method.md §5):
    /// the computation before the form, bit for bit. Only the reported cost differs, by rounding
    /// (`tests/tests/parametric_start.rs`).
    pub fn with_cost_from_free_response(mut self) -> Self {
        self.core.cost_from_state = false;
        self
    }
    /// Name of the nominal QP's backend, as in [`BackendKind::as_str`](crate::config::BackendKind::as_str):
    /// `active_set` or `clarabel`.
    pub fn backend_name(&self) -> &'static str {
        self.core.nominal.backend.name()
    }
}

impl Controller for Madrpc {
    fn name(&self) -> &'static str {
        "madrpc"
    }

    fn planned_moves(&self) -> &[f64] {
        &self.core.du0
    }

    fn last_timing(&self) -> StepTiming {
        if self.timed {
            self.timing.timing()
        } else {
            StepTiming::default()
        }
    }

    fn set_step_timing(&mut self, on: bool) -> bool {
        if on && !self.timed {
            self.timing = StepClock::new();
        }
        self.timed = on;
        true
    }

    fn solver_counts(&self) -> crate::predictive::mpc_core::SolverCounts {
        self.core.counts
    }

    fn hand_over(&self) -> Option<HandOver> {
        let x = self.rejector.eso().state();
        Some(HandOver { xh: [x[0], x[1], x[2]], u_prev: self.core.u_prev })
    }

    /// docs/method.md §5b: the estimate continues (same modified plant: `tau`, `b0` are not
    /// re-tuned), the plan restarts from the applied input.
    fn take_over(&mut self, state: &HandOver) -> bool {
        self.rejector.set_estimate(nalgebra::Vector3::new(state.xh[0], state.xh[1], state.xh[2]));
        let ur = self.rejector.compensation();
        self.core.rebase(state.u_prev, ur);
        true
    }

    fn hold(&mut self, input: &StepInput, u_hold: f64) -> StepOutput {
        let start = self.timed.then(Instant::now);
        let u_prev = self.core.applied_prev(input.u_applied_prev);
        let xh = self.rejector.observe(input.y.filter(|v| v.is_finite()), u_prev);
        let ur = self.rejector.compensation();
        self.core.rebase(u_hold, ur);
        if let Some(start) = start {
            let end = Instant::now();
            self.timing = StepClock { start, observed: end, end };
        }
        StepOutput {
            u: u_hold,
            u0: u_hold + ur,
            xh: [xh[0], xh[1], xh[2]],
            path: StepPath::Hold,
            qp_iterations: 0,
            cost: f64::NAN,
            terminal: [f64::NAN; 2],
            du0_first: 0.0,
            guard_clamped: false,
        }
    }

    /// The observer at the hold point `xh = [y, 0, -b0 u_applied]` (the fixed point of its
    /// prediction under the held input, docs/method.md §4), `u0_{-1} = 0`, `u_{-1} = u_applied`,
    /// no previous plan.
    fn initialise_at(&mut self, y: f64, u_applied: f64) -> Result<(), &'static str> {
        if !(y.is_finite() && u_applied.is_finite()) {
            return Err("the plant's state is not finite");
        }
        self.rejector.reset(y, u_applied);
        self.core.restart_at(u_applied);
        Ok(())
    }

    fn step(&mut self, input: &StepInput) -> StepOutput {
        let start = self.timed.then(Instant::now);
        // The applied input echo must be usable; otherwise trust our own last output.
        let u_prev = self.core.applied_prev(input.u_applied_prev);
        let y = input.y.filter(|v| v.is_finite());
        let r = if input.r.is_finite() { input.r } else { self.rejector.eso().state()[0] };

        // 1. Rejector: observer fed the applied input (docs/method.md §4), compensation ur_k.
        let xh = self.rejector.observe(y, u_prev);
        let ur = self.rejector.compensation();
        let observed = start.map(|_| Instant::now());
        let out = self.core.step(&[xh[0], xh[1]], 0.0, r, u_prev, ur, y.is_some(), input.budget);
        // "qp" covers the QP's vectors, warm point, solve(s) and guard: everything after the observer.
        if let (Some(start), Some(observed)) = (start, observed) {
            self.timing = StepClock { start, observed, end: Instant::now() };
        }
        StepOutput {
            u: out.u,
            u0: out.u0,
            xh: [xh[0], xh[1], xh[2]],
            path: out.path,
            qp_iterations: out.iterations,
            cost: out.cost,
            terminal: out.terminal,
            du0_first: self.core.du0[0],
            guard_clamped: out.guard_clamped,
        }
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use crate::predictive::{ClarabelBackend, ClarabelSettings, QpBackend, QpBudget, QpStructure, StepVectors};
    use nalgebra::{DMatrix, DVector};
    use proptest::prelude::*;
    use shared_types::Limits;

    pub(crate) fn dc_motor_config() -> (MadrpcConfig, LoopSetup) {
        let cfg = MadrpcConfig {
            tau: 0.9,
            b0: 2.8,
            wo: 20.0,
            p: 40,
            c: 9,
            gamma: 1.0,
            lambda: 0.1,
            eps1: 1e5,
            eps2: 1e5,
            max_iter: 200,
            backend: Default::default(),
        };
        let limits = Limits { u_min: Some(-24.0), u_max: Some(24.0), du_min: Some(-5.0), du_max: Some(5.0), y_min: None, y_max: None };
        (cfg, LoopSetup { ts: 0.05, limits, u_ss: 0.0, y0: 0.0 })
    }

    const FREE: QpBudget = QpBudget { max_iter: u32::MAX, deadline: None };

    /// KKT check independent of the solver's own multipliers: take the rows active at `z`,
    /// solve the stationarity condition for their multipliers by least squares, and require
    /// dual feasibility and a small stationarity residual.
    pub(crate) fn assert_kkt(s: &QpStructure, q: &[f64], b_in: &[f64], b_eq: &[f64], z: &[f64]) {
        let z = DVector::from_column_slice(z);
        let scale = 1.0 + s.h.amax() * z.amax() + q.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        let r_in = &s.a_ineq * &z - DVector::from_column_slice(b_in);
        for (i, r) in r_in.iter().enumerate() {
            let tol = 1e-6 * (1.0 + b_in[i].abs());
            assert!(*r <= tol, "inequality row {i} violated by {r}");
        }
        let r_eq = &s.a_eq * &z - DVector::from_column_slice(b_eq);
        assert!(r_eq.amax() <= 1e-6 * (1.0 + b_eq.iter().fold(0.0f64, |a, v| a.max(v.abs()))), "equality residual {}", r_eq.amax());
        let active: Vec<usize> = (0..r_in.len()).filter(|&i| r_in[i] >= -1e-6 * (1.0 + b_in[i].abs())).collect();
        let grad = &s.h * &z + DVector::from_column_slice(q);
        let m = s.m_eq() + active.len();
        let mut at = DMatrix::zeros(s.n(), m);
        for j in 0..s.m_eq() {
            at.set_column(j, &s.a_eq.row(j).transpose());
        }
        for (k, &i) in active.iter().enumerate() {
            at.set_column(s.m_eq() + k, &s.a_ineq.row(i).transpose());
        }
        // grad + At mult = 0  =>  mult = lstsq(At, -grad)
        let svd = at.clone().svd(true, true);
        let mult = svd.solve(&(-&grad), 1e-12).unwrap();
        let resid = &grad + &at * &mult;
        assert!(resid.amax() <= 1e-5 * scale, "stationarity residual {} (scale {scale})", resid.amax());
        for k in 0..active.len() {
            let lam = mult[s.m_eq() + k];
            assert!(lam >= -1e-5 * scale, "negative multiplier {lam} on active row {}", active[k]);
        }
    }

    #[test]
    fn every_optimal_step_satisfies_the_kkt_conditions() {
        let (cfg, setup) = dc_motor_config();
        let mut c = Madrpc::new(cfg, setup).unwrap();
        let (mut y, mut u) = (0.0, 0.0);
        let mut plant_x = [0.0f64, 0.0];
        let (k_plant, t_plant, ts) = (2.5, 0.9, 0.05);
        let mut seen_active_rate = false;
        for k in 0..200 {
            let r = if k < 100 { 15.0 } else { 30.0 };
            let out = c.step(&StepInput { y: Some(y), r, u_applied_prev: u, budget: FREE });
            assert_eq!(out.path, StepPath::Optimal);
            let s = &c.nominal_qp().structure;
            let (q, b_in, b_eq) = c.last_nominal_vectors();
            // Re-solve the same QP and check KKT at its solution (and that it equals the step's plan).
            let mut b = ClarabelBackend::new(s, &ClarabelSettings::default()).unwrap();
            let mut z = vec![0.0; s.n()];
            let rep = b.solve(q, b_in, b_eq, None, FREE, &mut z);
            assert!(rep.status.has_solution(), "{:?}", rep.status);
            assert_kkt(s, q, b_in, b_eq, &z);
            seen_active_rate |= (out.u - u).abs() > 5.0 - 1e-6;
            u = out.u;
            // Euler-free exact-enough plant: fine sub-steps of K/(s(Ts+1)).
            for _ in 0..100 {
                let h = ts / 100.0;
                plant_x = [plant_x[0] + h * plant_x[1], plant_x[1] + h * (-plant_x[1] + k_plant * u) / t_plant];
            }
            y = plant_x[0];
        }
        assert!(seen_active_rate, "the rate limit should be reached in a 15-degree step");
    }

    fn hard_limits_hold(u: f64, u_prev: f64, l: &Limits) -> bool {
        let tol = 1e-9;
        l.u_max.is_none_or(|v| u <= v + tol)
            && l.u_min.is_none_or(|v| u >= v - tol)
            && l.du_max.is_none_or(|v| u - u_prev <= v + tol)
            && l.du_min.is_none_or(|v| u - u_prev >= v - tol)
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, .. ProptestConfig::default() })]
        /// For random feasible configurations, measurements, references and echoed inputs,
        /// the applied input of every path stays within the hard limits.
        #[test]
        fn applied_input_respects_hard_limits_on_every_path(
            tau in 0.2f64..3.0, b0 in prop_oneof![0.05f64..5.0, -5.0f64..-0.05], wo_frac in 0.02f64..0.9,
            ts in 0.01f64..0.2, c in 2usize..8, extra in 0usize..20,
            gamma in 0.0f64..5.0, lambda in 0.01f64..5.0,
            u_lo in -10.0f64..0.0, u_w in 0.5f64..20.0, du in 0.05f64..3.0,
            y_lim in prop::option::of(0.5f64..5.0),
            seq in prop::collection::vec((-20.0f64..20.0, -5.0f64..5.0, 0.0f64..1.0, 0u8..4), 1..25),
        ) {
            let wo = wo_frac * 2.0 * std::f64::consts::PI / ts;
            let cfg = MadrpcConfig { tau, b0, wo, p: c + extra, c, gamma, lambda, eps1: 1e5, eps2: 1e5, max_iter: 100, backend: Default::default() };
            let limits = Limits { u_min: Some(u_lo), u_max: Some(u_lo + u_w), du_min: Some(-du), du_max: Some(du), y_min: y_lim.map(|v| -v), y_max: y_lim };
            let u_ss = u_lo + 0.5 * u_w;
            let setup = LoopSetup { ts, limits, u_ss, y0: 0.0 };
            let Ok(mut ctl) = Madrpc::new(cfg, setup) else { return Ok(()) };
            for (y, r, frac, mode) in seq {
                // The echo of the applied input: anywhere within the magnitude limits.
                let u_prev = u_lo + frac * u_w;
                let budget = QpBudget { max_iter: if mode == 0 { 1 } else { u32::MAX }, deadline: None };
                let meas = if mode == 1 { None } else { Some(y) };
                let out = ctl.step(&StepInput { y: meas, r, u_applied_prev: u_prev, budget });
                prop_assert!(out.u.is_finite());
                prop_assert!(hard_limits_hold(out.u, u_prev, &limits), "u {} u_prev {} path {:?}", out.u, u_prev, out.path);
                // ... and not because the final guard clamped it: every path must produce an
                // admissible input by itself (a clamp is a defect, docs/method.md §5).
                // The solvers work to ~1e-9 relative to the data; with a compensation of order
                // 1e6 (tiny |b0|, wo Ts near 2 pi) that exceeds the guard's absolute 1e-9, so the
                // claim is made where the QP data are of order 1e3 or less.
                let scale = 1.0 + out.u0.abs() + (out.xh[2] / b0).abs();
                if scale < 1e3 {
                    prop_assert!(!out.guard_clamped, "the guard clamped: u {} u_prev {} path {:?} scale {}", out.u, u_prev, out.path, scale);
                }
                prop_assert!((out.u0 - out.xh[2] / b0 - out.u).abs() <= 1e-9 * (1.0 + out.u0.abs()));
            }
        }
    }

    #[test]
    fn hold_plan_is_feasible_for_the_hard_rows() {
        let (cfg, setup) = dc_motor_config();
        let mut c = Madrpc::new(cfg, setup).unwrap();
        let _ = c.step(&StepInput { y: Some(0.0), r: 15.0, u_applied_prev: 0.0, budget: FREE });
        let ur = c.rejector().compensation();
        let u_prev = 3.0;
        c.core.hold_plan(u_prev, ur);
        let s = c.nominal_qp().structure.clone();
        let y_free = c.last_free_response();
        let sv =
            StepVectors { y_free: &y_free, yt_free: &[0.0; 2], r: 15.0, u0_prev: c.core.u0_prev, u_applied_prev: u_prev, ur, state: None };
        let (mut q, mut bi, mut be) = (vec![0.0; s.n()], vec![0.0; s.m_ineq()], vec![0.0; 2]);
        c.core.nominal.qp.fill_vectors(&sv, &mut q, &mut bi, &mut be);
        // Hard rows are the first 4c rows (magnitude and rate blocks, all present here).
        for i in 0..4 * c.cfg.c {
            let lhs: f64 = (0..c.cfg.c).map(|j| s.a_ineq[(i, j)] * c.core.du0[j]).sum();
            assert!(lhs <= bi[i] + 1e-12, "hard row {i}: {lhs} > {}", bi[i]);
        }
    }

    #[test]
    fn iteration_limit_gives_the_warm_point_and_first_step_the_hold_plan() {
        let (cfg, setup) = dc_motor_config();
        let mut c = Madrpc::new(cfg, setup).unwrap();
        let tight = QpBudget { max_iter: 1, deadline: None };
        let out = c.step(&StepInput { y: Some(0.0), r: 15.0, u_applied_prev: 0.0, budget: tight });
        assert_eq!(out.path, StepPath::Hold);
        assert_eq!(out.u, 0.0);
        let out = c.step(&StepInput { y: Some(0.0), r: 15.0, u_applied_prev: 0.0, budget: FREE });
        assert_eq!(out.path, StepPath::Optimal);
        let plan: Vec<f64> = c.core.plan_applied.clone();
        let u_prev = out.u;
        let out = c.step(&StepInput { y: Some(0.01), r: 15.0, u_applied_prev: u_prev, budget: tight });
        assert_eq!(out.path, StepPath::WarmPoint);
        // The warm point applies the previous plan's second input, clamped into the admissible
        // interval around the applied input (docs/method.md §5a step 3), computed here by hand.
        let want = plan[1].clamp((-24.0f64).max(u_prev - 5.0), 24.0f64.min(u_prev + 5.0));
        assert!((out.u - want).abs() < 1e-12, "warm point {} vs {want} (plan {plan:?})", out.u);
        // The plan moves: the test distinguishes the warm point from holding the input.
        assert!((want - u_prev).abs() > 1e-6, "plan[1] = {} equals u_prev = {u_prev}", plan[1]);
    }

    #[test]
    fn infeasible_terminal_equality_uses_the_slack_fallback() {
        // A perturbation far larger than the input range can compensate makes the shared
        // terminal slack infeasible (docs/method.md §5); the per-row fallback must answer.
        let (cfg, mut setup) = dc_motor_config();
        setup.limits.u_min = Some(-1.0);
        setup.limits.u_max = Some(1.0);
        let mut c = Madrpc::new(cfg, setup).unwrap();
        let mut u = 0.0;
        let mut paths = Vec::new();
        for k in 0..40 {
            let y = 50.0 * (k as f64).powi(2) * 0.05;
            let out = c.step(&StepInput { y: Some(y), r: 0.0, u_applied_prev: u, budget: FREE });
            assert!(hard_limits_hold(out.u, u, &setup.limits));
            u = out.u;
            paths.push(out.path);
        }
        assert!(paths.contains(&StepPath::SlackFallback), "{paths:?}");
    }

    /// The DC motor of docs/method.md §7 in fine sub-steps (independent of the controller).
    fn motor_step(x: &mut [f64; 2], u: f64) -> f64 {
        let (k_plant, t_plant, h) = (2.5, 0.9, 0.05 / 100.0);
        for _ in 0..100 {
            *x = [x[0] + h * x[1], x[1] + h * (-x[1] + k_plant * u) / t_plant];
        }
        x[0]
    }

    #[test]
    fn a_swap_continues_the_estimate_and_respects_the_rate_limit() {
        let (cfg, setup) = dc_motor_config();
        let mut old = Madrpc::new(cfg.clone(), setup).unwrap();
        let (mut x, mut y, mut u) = ([0.0f64; 2], 0.0, 0.0);
        for _ in 0..30 {
            u = old.step(&StepInput { y: Some(y), r: 15.0, u_applied_prev: u, budget: FREE }).u;
            y = motor_step(&mut x, u);
        }
        // Mid-transient: the input moves; a new tuning (docs/method.md §9) takes over.
        let tuned = MadrpcConfig { wo: 12.0, gamma: 3.0, lambda: 0.5, p: 30, c: 5, ..cfg.clone() };
        let mut new = Madrpc::new(tuned.clone(), setup).unwrap();
        let h = old.hand_over().unwrap();
        assert_eq!(h.u_prev, u);
        assert!(new.take_over(&h));
        // Independent computation of the first estimate: the new observer's gains, started from
        // the old estimate, updated with y and the applied input.
        let mut eso = crate::rejector::CurrentEso::new(ModifiedPlant::new(setup.ts, cfg.tau, cfg.b0), 12.0).unwrap();
        eso.reset(nalgebra::Vector3::from(h.xh));
        let want = eso.update(y, u);
        let out = new.step(&StepInput { y: Some(y), r: 30.0, u_applied_prev: u, budget: FREE });
        for i in 0..3 {
            assert!((out.xh[i] - want[i]).abs() <= 1e-9 * (1.0 + want[i].abs()), "xh{i}: {} vs {}", out.xh[i], want[i]);
        }
        assert_eq!(out.path, StepPath::Optimal);
        assert!(!out.guard_clamped, "the plan itself must be admissible, not clamped");
        assert!(hard_limits_hold(out.u, u, &setup.limits), "first input {} after {u}", out.u);
        assert!((out.u0 - out.xh[2] / cfg.b0 - out.u).abs() <= 1e-9 * (1.0 + out.u0.abs()));
        // Without the hand-over the new controller would start from rest: a different estimate
        // (so the check above can fail).
        let mut cold = Madrpc::new(tuned, setup).unwrap();
        let cold_out = cold.step(&StepInput { y: Some(y), r: 30.0, u_applied_prev: u, budget: FREE });
        assert!((cold_out.xh[1] - out.xh[1]).abs() > 1e-3, "{:?} vs {:?}", cold_out.xh, out.xh);
        // ... and it keeps respecting the limits on the following steps.
        let mut u = out.u;
        for _ in 0..60 {
            let y = motor_step(&mut x, u);
            let o = new.step(&StepInput { y: Some(y), r: 30.0, u_applied_prev: u, budget: FREE });
            assert!(hard_limits_hold(o.u, u, &setup.limits));
            u = o.u;
        }
    }

    #[test]
    fn hold_applies_the_held_input_and_keeps_observing() {
        let (cfg, setup) = dc_motor_config();
        let mut c = Madrpc::new(cfg, setup).unwrap();
        let (mut x, mut y, mut u) = ([0.0f64; 2], 0.0, 0.0);
        for _ in 0..20 {
            u = c.step(&StepInput { y: Some(y), r: 15.0, u_applied_prev: u, budget: FREE }).u;
            y = motor_step(&mut x, u);
        }
        let held = u;
        let mut eso = c.rejector().eso().clone();
        for _ in 0..10 {
            let want = eso.update(y, u);
            let o = c.hold(&StepInput { y: Some(y), r: 15.0, u_applied_prev: u, budget: FREE }, held);
            assert_eq!((o.u, o.path), (held, StepPath::Hold));
            assert_eq!(o.xh, [want[0], want[1], want[2]]);
            u = o.u;
            y = motor_step(&mut x, u);
        }
        // Resume: the plan restarts from the held input, within the rate limit.
        let o = c.step(&StepInput { y: Some(y), r: 15.0, u_applied_prev: u, budget: FREE });
        assert_eq!(o.path, StepPath::Optimal);
        assert!(hard_limits_hold(o.u, held, &setup.limits) && !o.guard_clamped);
    }

    /// A take-over (docs/method.md §4): after `initialise_at(y, u)` the first input continues
    /// from the applied one. Checked against independent computations: the hold point is the
    /// fixed point of the ESO's prediction (computed here from `a`, `g1`, `g2`), at the
    /// reference the first input is the applied one, and away from it the first step equals that
    /// of a controller built at rest at that operating point (the §4 initial state) and lies
    /// within the rate limit of the applied input.
    #[test]
    fn initialise_at_continues_from_the_applied_input() {
        let (cfg, setup) = dc_motor_config();
        let (du_min, du_max) = (setup.limits.du_min.unwrap(), setup.limits.du_max.unwrap());
        let (y, u) = (12.0, 3.5);
        // the hold point, by hand: xh1' = y + g1 xh3 + b0 g1 u = y, xh2' = g2 xh3 + b0 g2 u = 0
        let m = ModifiedPlant::new(setup.ts, cfg.tau, cfg.b0);
        let xh3 = -cfg.b0 * u;
        assert!((y + m.g2 * 0.0 + m.g1 * xh3 + m.b0 * m.g1 * u - y).abs() < 1e-12);
        assert!((m.a * 0.0 + m.g2 * xh3 + m.b0 * m.g2 * u).abs() < 1e-12);

        // a controller that ran elsewhere first (its state says nothing about this plant)
        let mut c = Madrpc::new(cfg.clone(), setup).unwrap();
        let mut u_prev = 0.0;
        for _ in 0..30 {
            u_prev = c.step(&StepInput { y: Some(0.3), r: 15.0, u_applied_prev: u_prev, budget: FREE }).u;
        }
        c.initialise_at(y, u).unwrap();
        let x = c.rejector().eso().state();
        assert_eq!([x[0], x[1], x[2]], [y, 0.0, xh3]);

        // at the reference, at rest: nothing to do, the first input is the applied one
        let mut at_ref = Madrpc::new(cfg.clone(), setup).unwrap();
        at_ref.initialise_at(y, u).unwrap();
        let out = at_ref.step(&StepInput { y: Some(y), r: y, u_applied_prev: u, budget: FREE });
        assert_eq!(out.path, StepPath::Optimal);
        assert!((out.u - u).abs() < 1e-9, "first input {} vs the applied {u}", out.u);

        // away from the reference: the same first step as a controller started at rest there
        let r = 30.0;
        let out = c.step(&StepInput { y: Some(y), r, u_applied_prev: u, budget: FREE });
        let mut fresh = Madrpc::new(cfg.clone(), LoopSetup { y0: y, u_ss: u, ..setup }).unwrap();
        let want = fresh.step(&StepInput { y: Some(y), r, u_applied_prev: u, budget: FREE });
        assert!((out.u - want.u).abs() < 1e-9, "{} vs {}", out.u, want.u);
        assert!(out.u - u <= du_max + 1e-9 && out.u - u >= du_min - 1e-9, "first input {} leaves the rate limit of {u}", out.u);
        assert!((out.u - u).abs() > 1e-3, "the step must move towards r (the test distinguishes hold from control)");

        // without the initialisation the stale state would answer differently
        let mut stale = Madrpc::new(cfg, setup).unwrap();
        for _ in 0..30 {
            let _ = stale.step(&StepInput { y: Some(0.3), r: 15.0, u_applied_prev: 0.0, budget: FREE });
        }
        let s = stale.step(&StepInput { y: Some(y), r, u_applied_prev: u, budget: FREE });
        assert!((s.u - want.u).abs() > 1e-3, "the test must be able to fail: {} vs {}", s.u, want.u);
        // and a non-finite state is refused
        assert!(fresh.initialise_at(f64::NAN, 0.0).is_err());
    }

    #[test]
    fn rejected_sample_holds_the_input_and_only_predicts() {
        let (cfg, setup) = dc_motor_config();
        let mut c = Madrpc::new(cfg, setup).unwrap();
        let out = c.step(&StepInput { y: Some(0.0), r: 15.0, u_applied_prev: 0.0, budget: FREE });
        let predicted = c.rejector().eso().predict(out.u);
        let out2 = c.step(&StepInput { y: None, r: 15.0, u_applied_prev: out.u, budget: FREE });
        assert_eq!(out2.path, StepPath::RejectedSample);
        assert_eq!(out2.u, out.u);
        for i in 0..3 {
            assert!((out2.xh[i] - predicted[i]).abs() < 1e-12);
        }
        // NaN is treated as a missing measurement.
        let out3 = c.step(&StepInput { y: Some(f64::NAN), r: 15.0, u_applied_prev: out2.u, budget: FREE });
        assert_eq!(out3.path, StepPath::RejectedSample);
    }
}
