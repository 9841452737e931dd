//! The SIMC-tuned PID of the DC motor experiment (docs/method.md §6).
//!
//! Series form `Kc (1 + 1/(TI s)) (TD s + 1)` converted to parallel gains
//! `Kp = Kc (1 + TD/TI)`, `Ki = Kc/TI`, `Kd = Kc TD`; the derivative acts on the measurement
//! through a first-order filter of time constant `Tf = TD/N`. Discretised at `Ts` with backward
//! Euler:
//!
//! ```text
//! I_k = I_{k-1} + Ki Ts e_k                        (only when integrating does not deepen saturation)
//! D_k = (Tf D_{k-1} - Kd (y_k - y_{k-1})) / (Tf + Ts)
//! u_k = sat(Kp e_k + I_k + D_k),   |u| within the magnitude limits only
//! ```
//!
//! Anti-windup by conditional integration: the integral is frozen at a sample where the
//! unsaturated output is beyond a magnitude limit and the error pushes further into it. There is
//! deliberately no rate limiter (the paper shows the PID exceeding the rate limit): the audit
//! reports the rate violations of this controller, they are expected.

use super::{parse_table, positive};
use crate::config::{validate_loop, ConfigError, LoopSetup};
use crate::control::{Controller, StepInput, StepOutput, StepPath};
use serde::{Deserialize, Serialize};

/// The `[controller.pid]` table (series-form SIMC parameters).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidConfig {
    /// Controller gain `Kc` of the series form; finite, `!= 0`.
    pub kc: f64,
    /// Integral time `TI` (time unit of the scenario); `> 0`.
    pub ti: f64,
    /// Derivative time `TD` (time unit of the scenario); `>= 0`.
    pub td: f64,
    /// Derivative filter ratio: `Tf = TD / N`.
    pub n: f64,
}

impl PidConfig {
    /// Parse a `[controller.pid]` table; unknown and missing keys are refused.
    pub fn from_table(t: &toml::Table) -> Result<Self, ConfigError> {
        parse_table("pid", t)
    }
    /// Parallel gains `(Kp, Ki, Kd)` of the series form.
    pub fn parallel(&self) -> (f64, f64, f64) {
        (self.kc * (1.0 + self.td / self.ti), self.kc / self.ti, self.kc * self.td)
    }
}

/// The PID controller.
#[derive(Debug, Clone)]
pub struct Pid {
    cfg: PidConfig,
    setup: LoopSetup,
    kp: f64,
    ki: f64,
    kd: f64,
    tf: f64,
    integral: f64,
    deriv: f64,
    y_prev: f64,
}

impl Pid {
    /// Validate (the loop rules, `kc != 0`, `ti > 0`, `td >= 0`, `n > 0`) and convert to the
    /// parallel gains; the integral starts at `u_ss` (bumpless start).
    pub fn new(cfg: PidConfig, setup: LoopSetup) -> Result<Self, ConfigError> {
        validate_loop(&setup)?;
        if !(cfg.kc.is_finite() && cfg.kc != 0.0) {
            return Err(ConfigError::new("controller.pid.kc", cfg.kc, "must be finite and != 0"));
        }
        positive("pid", "ti", cfg.ti)?;
        if !(cfg.td.is_finite() && cfg.td >= 0.0) {
            return Err(ConfigError::new("controller.pid.td", cfg.td, "must be a finite number >= 0"));
        }
        positive("pid", "n", cfg.n)?;
        let (kp, ki, kd) = cfg.parallel();
        let tf = cfg.td / cfg.n;
        // Bumpless start: the integral carries the initial input.
        Ok(Pid { kp, ki, kd, tf, integral: setup.u_ss, deriv: 0.0, y_prev: setup.y0, setup, cfg })
    }
    /// The configuration the controller was built from.
    pub fn config(&self) -> &PidConfig {
        &self.cfg
    }
}

