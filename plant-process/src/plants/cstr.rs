//! The CSTR benchmark of docs/method.md §7 ([56]–[57]), time in minutes, states `[CA, T]`, input the
//! coolant flow `q`, output `CA`:
//!
//! ```text
//! CA' = F/V (CAf - CA) - k0 CA exp(-E/(R T))
//! T'  = F/V (Tf - T) - (dH k0 CA / (rho Cp)) exp(-E/(R T))
//!       + q (rho_c Cpc / (rho Cp V)) (1 - exp(-UA/(q rho_c Cpc))) (Tc - T)
//! ```
//!
//! Integrated over each sample with an adaptive Dormand–Prince 5(4) (tolerances `rtol`, `atol`)
//! with the input held. A coolant flow cannot be negative: the plant uses `max(q + d, 0)` (and the
//! heat-removal term tends to 0 as `q -> 0+`). No heap allocation in `advance`.

use super::params::{self, def, ParamDef, Rule};
use super::rk::{Dopri5, RkStats};
use shared_types::{Plant, PlantError, PlantEvent};

/// Parameters of the CSTR (docs/method.md §7), with the paper's values as defaults (so a scenario may just
/// say `model = "cstr"`). Units: mol/L, L, 1/min, K, cal/mol, g/L, cal/(g K), cal/(min K), L/min.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CstrParams {
    pub caf: f64,
    pub v: f64,
    pub k0: f64,
    pub e_over_r: f64,
    pub dh: f64,
    pub rho: f64,
    pub cp: f64,
    pub rho_c: f64,
    pub cp_c: f64,
    pub ua: f64,
    pub f: f64,
    pub tf: f64,
    pub tc: f64,
    /// Relative tolerance of the adaptive integrator (default `1e-10`).
    pub rtol: f64,
    /// Absolute tolerance of the adaptive integrator (default `1e-12`, same units as the states).
    pub atol: f64,
}

impl Default for CstrParams {
    fn default() -> Self {
        Self {
            caf: 1.0,
            v: 100.0,
            k0: 7.2e10,
            e_over_r: 1e4,
            dh: -2e5,
            rho: 1e3,
            cp: 1.0,
            rho_c: 1e3,
            cp_c: 1.0,
            ua: 7e5,
            f: 100.0,
            tf: 350.0,
            tc: 350.0,
            rtol: 1e-10,
            atol: 1e-12,
        }
    }
}

/// The CSTR model printed in the paper (docs/method.md §7), deviation variables `[CA, T]`, input `q`.
pub const PAPER_CSTR_A: [[f64; 2]; 2] = [[0.2248, -0.00342], [133.3, 1.501]];
/// Input column of the paper's printed CSTR model.
pub const PAPER_CSTR_B: [f64; 2] = [1.3071e-4, -0.0926];

/// Event-settable parameters of the CSTR (and their rules).
pub const CSTR_PARAMS: &[ParamDef] = &[
    def("caf", Rule::NonNegative),
    def("v", Rule::Positive),
    def("k0", Rule::Positive),
    def("e_over_r", Rule::Positive),
    def("dh", Rule::Finite),
    def("rho", Rule::Positive),
    def("cp", Rule::Positive),
    def("rho_c", Rule::Positive),
    def("cp_c", Rule::Positive),
    def("ua", Rule::Positive),
    def("f", Rule::Positive),
    def("tf", Rule::Positive),
    def("tc", Rule::Positive),
    def("rtol", Rule::Positive),
    def("atol", Rule::Positive),
];

const MODEL: &str = "cstr";

impl CstrParams {
    /// The value of a named parameter.
    pub fn get(&self, name: &str) -> Option<f64> {
        let mut p = self.clone();
        p.get_mut(name).map(|v| *v)
    }

