//! A user's own linear plant from its transfer function, `[plant] model = "transfer_function"`:
//!
//! ```text
//! G(s) = (num[0] s^m + ... + num[m]) / (den[0] s^n + ... + den[n]) * exp(-delay s),   m <= n
//! ```
//!
//! coefficients in descending powers of `s` (as `tf` in MATLAB and python-control). The
//! strictly proper part is realised in controllable canonical form and sampled exactly (ZOH,
//! [`LinearPlant`]); a proper transfer function's direct feedthrough `D = num[0]/den[0]` acts on
//! the input held over the last interval (a sample is read at `k Ts` before `u_k` is applied, so
//! the input in force at that instant is `u_{k-1}`). A dead time that is a multiple of `Ts` is
//! realised exactly by a FIFO of `delay/Ts` held inputs; any other dead time is refused.
//!
//! The plant starts at its steady state under `u_ss` (delay line full of `u_ss`). An integrating
//! plant (`den[n] = 0`) has one only for `u_ss = 0`; its initial output can then be set with
//! `y0` (any output level is an equilibrium under zero input).

use nalgebra::DVector;
use shared_types::{Plant, PlantError, PlantEvent};

use super::linear::{LinearPlant, StateSpace, MAX_ORDER};

/// The model name of this plant.
pub const MODEL: &str = "transfer_function";

/// Largest dead time in samples (bounds the delay line's allocation).
pub const MAX_DELAY_SAMPLES: usize = 100_000;

/// The `[plant]` keys of a transfer-function plant.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct TransferFunctionSpec {
    /// Numerator coefficients, descending powers of `s`.
    pub num: Vec<f64>,
    /// Denominator coefficients, descending powers of `s`; `den[0] != 0`.
    pub den: Vec<f64>,
    /// Input dead time (in the loop's time unit), a multiple of `Ts`; default 0.
    #[serde(default)]
    pub delay: f64,
    /// Initial output of an integrating plant (only with `u_ss = 0`).
    #[serde(default)]
    pub y0: Option<f64>,
}

fn invalid(param: &str, value: f64, rule: &'static str) -> PlantError {
    PlantError::InvalidParam { model: MODEL, param: param.to_owned(), value, rule }
}

impl TransferFunctionSpec {
    /// The rules on the keys: finite coefficients, `den[0] != 0`, `1 <= deg den <= 16`,
    /// `deg num <= deg den` (proper), `delay >= 0` finite and a multiple of `ts` (at most
    /// [`MAX_DELAY_SAMPLES`]); returns the dead time in samples.
    pub fn check(&self, ts: f64) -> Result<usize, PlantError> {
        if self.den.is_empty() {
            return Err(PlantError::InvalidModel { model: MODEL, message: "`den` must not be empty".into() });
        }
        if self.num.is_empty() {
            return Err(PlantError::InvalidModel { model: MODEL, message: "`num` must not be empty".into() });
        }
        for (key, coefs) in [("num", &self.num), ("den", &self.den)] {
            if let Some(&v) = coefs.iter().find(|v| !v.is_finite()) {
                return Err(invalid(key, v, "every coefficient must be finite"));
            }
        }
        if self.den[0] == 0.0 {
            return Err(invalid("den", 0.0, "the leading coefficient den[0] must be non-zero"));
        }
        let n = self.den.len() - 1;
        if n == 0 {
            return Err(invalid("den", self.den[0], "degree 0: a static gain is not a dynamic plant (give at least two coefficients)"));
        }
        if n > MAX_ORDER {
            return Err(invalid("den", n as f64, "degree must be at most 16"));
        }
        let first = self.num.iter().position(|&v| v != 0.0).unwrap_or(self.num.len());
        if self.num.len() - first > n + 1 {
            return Err(invalid("num", (self.num.len() - first - 1) as f64, "must be proper: deg num <= deg den"));
        }
        if first == self.num.len() {
            return Err(invalid("num", 0.0, "an all-zero numerator is no plant"));
        }
        if !(self.delay.is_finite() && self.delay >= 0.0) {
            return Err(invalid("delay", self.delay, "must be finite and >= 0"));
        }
        let samples = self.delay / ts;
        let rounded = samples.round();
        if (samples - rounded).abs() > 1e-9 * rounded.max(1.0) {
            return Err(invalid("delay", self.delay, "must be a multiple of ts (a dead time is realised exactly as whole samples)"));
        }
        if rounded > MAX_DELAY_SAMPLES as f64 {
            return Err(invalid("delay", self.delay, "must be at most 100000 samples"));
        }
        if let Some(y0) = self.y0 {
            if !y0.is_finite() {
                return Err(invalid("y0", y0, "must be finite"));
            }
        }
        Ok(rounded as usize)
    }

