//! The low-order linear models the identification fits (docs/method.md §10.2): the modified
//! plant itself, FOPDT, SOPDT and the integrating IPDT, in deviation variables around the
//! operating point `(u_ss, y0)`, sampled with an exact zero-order hold, and a [`Plant`] that
//! simulates one of them (the closed-loop prediction of §10.4 runs against it).

use nalgebra::{DMatrix, DVector};
use serde::Serialize;
use shared_types::{Plant, PlantError, PlantEvent};

/// A fitted model of the plant, from the deviation `u - u_ss` to the deviation `y - y0`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ModelKind {
    /// The modified plant `b0 / (s (tau s + 1))` (docs/method.md §3), i.e. `K = b0 tau`.
    Modified {
        /// The critical gain `b0` (output units per input unit per time unit squared): the
        /// initial acceleration of the step response per unit input; its sign is the plant's.
        b0: f64,
        /// The lag `tau` (time units).
        tau: f64,
    },
    /// `K e^{-L s} / (T s + 1)`.
    Fopdt {
        /// Static gain `K` (output units per input unit).
        k: f64,
        /// Time constant `T` (time units).
        t1: f64,
    },
    /// `K (1 + z s) e^{-L s} / ((T1 s + 1)(T2 s + 1))`: a lead or, with `z < 0`, the inverse
    /// response of a non-minimum-phase plant.
    Sopdt {
        /// Static gain `K` (output units per input unit).
        k: f64,
        /// The slower time constant `T1` (time units).
        t1: f64,
        /// The faster time constant `T2` (time units); the fit keeps `0 < T2 <= T1`.
        t2: f64,
        /// Time constant `z` of the zero (time units): `z > 0` a lead, `z < 0` an inverse
        /// response, `0` none.
        z: f64,
    },
    /// `K (1 + z s) e^{-L s} / (T^2 s^2 + 2 zeta T s + 1)` with `zeta < 1`: a lightly damped
    /// plant (an oscillatory step response), which SOPDT with real poles cannot describe.
    Underdamped {
        /// Static gain `K` (output units per input unit).
        k: f64,
        /// `T = 1/omega_n` (time units).
        t0: f64,
        /// Damping ratio, in `(0, 1]`.
        zeta: f64,
        /// Time constant `z` of the zero (time units), as in SOPDT.
        z: f64,
    },
    /// `K e^{-L s} / (s (T s + 1))`: integrating, `b0 = K/T`, `tau = T`.
    Ipdt {
        /// Velocity gain `K`: the final slope of the step response per unit input (output
        /// units per input unit per time unit).
        k: f64,
        /// Time constant `T` (time units).
        t1: f64,
    },
}

/// A model with its dead time (a whole number of samples) at the sample time it was fitted at.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FittedModel {
    /// The model without its dead time, in deviation variables.
    pub model: ModelKind,
    /// Dead time in samples.
    pub delay_samples: usize,
}

