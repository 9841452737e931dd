//! Scenario files: one experiment of spec §7 (plant, sample time, setpoint schedule, events,
//! limits, initial condition, and each controller's tuning) as TOML. The built-in scenarios are
//! embedded in the binary; any other file can be loaded by path.
//!
//! The controller sections (`[controller.madrpc]`, `[controller.ladrc]`, …) are kept as raw TOML
//! tables here and parsed (and validated) by the controller crate, so this crate stays free of
//! controller types.

use std::collections::BTreeMap;
use thiserror::Error;

/// The plant model and its parameters (spec §7).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum PlantSpec {
    /// `G_M(s) = K/(s (T s + 1))`, output the shaft angle.
    DcMotor { k: f64, t: f64 },
    /// `G_F(s) = K/((s+1)(b s+1)(b^2 s+1)(b^3 s+1))`.
    Gf { k: f64, b: f64 },
    /// `G_R(s) = (1 - b s)/(T s + 1)^order` (order 3 by default).
    Gr {
        b: f64,
        t: f64,
        #[serde(default = "default_gr_order")]
        order: u32,
    },
    /// The CSTR of spec §7 ([56]–[57]); output `CA`, input coolant flow `q`.
    Cstr(CstrParams),
}

fn default_gr_order() -> u32 {
    3
}

/// Parameters of the CSTR (spec §7), with the paper's values as defaults (so a scenario may just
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

/// Hard limits of the actuator and the (soft) output limits; an absent limit is infinite.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    pub u_min: Option<f64>,
    pub u_max: Option<f64>,
    pub du_min: Option<f64>,
    pub du_max: Option<f64>,
    pub y_min: Option<f64>,
    pub y_max: Option<f64>,
}

/// A setpoint that takes effect at sample `round(t/Ts)` and holds until the next one.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct SetpointStep {
    pub t: f64,
    pub r: f64,
}

/// A plant event at time `t` (takes effect at sample `round(t/Ts)`).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct ScheduledEvent {
    pub t: f64,
    #[serde(flatten)]
    pub event: crate::plant::PlantEvent,
}

/// One experiment.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Time unit of `ts`, `duration` and event times (`s` or `min`), for reports only.
    #[serde(default = "default_time_unit")]
    pub time_unit: String,
    pub ts: f64,
    pub duration: f64,
    /// Input applied before the first sample; the plant starts in steady state under it.
    #[serde(default)]
    pub u_ss: f64,
    pub plant: PlantSpec,
    #[serde(default)]
    pub limits: Limits,
    /// Setpoint schedule. When the first entry is at `t > 0` (or the list is empty), the
    /// reference starts at the initial output.
    #[serde(default)]
    pub setpoints: Vec<SetpointStep>,
    #[serde(default)]
    pub events: Vec<ScheduledEvent>,
    /// Controller tunings, keyed by controller name (`madrpc`, `ladrc`, `ofmpc`, `pid`).
    #[serde(default)]
    pub controller: BTreeMap<String, toml::Table>,
}

fn default_time_unit() -> String {
    "s".to_owned()
}

/// Errors of scenario loading.
#[derive(Debug, Error)]
pub enum ScenarioError {
    #[error("unknown scenario `{name}` (built in: {known}); pass a path to load a file")]
    Unknown { name: String, known: String },
    #[error("cannot read scenario file {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("scenario {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("scenario {origin}: field `{field}` = {value}: {rule}")]
    Invalid { origin: String, field: String, value: String, rule: String },
}

/// Largest number of samples a scenario may have (guards against absurd `duration/ts`).
pub const MAX_SAMPLES: f64 = 1e8;

/// The built-in scenarios: name and embedded TOML source.
const BUILTIN: &[(&str, &str)] = &[
    ("dcmotor", include_str!("../scenarios/dcmotor.toml")),
    ("dcmotor-uncertain", include_str!("../scenarios/dcmotor-uncertain.toml")),
    ("gf", include_str!("../scenarios/gf.toml")),
    ("gf-uncertain", include_str!("../scenarios/gf-uncertain.toml")),
    ("gf-uncertain-plus", include_str!("../scenarios/gf-uncertain-plus.toml")),
    ("gr", include_str!("../scenarios/gr.toml")),
    ("gr-uncertain", include_str!("../scenarios/gr-uncertain.toml")),
    ("cstr", include_str!("../scenarios/cstr.toml")),
];

