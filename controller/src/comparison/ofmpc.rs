//! Offset-free state-space MPC, the "full model" reference of docs/method.md §6.
//!
//! The controller's model is the plant's own linear model, discretised with an exact zero-order
//! hold at `Ts` (linear plants), or the CSTR linearised at its operating point (our own exact-ZOH
//! linearisation by default, the paper's printed matrices with `linearisation = "paper"`). It is
//! the *nominal* model: a scenario with an uncertain plant names the nominal plant in
//! `[controller.ofmpc.nominal_plant]` (same keys as `[plant]`); without that table the
//! scenario's own plant is the model.
//!
//! Everything is in deviation variables around the operating point `(x_op, u_op = u_ss,
//! y_op = C x_op)`. Offset-free through the augmented model
//!
//! ```text
//! x_{k+1} = A x_k + B (u_k + d_k),   d_{k+1} = d_k,   y = C x
//! ```
//!
//! estimated by a current Luenberger observer on `[x; d]` with its `n + 1` poles the stable
//! roots of `(s/wo)^(2m) = (-1)^(m+1)`, `m = n + 1` (\[54\]), mapped by `z = exp(s Ts)` (\[55\]);
//! gains by Ackermann's formula, verified at start-up on the characteristic polynomial.
//! With `full_state = true` (the DC motor: "full access to the states") the model state is the
//! plant's state, and `d` is estimated from the one-step state residual
//! `d_k = d_{k-1} + l_d B'(x_k - A x_{k-1} - B (u_{k-1} + d_{k-1}))/(B'B)`, `l_d = 1 - exp(-wo Ts)`
//! (the real root `-wo` of the same pattern). When no plant state is supplied in a step (e.g.
//! over IPC) the Luenberger estimate is used instead.
//!
//! The QP is MADRPC's (cost, soft output rows with `xi1`, soft terminal equality, now on `n`
//! extra samples; by default one shared slack for `n <= 2` and one slack per terminal row for `n >= 3`: see [`OfmpcConfig::terminal_slack`]) with the rate/magnitude rows "without compensation": `ur = 0`,
//! `u0_{k-1} = u_{k-1}`; the free response holds the estimated `d` constant over the horizon.
//! The step logic (warm point, slack fallback, hold, guard) is the shared
//! [`mpc_core`](crate::predictive::mpc_core).

use super::linalg::{
    ackermann_current, ackermann_prediction, butterworth_poles, characteristic_polynomial, discretise_poles, discretise_poles_tustin,
    polynomial_distance, polynomial_from_roots,
};
use super::{observer_bandwidth, parse_table, positive};
use crate::config::{validate_loop, BackendKind, ConfigError, LoopSetup};
use crate::control::{Controller, StepInput, StepOutput};
use crate::predictive::mpc_core::{MpcCore, SolverSettings};
use crate::predictive::{PredictionMatrices, TerminalSlack, Weights};
use nalgebra::Complex;
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use shared_types::Limits;

/// Which linear model of the CSTR the OF-MPC uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Linearisation {
    /// Our exact-ZOH linearisation at the operating point (default).
    #[default]
    Own,
    /// The matrices printed in the paper (docs/method.md §7).
    Paper,
}

/// How the OF-MPC's terminal equality is softened (see [`OfmpcConfig::terminal_slack`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TerminalSlackChoice {
    /// `shared` for `n <= 2` terminal rows, `per_row` for `n >= 3` (robust to model mismatch,
    /// weaker disturbance rejection: docs/method.md §6).
    Auto,
    /// One slack for every terminal row: the paper's \[52\] (default).
    #[default]
    Shared,
    /// One slack per terminal row.
    PerRow,
}

/// Where the OF-MPC's disturbance enters its model (see [`OfmpcConfig::disturbance`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DisturbanceEntry {
    /// `x_{k+1} = A x_k + B (u_k + d_k)` (default).
    #[default]
    Input,
    /// `y_k = C x_k + d_k` (the DMC-like output bias as a state of the observer).
    Output,
}