impl ModelKind {
    /// The name used in reports.
    pub fn name(&self) -> &'static str {
        match self {
            ModelKind::Modified { .. } => "modified",
            ModelKind::Fopdt { .. } => "fopdt",
            ModelKind::Sopdt { .. } => "sopdt",
            ModelKind::Underdamped { .. } => "underdamped",
            ModelKind::Ipdt { .. } => "ipdt",
        }
    }

    /// Whether the model integrates (no steady state under a constant input).
    pub fn integrating(&self) -> bool {
        matches!(self, ModelKind::Modified { .. } | ModelKind::Ipdt { .. })
    }

    /// The steady-state gain (output per input) of a self-regulating model; `None` for an
    /// integrating one.
    pub fn dc_gain(&self) -> Option<f64> {
        if self.integrating() {
            None
        } else {
            Some(self.split().1)
        }
    }

    /// The same shape with unit gain, and the gain.
    fn split(&self) -> (ModelKind, f64) {
        match *self {
            ModelKind::Modified { b0, tau } => (ModelKind::Modified { b0: 1.0, tau }, b0),
            ModelKind::Fopdt { k, t1 } => (ModelKind::Fopdt { k: 1.0, t1 }, k),
            ModelKind::Sopdt { k, t1, t2, z } => (ModelKind::Sopdt { k: 1.0, t1, t2, z }, k),
            ModelKind::Underdamped { k, t0, zeta, z } => (ModelKind::Underdamped { k: 1.0, t0, zeta, z }, k),
            ModelKind::Ipdt { k, t1 } => (ModelKind::Ipdt { k: 1.0, t1 }, k),
        }
    }

    /// Continuous-time `(A, B)`; the output is `C x` with [`ModelKind::output_row`].
    fn continuous(&self) -> (DMatrix<f64>, DVector<f64>) {
        match *self {
            // x = [y, y']: y'' = -y'/tau + b0 u.
            ModelKind::Modified { b0, tau } => {
                (DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, -1.0 / tau]), DVector::from_vec(vec![0.0, b0]))
            }
            ModelKind::Fopdt { k, t1 } => (DMatrix::from_element(1, 1, -1.0 / t1), DVector::from_element(1, k / t1)),
            // x = [y, x2]: x2' = (-x2 + k u)/t1, y' = (-y + x2)/t2.
            ModelKind::Sopdt { k, t1, t2, .. } => {
                (DMatrix::from_row_slice(2, 2, &[-1.0 / t2, 1.0 / t2, 0.0, -1.0 / t1]), DVector::from_vec(vec![0.0, k / t1]))
            }
            // x = [yb, yb']: T^2 yb'' + 2 zeta T yb' + yb = k u.
            ModelKind::Underdamped { k, t0, zeta, .. } => (
                DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -1.0 / (t0 * t0), -2.0 * zeta / t0]),
                DVector::from_vec(vec![0.0, k / (t0 * t0)]),
            ),
            // x = [y, x2]: x2' = (-x2 + k u)/t1, y' = x2.
            ModelKind::Ipdt { k, t1 } => (DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, -1.0 / t1]), DVector::from_vec(vec![0.0, k / t1])),
        }
    }

    /// `C` of `y = C x`: `e_0`, except the zero of SOPDT, `y = yb + z yb'` with
    /// `yb' = (x2 - yb)/T2`.
    pub fn output_row(&self) -> [f64; 2] {
        match *self {
            ModelKind::Sopdt { t2, z, .. } => [1.0 - z / t2, z / t2],
            ModelKind::Underdamped { z, .. } => [1.0, z],
            _ => [1.0, 0.0],
        }
    }

    /// Exact zero-order hold at `ts`: `exp([[A, B], [0, 0]] ts)` (docs/method.md §7 conventions).
    pub fn discretise(&self, ts: f64) -> (DMatrix<f64>, DVector<f64>) {
        let (a, b) = self.continuous();
        let n = a.nrows();
        let mut m = DMatrix::zeros(n + 1, n + 1);
        m.view_mut((0, 0), (n, n)).copy_from(&(a * ts));
        m.view_mut((0, n), (n, 1)).copy_from(&(b * ts));
        let e = m.exp();
        (e.view((0, 0), (n, n)).into_owned(), e.view((0, n), (n, 1)).column(0).into_owned())
    }

    /// The deviation response `y_k - y0` to the input deviations `du_k` (held over `[k, k+1)`),
    /// from rest, without dead time.
    pub fn response(&self, ts: f64, du: &[f64]) -> Vec<f64> {
        let (a, b) = self.discretise(ts);
        let n = a.nrows();
        let mut x = DVector::zeros(n);
        let mut tmp = DVector::zeros(n);
        let cr = self.output_row();
        let mut y = Vec::with_capacity(du.len());
        for &u in du {
            y.push(cr[0] * x[0] + if n > 1 { cr[1] * x[1] } else { 0.0 });
            a.mul_to(&x, &mut tmp);
            tmp.axpy(u, &b, 1.0);
            std::mem::swap(&mut x, &mut tmp);
        }
        y
    }

    /// The unit-gain response (the fitted gain multiplies it), and the gain.
    pub(crate) fn unit_response(&self, ts: f64, du: &[f64]) -> (Vec<f64>, f64) {
        let (shape, gain) = self.split();
        (shape.response(ts, du), gain)
    }

    /// SOPDT without zero, unit gain: its response `yb` and the derivative `yb'` at the samples
    /// (the zero's term: `y = K (yb + z yb')` is linear in `K` and `K z`).
    pub(crate) fn sopdt_bases(t1: f64, t2: f64, ts: f64, du: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let (a, b) = ModelKind::Sopdt { k: 1.0, t1, t2, z: 0.0 }.discretise(ts);
        let mut x = DVector::zeros(2);
        let mut tmp = DVector::zeros(2);
        let (mut y, mut yd) = (Vec::with_capacity(du.len()), Vec::with_capacity(du.len()));
        for &u in du {
            y.push(x[0]);
            yd.push((x[1] - x[0]) / t2);
            a.mul_to(&x, &mut tmp);
            tmp.axpy(u, &b, 1.0);
            std::mem::swap(&mut x, &mut tmp);
        }
        (y, yd)
    }

    /// Underdamped without zero, unit gain: its response `yb` and derivative `yb'` at the
    /// samples (`y = K (yb + z yb')`, linear in `K` and `K z`).
    pub(crate) fn underdamped_bases(t0: f64, zeta: f64, ts: f64, du: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let (a, b) = ModelKind::Underdamped { k: 1.0, t0, zeta, z: 0.0 }.discretise(ts);
        let mut x = DVector::zeros(2);
        let mut tmp = DVector::zeros(2);
        let (mut y, mut yd) = (Vec::with_capacity(du.len()), Vec::with_capacity(du.len()));
        for &u in du {
            y.push(x[0]);
            yd.push(x[1]);
            a.mul_to(&x, &mut tmp);
            tmp.axpy(u, &b, 1.0);
            std::mem::swap(&mut x, &mut tmp);
        }
        (y, yd)
    }

    /// The same model with its gain and time constants scaled (the robustness checks of
    /// docs/method.md §10.3).
    pub fn scaled(&self, gain: f64, lag: f64) -> ModelKind {
        match *self {
            ModelKind::Modified { b0, tau } => ModelKind::Modified { b0: b0 * gain / lag, tau: tau * lag },
            ModelKind::Fopdt { k, t1 } => ModelKind::Fopdt { k: k * gain, t1: t1 * lag },
            ModelKind::Sopdt { k, t1, t2, z } => ModelKind::Sopdt { k: k * gain, t1: t1 * lag, t2: t2 * lag, z: z * lag },
            ModelKind::Underdamped { k, t0, zeta, z } => ModelKind::Underdamped { k: k * gain, t0: t0 * lag, zeta, z: z * lag },
            ModelKind::Ipdt { k, t1 } => ModelKind::Ipdt { k: k * gain, t1: t1 * lag },
        }
    }

    /// The modified-plant parameters `(b0, tau)` this model implies where it is integrating
    /// (exact), `None` for a self-regulating model.
    pub fn modified_plant(&self) -> Option<(f64, f64)> {
        match *self {
            ModelKind::Modified { b0, tau } => Some((b0, tau)),
            ModelKind::Ipdt { k, t1 } => Some((k / t1, t1)),
            _ => None,
        }
    }

    /// Sum of the time constants (the "lag" of the model).
    pub fn lag(&self) -> f64 {
        match *self {
            ModelKind::Modified { tau, .. } => tau,
            ModelKind::Fopdt { t1, .. } => t1,
            ModelKind::Sopdt { t1, t2, z, .. } => t1 + t2 + (-z).max(0.0),
            // The sum of the time constants of a second-order lag, 2 zeta T (= 2T at zeta = 1, as
            // SOPDT with T1 = T2 = T), but at least T/(2 zeta) (equal at zeta = 0.5): a lightly
            // damped plant rings for long, its envelope's time constant is T/zeta.
            ModelKind::Underdamped { t0, zeta, z, .. } => (2.0 * zeta * t0).max(t0 / (2.0 * zeta)) + (-z).max(0.0),
            ModelKind::Ipdt { t1, .. } => t1,
        }
    }
}

