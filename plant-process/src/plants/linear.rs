//! Generic linear SISO plant `x' = A x + B (u + d)`, `y = C x` (strictly proper), sampled with an
//! exact zero-order hold: `exp([[A, B], [0, 0]] Ts) = [[Ad, Bd], [0, 1]]` (docs/method.md §7).
//!
//! The plant is re-discretised whenever a parameter changes; the continuous state is kept, so the
//! realisation of a named plant should have physically meaningful states (see `models.rs`).
//! `advance` does no heap allocation: the discrete matrices and a scratch vector are preallocated.

use nalgebra::{DMatrix, DVector};

use super::params::{self, ParamDef};
use shared_types::{Plant, PlantError, PlantEvent};

/// Largest `||[[A, B],[0, 0]] Ts||_1` accepted for the matrix exponential (beyond this the ratio of
/// the sample time to the fastest time constant is absurd and `exp` loses all accuracy).
const MAX_EXP_NORM: f64 = 1e6;

/// Largest state dimension accepted (guards scenario files against absurd orders).
pub const MAX_ORDER: usize = 16;

/// A continuous, strictly proper SISO state-space realisation `x' = A x + B u`, `y = C x`.
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpace {
    pub a: DMatrix<f64>,
    pub b: DVector<f64>,
    pub c: DVector<f64>,
}

impl StateSpace {
    /// Check dimensions and finiteness.
    pub fn new(a: DMatrix<f64>, b: DVector<f64>, c: DVector<f64>) -> Result<Self, String> {
        let n = a.nrows();
        if n == 0 || a.ncols() != n || b.len() != n || c.len() != n {
            return Err(format!("inconsistent dimensions: A {}x{}, B {}, C {}", a.nrows(), a.ncols(), b.len(), c.len()));
        }
        if n > MAX_ORDER {
            return Err(format!("order {n} exceeds the maximum {MAX_ORDER}"));
        }
        if !(a.iter().chain(b.iter()).chain(c.iter()).all(|v| v.is_finite())) {
            return Err("non-finite entry in A, B or C".to_owned());
        }
        Ok(Self { a, b, c })
    }

    /// Controllable canonical realisation of `num(s)/den(s)`, coefficients in descending powers of
    /// `s`. The transfer function must be strictly proper (`deg num < deg den`) with a non-zero
    /// leading denominator coefficient. Leading zeros of `num` are ignored.
    pub fn from_transfer_function(num: &[f64], den: &[f64]) -> Result<Self, String> {
        let first = num.iter().position(|&v| v != 0.0).unwrap_or(num.len());
        let num = &num[first..];
        if den.is_empty() || den[0] == 0.0 || !den[0].is_finite() {
            return Err("denominator must have a finite, non-zero leading coefficient".to_owned());
        }
        let n = den.len() - 1;
        if n == 0 {
            return Err("denominator of degree 0: a static gain is not a dynamic plant".to_owned());
        }
        if num.len() > n {
            return Err(format!("transfer function must be strictly proper (deg num = {} >= deg den = {n})", num.len() - 1));
        }
        let lead = den[0];
        // x = [v, v', ..., v^(n-1)], v^(n) = u - sum a_i v^(i); y = sum b_i v^(i).
        let mut a = DMatrix::zeros(n, n);
        for i in 0..n - 1 {
            a[(i, i + 1)] = 1.0;
        }
        for j in 0..n {
            // den = lead * (s^n + a_{n-1} s^{n-1} + ... + a_0): coefficient of s^j is den[n - j].
            a[(n - 1, j)] = -den[n - j] / lead;
        }
        let mut b = DVector::zeros(n);
        b[n - 1] = 1.0;
        let mut c = DVector::zeros(n);
        for (k, &coef) in num.iter().rev().enumerate() {
            c[k] = coef / lead;
        }
        Self::new(a, b, c)
    }

    /// State dimension.
    pub fn order(&self) -> usize {
        self.a.nrows()
    }