    fn get_mut(&mut self, name: &str) -> Option<&mut f64> {
        Some(match name {
            "caf" => &mut self.caf,
            "v" => &mut self.v,
            "k0" => &mut self.k0,
            "e_over_r" => &mut self.e_over_r,
            "dh" => &mut self.dh,
            "rho" => &mut self.rho,
            "cp" => &mut self.cp,
            "rho_c" => &mut self.rho_c,
            "cp_c" => &mut self.cp_c,
            "ua" => &mut self.ua,
            "f" => &mut self.f,
            "tf" => &mut self.tf,
            "tc" => &mut self.tc,
            "rtol" => &mut self.rtol,
            "atol" => &mut self.atol,
            _ => return None,
        })
    }

    /// Check every parameter against its rule; `rtol` must also be `>= 1e-14` (below that the
    /// integrator cannot meet it in double precision).
    pub fn validate(&self) -> Result<(), PlantError> {
        for d in CSTR_PARAMS {
            params::check(MODEL, d, self.get(d.name).expect("every CSTR_PARAMS entry is a field"))?;
        }
        if self.rtol < 1e-14 {
            return Err(PlantError::InvalidParam {
                model: MODEL,
                param: "rtol".to_owned(),
                value: self.rtol,
                rule: "must be >= 1e-14 (double precision)",
            });
        }
        Ok(())
    }

    /// Heat-removal coefficient `h(q) = q (rho_c Cpc/(rho Cp V)) (1 - exp(-UA/(q rho_c Cpc)))`
    /// (`0` for `q <= 0`).
    pub fn coolant_coefficient(&self, q: f64) -> f64 {
        if q <= 0.0 {
            return 0.0;
        }
        let rc = self.rho_c * self.cp_c;
        q * rc / (self.rho * self.cp * self.v) * (1.0 - (-self.ua / (q * rc)).exp())
    }

    /// `dh(q)/dq`.
    pub fn coolant_coefficient_dq(&self, q: f64) -> f64 {
        if q <= 0.0 {
            return 0.0;
        }
        let rc = self.rho_c * self.cp_c;
        let a = self.ua / rc;
        let e = (-a / q).exp();
        rc / (self.rho * self.cp * self.v) * (1.0 - e - a / q * e)
    }

    /// The right-hand side `[CA', T']` at state `x` with heat-removal coefficient `hq`.
    #[inline]
    pub fn rhs_h(&self, x: &[f64; 2], hq: f64) -> [f64; 2] {
        let (ca, t) = (x[0], x[1]);
        let dil = self.f / self.v;
        let r = self.k0 * (-self.e_over_r / t).exp();
        [dil * (self.caf - ca) - r * ca, dil * (self.tf - t) - self.dh * r * ca / (self.rho * self.cp) + hq * (self.tc - t)]
    }

    /// The right-hand side `[CA', T']` under coolant flow `q`.
    pub fn rhs(&self, x: &[f64; 2], q: f64) -> [f64; 2] {
        self.rhs_h(x, self.coolant_coefficient(q))
    }

    /// Jacobian `d rhs / d x` (row-major) and `d rhs / d q` at `(x, q)`.
    pub fn jacobian(&self, x: &[f64; 2], q: f64) -> ([[f64; 2]; 2], [f64; 2]) {
        let (ca, t) = (x[0], x[1]);
        let dil = self.f / self.v;
        let r = self.k0 * (-self.e_over_r / t).exp();
        let dr_dt = r * self.e_over_r / (t * t);
        let rc = self.rho * self.cp;
        let hq = self.coolant_coefficient(q);
        let j = [[-dil - r, -dr_dt * ca], [-self.dh * r / rc, -dil - self.dh * dr_dt * ca / rc - hq]];
        let jq = [0.0, self.coolant_coefficient_dq(q) * (self.tc - t)];
        (j, jq)
    }
}

/// A steady state of the CSTR and its local stability.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CstrSteadyState {
    /// `[CA, T]`.
    pub x: [f64; 2],
    /// The ODE right-hand side at `x` (should be ~0).
    pub residual: [f64; 2],
    /// Jacobian at `x`.
    pub jacobian: [[f64; 2]; 2],
    /// Eigenvalues of the Jacobian as `(re, im)` pairs.
    pub eigenvalues: [(f64, f64); 2],
    /// Both eigenvalues in the open left half-plane.
    pub stable: bool,
    /// Newton iterations used.
    pub iterations: usize,
}

