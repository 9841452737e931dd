//! The step logic every constrained MPC of this crate shares (MADRPC, docs/method.md §5/§5a, and the
//! OF-MPC comparison controller, docs/method.md §6): free responses, QP vectors, the constraint-only warm
//! point, the solve within the budget, the slack-variable fallback, the hold plan, the final
//! guard and the re-basing `u0 := u + ur`.
//!
//! A controller gives the model state `x_k`, the compensation `ur_k` (MADRPC: `xh3/b0`; OF-MPC:
//! 0, its rows are "without compensation") and an offset added to `u0_{k-1}` in the free response
//! only (OF-MPC: the estimated input disturbance `dh`, held constant over the horizon; MADRPC: 0).
//!
//! The machinery itself is internal to the crate; its one public item is [`GUARD_TOLERANCE`],
//! the threshold above which a clamp of the final guard is counted (`guard_clamped`).

use super::prediction::PredictionMatrices;
use super::qp::{free_response, free_response_and_error};
use super::warm_point::{admissible_interval, clamp_forward, shift};
use super::{build_backend, MpcQp, QpBackend, QpBudget, QpReport, QpStatus, StepVectors, TerminalSlack, Weights};
use crate::config::{BackendKind, ConfigError};
use crate::control::StepPath;
use shared_types::Limits;

/// A clamp of the final guard larger than this is counted as a defect (docs/method.md §5).
pub const GUARD_TOLERANCE: f64 = 1e-9;

/// Per-variant solver state: the constant QP, its backend and its vector buffers.
pub(crate) struct Variant {
    pub qp: MpcQp,
    pub backend: Box<dyn QpBackend>,
    pub q: Vec<f64>,
    pub b_ineq: Vec<f64>,
    pub b_eq: Vec<f64>,
    pub z: Vec<f64>,
    pub warm: Vec<f64>,
    /// `theta = (r, x, u_in)` of the step (see [`MpcQp::parametric`]).
    theta: Vec<f64>,
    /// Pass `theta` to the backend (`solve_parametric`); off: `solve` on the vectors alone.
    pub use_theta: bool,
    /// The vectors' constant entries are in place (written by the first fill; nothing else
    /// writes these buffers).
    constants_filled: bool,
    /// The backend is the active set (whose clarabel rescues are counted).
    is_active_set: bool,
}

impl Variant {
    fn new(pred: &PredictionMatrices, w: &Weights, limits: &Limits, slack: TerminalSlack, s: &SolverSettings) -> Result<Self, ConfigError> {
        let qp = MpcQp::new(pred, w, limits, slack);
        let mut backend = build_backend(s.backend, &qp.structure, s.max_iter)
            .map_err(|e| ConfigError::new(format!("{}.backend", s.table), s.backend.as_str(), e.to_string()))?;
        backend.set_parametric_start(s.parametric_start);
        backend.set_parametrisation(qp.parametric());
        let (n, mi, me) = (qp.n(), qp.structure.m_ineq(), qp.structure.m_eq());
        let theta = vec![0.0; qp.parametric().m()];
        Ok(Variant {
            qp,
            q: vec![0.0; n],
            b_ineq: vec![0.0; mi],
            b_eq: vec![0.0; me],
            z: vec![0.0; n],
            warm: vec![0.0; n],
            theta,
            use_theta: true,
            constants_filled: false,
            is_active_set: backend.name() == "active_set",
            backend,
        })
    }

    /// Fill the vectors of this variant for a step and solve them within the budget (with the
    /// step's `theta` when the vectors were formed from a known state).
    fn fill_and_solve(&mut self, sv: &StepVectors<'_>, du0: &[f64], budget: QpBudget) -> QpReport {
        self.qp.fill_step_vectors(sv, &mut self.q, &mut self.b_ineq, &mut self.b_eq, !self.constants_filled);
        self.constants_filled = true;
        // The warm point as a full QP point, only for backends that use one.
        let warm = if self.backend.uses_warm_point() {
            self.qp.complete_slacks(du0, &self.b_ineq, &self.b_eq, &mut self.warm);
            Some(&self.warm[..])
        } else {
            None
        };
        if self.use_theta && self.qp.theta(sv, &mut self.theta) {
            self.backend.solve_parametric(&self.theta, &self.q, &self.b_ineq, &self.b_eq, warm, budget, &mut self.z)
        } else {
            self.backend.solve(&self.q, &self.b_ineq, &self.b_eq, warm, budget, &mut self.z)
        }
    }
}