    /// `(D, strictly proper numerator)`: `num/den = D + rem/den`.
    fn split_feedthrough(&self) -> (f64, Vec<f64>) {
        let n = self.den.len() - 1;
        let first = self.num.iter().position(|&v| v != 0.0).unwrap_or(self.num.len());
        let num = &self.num[first..];
        if num.len() <= n {
            return (0.0, num.to_vec());
        }
        let d = num[0] / self.den[0];
        let rem: Vec<f64> = (1..=n).map(|i| num[i] - d * self.den[i]).collect();
        (d, rem)
    }
}

/// A transfer-function plant; see the module documentation.
#[derive(Debug, Clone)]
pub struct TransferFunctionPlant {
    inner: LinearPlant,
    feedthrough: f64,
    /// Held inputs not yet in force, oldest at `head`; empty without dead time.
    delay_line: Vec<f64>,
    head: usize,
    /// The input (with the disturbance) in force over the last interval, for the feedthrough.
    in_force: f64,
}

impl TransferFunctionPlant {
    /// Build the plant at sample time `ts`, at rest under `u_ss`.
    pub fn new(spec: &TransferFunctionSpec, ts: f64, u_ss: f64) -> Result<Self, PlantError> {
        let delay = spec.check(ts)?;
        let (feedthrough, rem) = spec.split_feedthrough();
        // An all-zero remainder (a pure gain times a lag-free factor) still needs a state: keep
        // the denominator's dynamics with a zero output map.
        let rem = if rem.iter().all(|&v| v == 0.0) { vec![0.0] } else { rem };
        let ss =
            StateSpace::from_transfer_function(&rem, &spec.den).map_err(|message| PlantError::InvalidModel { model: MODEL, message })?;
        let integrating = ss.is_integrating();
        let mut inner = LinearPlant::from_state_space(MODEL, ss, ts, u_ss)?;
        if let Some(y0) = spec.y0 {
            if !integrating {
                return Err(invalid(
                    "y0",
                    y0,
                    "only an integrating plant (den ending in 0) may set y0: a self-regulating plant starts at its steady state under u_ss",
                ));
            }
            // Under zero input the equilibria of the canonical form are x = [v, 0, .., 0]; its
            // output is c0 v.
            let c0 = inner.continuous().c[0];
            if c0 == 0.0 {
                return Err(invalid(
                    "y0",
                    y0,
                    "this plant's output does not depend on the integrator's level (numerator ends in 0): y0 cannot be set",
                ));
            }
            let mut x = DVector::zeros(inner.continuous().order());
            x[0] = y0 / c0;
            inner.set_state(x.as_slice());
        }
        Ok(Self { inner, feedthrough, delay_line: vec![u_ss; delay], head: 0, in_force: u_ss })
    }

    /// Dead time in samples.
    pub fn delay_samples(&self) -> usize {
        self.delay_line.len()
    }

    /// The sampled realisation of the strictly proper part.
    pub fn linear_part(&self) -> &LinearPlant {
        &self.inner
    }
}