impl FittedModel {
    /// The deviation response with the dead time.
    pub fn response(&self, ts: f64, du: &[f64]) -> Vec<f64> {
        let r = self.model.response(ts, du);
        let d = self.delay_samples;
        (0..du.len()).map(|k| if k >= d { r[k - d] } else { 0.0 }).collect()
    }
}

/// A [`Plant`] that simulates a fitted model around `(u_ss, y0)`: the identification's
/// stand-in for the real plant when a tuning is checked in closed loop (docs/method.md §10.4).
/// Input disturbances act on it; parameter changes of a loop file are ignored (the model has
/// none of the real plant's parameters); an optional deterministic measurement noise is added.
pub struct ModelPlant {
    a: DMatrix<f64>,
    b: DVector<f64>,
    c: [f64; 2],
    x: DVector<f64>,
    tmp: DVector<f64>,
    delay: Vec<f64>,
    head: usize,
    ts: f64,
    u_ss: f64,
    y0: f64,
    disturbance: f64,
    noise: Option<(f64, u64)>,
    current_noise: f64,
}

impl ModelPlant {
    /// At rest under `u_ss` with output `y0`.
    pub fn new(m: &FittedModel, ts: f64, u_ss: f64, y0: f64) -> ModelPlant {
        let (a, b) = m.model.discretise(ts);
        let n = a.nrows();
        ModelPlant {
            c: m.model.output_row(),
            a,
            b,
            x: DVector::zeros(n),
            tmp: DVector::zeros(n),
            delay: vec![0.0; m.delay_samples],
            head: 0,
            ts,
            u_ss,
            y0,
            disturbance: 0.0,
            noise: None,
            current_noise: 0.0,
        }
    }