/// Which observer estimates `[x; d]` (see [`OfmpcConfig::observer`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObserverForm {
    /// Current (predictor–corrector): the estimate at `k` uses `y_k` (default).
    #[default]
    Current,
    /// Prediction: the estimate at `k` is `x_{k|k-1}`, corrected with `y_{k-1}`.
    Prediction,
}

/// How the continuous observer poles are mapped to discrete time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoleMap {
    /// `z = exp(s Ts)` (\[55\], default).
    #[default]
    Exp,
    /// `z = (1 + s Ts/2)/(1 - s Ts/2)`.
    Tustin,
}

/// The continuous pole pattern of the observer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolePattern {
    /// The stable roots of `(s/wo)^(2m) = (-1)^(m+1)`, `m = n + 1` (\[54\], default).
    #[default]
    Butterworth,
    /// All `n + 1` poles at `s = -wo` (as the ESOs).
    Repeated,
}

/// How the estimated disturbance enters the prediction over the horizon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DisturbanceHold {
    /// `d` held at its current estimate over the whole horizon (`d_{k+1} = d_k`, default).
    #[default]
    Held,
    /// `d` left out of the prediction: it only corrects the state estimate (no offset-free
    /// mechanism in the prediction; shown for comparison).
    None,
}

/// Which disturbance estimate the full-state mode uses (see [`OfmpcConfig::full_state_disturbance`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FullStateDisturbance {
    /// The augmented observer's `d` (the same observer as without state access; default).
    #[default]
    Observer,
    /// A one-pole filter of the one-step state residual.
    Residual,
}

/// The `[controller.ofmpc]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OfmpcConfig {
    /// Prediction horizon `p` (samples): outputs `y_{k+1} .. y_{k+p}` enter the cost; `p >= c`.
    pub p: usize,
    /// Control horizon `c` (samples), at least the model order `n`.
    pub c: usize,
    /// Weight on the tracking error, as MADRPC's `gamma`; `>= 0`.
    pub gamma: f64,
    /// Weight on the input increments, as MADRPC's `lambda`; `>= 0`, not both 0.
    pub lambda: f64,
    /// Observer bandwidth of the pole pattern \[54\] (rad per time unit), with the `wo` band of
    /// docs/method.md §2.
    pub wo: f64,
    /// Weight of the output-limit slack `xi1`; `> 0`.
    pub eps1: f64,
    /// Weight of the terminal slack(s); `> 0`.
    pub eps2: f64,
    /// Take the model state from the plant (DC motor experiment).
    #[serde(default)]
    pub full_state: bool,
    /// CSTR only: `own` (default) or `paper`.
    #[serde(default)]
    pub linearisation: Linearisation,
    /// The nominal plant the model is built from, with the keys of a `[plant]` table (default:
    /// the loop's plant). Interpreted by whoever supplies the [`LinearModel`] (the plant side).
    #[serde(default)]
    pub nominal_plant: Option<toml::Table>,
    /// Terminal slack of the nominal QP: `shared` (default: the paper's single `xi2`, as the
    /// paper ran it), `per_row` (one slack per terminal row, the always-feasible form of
    /// docs/method.md §5), or `auto` (shared for `n <= 2`, per-row for `n >= 3`). With `n >= 3`
    /// terminal rows of a stable model far out on the horizon, a shared slack turns the `n - 1`
    /// row differences into hard equalities with tiny coefficients: the nominal loop rejects
    /// disturbances faster, but with model mismatch the input bang-bangs (docs/method.md §6).
    #[serde(default)]
    pub terminal_slack: TerminalSlackChoice,
    /// Where the disturbance enters the observer's model: `input` (default) or `output`.
    #[serde(default)]
    pub disturbance: DisturbanceEntry,
    /// `current` (default) or `prediction` observer.
    #[serde(default)]
    pub observer: ObserverForm,
    /// Continuous pole pattern: `butterworth` (\[54\], default) or `repeated`.
    #[serde(default)]
    pub poles: PolePattern,
    /// Mapping of the poles to discrete time: `exp` (\[55\], default) or `tustin`.
    #[serde(default)]
    pub pole_map: PoleMap,
    /// `held` (default): the estimated `d` is held over the horizon; `none`: left out.
    #[serde(default)]
    pub disturbance_hold: DisturbanceHold,
    /// Number of terminal samples of the soft terminal equality (default: the model order `n`,
    /// which pins the whole terminal state; 2 = MADRPC's count).
    #[serde(default)]
    pub terminal_samples: Option<usize>,
    /// Full-state mode only: `observer` (default, the augmented observer's `d`) or `residual`.
    #[serde(default)]
    pub full_state_disturbance: FullStateDisturbance,
    /// Iteration cap of one QP solve (default 200, `>= 1`).
    #[serde(default = "default_max_iter")]
    pub max_iter: u32,
    /// QP backend: `active_set` (default) or `clarabel`.
    #[serde(default)]
    pub backend: BackendKind,
}

