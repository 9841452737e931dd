//! Configuration of the MADRPC controller (docs/method.md §2) and its start-up validation.
//!
//! Every rule of docs/method.md §2 and the paper's stability Conditions 1–5 is checked before anything
//! runs; a violation is refused with a [`ConfigError`] naming the field, the value and the rule.

use serde::{Deserialize, Serialize};
use shared_types::Limits;

/// A refused configuration value: which key, what value, which rule (docs/method.md §2).
///
/// Displays as ``invalid configuration: `controller.madrpc.p` = 8: must be >= c = 9 (Condition: p >= c)``.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid configuration: `{field}` = {value}: {rule}")]
pub struct ConfigError {
    /// The refused key, spelled as in the loop file: `ts`, `u_ss`, `limits.du_min`,
    /// `controller.madrpc.p`, … (a whole table, e.g. `controller.ofmpc`, when it does not parse).
    pub field: String,
    /// The refused value as text; `(table)`, `(missing)` or `(model)` when a whole table or the
    /// OF-MPC's model is at fault rather than one number.
    pub value: String,
    /// The rule the value breaks, e.g. `must be >= c = 9 (Condition: p >= c)`.
    pub rule: String,
}

impl ConfigError {
    /// A refusal of `field` = `value` by `rule`. Floating-point values are printed readably
    /// (`1e-300`, not three hundred digits: [`shared_types::number::readable`]).
    pub fn new(field: impl Into<String>, value: impl ConfigValue, rule: impl Into<String>) -> Self {
        ConfigError { field: field.into(), value: value.render(), rule: rule.into() }
    }
}

/// A value as a refusal prints it.
pub trait ConfigValue {
    /// The value as the refusal prints it.
    fn render(&self) -> String;
}

impl ConfigValue for f64 {
    fn render(&self) -> String {
        shared_types::number::readable(*self)
    }
}

macro_rules! display_value {
    ($($t:ty),*) => {$(
        impl ConfigValue for $t {
            fn render(&self) -> String {
                self.to_string()
            }
        }
    )*};
}
display_value!(usize, u64, u32, i64, i32, bool, String, &str, &String);

/// Largest prediction horizon `p` (samples) of the MPC controllers (MADRPC, OF-MPC): the paper
/// uses 29–85; the bound keeps the prediction matrices (`p x c`) and the QP small.
pub const MAX_P: usize = 2000;
/// Largest control horizon `c` (samples): the QP has `c + 2` variables, its Hessian `(c+2)^2`.
pub const MAX_C: usize = 200;

/// Refuse a horizon above its bound (before anything is allocated for it).
pub fn horizon_bounds(table: &str, p: usize, c: usize) -> Result<(), ConfigError> {
    if c > MAX_C {
        return Err(ConfigError::new(format!("controller.{table}.c"), c, format!("must be <= {MAX_C} (the control horizon's bound)")));
    }
    if p > MAX_P {
        return Err(ConfigError::new(format!("controller.{table}.p"), p, format!("must be <= {MAX_P} (the prediction horizon's bound)")));
    }
    Ok(())
}

/// Bytes an MPC controller with horizons `p`, `c` and a model of order `n` may hold, an upper
/// estimate: the prediction matrices (`P`, `V`, `Yt` and their products, `p x (c + n + 2)`
/// each), the constraint rows (magnitude, rate and output rows, `(4c + 2p + 2n) x (c + 2)`, kept
/// in the dense active-set backend and in clarabel's sparse copy), the Hessian and its factor
/// (`(c + 2)^2` each) and the per-step vectors, with a factor 2 for the solvers' workspaces.
pub fn mpc_memory_estimate(p: usize, c: usize, n: usize) -> u64 {
    let (p, c, n) = (p as u64, c as u64, n as u64);
    let nz = c + 2;
    let rows = 4 * c + 2 * p + 2 * n + 8;
    let words = 6 * p * (c + n + 2) + 3 * rows * nz + 6 * nz * nz + 16 * (rows + p + nz);
    2 * 8 * words + 64 * 1024
}