/// Which solver, with which iteration limit, and the scenario table that configured it (for
/// error messages, e.g. `controller.ofmpc`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct SolverSettings {
    pub backend: BackendKind,
    pub max_iter: u32,
    pub table: &'static str,
    /// Terminal slack of the nominal QP (MADRPC: `Shared`, the paper's [52]).
    pub nominal_slack: TerminalSlack,
    /// Also try the per-row QP when the nominal solve fails numerically (not only when it is
    /// infeasible). MADRPC: false (docs/method.md §5a: numerical failure gives the warm point).
    pub fallback_on_numerical_error: bool,
    /// Let the backend form its start point from `theta` ([`QpBackend::set_parametric_start`]).
    /// MADRPC: true (its two-state map is well conditioned: the closed loops agree with the
    /// plain start to 5e-12, `tests/tests/parametric_start.rs`); OF-MPC: false (the map of a
    /// higher-order model's state has large entries that cancel; its results stay the plain
    /// start's, bit for bit).
    pub parametric_start: bool,
    /// Take the cost offset from the state ([`MpcQp::cost_offset_from_state`]) and form the
    /// free response over the horizon only when the vectors read it (output limits): MADRPC
    /// true; OF-MPC false (its traces stay bit for bit).
    pub cost_from_state: bool,
}

/// Solver outcomes the step paths do not show (counted over a run, reported in the audit):
/// reduced-accuracy solutions and infeasibility certificates of clarabel, and numerical failures
/// of the active set that clarabel re-solved.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct SolverCounts {
    /// Solves accepted at reduced accuracy (`AlmostOptimal`).
    pub almost_solved: u64,
    /// Solves reported infeasible at reduced accuracy (`AlmostInfeasible`).
    pub almost_infeasible: u64,
    /// Numerical failures of the active set answered by its clarabel fallback.
    pub numerical_rescues: u64,
}

impl SolverCounts {
    fn count(&mut self, status: QpStatus, variant: &Variant) {
        match status {
            QpStatus::AlmostOptimal => self.almost_solved += 1,
            QpStatus::AlmostInfeasible => self.almost_infeasible += 1,
            _ => {}
        }
        if variant.is_active_set && variant.backend.last_solver() == "clarabel" {
            self.numerical_rescues += 1;
        }
    }
}

/// What one MPC step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct CoreOutput {
    pub u: f64,
    pub u0: f64,
    pub path: StepPath,
    pub iterations: u32,
    pub cost: f64,
    pub terminal: [f64; 2],
    pub guard_clamped: bool,
}

/// What the constraint-only warm point is formed from (the fields of [`MpcCore`] it reads, so
/// that it can be formed while the step's vectors borrow the free responses).
struct WarmPlan<'a> {
    plan_applied: &'a [f64],
    has_plan: bool,
    u0_prev: f64,
    limits: &'a Limits,
}

impl WarmPlan<'_> {
    /// The previous plan's applied inputs shifted by one (or the applied input held), clamped
    /// forward into the hard rows, as MPC moves with the new compensation `ur` (docs/method.md §5a
    /// step 3), into `du0`; `warm_applied` is scratch.
    fn fill(&self, u_prev: f64, ur: f64, warm_applied: &mut [f64], du0: &mut [f64]) {
        warm_applied.copy_from_slice(self.plan_applied);
        if self.has_plan {
            shift(warm_applied);
        } else {
            warm_applied.fill(u_prev);
        }
        clamp_forward(warm_applied, u_prev, self.limits);
        // Back to MPC moves with the new compensation: u0_i = v_i + ur_k.
        du0[0] = warm_applied[0] + ur - self.u0_prev;
        for (d, w) in du0[1..].iter_mut().zip(warm_applied.windows(2)) {
            *d = w[1] - w[0];
        }
    }
}