fn default_max_iter() -> u32 {
    200
}

impl OfmpcConfig {
    /// Parse a `[controller.ofmpc]` table.
    pub fn from_table(t: &toml::Table) -> Result<Self, ConfigError> {
        parse_table("ofmpc", t)
    }

    /// The rules that need no model: `p >= c`, weights, slack weights, iteration budget and
    /// observer bandwidth (docs/method.md §2, §6). Returns the warnings. (`c >= n`, the model
    /// order, is checked when the controller is built on its model.)
    pub fn validate(&self, setup: &LoopSetup) -> Result<Vec<String>, ConfigError> {
        let mut warnings = Vec::new();
        crate::config::horizon_bounds("ofmpc", self.p, self.c)?;
        if self.p < self.c {
            return Err(ConfigError::new("controller.ofmpc.p", self.p, format!("must be >= c = {}", self.c)));
        }
        for (f, v) in [("gamma", self.gamma), ("lambda", self.lambda)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ConfigError::new(format!("controller.ofmpc.{f}"), v, "must be a finite number >= 0"));
            }
        }
        if self.gamma == 0.0 && self.lambda == 0.0 {
            return Err(ConfigError::new("controller.ofmpc.gamma", self.gamma, "gamma or lambda must be > 0"));
        }
        positive("ofmpc", "eps1", self.eps1)?;
        positive("ofmpc", "eps2", self.eps2)?;
        if self.max_iter == 0 {
            return Err(ConfigError::new("controller.ofmpc.max_iter", self.max_iter, "must be >= 1"));
        }
        observer_bandwidth("ofmpc", self.wo, setup.ts, &mut warnings)?;
        Ok(warnings)
    }
}

/// The controller's discrete linear model with its operating point.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearModel {
    /// State matrix `A` (`n x n`) of the discrete model at the loop's `Ts`, in deviation variables.
    pub a: DMatrix<f64>,
    /// Input vector `B` (length `n`).
    pub b: DVector<f64>,
    /// Output vector `C` (length `n`): `y - y_op = C'(x - x_op)`.
    pub c: DVector<f64>,
    /// Operating-point state `x_op` (absolute units).
    pub x_op: DVector<f64>,
    /// Operating-point input `u_op` (the loop's `u_ss`).
    pub u_op: f64,
    /// Operating-point output `y_op = C' x_op`.
    pub y_op: f64,
    /// Where the model came from (for reports).
    pub source: String,
}

/// A refusal of the model supplied for `controller.ofmpc.nominal_plant` (or the loop's plant).
pub fn model_error(e: impl std::fmt::Display) -> ConfigError {
    ConfigError::new("controller.ofmpc.nominal_plant", "(model)", e.to_string())
}