const BUILTIN_NAMES: &[&str] = &["dcmotor", "dcmotor-uncertain", "gf", "gf-uncertain", "gf-uncertain-plus", "gr", "gr-uncertain", "cstr"];

impl PlantSpec {
    /// The model name, as returned by [`crate::Plant::model`].
    pub fn model_name(&self) -> &'static str {
        match self {
            PlantSpec::DcMotor { .. } => "dc_motor",
            PlantSpec::Gf { .. } => "gf",
            PlantSpec::Gr { .. } => "gr",
            PlantSpec::Cstr(_) => "cstr",
        }
    }

    /// Parameters that events may change.
    pub fn param_names(&self) -> Vec<&'static str> {
        use crate::plants::{cstr::CSTR_PARAMS, models};
        let defs = match self {
            PlantSpec::DcMotor { .. } => models::DC_MOTOR_PARAMS,
            PlantSpec::Gf { .. } => models::GF_PARAMS,
            PlantSpec::Gr { .. } => models::GR_PARAMS,
            PlantSpec::Cstr(_) => CSTR_PARAMS,
        };
        defs.iter().map(|d| d.name).collect()
    }
}

fn invalid(origin: &str, field: impl Into<String>, value: impl std::fmt::Display, rule: impl Into<String>) -> ScenarioError {
    ScenarioError::Invalid { origin: origin.to_owned(), field: field.into(), value: value.to_string(), rule: rule.into() }
}

fn plant_error_to_scenario(origin: &str, prefix: &str, e: crate::plant::PlantError) -> ScenarioError {
    use crate::plant::PlantError;
    match e {
        PlantError::InvalidParam { param, value, rule, .. } => {
            let field = if param == "ts" { "ts".to_owned() } else { format!("{prefix}.{param}") };
            invalid(origin, field, value, rule)
        }
        PlantError::UnknownParam { param, known, .. } => {
            invalid(origin, format!("{prefix}.param"), param, format!("unknown parameter (known: {known})"))
        }
        PlantError::NoSteadyState { u_ss, reason, .. } => invalid(origin, "u_ss", u_ss, reason),
        PlantError::InvalidModel { message, .. } => invalid(origin, prefix, "(model)", message),
    }
}