/// Which QP backend solves the MPC problem.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackendKind {
    /// Clarabel interior point (sparse, general).
    Clarabel,
    /// Dense Goldfarb–Idnani dual active set over the constant Hessian, warm-started from the
    /// previous active set; falls back to clarabel on numerical failure. The default: faster
    /// than clarabel on every built-in scenario at every percentile (`madrpc bench step`).
    #[default]
    ActiveSet,
}

impl std::str::FromStr for BackendKind {
    type Err = String;
    /// `active_set` or `clarabel`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        BackendKind::ALL
            .into_iter()
            .find(|b| b.as_str() == s)
            .ok_or_else(|| format!("unknown QP backend {s:?} (expected `active_set` or `clarabel`)"))
    }
}

impl BackendKind {
    /// The name used in `[controller.madrpc] backend = …`, by `--backend` and in reports:
    /// `clarabel` or `active_set` (the inverse of [`str::parse`]).
    pub fn as_str(self) -> &'static str {
        match self {
            BackendKind::Clarabel => "clarabel",
            BackendKind::ActiveSet => "active_set",
        }
    }

    /// Every backend, in the order reports list them.
    pub const ALL: [BackendKind; 2] = [BackendKind::Clarabel, BackendKind::ActiveSet];

    /// Select this backend in a scenario's `[controller.madrpc]` table (the `--backend` command
    /// line override). Returns false when the scenario has no such table.
    pub fn apply_to(self, scenario: &mut shared_types::Scenario) -> bool {
        match scenario.controller.get_mut("madrpc") {
            Some(t) => {
                t.insert("backend".to_owned(), toml::Value::String(self.as_str().to_owned()));
                true
            }
            None => false,
        }
    }
}

/// The `[controller.madrpc]` table of a scenario: the MADRPC tuning of docs/method.md §2.
///
/// Unknown keys and missing required keys are refused by [`MadrpcConfig::from_table`]; the
/// values are checked against the loop by [`MadrpcConfig::validate`] (and by [`Madrpc::new`](crate::Madrpc::new)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MadrpcConfig {
    /// Apparent time constant `tau` of the modified plant `y'' = -y'/tau + b0 u0` (time unit of
    /// the scenario); finite, `> 0` (docs/method.md §1, §3).
    pub tau: f64,
    /// Nominal critical gain `b0 = K/tau`, `K` the ramp slope per unit input; its sign is the
    /// plant gain's; finite, `!= 0` (docs/method.md §9.4 on finding it).
    pub b0: f64,
    /// ESO bandwidth `wo` (rad per time unit): the observer's triple pole is `zo = exp(-wo Ts)`.
    /// Refused above `2π/Ts`, warned about above a fifth of it (docs/method.md §2, §9.5).
    pub wo: f64,
    /// Prediction horizon `p` (samples): outputs `y_{k+1} .. y_{k+p}` enter the cost, and the
    /// terminal equality acts at `k+p+1, k+p+2`; `p >= c`.
    pub p: usize,
    /// Control horizon `c` (samples): the free moves `du0_0 .. du0_{c-1}`; `c >= n = 2`.
    pub c: usize,
    /// Weight `gamma` on the tracking error `||yr - y_f||^2` of the cost \[51\]/\[52\]; `>= 0`.
    pub gamma: f64,
    /// Weight `lambda` on the increments `||du0||^2` of the MPC output; `>= 0`, and not both
    /// `gamma` and `lambda` 0.
    pub lambda: f64,
    /// Weight `eps1` of the output-limit slack `xi1` (cost term `p eps1 xi1^2`); `> 0`.
    pub eps1: f64,
    /// Weight `eps2` of the terminal-equality slack `xi2` (cost term `2 eps2 xi2^2`); `> 0`.
    pub eps2: f64,
    /// Iteration cap of one QP solve (default 200, `>= 1`); a step's [`QpBudget`](crate::predictive::QpBudget)
    /// may lower it further.
    #[serde(default = "default_max_iter")]
    pub max_iter: u32,
    /// QP backend: `active_set` (default) or `clarabel`.
    #[serde(default)]
    pub backend: BackendKind,
}