/// How a step has the cost offset of [`MpcQp::cost_offset`].
#[derive(Debug, Clone, Copy)]
enum Tracking {
    /// The offset itself, from the state.
    Offset(f64),
    /// The free response's tracking error `sum (r - y_free)^2`, to be weighted.
    Error(f64),
}

/// Shared MPC machinery; see the module documentation.
pub(crate) struct MpcCore {
    pub pred: PredictionMatrices,
    pub nominal: Variant,
    pub fallback: Variant,
    limits: Limits,
    fallback_on_numerical_error: bool,
    /// See [`SolverSettings::cost_from_state`].
    pub cost_from_state: bool,
    /// Free response over the horizon (length p), formed by the last step only when
    /// `y_free_formed` (else [`MpcCore::free_response_of_last_step`] forms it).
    pub y_free: Vec<f64>,
    pub y_free_formed: bool,
    /// State and input the last step's free responses were formed from.
    x_last: Vec<f64>,
    u_in_last: f64,
    /// Free terminal response (length n_t).
    pub yt_free: Vec<f64>,
    /// Moves of the plan actually used this step (length c).
    pub du0: Vec<f64>,
    /// Planned applied inputs `v_0 .. v_{c-1}` of the last step (for the warm point).
    pub plan_applied: Vec<f64>,
    has_plan: bool,
    /// Warm-point scratch (applied inputs).
    warm_applied: Vec<f64>,
    pub u0_prev: f64,
    pub u_prev: f64,
    /// Solver outcomes over the run so far.
    pub counts: SolverCounts,
}

impl MpcCore {
    /// Build both QP variants (shared and per-row terminal slack) and their backends, once.
    /// `u_prev` is the input applied before the first sample, `u0_prev` the initial MPC output.
    pub fn new(
        pred: PredictionMatrices,
        w: &Weights,
        limits: Limits,
        s: SolverSettings,
        u_prev: f64,
        u0_prev: f64,
    ) -> Result<Self, ConfigError> {
        let nominal = Variant::new(&pred, w, &limits, s.nominal_slack, &s)?;
        let fallback = Variant::new(&pred, w, &limits, TerminalSlack::PerRow, &s)?;
        let (p, c, nt, nx) = (pred.p, pred.c, pred.n_terminal, pred.order());
        Ok(MpcCore {
            pred,
            nominal,
            fallback,
            limits,
            fallback_on_numerical_error: s.fallback_on_numerical_error,
            cost_from_state: s.cost_from_state,
            y_free: vec![0.0; p],
            y_free_formed: true,
            x_last: vec![0.0; nx],
            u_in_last: 0.0,
            yt_free: vec![0.0; nt],
            du0: vec![0.0; c],
            plan_applied: vec![u_prev; c],
            has_plan: false,
            warm_applied: vec![0.0; c],
            u0_prev,
            u_prev,
            counts: SolverCounts::default(),
        })
    }

    /// Restart at rest under the applied input `u_applied` with `u0 = 0` (the initial-state
    /// convention of docs/method.md §4 at another operating point): no plan, the warm point and
    /// the hold plan continue from `u_applied`.
    pub fn restart_at(&mut self, u_applied: f64) {
        self.du0.fill(0.0);
        self.plan_applied.fill(u_applied);
        self.has_plan = false;
        self.u0_prev = 0.0;
        self.u_prev = u_applied;
    }

    /// The free response over the horizon of the last step (the step forms it only when its
    /// vectors read it): `P x + V u_in` of the step's state, bit for bit what the step would have
    /// formed (no output offset).
    pub fn free_response_of_last_step(&self) -> Vec<f64> {
        if self.y_free_formed {
            return self.y_free.clone();
        }
        let mut y = vec![0.0; self.pred.p];
        free_response(&self.pred.p_mat, &self.pred.v, &self.x_last, self.u_in_last, &mut y);
        y
    }

    /// The echo of the applied input if usable, otherwise our own last output.
    pub fn applied_prev(&self, echo: f64) -> f64 {
        if echo.is_finite() {
            echo
        } else {
            self.u_prev
        }
    }