/// The observer's design choices (docs/method.md §6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ObserverDesign {
    /// Where the estimated disturbance enters the model: the plant input or the output.
    pub disturbance: DisturbanceEntry,
    /// Current (uses `y_k` in the same step) or prediction observer.
    pub form: ObserverForm,
    /// Continuous pole pattern of the `n + 1` observer poles (Butterworth-like \[54\] or repeated).
    pub poles: PolePattern,
    /// How the continuous poles are mapped to discrete time (`exp(s Ts)` \[55\] or Tustin).
    pub pole_map: PoleMap,
}

impl ObserverDesign {
    /// The design a `[controller.ofmpc]` table selects.
    pub fn of(cfg: &OfmpcConfig) -> Self {
        ObserverDesign { disturbance: cfg.disturbance, form: cfg.observer, poles: cfg.poles, pole_map: cfg.pole_map }
    }
}

/// The augmented model `[x; d]` and its observer gain for bandwidth `wo`.
pub struct AugmentedObserver {
    /// `Aa = [[A, B], [0, 1]]`, `(n+1) x (n+1)`: the model with the input disturbance `d` held constant.
    pub aa: DMatrix<f64>,
    /// `Ba = [B; 0]`.
    pub ba: DVector<f64>,
    /// `Ca = [C; 0]`: `y = Ca' [x; d]`.
    pub ca: DVector<f64>,
    /// The current-observer gain `L` (Ackermann's formula).
    pub l: DVector<f64>,
    /// Designed characteristic polynomial of the error matrix (descending, monic).
    pub desired: Vec<f64>,
    /// The design choices the gain was placed with.
    pub design: ObserverDesign,
}

impl AugmentedObserver {
    /// The paper's design: input disturbance, current observer, \[54\] poles mapped by \[55\].
    pub fn new(m: &LinearModel, wo: f64, ts: f64) -> Result<Self, ConfigError> {
        Self::with_design(m, wo, ts, ObserverDesign::default())
    }

    /// Augment `m` with `d` as `design` says, place the `n + 1` poles for `wo` at `ts`, and
    /// compute the gain. Refused, naming `controller.ofmpc.wo`, when `[x; d]` is not observable
    /// from `y` or the error polynomial misses the design.
    pub fn with_design(m: &LinearModel, wo: f64, ts: f64, design: ObserverDesign) -> Result<Self, ConfigError> {
        let n = m.a.nrows();
        let mut aa = DMatrix::zeros(n + 1, n + 1);
        aa.view_mut((0, 0), (n, n)).copy_from(&m.a);
        aa[(n, n)] = 1.0;
        let mut ba = DVector::zeros(n + 1);
        ba.rows_mut(0, n).copy_from(&m.b);
        let mut ca = DVector::zeros(n + 1);
        ca.rows_mut(0, n).copy_from(&m.c);
        match design.disturbance {
            DisturbanceEntry::Input => aa.view_mut((0, n), (n, 1)).copy_from(&m.b),
            DisturbanceEntry::Output => ca[n] = 1.0,
        }
        let s: Vec<Complex<f64>> = match design.poles {
            PolePattern::Butterworth => butterworth_poles(n + 1, wo),
            PolePattern::Repeated => vec![Complex::new(-wo, 0.0); n + 1],
        };
        let z = match design.pole_map {
            PoleMap::Exp => discretise_poles(&s, ts),
            PoleMap::Tustin => discretise_poles_tustin(&s, ts),
        };
        let desired = polynomial_from_roots(&z);
        let l = match design.form {
            ObserverForm::Current => ackermann_current(&aa, &ca, &desired),
            ObserverForm::Prediction => ackermann_prediction(&aa, &ca, &desired),
        }
        .ok_or_else(|| {
            ConfigError::new(
                "controller.ofmpc.wo",
                wo,
                format!("the model augmented with an {:?} disturbance is not observable from y", design.disturbance).to_lowercase(),
            )
        })?;
        let obs = AugmentedObserver { aa, ba, ca, l, desired, design };
        let got = characteristic_polynomial(&obs.error_matrix());
        let dev = polynomial_distance(&got, &obs.desired);
        if !(dev <= 1e-6) {
            return Err(ConfigError::new(
                "controller.ofmpc.wo",
                wo,
                format!("observer gains numerically unreliable: error polynomial off the design by {dev:e}"),
            ));
        }
        Ok(obs)
    }

