//! Linear ADRC (docs/method.md §6, \[13\]–\[17\]): the plant is taken as a second-order integrator chain
//! `y'' = b0 u + f`, a current ESO estimates `[y, y', f]` with a triple pole `zL = exp(-wo Ts)`,
//! and the law \[17\] `u = (wc^2 (r - xh1) - 2 wc xh2 - xh3)/b0` is limited to the rate, then the
//! magnitude bounds. The ESO is fed the input actually applied (after limiting), so the limits
//! cause no windup.
//!
//! Discretisation: the integrator chain is discretised exactly with zero-order hold
//! (`A_L`, `B_L` below); the ESO is of the current (predictor–corrector) type, like MADRPC's.

use super::linalg::{characteristic_polynomial, polynomial_distance};
use super::{observer_bandwidth, parse_table, positive};
use crate::config::{validate_loop, ConfigError, LoopSetup};
use crate::control::{Controller, StepInput, StepOutput, StepPath};
use crate::predictive::warm_point::admissible_interval;
use nalgebra::{DMatrix, Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// The `[controller.ladrc]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LadrcConfig {
    /// Nominal critical gain of the integrator chain.
    pub b0: f64,
    /// ESO bandwidth (triple pole at `exp(-wo Ts)`).
    pub wo: f64,
    /// Controller bandwidth (closed-loop double pole at `-wc`).
    pub wc: f64,
}

impl LadrcConfig {
    /// Parse a `[controller.ladrc]` table; unknown and missing keys are refused.
    pub fn from_table(t: &toml::Table) -> Result<Self, ConfigError> {
        parse_table("ladrc", t)
    }
}

/// The LADRC controller.
#[derive(Debug, Clone)]
pub struct Ladrc {
    cfg: LadrcConfig,
    setup: LoopSetup,
    a: Matrix3<f64>,
    b: Vector3<f64>,
    l: Vector3<f64>,
    xh: Vector3<f64>,
    u_prev: f64,
    warnings: Vec<String>,
}

/// ESO gains of docs/method.md §6 for the triple pole `zL`.
pub fn ladrc_gains(ts: f64, zl: f64) -> Vector3<f64> {
    Vector3::new(1.0 - zl.powi(3), 3.0 * (1.0 - zl).powi(2) * (1.0 + zl) / (2.0 * ts), (1.0 - zl).powi(3) / (ts * ts))
}

impl Ladrc {
    /// Validate (the loop rules, `b0` finite and `!= 0`, the `wo` band of docs/method.md §2,
    /// `wc > 0`) and build the ESO, starting at `[y0, 0, -b0 u_ss]`. Refused, naming
    /// `controller.ladrc.wo`, when the error polynomial is not `(z - zL)^3` to 1e-9.
    pub fn new(cfg: LadrcConfig, setup: LoopSetup) -> Result<Self, ConfigError> {
        validate_loop(&setup)?;
        let mut warnings = Vec::new();
        if !(cfg.b0.is_finite() && cfg.b0 != 0.0) {
            return Err(ConfigError::new("controller.ladrc.b0", cfg.b0, "must be finite and != 0 (its sign is the plant gain's)"));
        }
        observer_bandwidth("ladrc", cfg.wo, setup.ts, &mut warnings)?;
        positive("ladrc", "wc", cfg.wc)?;
        let ts = setup.ts;
        let a = Matrix3::new(1.0, ts, ts * ts / 2.0, 0.0, 1.0, ts, 0.0, 0.0, 1.0);
        let b = Vector3::new(ts * ts / 2.0, ts, 0.0) * cfg.b0;
        let zl = (-cfg.wo * ts).exp();
        let l = ladrc_gains(ts, zl);
        let c = Ladrc { a, b, l, xh: Vector3::new(setup.y0, 0.0, -cfg.b0 * setup.u_ss), u_prev: setup.u_ss, setup, cfg, warnings };
        // Start-up check: the error matrix has the designed triple pole.
        let got = characteristic_polynomial(&c.error_matrix());
        let want = [1.0, -3.0 * zl, 3.0 * zl * zl, -zl.powi(3)];
        let dev = polynomial_distance(&got, &want);
        let tol = 1e-9 * (1.0 + l.amax() * ts * ts);
        if !(dev <= tol) {
            return Err(ConfigError::new(
                "controller.ladrc.wo",
                c.cfg.wo,
                format!("ESO gains numerically unreliable: characteristic polynomial off (z - zL)^3 by {dev:e}"),
            ));
        }
        Ok(c)
    }

    /// The observer error matrix `A_L - l C_L A_L` (current form).
    pub fn error_matrix(&self) -> DMatrix<f64> {
        let ca = self.a.row(0).into_owned();
        let e = self.a - self.l * ca;
        DMatrix::from_fn(3, 3, |i, j| e[(i, j)])
    }
    /// The ESO gains `[l1, l2, l3]` of docs/method.md §6.
    pub fn gains(&self) -> Vector3<f64> {
        self.l
    }
    /// Rules of thumb the configuration breaks (not errors), e.g. a fast `wo`.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }
    /// The ESO estimate `[xh1, xh2, xh3]` of `[y, y', f]` after the last step.
    pub fn state(&self) -> Vector3<f64> {
        self.xh
    }
}