    /// Exact zero-order-hold discretisation `(Ad, Bd)` at sample time `ts`.
    pub fn zoh(&self, ts: f64) -> Result<(DMatrix<f64>, DVector<f64>), String> {
        if !(ts.is_finite() && ts > 0.0) {
            return Err(format!("sample time {ts} must be finite and > 0"));
        }
        let n = self.order();
        let mut m = DMatrix::zeros(n + 1, n + 1);
        m.view_mut((0, 0), (n, n)).copy_from(&(&self.a * ts));
        m.view_mut((0, n), (n, 1)).copy_from(&(&self.b * ts));
        let norm1 = (0..n + 1).map(|j| m.column(j).iter().map(|v| v.abs()).sum::<f64>()).fold(0.0, f64::max);
        if !(norm1.is_finite() && norm1 <= MAX_EXP_NORM) {
            return Err(format!(
                "||[A B; 0 0] Ts||_1 = {norm1:e} exceeds {MAX_EXP_NORM:e}: sample time far too long for the model's time constants"
            ));
        }
        let e = m.exp();
        if !e.iter().all(|v| v.is_finite()) {
            return Err("matrix exponential is not finite".to_owned());
        }
        let ad = e.view((0, 0), (n, n)).into_owned();
        let bd = e.view((0, n), (n, 1)).column(0).into_owned();
        Ok((ad, bd))
    }

    /// Whether `A` is (numerically) singular, i.e. the plant contains an integrator.
    pub fn is_integrating(&self) -> bool {
        let sv = self.a.clone().svd(false, false).singular_values;
        let max = sv.max();
        let min = sv.min();
        max == 0.0 || min <= 1e-12 * max
    }

    /// The equilibrium under the constant input `u`: solves `A x + B u = 0`. For an integrating
    /// plant only `u = 0` has an equilibrium, taken as the zero state.
    pub fn steady_state(&self, u: f64) -> Result<DVector<f64>, String> {
        if !u.is_finite() {
            return Err("u_ss must be finite".to_owned());
        }
        if self.is_integrating() {
            if u == 0.0 {
                return Ok(DVector::zeros(self.order()));
            }
            return Err(format!(
                "the plant is integrating (A is singular): it has no steady state under a non-zero \
                 constant input (u_ss = {u}); use u_ss = 0"
            ));
        }
        let rhs = -&self.b * u;
        let x = self.a.clone().lu().solve(&rhs).ok_or_else(|| "A is singular".to_owned())?;
        if x.iter().all(|v| v.is_finite()) {
            Ok(x)
        } else {
            Err("steady state is not finite".to_owned())
        }
    }

    /// Static gain `-C A^{-1} B` (`None` for an integrating plant).
    pub fn dc_gain(&self) -> Option<f64> {
        if self.is_integrating() {
            return None;
        }
        self.steady_state(1.0).ok().map(|x| self.c.dot(&x))
    }
}

/// Builds the realisation of a parametrised model from its parameter values.
pub type Realise = fn(&[f64]) -> Result<StateSpace, String>;

/// A linear SISO plant with exact ZOH sampling; see the module documentation.
#[derive(Debug, Clone)]
pub struct LinearPlant {
    model: &'static str,
    defs: &'static [ParamDef],
    values: Vec<f64>,
    realise: Option<Realise>,
    ts: f64,
    ss: StateSpace,
    ad: DMatrix<f64>,
    bd: DVector<f64>,
    x: DVector<f64>,
    scratch: DVector<f64>,
    disturbance: f64,
}

fn model_err(model: &'static str, message: String) -> PlantError {
    PlantError::InvalidModel { model, message }
}

impl LinearPlant {
    /// A plant from a fixed realisation (no parameters), in steady state under `u_ss`.
    pub fn from_state_space(model: &'static str, ss: StateSpace, ts: f64, u_ss: f64) -> Result<Self, PlantError> {
        Self::build(model, &[], Vec::new(), None, ss, ts, u_ss)
    }

    /// A plant from `num(s)/den(s)` (descending powers of `s`, strictly proper), model name `transfer_function`.
    pub fn from_transfer_function(num: &[f64], den: &[f64], ts: f64, u_ss: f64) -> Result<Self, PlantError> {
        let ss = StateSpace::from_transfer_function(num, den).map_err(|m| model_err("transfer_function", m))?;
        Self::from_state_space("transfer_function", ss, ts, u_ss)
    }