impl Plant for TransferFunctionPlant {
    fn model(&self) -> &'static str {
        MODEL
    }
    fn ts(&self) -> f64 {
        self.inner.ts()
    }
    fn output(&self) -> f64 {
        self.inner.output() + self.feedthrough * self.in_force
    }
    fn advance(&mut self, u: f64) {
        let applied = if self.delay_line.is_empty() {
            u
        } else {
            let oldest = std::mem::replace(&mut self.delay_line[self.head], u);
            self.head = (self.head + 1) % self.delay_line.len();
            oldest
        };
        self.in_force = applied + self.inner.input_disturbance();
        self.inner.advance(applied);
    }
    fn apply(&mut self, event: &PlantEvent) -> Result<(), PlantError> {
        self.inner.apply(event)
    }
    fn state(&self) -> &[f64] {
        self.inner.state()
    }
    fn input_disturbance(&self) -> f64 {
        self.inner.input_disturbance()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(num: &[f64], den: &[f64], delay: f64) -> TransferFunctionSpec {
        TransferFunctionSpec { num: num.to_vec(), den: den.to_vec(), delay, y0: None }
    }

    /// Unit step response of `1/(2 s^2 + 3 s + 1) = 1/((2s+1)(s+1))`:
    /// `y(t) = 1 - 2 e^{-t/2} + e^{-t}` (partial fractions, computed by hand).
    #[test]
    fn step_response_equals_the_closed_form() {
        let mut p = TransferFunctionPlant::new(&spec(&[1.0], &[2.0, 3.0, 1.0], 0.0), 0.1, 0.0).unwrap();
        for k in 0..=100 {
            let t = k as f64 * 0.1;
            let exact = 1.0 - 2.0 * (-t / 2.0).exp() + (-t).exp();
            assert!((p.output() - exact).abs() < 1e-12, "t = {t}: {} vs {exact}", p.output());
            p.advance(1.0);
        }
    }

    #[test]
    fn dead_time_shifts_the_response_by_whole_samples() {
        let mut plain = TransferFunctionPlant::new(&spec(&[1.0], &[2.0, 3.0, 1.0], 0.0), 0.1, 0.0).unwrap();
        let mut delayed = TransferFunctionPlant::new(&spec(&[1.0], &[2.0, 3.0, 1.0], 0.3), 0.1, 0.0).unwrap();
        assert_eq!(delayed.delay_samples(), 3);
        let mut ys = Vec::new();
        for k in 0..60 {
            let u = if k < 30 { 1.0 } else { -0.5 };
            ys.push(plain.output());
            plain.advance(u);
            if k >= 3 {
                assert_eq!(delayed.output(), ys[k - 3], "sample {k}");
            } else {
                assert_eq!(delayed.output(), 0.0);
            }
            delayed.advance(u);
        }
    }

    #[test]
    fn a_proper_plant_feeds_the_held_input_through() {
        // (s + 2)/(s + 1) = 1 + 1/(s + 1): unit step from rest -> y(t) = 1 + (1 - e^{-t}) once the
        // step is in force (after the first interval), 0 at the first sample.
        let mut p = TransferFunctionPlant::new(&spec(&[1.0, 2.0], &[1.0, 1.0], 0.0), 0.1, 0.0).unwrap();
        assert_eq!(p.output(), 0.0);
        for k in 1..=50 {
            p.advance(1.0);
            let t = k as f64 * 0.1;
            assert!((p.output() - (2.0 - (-t).exp())).abs() < 1e-12);
        }
    }

    #[test]
    fn steady_state_and_integrating_initial_output() {
        let p = TransferFunctionPlant::new(&spec(&[3.0], &[1.0, 1.0], 0.0), 0.1, 2.0).unwrap();
        assert!((p.output() - 6.0).abs() < 1e-12);
        let mut s = spec(&[2.0], &[1.0, 1.0, 0.0], 0.0);
        s.y0 = Some(4.0);
        let mut p = TransferFunctionPlant::new(&s, 0.1, 0.0).unwrap();
        assert!((p.output() - 4.0).abs() < 1e-12);
        p.advance(0.0);
        assert!((p.output() - 4.0).abs() < 1e-12, "at rest under zero input");
        assert!(TransferFunctionPlant::new(&spec(&[2.0], &[1.0, 1.0, 0.0], 0.0), 0.1, 1.0).is_err(), "integrating: no steady state");
    }

    #[test]
    fn bad_keys_are_refused_by_name() {
        let param = |s: TransferFunctionSpec| match TransferFunctionPlant::new(&s, 0.1, 0.0).unwrap_err() {
            PlantError::InvalidParam { param, .. } => param,
            e => panic!("{e}"),
        };
        assert_eq!(param(spec(&[1.0], &[0.0, 1.0], 0.0)), "den");
        assert_eq!(param(spec(&[1.0, 2.0, 3.0], &[1.0, 1.0], 0.0)), "num");
        assert_eq!(param(spec(&[f64::NAN], &[1.0, 1.0], 0.0)), "num");
        assert_eq!(param(spec(&[1.0], &[1.0, f64::INFINITY], 0.0)), "den");
        assert_eq!(param(spec(&[1.0], &[1.0, 1.0], 0.25)), "delay");
        assert_eq!(param(spec(&[1.0], &[1.0, 1.0], -0.1)), "delay");
        assert_eq!(param(spec(&[1.0], &[1.0, 1.0], 1e9)), "delay");
        assert_eq!(param(spec(&[1.0], &[5.0], 0.0)), "den");
        assert_eq!(param(TransferFunctionSpec { y0: Some(1.0), ..spec(&[1.0], &[1.0, 1.0], 0.0) }), "y0");
    }
}