impl Controller for Pid {
    fn name(&self) -> &'static str {
        "pid"
    }

    fn step(&mut self, input: &StepInput) -> StepOutput {
        let l = &self.setup.limits;
        let (u_min, u_max) = (l.bounds().u_min, l.bounds().u_max);
        let u_hold = if input.u_applied_prev.is_finite() { input.u_applied_prev } else { self.integral };
        let Some(y) = input.y.filter(|v| v.is_finite()) else {
            return out(u_hold.clamp(u_min, u_max), StepPath::RejectedSample);
        };
        let r = if input.r.is_finite() { input.r } else { y };
        let e = r - y;
        let ts = self.setup.ts;
        let deriv = if self.tf + ts > 0.0 { (self.tf * self.deriv - self.kd * (y - self.y_prev)) / (self.tf + ts) } else { 0.0 };
        let integral = self.integral + self.ki * ts * e;
        let v = self.kp * e + integral + deriv;
        // Conditional integration: freeze the integral when saturated and pushed further.
        let winding = (v > u_max && e > 0.0) || (v < u_min && e < 0.0);
        if !winding {
            self.integral = integral;
        }
        self.deriv = deriv;
        self.y_prev = y;
        let v = self.kp * e + self.integral + deriv;
        let u = if v.is_finite() { v.clamp(u_min, u_max) } else { u_hold.clamp(u_min, u_max) };
        out(u, StepPath::Law)
    }
}

fn out(u: f64, path: StepPath) -> StepOutput {
    StepOutput::law(u, path, [f64::NAN; 3])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::predictive::QpBudget;
    use shared_types::Limits;

    #[test]
    fn series_to_parallel_and_limits() {
        let cfg = PidConfig { kc: 1.6, ti: 1.0, td: 0.9, n: 10.0 };
        let (kp, ki, kd) = cfg.parallel();
        assert!((kp - 1.6 * 1.9).abs() < 1e-12 && (ki - 1.6).abs() < 1e-12 && (kd - 1.44).abs() < 1e-12);
        let limits = Limits { u_min: Some(-24.0), u_max: Some(24.0), du_min: Some(-5.0), du_max: Some(5.0), ..Default::default() };
        let mut pid = Pid::new(cfg, LoopSetup { ts: 0.05, limits, u_ss: 0.0, y0: 0.0 }).unwrap();
        let b = QpBudget { max_iter: 1, deadline: None };
        // A 15-degree step saturates the magnitude at once (and jumps far beyond the rate limit).
        let o = pid.step(&StepInput { y: Some(0.0), r: 15.0, u_applied_prev: 0.0, budget: b });
        assert_eq!(o.u, 24.0);
        // Held in saturation, the integral does not wind up.
        for _ in 0..100 {
            pid.step(&StepInput { y: Some(0.0), r: 15.0, u_applied_prev: 24.0, budget: b });
        }
        assert!(pid.integral.abs() < 1e-12, "integral wound up to {}", pid.integral);
    }

    #[test]
    fn refuses_bad_fields_by_name() {
        let s = LoopSetup { ts: 0.05, limits: Limits::default(), u_ss: 0.0, y0: 0.0 };
        assert_eq!(Pid::new(PidConfig { kc: 0.0, ti: 1.0, td: 0.9, n: 10.0 }, s).unwrap_err().field, "controller.pid.kc");
        assert_eq!(Pid::new(PidConfig { kc: 1.0, ti: 0.0, td: 0.9, n: 10.0 }, s).unwrap_err().field, "controller.pid.ti");
        assert_eq!(Pid::new(PidConfig { kc: 1.0, ti: 1.0, td: -1.0, n: 10.0 }, s).unwrap_err().field, "controller.pid.td");
        assert_eq!(Pid::new(PidConfig { kc: 1.0, ti: 1.0, td: 1.0, n: 0.0 }, s).unwrap_err().field, "controller.pid.n");
    }
}
