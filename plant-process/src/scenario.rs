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
    Gr { b: f64, t: f64, #[serde(default = "default_gr_order")] order: u32 },
    /// Van de Vusse-free CSTR of spec §7 ([56]–[57]); output `CA`, input coolant flow `q`.
    Cstr(CstrParams),
}

fn default_gr_order() -> u32 {
    3
}

/// Parameters of the CSTR (spec §7), with the paper's values as defaults.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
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
    /// Relative tolerance of the adaptive integrator.
    pub rtol: f64,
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
