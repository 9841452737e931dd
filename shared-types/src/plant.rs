//! The [`Plant`] trait every plant implements (the benchmark plants, a transfer function, a
//! user's own model), and the scheduled events a plant may receive. The in-process simulation of
//! the method library and the plant process both drive a plant through this trait only.

use thiserror::Error;

/// A sampled plant: the input is held over one sample `Ts` (zero-order hold) and the output is
/// read at the sample instants.
///
/// The convention of docs/method.md §7: `y_k = output()` is sampled at `k Ts`, then `advance(u_k)` holds
/// `u_k` (plus any active input disturbance) over `[k Ts, (k+1) Ts)`.
pub trait Plant: Send {
    /// Short name of the plant model (`dc_motor`, `gf`, `gr`, `cstr`).
    fn model(&self) -> &'static str;
    /// Sample time `Ts` in the plant's time unit.
    fn ts(&self) -> f64;
    /// The measured output at the current sample instant.
    fn output(&self) -> f64;
    /// Hold `u` (the input the actuator applies; the plant adds its own input disturbance) over
    /// one sample and advance the state to the next sample instant.
    fn advance(&mut self, u: f64);
    /// Apply a scheduled event (input disturbance, parameter change). Unknown parameters are an
    /// error naming the parameter.
    fn apply(&mut self, event: &PlantEvent) -> Result<(), PlantError>;
    /// The continuous-time state (for traces and tests).
    fn state(&self) -> &[f64];
    /// Current value of a named parameter (`None` if the plant has no such parameter).
    fn param(&self, name: &str) -> Option<f64> {
        let _ = name;
        None
    }
    /// Names of the parameters that `SetParam`/`ScaleParam` events may change.
    fn param_names(&self) -> Vec<&'static str> {
        Vec::new()
    }
    /// The input disturbance currently added to the input.
    fn input_disturbance(&self) -> f64 {
        0.0
    }
}

/// Something that happens to the plant at a scheduled sample.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PlantEvent {
    /// From this sample on, `value` is added to the plant input (persists; replaces any previous
    /// input disturbance).
    InputDisturbance { value: f64 },
    /// Set a named parameter to an absolute value.
    SetParam { param: String, value: f64 },
    /// Multiply a named parameter by `factor` (e.g. `0.98` for −2 %).
    ScaleParam { param: String, factor: f64 },
    /// A note in the schedule: changes nothing in the plant, but closes a metrics segment and
    /// opens a regulatory window (docs/method.md §8), so that a disturbance of an external
    /// plant, which the loop file cannot describe, can still be measured.
    Marker { label: String },
}

impl PlantEvent {
    /// Whether the event acts on the plant (every kind but [`PlantEvent::Marker`]).
    pub fn acts_on_plant(&self) -> bool {
        !matches!(self, PlantEvent::Marker { .. })
    }
}

/// Errors of plant construction and events.
#[derive(Debug, Error, PartialEq)]
pub enum PlantError {
    #[error("plant `{model}` has no parameter `{param}` (known: {known})")]
    UnknownParam { model: &'static str, param: String, known: String },
    #[error("plant `{model}`: parameter `{param}` = {value} is invalid: {rule}")]
    InvalidParam { model: &'static str, param: String, value: f64, rule: &'static str },
    #[error("plant `{model}` has no steady state under u_ss = {u_ss}: {reason}")]
    NoSteadyState { model: &'static str, u_ss: f64, reason: String },
    #[error("plant `{model}`: {message}")]
    InvalidModel { model: &'static str, message: String },
}