fn default_max_iter() -> u32 {
    200
}

/// The loop-level facts a controller is validated against (top-level keys of the loop file).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopSetup {
    /// Sample time `Ts`, in the scenario's time unit (s or min); finite, `> 0`.
    pub ts: f64,
    /// Hard limits of the applied input (`u_min, u_max`; rate `du_min, du_max` on
    /// `u_k - u_{k-1}`) and soft output limits (`y_min, y_max`); an absent limit is unbounded.
    pub limits: Limits,
    /// Input applied before the first sample (the plant is at rest under it).
    pub u_ss: f64,
    /// Output at the first sample.
    pub y0: f64,
}

fn finite(field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::new(field, v, "must be a finite number"))
    }
}

fn positive(field: &str, v: f64) -> Result<(), ConfigError> {
    finite(field, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(field, v, "must be > 0"))
    }
}

/// Rules of docs/method.md §2 on the limits and the initial input, shared by every controller.
pub fn validate_loop(setup: &LoopSetup) -> Result<(), ConfigError> {
    positive("ts", setup.ts)?;
    finite("u_ss", setup.u_ss)?;
    finite("y0", setup.y0)?;
    // The limits' rules are shared_types::limits' (one place for the loop file, the
    // controllers and the plant's actuator).
    let limit = |e: shared_types::LimitError| ConfigError { field: e.field, value: e.value, rule: e.rule };
    setup.limits.validate().map_err(limit)?;
    setup.limits.validate_initial_input(setup.u_ss).map_err(limit)?;
    Ok(())
}

impl MadrpcConfig {
    /// Parse a `[controller.madrpc]` table.
    pub fn from_table(table: &toml::Table) -> Result<Self, ConfigError> {
        MadrpcConfig::deserialize(toml::Value::Table(table.clone()))
            .map_err(|e| ConfigError::new("controller.madrpc", "(table)", e.to_string()))
    }

    /// Bytes this controller may hold (see [`mpc_memory_estimate`]; the modified plant has
    /// order 2).
    pub fn memory_estimate(&self) -> u64 {
        mpc_memory_estimate(self.p, self.c, 2)
    }