    /// Fill the constraint-only warm point (docs/method.md §5a step 3) into `self.du0` and
    /// `self.warm_applied` (without a previous plan it is the hold plan).
    fn warm_point(&mut self, u_prev: f64, ur: f64) {
        let plan = WarmPlan { plan_applied: &self.plan_applied, has_plan: self.has_plan, u0_prev: self.u0_prev, limits: &self.limits };
        plan.fill(u_prev, ur, &mut self.warm_applied, &mut self.du0);
    }

    /// Start over from the applied input `u_prev` with compensation `ur` (a bumpless swap or a
    /// held step, docs/method.md §5b): `u0_{k-1} = u_prev + ur`, no previous plan, so the next
    /// warm point is the hold plan and the rate rows are relative to `u_prev`.
    pub fn rebase(&mut self, u_prev: f64, ur: f64) {
        self.u_prev = u_prev;
        self.u0_prev = u_prev + ur;
        self.plan_applied.fill(u_prev);
        self.du0.fill(0.0);
        self.has_plan = false;
    }

    /// The hold plan: `u_k = u_{k-1}`, no further moves.
    pub fn hold_plan(&mut self, u_prev: f64, ur: f64) {
        self.du0.fill(0.0);
        self.du0[0] = u_prev + ur - self.u0_prev;
    }

    fn terminal_prediction(&self) -> [f64; 2] {
        let mut yt = [f64::NAN; 2];
        let nt = self.pred.n_terminal;
        // Gt is column-major (n_t x c): column j holds the coefficients of du0_j; the sum runs
        // over j in order, as yt_free_i + sum_j Gt_ij du0_j.
        let gt = self.pred.gt.as_slice();
        for (i, y) in yt.iter_mut().enumerate().take(nt) {
            let mut acc = self.yt_free[i];
            for (col, d) in gt.chunks_exact(nt).zip(&self.du0) {
                acc += col[i] * d;
            }
            *y = acc;
        }
        yt
    }