    /// `Aa - L Ca Aa` (current) or `Aa - L Ca` (prediction).
    pub fn error_matrix(&self) -> DMatrix<f64> {
        match self.design.form {
            ObserverForm::Current => {
                let caa = self.ca.transpose() * &self.aa;
                &self.aa - &self.l * caa
            }
            ObserverForm::Prediction => &self.aa - &self.l * self.ca.transpose(),
        }
    }
}

/// The OF-MPC controller.
pub struct OfMpc {
    cfg: OfmpcConfig,
    model: LinearModel,
    obs: AugmentedObserver,
    /// Estimate `[x; d]` (deviation variables).
    xa: DVector<f64>,
    scratch: DVector<f64>,
    /// Prediction observer: the innovation of the last measured sample (0 if missing).
    last_innov: f64,
    /// Full-state mode: the plant state of this step, the previous one, the `d` estimate.
    plant_x: DVector<f64>,
    has_plant_x: bool,
    x_prev: DVector<f64>,
    has_x_prev: bool,
    scratch_n: DVector<f64>,
    d_full: f64,
    ld: f64,
    x_buf: Vec<f64>,
    core: MpcCore,
    warnings: Vec<String>,
}

fn shift_limits(l: &Limits, u_op: f64, y_op: f64) -> Limits {
    Limits {
        u_min: l.u_min.map(|v| v - u_op),
        u_max: l.u_max.map(|v| v - u_op),
        du_min: l.du_min,
        du_max: l.du_max,
        y_min: l.y_min.map(|v| v - y_op),
        y_max: l.y_max.map(|v| v - y_op),
    }
}

impl OfMpc {
    /// Solve every QP without the vectors' parametrisation (the computation before the active
    /// set's parametric start, bit for bit), as [`Madrpc::without_parametrisation`](crate::Madrpc::without_parametrisation).
    pub fn without_parametrisation(mut self) -> Self {
        self.core.nominal.use_theta = false;
        self.core.fallback.use_theta = false;
        self
    }