impl Scenario {
    /// Names of the built-in scenarios.
    pub fn builtin_names() -> &'static [&'static str] {
        BUILTIN_NAMES
    }

    /// The embedded TOML source of a built-in scenario.
    pub fn builtin_source(name: &str) -> Option<&'static str> {
        BUILTIN.iter().find(|(n, _)| *n == name).map(|(_, s)| *s)
    }

    /// A built-in scenario, parsed and validated.
    pub fn builtin(name: &str) -> Result<Scenario, ScenarioError> {
        let src =
            Self::builtin_source(name).ok_or_else(|| ScenarioError::Unknown { name: name.to_owned(), known: BUILTIN_NAMES.join(", ") })?;
        Self::from_toml_str(src, &format!("builtin `{name}`"))
    }

    /// A built-in scenario by name or else a scenario file by path.
    pub fn load(name_or_path: &str) -> Result<Scenario, ScenarioError> {
        if Self::builtin_source(name_or_path).is_some() {
            return Self::builtin(name_or_path);
        }
        let path = std::path::Path::new(name_or_path);
        if !path.exists() && !name_or_path.contains(['/', '\\', '.']) {
            return Err(ScenarioError::Unknown { name: name_or_path.to_owned(), known: BUILTIN_NAMES.join(", ") });
        }
        Self::from_path(path)
    }

    /// A scenario file by path, parsed and validated.
    pub fn from_path(path: impl AsRef<std::path::Path>) -> Result<Scenario, ScenarioError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io { path: path.display().to_string(), source })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parse and validate TOML text; `origin` names the source in error messages.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Scenario, ScenarioError> {
        let sc: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse { origin: origin.to_owned(), message: e.to_string() })?;
        sc.validate_with_origin(origin)?;
        Ok(sc)
    }

    /// Check every rule of spec §2/§7 (see [`Scenario::validate_with_origin`]); the origin in the
    /// error is the scenario's name.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        self.validate_with_origin(&format!("`{}`", self.name))
    }

    /// Check: `ts > 0` finite; `duration > 0` finite with at least one sample step
    /// (`round(duration/ts) >= 1`, at most [`MAX_SAMPLES`]); setpoint and event times finite,
    /// within `[0, duration]` and non-decreasing; setpoint values and event values finite; event
    /// parameters known to the plant; limits finite with `min < max`, `du_min <= 0 <= du_max`;
    /// `u_ss` finite and within `[u_min, u_max]`; plant parameters valid, the plant has a steady
    /// state under `u_ss`, and every event can be applied to it in order.
    pub fn validate_with_origin(&self, origin: &str) -> Result<(), ScenarioError> {
        let o = origin;
        if !(self.ts.is_finite() && self.ts > 0.0) {
            return Err(invalid(o, "ts", self.ts, "must be finite and > 0"));
        }
        if !(self.duration.is_finite() && self.duration > 0.0) {
            return Err(invalid(o, "duration", self.duration, "must be finite and > 0"));
        }
        let steps = (self.duration / self.ts).round();
        if steps < 1.0 {
            return Err(invalid(
                o,
                "duration",
                self.duration,
                format!("must span at least one sample step (round(duration/ts) >= 1 with ts = {})", self.ts),
            ));
        }
        if steps > MAX_SAMPLES {
            return Err(invalid(o, "duration", self.duration, format!("more than {MAX_SAMPLES:e} samples at ts = {}", self.ts)));
        }
        if !matches!(self.time_unit.as_str(), "s" | "min") {
            return Err(invalid(o, "time_unit", &self.time_unit, "must be `s` or `min`"));
        }
        let check_time = |field: String, t: f64, prev: Option<f64>| -> Result<(), ScenarioError> {
            if !t.is_finite() {
                return Err(invalid(o, field, t, "must be finite"));
            }
            if !(0.0..=self.duration).contains(&t) {
                return Err(invalid(o, field, t, format!("must be within [0, duration = {}]", self.duration)));
            }
            if let Some(p) = prev {
                if t < p {
                    return Err(invalid(o, field, t, format!("times must be non-decreasing (previous entry at {p})")));
                }
            }
            Ok(())
        };
        let mut prev = None;
        for (i, sp) in self.setpoints.iter().enumerate() {
            check_time(format!("setpoints[{i}].t"), sp.t, prev)?;
            if !sp.r.is_finite() {
                return Err(invalid(o, format!("setpoints[{i}].r"), sp.r, "must be finite"));
            }
            prev = Some(sp.t);
        }
        let names = self.plant.param_names();
        let mut prev = None;
        for (i, ev) in self.events.iter().enumerate() {
            check_time(format!("events[{i}].t"), ev.t, prev)?;
            prev = Some(ev.t);
            use crate::plant::PlantEvent;
            let (field, v) = match &ev.event {
                PlantEvent::InputDisturbance { value } => ("value", *value),
                PlantEvent::SetParam { value, .. } => ("value", *value),
                PlantEvent::ScaleParam { factor, .. } => ("factor", *factor),
            };
            if !v.is_finite() {
                return Err(invalid(o, format!("events[{i}].{field}"), v, "must be finite"));
            }
            if let PlantEvent::SetParam { param, .. } | PlantEvent::ScaleParam { param, .. } = &ev.event {
                if !names.contains(&param.as_str()) {
                    return Err(invalid(
                        o,
                        format!("events[{i}].param"),
                        param,
                        format!("unknown parameter of plant `{}` (known: {})", self.plant.model_name(), names.join(", ")),
                    ));
                }
            }
        }
        let l = &self.limits;
        for (field, v) in [
            ("limits.u_min", l.u_min),
            ("limits.u_max", l.u_max),
            ("limits.du_min", l.du_min),
            ("limits.du_max", l.du_max),
            ("limits.y_min", l.y_min),
            ("limits.y_max", l.y_max),
        ] {
            if let Some(v) = v {
                if !v.is_finite() {
                    return Err(invalid(o, field, v, "must be finite (omit the key for no limit)"));
                }
            }
        }
        for (lo_name, lo, hi_name, hi) in [
            ("limits.u_min", l.u_min, "limits.u_max", l.u_max),
            ("limits.du_min", l.du_min, "limits.du_max", l.du_max),
            ("limits.y_min", l.y_min, "limits.y_max", l.y_max),
        ] {
            if let (Some(lo), Some(hi)) = (lo, hi) {
                if lo >= hi {
                    return Err(invalid(o, lo_name, lo, format!("must be < {hi_name} = {hi}")));
                }
            }
        }
        if let Some(v) = l.du_min {
            if v > 0.0 {
                return Err(invalid(o, "limits.du_min", v, "must be <= 0 (holding the input must be allowed)"));
            }
        }
        if let Some(v) = l.du_max {
            if v < 0.0 {
                return Err(invalid(o, "limits.du_max", v, "must be >= 0 (holding the input must be allowed)"));
            }
        }
        if !self.u_ss.is_finite() {
            return Err(invalid(o, "u_ss", self.u_ss, "must be finite"));
        }
        if let Some(lo) = l.u_min {
            if self.u_ss < lo {
                return Err(invalid(o, "u_ss", self.u_ss, format!("must be >= limits.u_min = {lo}")));
            }
        }
        if let Some(hi) = l.u_max {
            if self.u_ss > hi {
                return Err(invalid(o, "u_ss", self.u_ss, format!("must be <= limits.u_max = {hi}")));
            }
        }
        let mut plant = crate::plant::build_plant(&self.plant, self.ts, self.u_ss).map_err(|e| plant_error_to_scenario(o, "plant", e))?;
        for (i, ev) in self.events.iter().enumerate() {
            plant.apply(&ev.event).map_err(|e| plant_error_to_scenario(o, &format!("events[{i}]"), e))?;
        }
        Ok(())
    }

    /// Number of samples of the run, `round(duration/ts) + 1` (`k = 0 ..= round(duration/ts)`).
    pub fn n_samples(&self) -> usize {
        (self.duration / self.ts).round() as usize + 1
    }

    /// The sample at which something scheduled at time `t` takes effect, `round(t/ts)`.
    pub fn sample_of(&self, t: f64) -> usize {
        (t / self.ts).round() as usize
    }

    /// The time of sample `k`, `k ts`.
    pub fn time_of(&self, k: usize) -> f64 {
        k as f64 * self.ts
    }

    /// Setpoint steps as `(sample, r)`, in order.
    pub fn setpoint_schedule(&self) -> Vec<(usize, f64)> {
        self.setpoints.iter().map(|s| (self.sample_of(s.t), s.r)).collect()
    }

    /// The setpoint in force at sample `k`: the last step with `sample_of(t) <= k`, else `y0`
    /// (the initial output) before the first step or when there is none.
    pub fn reference_at(&self, k: usize, y0: f64) -> f64 {
        self.setpoints.iter().take_while(|s| self.sample_of(s.t) <= k).last().map_or(y0, |s| s.r)
    }

    /// Plant events as `(sample, event)`, in order of application.
    pub fn event_schedule(&self) -> Vec<(usize, crate::plant::PlantEvent)> {
        self.events.iter().map(|e| (self.sample_of(e.t), e.event.clone())).collect()
    }

    /// The plant events taking effect at sample `k`, in order.
    pub fn events_at(&self, k: usize) -> impl Iterator<Item = &crate::plant::PlantEvent> + '_ {
        self.events.iter().filter(move |e| self.sample_of(e.t) == k).map(|e| &e.event)
    }

    /// The plant of the scenario, in steady state under `u_ss`.
    pub fn plant(&self) -> Result<Box<dyn crate::plant::Plant>, crate::plant::PlantError> {
        crate::plant::build_plant(&self.plant, self.ts, self.u_ss)
    }

    /// The raw TOML table of a controller's tuning (`madrpc`, `ladrc`, `ofmpc`, `pid`).
    pub fn controller_table(&self, name: &str) -> Option<&toml::Table> {
        self.controller.get(name)
    }
}