    /// Add white Gaussian measurement noise of standard deviation `std` (deterministic, seeded).
    pub fn with_noise(mut self, std: f64, seed: u64) -> ModelPlant {
        self.noise = Some((std, seed.max(1)));
        self.draw();
        self
    }

    fn draw(&mut self) {
        if let Some((std, ref mut s)) = self.noise {
            self.current_noise = std * gaussian(s);
        }
    }
}

/// A standard normal draw from a xorshift64* state (Box–Muller): deterministic noise for the
/// jitter check and the tests.
pub fn gaussian(state: &mut u64) -> f64 {
    let mut uniform = || {
        *state ^= *state >> 12;
        *state ^= *state << 25;
        *state ^= *state >> 27;
        let v = state.wrapping_mul(0x2545_f491_4f6c_dd1d);
        ((v >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let (u1, u2) = (uniform(), uniform());
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

impl Plant for ModelPlant {
    fn model(&self) -> &'static str {
        "identified"
    }
    fn ts(&self) -> f64 {
        self.ts
    }
    fn output(&self) -> f64 {
        let y = self.c[0] * self.x[0] + if self.x.len() > 1 { self.c[1] * self.x[1] } else { 0.0 };
        self.y0 + y + self.current_noise
    }
    fn advance(&mut self, u: f64) {
        let mut du = u + self.disturbance - self.u_ss;
        if !self.delay.is_empty() {
            let out = self.delay[self.head];
            self.delay[self.head] = du;
            self.head = (self.head + 1) % self.delay.len();
            du = out;
        }
        self.a.mul_to(&self.x, &mut self.tmp);
        self.tmp.axpy(du, &self.b, 1.0);
        std::mem::swap(&mut self.x, &mut self.tmp);
        self.draw();
    }
    fn apply(&mut self, event: &PlantEvent) -> Result<(), PlantError> {
        if let PlantEvent::InputDisturbance { value } = event {
            self.disturbance = *value;
        }
        Ok(())
    }
    fn state(&self) -> &[f64] {
        self.x.as_slice()
    }
    fn input_disturbance(&self) -> f64 {
        self.disturbance
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// FOPDT step response against its closed form `K (1 - e^{-t/T})` (exact at the samples
    /// under ZOH), and the dead time as a pure shift.
    #[test]
    fn fopdt_step_response_is_the_closed_form() {
        let m = FittedModel { model: ModelKind::Fopdt { k: 2.0, t1: 0.7 }, delay_samples: 3 };
        let ts = 0.1;
        let y = m.response(ts, &[1.0; 50]);
        for (k, v) in y.iter().enumerate() {
            let t = (k as f64 - 3.0) * ts;
            let want = if k >= 3 { 2.0 * (1.0 - (-t / 0.7).exp()) } else { 0.0 };
            assert!((v - want).abs() < 1e-12, "k={k}: {v} vs {want}");
        }
    }

    /// The modified plant's step response is `b0 (tau t - tau^2 (1 - e^{-t/tau}))` (docs/method.md §4)
    /// and IPDT with `K = b0 tau`, `T = tau` is the same plant.
    #[test]
    fn modified_plant_and_ipdt_agree_with_the_fopi_formula() {
        let (b0, tau, ts) = (2.8, 0.9, 0.05);
        let a = ModelKind::Modified { b0, tau }.response(ts, &[1.0; 80]);
        let b = ModelKind::Ipdt { k: b0 * tau, t1: tau }.response(ts, &[1.0; 80]);
        for k in 0..80 {
            let t = k as f64 * ts;
            let want = b0 * (tau * t - tau * tau * (1.0 - (-t / tau).exp()));
            assert!((a[k] - want).abs() < 1e-10 && (b[k] - want).abs() < 1e-10);
        }
    }

    /// SOPDT against the two-lag closed form `K (1 - (T1 e^{-t/T1} - T2 e^{-t/T2})/(T1 - T2))`
    /// plus `z` times its derivative (the zero).
    #[test]
    fn sopdt_step_response_is_the_closed_form() {
        let (k, t1, t2, ts) = (1.5, 2.0, 0.5, 0.1);
        let z = -0.7;
        let y = ModelKind::Sopdt { k, t1, t2, z }.response(ts, &[1.0; 100]);
        for (i, v) in y.iter().enumerate() {
            let t = i as f64 * ts;
            let base = k * (1.0 - (t1 * (-t / t1).exp() - t2 * (-t / t2).exp()) / (t1 - t2));
            let slope = k * ((-t / t1).exp() - (-t / t2).exp()) / (t1 - t2);
            assert!((v - (base + z * slope)).abs() < 1e-10, "{i}");
        }
    }

    /// The underdamped model's step response against the closed form
    /// `K (1 - e^{-zeta t/T} (cos wd t + zeta/sqrt(1 - zeta^2) sin wd t))`, `wd = sqrt(1 - zeta^2)/T`,
    /// plus `z` times its derivative `K e^{-zeta t/T} sin(wd t) / (T sqrt(1 - zeta^2))`.
    #[test]
    fn underdamped_step_response_is_the_closed_form() {
        let (k, t0, zeta, z, ts) = (0.8, 0.4, 0.1, 0.3, 0.05);
        let y = ModelKind::Underdamped { k, t0, zeta, z }.response(ts, &[1.0; 200]);
        let q = (1.0 - zeta * zeta).sqrt();
        let wd = q / t0;
        for (i, v) in y.iter().enumerate() {
            let t = i as f64 * ts;
            let env = (-zeta * t / t0).exp();
            let base = k * (1.0 - env * ((wd * t).cos() + zeta / q * (wd * t).sin()));
            let slope = k * env * (wd * t).sin() / (t0 * q);
            assert!((v - (base + z * slope)).abs() < 1e-10, "{i}: {v} vs {}", base + z * slope);
        }
    }

    #[test]
    fn model_plant_follows_the_model_response_with_delay_and_offsets() {
        let m = FittedModel { model: ModelKind::Sopdt { k: 1.5, t1: 2.0, t2: 0.5, z: -0.3 }, delay_samples: 4 };
        let mut p = ModelPlant::new(&m, 0.1, 3.0, 10.0);
        let want = m.response(0.1, &[0.5; 60]);
        for w in want {
            assert!((p.output() - 10.0 - w).abs() < 1e-12);
            p.advance(3.5);
        }
    }
}