    /// One MPC step (docs/method.md §5a steps 2–5). `measured = false` is a rejected or missing sample:
    /// the input is held. Allocation-free.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        x: &[f64],
        free_input_offset: f64,
        r: f64,
        u_prev: f64,
        ur: f64,
        measured: bool,
        budget: QpBudget,
    ) -> CoreOutput {
        self.step_with_output_offset(x, free_input_offset, 0.0, r, u_prev, ur, measured, budget)
    }

    /// [`MpcCore::step`] with an offset added to every predicted output, held over the horizon
    /// (OF-MPC's output-disturbance model, docs/method.md §6). With `output_offset = 0` it is
    /// exactly `step`.
    #[allow(clippy::too_many_arguments)]
    pub fn step_with_output_offset(
        &mut self,
        x: &[f64],
        free_input_offset: f64,
        output_offset: f64,
        r: f64,
        u_prev: f64,
        ur: f64,
        measured: bool,
        budget: QpBudget,
    ) -> CoreOutput {
        let c = self.pred.c;
        let u_in = self.u0_prev + free_input_offset;
        let has_output_offset = output_offset != 0.0;
        self.x_last.copy_from_slice(x);
        self.u_in_last = u_in;
        // The cost offset: from the state when the vectors need no free response over the
        // horizon (no output limits), else the free response's tracking error summed while it
        // is formed (unless an output offset is added afterwards).
        let needs_free = self.nominal.qp.reads_free_response(&StepVectors {
            y_free: &[],
            yt_free: &[],
            r,
            u0_prev: self.u0_prev,
            u_applied_prev: u_prev,
            ur,
            state: if has_output_offset { None } else { Some((x, u_in)) },
        });
        let mut tracking = None;
        if !has_output_offset && !needs_free && self.cost_from_state {
            tracking = self.nominal.qp.cost_offset_from_state(r, x, u_in).map(Tracking::Offset);
        }
        self.y_free_formed = tracking.is_none();
        if has_output_offset {
            free_response(&self.pred.p_mat, &self.pred.v, x, u_in, &mut self.y_free);
        } else if tracking.is_none() {
            tracking = Some(Tracking::Error(free_response_and_error(&self.pred.p_mat, &self.pred.v, x, u_in, r, &mut self.y_free)));
        }
        free_response(&self.pred.pt, &self.pred.vt, x, u_in, &mut self.yt_free);
        if has_output_offset {
            self.y_free.iter_mut().chain(self.yt_free.iter_mut()).for_each(|y| *y += output_offset);
        }

        let mut iterations = 0;
        let mut cost = f64::NAN;
        let path;
        if !measured {
            // Rejected or missing sample: the observer only predicted; hold the input.
            self.hold_plan(u_prev, ur);
            path = StepPath::RejectedSample;
        } else {
            // 3. Constraint-only warm point (also the answer of last resort): formed before the
            // solve only for a backend that starts from it, else only when no solution came.
            let had_plan = self.has_plan;
            let mut warm_formed = false;
            if self.nominal.backend.uses_warm_point() {
                self.warm_point(u_prev, ur);
                warm_formed = true;
            }
            // 2. Vectors of the nominal QP.
            let sv = StepVectors {
                y_free: &self.y_free,
                yt_free: &self.yt_free,
                r,
                u0_prev: self.u0_prev,
                u_applied_prev: u_prev,
                ur,
                // The (r, x, u_in) map of q knows no output offset: use the free response then.
                state: if has_output_offset { None } else { Some((x, u_in)) },
            };
            let nom = &mut self.nominal;
            let offset = match tracking {
                Some(Tracking::Offset(o)) => o,
                Some(Tracking::Error(e)) => nom.qp.cost_offset_from_error(e),
                None => nom.qp.cost_offset(&sv),
            };
            // 4. Solve within the budget.
            let rep = nom.fill_and_solve(&sv, &self.du0, budget);
            iterations += rep.iterations;
            self.counts.count(rep.status, nom);
            let try_fallback = rep.status.is_infeasible() || (rep.status == QpStatus::NumericalError && self.fallback_on_numerical_error);
            if !rep.status.has_solution() && !warm_formed {
                let plan =
                    WarmPlan { plan_applied: &self.plan_applied, has_plan: self.has_plan, u0_prev: self.u0_prev, limits: &self.limits };
                plan.fill(u_prev, ur, &mut self.warm_applied, &mut self.du0);
            }
            path = if rep.status.has_solution() {
                self.du0.copy_from_slice(&nom.z[..c]);
                cost = rep.objective + offset;
                StepPath::Optimal
            } else if try_fallback {
                // Slack-variable fallback: one terminal slack per row, always feasible.
                let fb = &mut self.fallback;
                let rep = fb.fill_and_solve(&sv, &self.du0, budget);
                iterations += rep.iterations;
                self.counts.count(rep.status, fb);
                if rep.status.has_solution() {
                    self.du0.copy_from_slice(&fb.z[..c]);
                    cost = rep.objective + offset;
                    StepPath::SlackFallback
                } else if had_plan {
                    StepPath::WarmPoint
                } else {
                    StepPath::Hold
                }
            } else if had_plan {
                StepPath::WarmPoint
            } else {
                StepPath::Hold
            };
            if self.du0.iter().any(|v| !v.is_finite()) {
                self.hold_plan(u_prev, ur);
            }
        }

        // 5. Applied input, final guard (counted), re-base u0 so that u = u0 - ur holds.
        let mut u0 = self.u0_prev + self.du0[0];
        let u_planned = u0 - ur;
        let (lo, hi) = admissible_interval(u_prev, &self.limits);
        let mut u = if u_planned.is_finite() { u_planned.clamp(lo, hi) } else { u_prev.clamp(lo, hi) };
        let guard_clamped = !((u - u_planned).abs() <= GUARD_TOLERANCE);
        if !u.is_finite() {
            u = self.u_prev;
        }
        u0 = u + ur;
        let terminal = if matches!(path, StepPath::Optimal | StepPath::SlackFallback) { self.terminal_prediction() } else { [f64::NAN; 2] };
        // Store the planned applied inputs for the next warm point (first entry = applied u).
        let mut acc = self.u0_prev;
        for i in 0..c {
            acc += self.du0[i];
            self.plan_applied[i] = acc - ur;
        }
        self.plan_applied[0] = u;
        self.du0[0] = u0 - self.u0_prev;
        self.has_plan = true;
        self.u0_prev = u0;
        self.u_prev = u;
        CoreOutput { u, u0, path, iterations, cost, terminal, guard_clamped }
    }
}