    /// A parametrised plant: `realise(values)` gives the realisation; parameters named in `defs`
    /// can be changed by events (the plant is then re-discretised, its state kept).
    pub fn with_params(
        model: &'static str,
        defs: &'static [ParamDef],
        values: Vec<f64>,
        realise: Realise,
        ts: f64,
        u_ss: f64,
    ) -> Result<Self, PlantError> {
        assert_eq!(defs.len(), values.len(), "one value per parameter definition");
        params::check_all(model, defs, &values)?;
        let ss = realise(&values).map_err(|m| model_err(model, m))?;
        Self::build(model, defs, values, Some(realise), ss, ts, u_ss)
    }

    fn build(
        model: &'static str,
        defs: &'static [ParamDef],
        values: Vec<f64>,
        realise: Option<Realise>,
        ss: StateSpace,
        ts: f64,
        u_ss: f64,
    ) -> Result<Self, PlantError> {
        if !(ts.is_finite() && ts > 0.0) {
            return Err(PlantError::InvalidParam { model, param: "ts".to_owned(), value: ts, rule: "must be finite and > 0" });
        }
        let (ad, bd) = ss.zoh(ts).map_err(|m| model_err(model, m))?;
        let x = ss.steady_state(u_ss).map_err(|reason| PlantError::NoSteadyState { model, u_ss, reason })?;
        let n = ss.order();
        Ok(Self { model, defs, values, realise, ts, ss, ad, bd, x, scratch: DVector::zeros(n), disturbance: 0.0 })
    }

    /// The continuous realisation currently simulated.
    pub fn continuous(&self) -> &StateSpace {
        &self.ss
    }

    /// The discrete matrices `(Ad, Bd)` currently used.
    pub fn discrete(&self) -> (&DMatrix<f64>, &DVector<f64>) {
        (&self.ad, &self.bd)
    }

    /// Overwrite the state (tests, re-initialisation). Panics on a dimension mismatch.
    pub fn set_state(&mut self, x: &[f64]) {
        assert_eq!(x.len(), self.x.len(), "state dimension");
        self.x.copy_from_slice(x);
    }

    fn set_param(&mut self, i: usize, v: f64) -> Result<(), PlantError> {
        let realise = self.realise.expect("parametrised plant has a realisation");
        let old = self.values[i];
        self.values[i] = v;
        let result = realise(&self.values)
            .and_then(|ss| {
                if ss.order() != self.x.len() {
                    return Err(format!("state dimension changed from {} to {}", self.x.len(), ss.order()));
                }
                let (ad, bd) = ss.zoh(self.ts)?;
                Ok((ss, ad, bd))
            })
            .map_err(|m| model_err(self.model, m));
        match result {
            Ok((ss, ad, bd)) => {
                self.ss = ss;
                self.ad = ad;
                self.bd = bd;
                Ok(())
            }
            Err(e) => {
                self.values[i] = old;
                Err(e)
            }
        }
    }
}

impl Plant for LinearPlant {
    fn model(&self) -> &'static str {
        self.model
    }

    fn ts(&self) -> f64 {
        self.ts
    }

    fn output(&self) -> f64 {
        self.ss.c.dot(&self.x)
    }

    fn advance(&mut self, u: f64) {
        let ue = u + self.disturbance;
        // scratch = Ad x + Bd ue, in place (no allocation), then swap.
        self.scratch.gemv(1.0, &self.ad, &self.x, 0.0);
        self.scratch.axpy(ue, &self.bd, 1.0);
        std::mem::swap(&mut self.x, &mut self.scratch);
    }

    fn apply(&mut self, event: &PlantEvent) -> Result<(), PlantError> {
        match event {
            PlantEvent::InputDisturbance { value } => {
                params::check_disturbance(self.model, *value)?;
                self.disturbance = *value;
                Ok(())
            }
            PlantEvent::SetParam { param, .. } | PlantEvent::ScaleParam { param, .. } => {
                let i = params::index_of(self.model, self.defs, param)?;
                let v = params::new_value(self.model, &self.defs[i], self.values[i], event)?;
                self.set_param(i, v)
            }
            PlantEvent::Marker { .. } => Ok(()),
        }
    }

    fn state(&self) -> &[f64] {
        self.x.as_slice()
    }

    fn param(&self, name: &str) -> Option<f64> {
        self.defs.iter().position(|d| d.name == name).map(|i| self.values[i])
    }

    fn param_names(&self) -> Vec<&'static str> {
        self.defs.iter().map(|d| d.name).collect()
    }

    fn input_disturbance(&self) -> f64 {
        self.disturbance
    }
}