    /// Validate the table and build observer and QP on `model`, the discrete linear model of
    /// the nominal plant at the loop's `Ts` around its operating point (supplied by the plant
    /// side: `plant_process::nominal::linear_model`).
    pub fn new(cfg: OfmpcConfig, model: LinearModel, setup: LoopSetup) -> Result<Self, ConfigError> {
        validate_loop(&setup)?;
        let mut warnings = Vec::new();
        let n = model.a.nrows();
        if n == 0 || model.a.ncols() != n || model.b.len() != n || model.c.len() != n || model.x_op.len() != n {
            return Err(model_error(format!(
                "inconsistent model dimensions (A {}x{}, B {}, C {}, x_op {})",
                model.a.nrows(),
                model.a.ncols(),
                model.b.len(),
                model.c.len(),
                model.x_op.len()
            )));
        }
        if !model.a.iter().chain(model.b.iter()).chain(model.c.iter()).chain(model.x_op.iter()).all(|v| v.is_finite()) {
            return Err(model_error("non-finite entry in the model"));
        }
        if cfg.c < n {
            return Err(ConfigError::new("controller.ofmpc.c", cfg.c, format!("must be >= the model order n = {n}")));
        }
        warnings.extend(cfg.validate(&setup)?);
        let obs = AugmentedObserver::with_design(&model, cfg.wo, setup.ts, ObserverDesign::of(&cfg))?;
        let nt = cfg.terminal_samples.unwrap_or(n);
        if nt == 0 || nt > n {
            return Err(ConfigError::new("controller.ofmpc.terminal_samples", nt, format!("must be in 1..={n} (the model order)")));
        }
        let pred = PredictionMatrices::from_state_space(&model.a, &model.b, &model.c, cfg.p, cfg.c, nt);
        let w = Weights { gamma: cfg.gamma, lambda: cfg.lambda, eps1: cfg.eps1, eps2: cfg.eps2 };
        let solver = SolverSettings {
            backend: cfg.backend,
            max_iter: cfg.max_iter,
            table: "controller.ofmpc",
            nominal_slack: match cfg.terminal_slack {
                TerminalSlackChoice::Shared => TerminalSlack::Shared,
                TerminalSlackChoice::PerRow => TerminalSlack::PerRow,
                TerminalSlackChoice::Auto if nt <= 2 => TerminalSlack::Shared,
                TerminalSlackChoice::Auto => TerminalSlack::PerRow,
            },
            fallback_on_numerical_error: true,
            // The map of the model's state to the start point is not well conditioned for every
            // model: the plain start (results unchanged bit for bit), the screen still prunes.
            parametric_start: false,
            cost_from_state: false,
        };
        let limits = shift_limits(&setup.limits, model.u_op, model.y_op);
        let u0 = setup.u_ss - model.u_op;
        let core = MpcCore::new(pred, &w, limits, solver, u0, u0)?;
        let ld = 1.0 - (-cfg.wo * setup.ts).exp();
        Ok(OfMpc {
            xa: DVector::zeros(n + 1),
            scratch: DVector::zeros(n + 1),
            last_innov: 0.0,
            plant_x: DVector::zeros(n),
            has_plant_x: false,
            x_prev: DVector::zeros(n),
            has_x_prev: false,
            scratch_n: DVector::zeros(n),
            d_full: 0.0,
            ld,
            x_buf: vec![0.0; n],
            core,
            warnings,
            obs,
            model,
            cfg,
        })
    }

    /// The nominal linear model the controller was built on.
    pub fn model(&self) -> &LinearModel {
        &self.model
    }
    /// The augmented observer on `[x; d]`.
    pub fn observer(&self) -> &AugmentedObserver {
        &self.obs
    }
    /// Rules of thumb the configuration breaks (not errors), e.g. a fast `wo`.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }
    /// The configuration the controller was built from.
    pub fn config(&self) -> &OfmpcConfig {
        &self.cfg
    }
    /// The estimate `[x; d]` (deviation variables).
    pub fn estimate(&self) -> &DVector<f64> {
        &self.xa
    }
    /// The disturbance estimate used by the last step.
    pub fn disturbance_estimate(&self) -> f64 {
        if self.cfg.full_state && self.has_x_prev && self.cfg.full_state_disturbance == FullStateDisturbance::Residual {
            self.d_full
        } else {
            self.xa[self.x_buf.len()]
        }
    }

    /// Full-state mode: update `d` from the one-step residual of the measured state.
    fn update_full_state_disturbance(&mut self, u_prev: f64) {
        let m = &self.model;
        if self.has_x_prev {
            self.scratch_n.gemv(1.0, &m.a, &self.x_prev, 0.0);
            self.scratch_n.axpy(u_prev + self.d_full, &m.b, 1.0);
            // residual = x_k - (A x_{k-1} + B (u + d))
            let bb = m.b.dot(&m.b);
            let mut br = 0.0;
            for i in 0..self.x_buf.len() {
                br += m.b[i] * (self.plant_x[i] - self.scratch_n[i]);
            }
            if bb > 0.0 {
                self.d_full += self.ld * br / bb;
            }
        }
        self.x_prev.copy_from(&self.plant_x);
        self.has_x_prev = true;
    }
}