    /// Check every rule of docs/method.md §2 and Conditions 1–5. Returns the warnings (rules of thumb
    /// that are not violated hard), or the first error.
    ///
    /// The error names the field, so a refused loop file points at the key to change:
    ///
    /// ```
    /// use madrpc::prelude::*;
    ///
    /// let mut cfg = MadrpcConfig {
    ///     tau: 0.9, b0: 2.8, wo: 20.0, p: 40, c: 9, gamma: 1.0, lambda: 0.1,
    ///     eps1: 1e5, eps2: 1e5, max_iter: 200, backend: BackendKind::ActiveSet,
    /// };
    /// let setup = LoopSetup { ts: 0.05, limits: Limits::default(), u_ss: 0.0, y0: 0.0 };
    /// assert!(cfg.validate(&setup)?.is_empty());
    ///
    /// // Condition p >= c: a prediction horizon shorter than the control horizon is refused.
    /// cfg.p = 8;
    /// let err = cfg.validate(&setup).unwrap_err();
    /// assert_eq!(err.field, "controller.madrpc.p");
    /// assert_eq!(err.to_string(), "invalid configuration: `controller.madrpc.p` = 8: must be >= c = 9 (Condition: p >= c)");
    ///
    /// // An observer above a fifth of 2π/Ts still starts, with a warning.
    /// cfg.p = 40;
    /// cfg.wo = 40.0;
    /// assert_eq!(cfg.validate(&setup)?.len(), 1);
    /// # Ok::<(), ConfigError>(())
    /// ```
    pub fn validate(&self, setup: &LoopSetup) -> Result<Vec<String>, ConfigError> {
        validate_loop(setup)?;
        let mut warnings = Vec::new();
        positive("controller.madrpc.tau", self.tau)?;
        finite("controller.madrpc.b0", self.b0)?;
        if self.b0 == 0.0 {
            return Err(ConfigError::new("controller.madrpc.b0", self.b0, "must be != 0 (its sign is the plant gain's)"));
        }
        positive("controller.madrpc.wo", self.wo)?;
        let nyquist_like = 2.0 * std::f64::consts::PI / setup.ts;
        if self.wo > nyquist_like {
            return Err(ConfigError::new(
                "controller.madrpc.wo",
                self.wo,
                format!("must be <= 2*pi/Ts = {nyquist_like:.4}: a faster observer than the sampling supports"),
            ));
        }
        if self.wo > nyquist_like / 5.0 {
            warnings.push(format!(
                "controller.madrpc.wo = {} is above (2*pi/Ts)/5 = {:.4}: the paper recommends an observer five to ten times slower than the sampling",
                self.wo,
                nyquist_like / 5.0
            ));
        }
        if self.c < 2 {
            return Err(ConfigError::new("controller.madrpc.c", self.c, "must be >= n = 2 (Condition: c >= n)"));
        }
        horizon_bounds("madrpc", self.p, self.c)?;
        if self.p < self.c {
            return Err(ConfigError::new("controller.madrpc.p", self.p, format!("must be >= c = {} (Condition: p >= c)", self.c)));
        }
        finite("controller.madrpc.gamma", self.gamma)?;
        finite("controller.madrpc.lambda", self.lambda)?;
        if self.gamma < 0.0 {
            return Err(ConfigError::new("controller.madrpc.gamma", self.gamma, "must be >= 0"));
        }
        if self.lambda < 0.0 {
            return Err(ConfigError::new("controller.madrpc.lambda", self.lambda, "must be >= 0"));
        }
        if self.gamma == 0.0 && self.lambda == 0.0 {
            return Err(ConfigError::new(
                "controller.madrpc.gamma",
                self.gamma,
                "gamma or lambda must be > 0 (the QP Hessian must be positive definite)",
            ));
        }
        positive("controller.madrpc.eps1", self.eps1)?;
        positive("controller.madrpc.eps2", self.eps2)?;
        if self.max_iter == 0 {
            return Err(ConfigError::new("controller.madrpc.max_iter", self.max_iter, "must be >= 1"));
        }
        // Condition 1 (observer poles inside the unit circle) and the numerical sanity check of
        // docs/method.md §4: the characteristic polynomial of the error matrix.
        let model = crate::rejector::ModifiedPlant::new(setup.ts, self.tau, self.b0);
        crate::rejector::CurrentEso::new(model, self.wo).map_err(|e| ConfigError::new("controller.madrpc.wo", self.wo, e.to_string()))?;
        Ok(warnings)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn valid() -> (MadrpcConfig, LoopSetup) {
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
            backend: BackendKind::Clarabel,
        };
        let limits = Limits { u_min: Some(-24.0), u_max: Some(24.0), du_min: Some(-5.0), du_max: Some(5.0), y_min: None, y_max: None };
        (cfg, LoopSetup { ts: 0.05, limits, u_ss: 0.0, y0: 0.0 })
    }

    fn refused(f: impl FnOnce(&mut MadrpcConfig, &mut LoopSetup), field: &str) {
        let (mut cfg, mut setup) = valid();
        f(&mut cfg, &mut setup);
        let err = cfg.validate(&setup).expect_err("must be refused");
        assert_eq!(err.field, field, "{err}");
        assert!(err.to_string().contains(field), "{err}");
    }

    #[test]
    fn the_paper_tuning_is_valid() {
        let (cfg, setup) = valid();
        assert_eq!(cfg.validate(&setup).unwrap(), Vec::<String>::new());
    }