/// Default Newton starting point: the high-temperature, high-conversion branch of docs/method.md §7.
pub const HIGH_TEMPERATURE_GUESS: [f64; 2] = [0.1, 439.0];

/// Solve `rhs(x, q) = 0` by damped Newton from `guess`.
pub fn steady_state_from(p: &CstrParams, q: f64, guess: [f64; 2]) -> Result<CstrSteadyState, String> {
    if !q.is_finite() {
        return Err(format!("coolant flow {q} must be finite"));
    }
    // Residuals scaled so both equations weigh alike (CA ~ 0.1 mol/L, T ~ 100 K).
    let scale = [p.caf.abs().max(1e-3), p.tf.abs().max(1.0)];
    let norm = |r: &[f64; 2]| ((r[0] / scale[0]).powi(2) + (r[1] / scale[1]).powi(2)).sqrt();
    let mut x = guess;
    let mut r = p.rhs(&x, q);
    for it in 1..=100 {
        let (j, _) = p.jacobian(&x, q);
        let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
        if !(det.is_finite() && det != 0.0) {
            return Err(format!("singular Jacobian at CA = {}, T = {}", x[0], x[1]));
        }
        let dx = [-(j[1][1] * r[0] - j[0][1] * r[1]) / det, -(-j[1][0] * r[0] + j[0][0] * r[1]) / det];
        let n0 = norm(&r);
        let mut lambda = 1.0;
        let (xn, rn) = loop {
            let xn = [x[0] + lambda * dx[0], x[1] + lambda * dx[1]];
            let rn = p.rhs(&xn, q);
            if xn[1] > 0.0 && rn.iter().all(|v| v.is_finite()) && norm(&rn) <= n0 || lambda < 1e-6 {
                break (xn, rn);
            }
            lambda *= 0.5;
        };
        let step = (dx[0] / scale[0]).abs().max((dx[1] / scale[1]).abs()) * lambda;
        x = xn;
        r = rn;
        if !(x.iter().all(|v| v.is_finite()) && x[1] > 0.0) {
            return Err("Newton iteration diverged".to_owned());
        }
        if step < 1e-15 || norm(&r) < 1e-15 {
            let (j, _) = p.jacobian(&x, q);
            let tr = j[0][0] + j[1][1];
            let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
            let disc = tr * tr / 4.0 - det;
            let eigenvalues = if disc >= 0.0 {
                let s = disc.sqrt();
                [(tr / 2.0 - s, 0.0), (tr / 2.0 + s, 0.0)]
            } else {
                let s = (-disc).sqrt();
                [(tr / 2.0, -s), (tr / 2.0, s)]
            };
            return Ok(CstrSteadyState { x, residual: r, jacobian: j, eigenvalues, stable: tr < 0.0 && det > 0.0, iterations: it });
        }
    }
    Err("Newton iteration did not converge in 100 iterations".to_owned())
}

/// The high-temperature steady state under coolant flow `q` (Newton from
/// [`HIGH_TEMPERATURE_GUESS`]).
pub fn steady_state(p: &CstrParams, q: f64) -> Result<CstrSteadyState, String> {
    steady_state_from(p, q, HIGH_TEMPERATURE_GUESS)
}

/// Exact-ZOH discretisation at sample time `ts` of the CSTR linearised at `(x, q)` (deviation
/// variables, states `[CA, T]`, input `q`): returns `(Ad, Bd)` with `Ad` row-major. For comparison
/// with the OF-MPC model printed in docs/method.md §7.
pub fn linearise_zoh(p: &CstrParams, x: &[f64; 2], q: f64, ts: f64) -> Result<([[f64; 2]; 2], [f64; 2]), String> {
    use nalgebra::{DMatrix, DVector};
    let (j, jq) = p.jacobian(x, q);
    let a = DMatrix::from_row_slice(2, 2, &[j[0][0], j[0][1], j[1][0], j[1][1]]);
    let b = DVector::from_column_slice(&jq);
    let c = DVector::from_column_slice(&[1.0, 0.0]);
    let ss = super::linear::StateSpace::new(a, b, c)?;
    let (ad, bd) = ss.zoh(ts)?;
    Ok(([[ad[(0, 0)], ad[(0, 1)]], [ad[(1, 0)], ad[(1, 1)]]], [bd[0], bd[1]]))
}