impl Controller for Ladrc {
    fn name(&self) -> &'static str {
        "ladrc"
    }

    /// The ESO at the hold point `[y, 0, -b0 u_applied]` (as the initial state, docs/method.md §4).
    fn initialise_at(&mut self, y: f64, u_applied: f64) -> Result<(), &'static str> {
        if !(y.is_finite() && u_applied.is_finite()) {
            return Err("the plant's state is not finite");
        }
        self.xh = Vector3::new(y, 0.0, -self.cfg.b0 * u_applied);
        self.u_prev = u_applied;
        Ok(())
    }

    fn step(&mut self, input: &StepInput) -> StepOutput {
        let u_prev = if input.u_applied_prev.is_finite() { input.u_applied_prev } else { self.u_prev };
        let xp = self.a * self.xh + self.b * u_prev;
        let y = input.y.filter(|v| v.is_finite());
        self.xh = match y {
            Some(y) => xp + self.l * (y - xp[0]),
            None => xp,
        };
        let xh = self.xh;
        let (lo, hi) = admissible_interval(u_prev, &self.setup.limits);
        let (u, path) = match y {
            Some(_) => {
                let r = if input.r.is_finite() { input.r } else { xh[0] };
                let wc = self.cfg.wc;
                let law = (wc * wc * (r - xh[0]) - 2.0 * wc * xh[1] - xh[2]) / self.cfg.b0;
                // Rate, then magnitude (admissible_interval intersects both; magnitude wins).
                (if law.is_finite() { law.clamp(lo, hi) } else { u_prev.clamp(lo, hi) }, StepPath::Law)
            }
            None => (u_prev.clamp(lo, hi), StepPath::RejectedSample),
        };
        self.u_prev = u;
        StepOutput::law(u, path, [xh[0], xh[1], xh[2]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::Limits;

    fn setup(ts: f64) -> LoopSetup {
        let limits = Limits { u_min: Some(-5.0), u_max: Some(5.0), du_min: Some(-1.0), du_max: Some(1.0), ..Default::default() };
        LoopSetup { ts, limits, u_ss: 0.0, y0: 0.0 }
    }

    #[test]
    fn error_matrix_has_the_designed_triple_pole() {
        for &(ts, b0, wo, wc) in &[(0.1, 25.68, 23.2, 2.32), (0.1, 10.37, 9.6, 0.96), (0.083, 3.0, 15.0, 10.0), (0.05, 1.0, 1.0, 1.0)] {
            let c = Ladrc::new(LadrcConfig { b0, wo, wc }, setup(ts)).unwrap();
            let zl = (-wo * ts).exp();
            let got = characteristic_polynomial(&c.error_matrix());
            let want = [1.0, -3.0 * zl, 3.0 * zl * zl, -zl.powi(3)];
            assert!(polynomial_distance(&got, &want) < 1e-12, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn refuses_bad_fields_by_name() {
        let bad = |cfg: LadrcConfig| Ladrc::new(cfg, setup(0.1)).unwrap_err().field;
        assert_eq!(bad(LadrcConfig { b0: 0.0, wo: 1.0, wc: 1.0 }), "controller.ladrc.b0");
        assert_eq!(bad(LadrcConfig { b0: 1.0, wo: -1.0, wc: 1.0 }), "controller.ladrc.wo");
        assert_eq!(bad(LadrcConfig { b0: 1.0, wo: 100.0, wc: 1.0 }), "controller.ladrc.wo");
        assert_eq!(bad(LadrcConfig { b0: 1.0, wo: 1.0, wc: 0.0 }), "controller.ladrc.wc");
        let t: toml::Table = toml::from_str("b0 = 1\nwo = 1\nwc = 1\nextra = 2").unwrap();
        assert!(LadrcConfig::from_table(&t).unwrap_err().to_string().contains("extra"));
    }

    #[test]
    fn law_is_rate_then_magnitude_limited_and_the_eso_sees_the_applied_input() {
        let mut c = Ladrc::new(LadrcConfig { b0: 1.0, wo: 5.0, wc: 5.0 }, setup(0.1)).unwrap();
        let budget = crate::predictive::QpBudget { max_iter: 1, deadline: None };
        let mut u = 0.0;
        for _ in 0..10 {
            let out = c.step(&StepInput { y: Some(0.0), r: 100.0, u_applied_prev: u, budget });
            assert!((out.u - u).abs() <= 1.0 + 1e-12 && out.u.abs() <= 5.0 + 1e-12);
            assert_eq!(out.path, StepPath::Law);
            u = out.u;
        }
        assert_eq!(u, 5.0);
        // The plant applied something else than our last output (e.g. it held an older input):
        // the ESO must be predicted with the applied input, and the rate window centred on it.
        let (ts, b0) = (0.1, 1.0);
        let a = Matrix3::new(1.0, ts, ts * ts / 2.0, 0.0, 1.0, ts, 0.0, 0.0, 1.0);
        let b = Vector3::new(ts * ts / 2.0, ts, 0.0) * b0;
        let xh_before = c.state();
        let applied = u - 3.5;
        let y = 0.3;
        let out = c.step(&StepInput { y: Some(y), r: 100.0, u_applied_prev: applied, budget });
        let xp = a * xh_before + b * applied;
        let want = xp + c.gains() * (y - xp[0]);
        assert!((c.state() - want).amax() <= 1e-12 * (1.0 + want.amax()), "{:?} vs {want:?}", c.state());
        let xp_last_output = a * xh_before + b * u;
        let not_want = xp_last_output + c.gains() * (y - xp_last_output[0]);
        assert!((want - not_want).amax() > 1e-3, "the test must distinguish the two inputs");
        assert!((out.u - applied).abs() <= 1.0 + 1e-12, "rate window around the applied input: {} vs {applied}", out.u);
    }
}