    #[test]
    fn each_rule_of_spec_2_is_refused_with_the_field_named() {
        refused(|_, s| s.ts = 0.0, "ts");
        refused(|_, s| s.ts = f64::NAN, "ts");
        refused(|c, _| c.tau = -1.0, "controller.madrpc.tau");
        refused(|c, _| c.b0 = 0.0, "controller.madrpc.b0");
        refused(|c, _| c.wo = 0.0, "controller.madrpc.wo");
        refused(|c, _| c.wo = 2.0 * std::f64::consts::PI / 0.05 + 1.0, "controller.madrpc.wo");
        refused(|c, _| c.c = 1, "controller.madrpc.c");
        refused(|c, _| c.p = 8, "controller.madrpc.p");
        refused(|c, _| c.gamma = -1.0, "controller.madrpc.gamma");
        refused(|c, _| c.lambda = -0.1, "controller.madrpc.lambda");
        refused(
            |c, _| {
                c.gamma = 0.0;
                c.lambda = 0.0
            },
            "controller.madrpc.gamma",
        );
        refused(|c, _| c.eps1 = 0.0, "controller.madrpc.eps1");
        refused(|c, _| c.eps2 = -1.0, "controller.madrpc.eps2");
        refused(|_, s| s.limits.u_min = Some(30.0), "limits.u_min");
        refused(|_, s| s.limits.du_min = Some(0.5), "limits.du_min");
        refused(|_, s| s.limits.du_max = Some(-0.5), "limits.du_max");
        refused(
            |_, s| {
                s.limits.du_min = Some(1.0);
                s.limits.du_max = Some(1.0)
            },
            "limits.du_min",
        );
        refused(
            |_, s| {
                s.limits.y_min = Some(2.0);
                s.limits.y_max = Some(1.0)
            },
            "limits.y_min",
        );
        refused(|_, s| s.u_ss = 25.0, "u_ss");
        refused(|_, s| s.u_ss = -25.0, "u_ss");
        refused(|c, _| c.max_iter = 0, "controller.madrpc.max_iter");
        refused(|c, _| c.p = usize::MAX, "controller.madrpc.p");
        refused(|c, _| c.p = MAX_P + 1, "controller.madrpc.p");
        refused(
            |c, _| {
                c.c = MAX_C + 1;
                c.p = 100_000
            },
            "controller.madrpc.c",
        );
    }

    #[test]
    fn refused_values_are_printed_readably() {
        let (mut cfg, setup) = valid();
        cfg.tau = -1e-300;
        let e = cfg.validate(&setup).unwrap_err().to_string();
        assert!(e.contains("-1e-300"), "{e}");
        assert!(e.len() < 200, "{e}");
        assert_eq!(ConfigError::new("x", 0.05, "r").value, "0.05");
        assert_eq!(ConfigError::new("x", 1.5e20, "r").value, "1.5e20");
    }

    #[test]
    fn the_memory_estimate_grows_with_the_horizons_and_is_small_for_the_paper() {
        let (cfg, _) = valid();
        assert!(cfg.memory_estimate() < 4 << 20, "{}", cfg.memory_estimate());
        let big = mpc_memory_estimate(MAX_P, MAX_C, 2);
        assert!(big > cfg.memory_estimate() && big < 1 << 30, "{big}");
        assert!(mpc_memory_estimate(100, 20, 2) > mpc_memory_estimate(50, 20, 2));
    }

    #[test]
    fn a_fast_observer_is_warned_about() {
        let (mut cfg, setup) = valid();
        cfg.wo = 40.0; // (2 pi / 0.05)/5 = 25.1
        let w = cfg.validate(&setup).unwrap();
        assert_eq!(w.len(), 1);
        assert!(w[0].contains("controller.madrpc.wo"));
    }

    #[test]
    fn unknown_keys_and_missing_fields_are_refused() {
        let t: toml::Table =
            toml::from_str("tau = 1\nb0 = 1\nwo = 1\np = 5\nc = 2\ngamma = 1\nlambda = 1\neps1 = 1\neps2 = 1\nfoo = 3").unwrap();
        let e = MadrpcConfig::from_table(&t).unwrap_err();
        assert!(e.to_string().contains("foo"), "{e}");
        let t: toml::Table = toml::from_str("tau = 1").unwrap();
        assert!(MadrpcConfig::from_table(&t).unwrap_err().to_string().contains("b0"));
    }
}