/// The CSTR plant (model `cstr`).
#[derive(Debug, Clone)]
pub struct Cstr {
    p: CstrParams,
    ts: f64,
    x: [f64; 2],
    disturbance: f64,
    rk: Dopri5,
    initial: CstrSteadyState,
}

impl Cstr {
    /// The CSTR in its high-temperature steady state under `u_ss`.
    pub fn new(p: CstrParams, ts: f64, u_ss: f64) -> Result<Self, PlantError> {
        p.validate()?;
        if !(ts.is_finite() && ts > 0.0) {
            return Err(PlantError::InvalidParam { model: MODEL, param: "ts".to_owned(), value: ts, rule: "must be finite and > 0" });
        }
        let ss = steady_state(&p, u_ss).map_err(|reason| PlantError::NoSteadyState { model: MODEL, u_ss, reason })?;
        let tol = 1e-9 * (1.0 + ss.x[0].abs().max(ss.x[1].abs()));
        if ss.residual.iter().any(|r| r.abs() > tol) {
            return Err(PlantError::NoSteadyState { model: MODEL, u_ss, reason: format!("Newton residual {:?} too large", ss.residual) });
        }
        let rk = Dopri5::new(p.rtol, p.atol);
        Ok(Self { p, ts, x: ss.x, disturbance: 0.0, rk, initial: ss })
    }

    /// The steady state the plant started from (with its Jacobian eigenvalues).
    pub fn initial_steady_state(&self) -> &CstrSteadyState {
        &self.initial
    }

    /// The current parameters.
    pub fn params(&self) -> &CstrParams {
        &self.p
    }

    /// Integrator counters since construction.
    pub fn integrator_stats(&self) -> RkStats {
        self.rk.stats
    }

    /// Overwrite the state `[CA, T]`.
    pub fn set_state(&mut self, x: [f64; 2]) {
        self.x = x;
    }
}

impl Plant for Cstr {
    fn model(&self) -> &'static str {
        MODEL
    }

    fn ts(&self) -> f64 {
        self.ts
    }

    fn output(&self) -> f64 {
        self.x[0]
    }

    fn advance(&mut self, u: f64) {
        let q = u + self.disturbance;
        // Negative flow is impossible; NaN is propagated (not clamped) so the fault stays visible.
        let q = if q < 0.0 { 0.0 } else { q };
        let hq = self.p.coolant_coefficient(q);
        let p = &self.p;
        self.rk.integrate(|x| p.rhs_h(x, hq), &mut self.x, self.ts);
    }

    fn apply(&mut self, event: &PlantEvent) -> Result<(), PlantError> {
        match event {
            PlantEvent::InputDisturbance { value } => {
                params::check_disturbance(MODEL, *value)?;
                self.disturbance = *value;
                Ok(())
            }
            PlantEvent::SetParam { param, .. } | PlantEvent::ScaleParam { param, .. } => {
                let i = params::index_of(MODEL, CSTR_PARAMS, param)?;
                let d = &CSTR_PARAMS[i];
                let old = self.p.get(d.name).expect("known parameter");
                let v = params::new_value(MODEL, d, old, event)?;
                let mut np = self.p.clone();
                *np.get_mut(d.name).expect("known parameter") = v;
                np.validate()?;
                self.rk.rtol = np.rtol;
                self.rk.atol = np.atol;
                self.p = np;
                Ok(())
            }
            PlantEvent::Marker { .. } => Ok(()),
        }
    }

    fn state(&self) -> &[f64] {
        &self.x
    }

    fn param(&self, name: &str) -> Option<f64> {
        self.p.get(name)
    }

    fn param_names(&self) -> Vec<&'static str> {
        CSTR_PARAMS.iter().map(|d| d.name).collect()
    }

    fn input_disturbance(&self) -> f64 {
        self.disturbance
    }
}