impl Controller for OfMpc {
    fn name(&self) -> &'static str {
        "ofmpc"
    }

    fn planned_moves(&self) -> &[f64] {
        &self.core.du0
    }

    fn wants_plant_state(&self) -> bool {
        self.cfg.full_state
    }

    fn set_plant_state(&mut self, x: &[f64]) {
        if x.len() == self.plant_x.len() && x.iter().all(|v| v.is_finite()) {
            for (i, v) in x.iter().enumerate() {
                self.plant_x[i] = v - self.model.x_op[i];
            }
            self.has_plant_x = true;
        }
    }

    fn solver_counts(&self) -> crate::predictive::mpc_core::SolverCounts {
        self.core.counts
    }

    fn step(&mut self, input: &StepInput) -> StepOutput {
        let (u_op, y_op) = (self.model.u_op, self.model.y_op);
        let n = self.x_buf.len();
        let u_prev = if input.u_applied_prev.is_finite() { input.u_applied_prev - u_op } else { self.core.u_prev };
        let y = input.y.filter(|v| v.is_finite()).map(|y| y - y_op);
        // Observer on [x; d]: predict with the applied input, then correct.
        self.scratch.gemv(1.0, &self.obs.aa, &self.xa, 0.0);
        self.scratch.axpy(u_prev, &self.obs.ba, 1.0);
        match self.obs.design.form {
            ObserverForm::Current => {
                // x_{k|k} = xp + L (y_k - Ca xp)
                self.xa.copy_from(&self.scratch);
                if let Some(y) = y {
                    let innov = y - self.obs.ca.dot(&self.scratch);
                    self.xa.axpy(innov, &self.obs.l, 1.0);
                }
            }
            ObserverForm::Prediction => {
                // x_{k|k-1} = Aa x_{k-1|k-2} + Ba u_{k-1} + L (y_{k-1} - Ca x_{k-1|k-2}); y_k waits.
                self.scratch.axpy(self.last_innov, &self.obs.l, 1.0);
                self.xa.copy_from(&self.scratch);
                self.last_innov = y.map_or(0.0, |y| y - self.obs.ca.dot(&self.xa));
            }
        }
        let use_plant = self.cfg.full_state && self.has_plant_x;
        let d = if use_plant {
            self.update_full_state_disturbance(u_prev);
            self.x_buf.copy_from_slice(self.plant_x.as_slice());
            match self.cfg.full_state_disturbance {
                FullStateDisturbance::Residual => self.d_full,
                FullStateDisturbance::Observer => self.xa[n],
            }
        } else {
            self.x_buf.copy_from_slice(&self.xa.as_slice()[..n]);
            self.xa[n]
        };
        self.has_plant_x = false;
        let r = if input.r.is_finite() { input.r - y_op } else { self.model.c.dot(&self.scratch.rows(0, n)) };
        let (d_in, d_out) = match (self.cfg.disturbance_hold, self.obs.design.disturbance) {
            (DisturbanceHold::None, _) => (0.0, 0.0),
            (DisturbanceHold::Held, DisturbanceEntry::Input) => (d, 0.0),
            (DisturbanceHold::Held, DisturbanceEntry::Output) => (0.0, d),
        };
        let out = self.core.step_with_output_offset(&self.x_buf, d_in, d_out, r, u_prev, 0.0, y.is_some(), input.budget);
        let d_y = if self.obs.design.disturbance == DisturbanceEntry::Output { self.xa[n] } else { 0.0 };
        let yhat = self.model.c.dot(&self.xa.rows(0, n)) + d_y + y_op;
        StepOutput {
            u: out.u + u_op,
            u0: f64::NAN,
            xh: [yhat, f64::NAN, d],
            path: out.path,
            qp_iterations: out.iterations,
            cost: out.cost,
            terminal: [out.terminal[0] + y_op, out.terminal[1] + y_op],
            du0_first: self.core.du0[0],
            guard_clamped: out.guard_clamped,
        }
    }
}
