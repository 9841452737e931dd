//! Loop files: one control loop as TOML — the plant (a built-in model, a transfer function, or
//! `model = "external"`), the sample time and run length, the initial input, the limits, the
//! setpoint schedule, scheduled events, and each controller's tuning.
//!
//! This module owns the file format and every rule that does not depend on a plant model or a
//! controller: the `[plant]` table is kept raw here and interpreted by the plant's side
//! (`plant-process`), the `[controller.<name>]` tables by the method library (`madrpc`). A loop
//! file is fully checked only when all three have accepted it; each names the refused key.

use std::collections::BTreeMap;

use crate::limits::Limits;
use crate::number::readable;
use crate::plant::PlantEvent;

/// A setpoint that takes effect at sample `round(t/Ts)` and holds until the next one.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct SetpointStep {
    /// Time at which the setpoint takes effect (in the loop's time unit).
    pub t: f64,
    /// The new setpoint.
    pub r: f64,
}

/// An event at time `t` (takes effect at sample `round(t/Ts)`).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct ScheduledEvent {
    /// Time of the event (in the loop's time unit).
    pub t: f64,
    /// What happens.
    #[serde(flatten)]
    pub event: PlantEvent,
}

/// One control loop, as read from a loop file (built-in ones are called scenarios).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Name of the loop (for reports and file names).
    pub name: String,
    /// One line on what the loop is.
    #[serde(default)]
    pub description: String,
    /// Time unit of `ts`, `duration` and event times (`s` or `min`), for reports only.
    #[serde(default = "default_time_unit")]
    pub time_unit: String,
    /// Unit of the output `y` and the reference (e.g. `deg`, `mol/L`), for figures and reports
    /// only; empty when dimensionless or unknown. At most [`MAX_UNIT_CHARS`] printable characters.
    #[serde(default)]
    pub y_unit: String,
    /// Unit of the input `u` (e.g. `V`, `L/min`), as `y_unit`.
    #[serde(default)]
    pub u_unit: String,
    /// Sample time `Ts`.
    pub ts: f64,
    /// Length of the run; the run has `round(duration/ts) + 1` samples.
    pub duration: f64,
    /// Input applied before the first sample; the plant starts in steady state under it.
    #[serde(default)]
    pub u_ss: f64,
    /// The plant: `model = "<name>"` and the model's keys, interpreted by the plant's side
    /// (`model = "external"` for a plant process of one's own).
    pub plant: toml::Table,
    /// Actuator and output limits.
    #[serde(default)]
    pub limits: Limits,
    /// Setpoint schedule. When the first entry is at `t > 0` (or the list is empty), the
    /// reference starts at the initial output.
    #[serde(default)]
    pub setpoints: Vec<SetpointStep>,
    /// Scheduled events (disturbances, parameter changes, markers).
    #[serde(default)]
    pub events: Vec<ScheduledEvent>,
    /// Controller tunings, keyed by controller name (`madrpc`, `ladrc`, `ofmpc`, `pid`).
    #[serde(default)]
    pub controller: BTreeMap<String, toml::Table>,
}

fn default_time_unit() -> String {
    "s".to_owned()
}

/// Errors of loop-file loading.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// A name that is neither a built-in scenario nor a file.
    #[error("unknown scenario `{name}` (built in: {known}); pass a path to load a file")]
    Unknown {
        /// The name given.
        name: String,
        /// The built-in names.
        known: String,
    },
    /// The file could not be read.
    #[error("cannot read scenario file {path}: {source}")]
    Io {
        /// The path given.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Not TOML, or not of the loop-file form (unknown or missing keys, wrong types).
    #[error("scenario {origin}: {message}")]
    Parse {
        /// Where the text came from.
        origin: String,
        /// The parser's message (it names the key).
        message: String,
    },
    /// A value that breaks a rule.
    #[error("scenario {origin}: field `{field}` = {value}: {rule}")]
    Invalid {
        /// Where the text came from.
        origin: String,
        /// The refused key (`limits.du_min`, `events[2].t`, `plant.den`).
        field: String,
        /// The refused value, printed readably.
        value: String,
        /// The rule it breaks.
        rule: String,
    },
}

impl ScenarioError {
    /// The refused key, where there is one.
    pub fn field(&self) -> Option<&str> {
        match self {
            ScenarioError::Invalid { field, .. } => Some(field),
            _ => None,
        }
    }
}

/// Largest file a loop file may be (a loop file is a few kilobytes; anything larger is refused
/// before it is read).
pub const MAX_FILE_BYTES: u64 = 1 << 20;

/// Largest number of samples a run may have (guards against absurd `duration/ts`).
pub const MAX_SAMPLES: f64 = 1e8;

/// Default bound of the memory a run may need (`--max-memory` of `madrpc run`/`sim` and of
/// `plant-process` raises or lowers it): 2 GiB.
pub const DEFAULT_MAX_MEMORY: u64 = 2 << 30;

/// Bytes a run keeps per sample, an upper estimate: the trace row of every session `madrpc run`
/// may have (up to 5 with the default 3 restarts, 160 bytes each), its CSV text and the metrics'
/// copies.
pub const BYTES_PER_SAMPLE: u64 = 2048;

/// Refuse a run whose estimated memory (`parts`: key of the loop file → bytes it drives) exceeds
/// `limit`, naming the key that drives the most, before anything is allocated.
pub fn check_memory(origin: &str, parts: &[(String, u64)], limit: u64) -> Result<(), ScenarioError> {
    let total: u64 = parts.iter().map(|(_, b)| *b).fold(0u64, u64::saturating_add);
    if total <= limit {
        return Ok(());
    }
    let (key, bytes) = parts.iter().max_by_key(|(_, b)| *b).cloned().unwrap_or_default();
    let mib = |b: u64| readable(b as f64 / (1u64 << 20) as f64);
    Err(invalid(
        origin,
        key,
        format!("{} MiB", mib(bytes)),
        format!("the run would need about {} MiB in all, above the limit of {} MiB (--max-memory)", mib(total), mib(limit)),
    ))
}

/// The memory the samples of this run drive (`duration / ts` samples × [`BYTES_PER_SAMPLE`]),
/// keyed `duration`.
pub fn sample_memory(s: &Scenario) -> (String, u64) {
    ("duration".to_owned(), (s.n_samples() as u64).saturating_mul(BYTES_PER_SAMPLE))
}

/// A loop file that is not UTF-8: the key on the line of the first invalid byte.
fn not_utf8(origin: &str, bytes: &[u8], e: std::str::Utf8Error) -> ScenarioError {
    let at = e.valid_up_to();
    let line_start = bytes[..at].iter().rposition(|b| *b == b'\n').map_or(0, |i| i + 1);
    let line_no = bytes[..at].iter().filter(|b| **b == b'\n').count() + 1;
    let line_end = bytes[at..].iter().position(|b| *b == b'\n').map_or(bytes.len(), |i| at + i);
    let line = String::from_utf8_lossy(&bytes[line_start..line_end]);
    let key = match line.split_once('=') {
        Some((k, _)) if !k.trim().is_empty() => k.trim().to_owned(),
        _ => format!("(line {line_no})"),
    };
    invalid(origin, key, format!("byte {:#04x} at line {line_no}", bytes[at]), "a loop file must be UTF-8")
}
/// Longest `y_unit` / `u_unit`, in characters.
pub const MAX_UNIT_CHARS: usize = 24;

/// The plant model name a loop file uses for a plant process of one's own.
pub const EXTERNAL_MODEL: &str = "external";

/// A refusal of `field` = `value` by `rule`, from `origin`.
pub fn invalid(origin: &str, field: impl Into<String>, value: impl std::fmt::Display, rule: impl Into<String>) -> ScenarioError {
    ScenarioError::Invalid { origin: origin.to_owned(), field: field.into(), value: value.to_string(), rule: rule.into() }
}

impl Scenario {
    /// A loop file by path, parsed and checked by [`Scenario::validate_with_origin`] (the
    /// plant's and the controllers' rules are checked by their own crates).
    pub fn from_path(path: impl AsRef<std::path::Path>) -> Result<Scenario, ScenarioError> {
        let path = path.as_ref();
        let io = |source| ScenarioError::Io { path: path.display().to_string(), source };
        let len = std::fs::metadata(path).map_err(io)?.len();
        if len > MAX_FILE_BYTES {
            return Err(invalid(
                &path.display().to_string(),
                "(file)",
                format!("{len} bytes"),
                format!("a loop file must be at most {MAX_FILE_BYTES} bytes"),
            ));
        }
        let bytes = std::fs::read(path).map_err(io)?;
        let text = std::str::from_utf8(&bytes).map_err(|e| not_utf8(&path.display().to_string(), &bytes, e))?;
        Self::from_toml_str(text, &path.display().to_string())
    }

    /// As [`Scenario::from_toml_str`] for raw bytes: input that is not UTF-8 is refused with the
    /// key of the line that holds the first invalid byte.
    pub fn from_toml_bytes(bytes: &[u8], origin: &str) -> Result<Scenario, ScenarioError> {
        let text = std::str::from_utf8(bytes).map_err(|e| not_utf8(origin, bytes, e))?;
        Self::from_toml_str(text, origin)
    }

    /// Parse TOML text and check the rules of the file format; `origin` names the source in
    /// error messages.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Scenario, ScenarioError> {
        let sc: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse { origin: origin.to_owned(), message: e.to_string() })?;
        sc.validate_with_origin(origin)?;
        Ok(sc)
    }

    /// Check the rules of the file format (see [`Scenario::validate_with_origin`]); the origin
    /// in the error is the loop's name.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        self.validate_with_origin(&format!("`{}`", self.name))
    }

    /// Check: `ts > 0` finite; `duration > 0` finite with at least one sample step
    /// (`round(duration/ts) >= 1`, at most [`MAX_SAMPLES`]); `time_unit` is `s` or `min`;
    /// setpoint and event times finite, within `[0, duration]` and non-decreasing; setpoint and
    /// event values finite; `plant.model` a string; the limits (docs/method.md §2) and `u_ss`
    /// within `[u_min, u_max]`.
    pub fn validate_with_origin(&self, origin: &str) -> Result<(), ScenarioError> {
        let o = origin;
        if !(self.ts.is_finite() && self.ts > 0.0) {
            return Err(invalid(o, "ts", readable(self.ts), "must be finite and > 0"));
        }
        if !(self.duration.is_finite() && self.duration > 0.0) {
            return Err(invalid(o, "duration", readable(self.duration), "must be finite and > 0"));
        }
        let steps = (self.duration / self.ts).round();
        if steps < 1.0 {
            return Err(invalid(
                o,
                "duration",
                readable(self.duration),
                format!("must span at least one sample step (round(duration/ts) >= 1 with ts = {})", readable(self.ts)),
            ));
        }
        if steps > MAX_SAMPLES {
            return Err(invalid(
                o,
                "duration",
                readable(self.duration),
                format!("more than {MAX_SAMPLES:e} samples at ts = {}", readable(self.ts)),
            ));
        }
        if !matches!(self.time_unit.as_str(), "s" | "min") {
            return Err(invalid(o, "time_unit", &self.time_unit, "must be `s` or `min`"));
        }
        for (field, unit) in [("y_unit", &self.y_unit), ("u_unit", &self.u_unit)] {
            if unit.chars().count() > MAX_UNIT_CHARS {
                return Err(invalid(o, field, format!("{unit:?}"), format!("must be at most {MAX_UNIT_CHARS} characters")));
            }
            if unit.chars().any(|c| c.is_control()) {
                return Err(invalid(o, field, format!("{unit:?}"), "must be printable (no control characters)"));
            }
        }
        let check_time = |field: String, t: f64, prev: Option<f64>| -> Result<(), ScenarioError> {
            if !t.is_finite() {
                return Err(invalid(o, field, readable(t), "must be finite"));
            }
            if !(0.0..=self.duration).contains(&t) {
                return Err(invalid(o, field, readable(t), format!("must be within [0, duration = {}]", readable(self.duration))));
            }
            if let Some(p) = prev {
                if t < p {
                    return Err(invalid(
                        o,
                        field,
                        readable(t),
                        format!("times must be non-decreasing (previous entry at {})", readable(p)),
                    ));
                }
            }
            Ok(())
        };
        let mut prev = None;
        for (i, sp) in self.setpoints.iter().enumerate() {
            check_time(format!("setpoints[{i}].t"), sp.t, prev)?;
            if !sp.r.is_finite() {
                return Err(invalid(o, format!("setpoints[{i}].r"), readable(sp.r), "must be finite"));
            }
            prev = Some(sp.t);
        }
        let mut prev = None;
        for (i, ev) in self.events.iter().enumerate() {
            check_time(format!("events[{i}].t"), ev.t, prev)?;
            prev = Some(ev.t);
            let value = match &ev.event {
                PlantEvent::InputDisturbance { value } | PlantEvent::SetParam { value, .. } => Some(("value", *value)),
                PlantEvent::ScaleParam { factor, .. } => Some(("factor", *factor)),
                PlantEvent::Marker { .. } => None,
            };
            if let Some((field, v)) = value {
                if !v.is_finite() {
                    return Err(invalid(o, format!("events[{i}].{field}"), readable(v), "must be finite"));
                }
            }
        }
        match self.plant.get("model") {
            Some(toml::Value::String(_)) => {}
            Some(v) => return Err(invalid(o, "plant.model", v, "must be a string (a built-in model, `transfer_function` or `external`)")),
            None => return Err(invalid(o, "plant.model", "(missing)", "the [plant] table must name its `model`")),
        }
        let limit = |e: crate::limits::LimitError| invalid(o, e.field, e.value, e.rule);
        self.limits.validate().map_err(limit)?;
        self.limits.validate_initial_input(self.u_ss).map_err(limit)?;
        Ok(())
    }

    /// The plant model the loop names (`dc_motor`, `transfer_function`, `external`, …).
    pub fn plant_model(&self) -> &str {
        self.plant.get("model").and_then(|v| v.as_str()).unwrap_or("")
    }

    /// Whether the plant is a process of the user's own (`model = "external"`): nothing can
    /// simulate it, a controller can only be pointed at it.
    pub fn is_external(&self) -> bool {
        self.plant_model() == EXTERNAL_MODEL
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

    /// Events as `(sample, event)`, in order of application (markers included).
    pub fn event_schedule(&self) -> Vec<(usize, PlantEvent)> {
        self.events.iter().map(|e| (self.sample_of(e.t), e.event.clone())).collect()
    }

    /// The events taking effect at sample `k`, in order (markers included).
    pub fn events_at(&self, k: usize) -> impl Iterator<Item = &PlantEvent> + '_ {
        self.events.iter().filter(move |e| self.sample_of(e.t) == k).map(|e| &e.event)
    }

    /// The raw TOML table of a controller's tuning (`madrpc`, `ladrc`, `ofmpc`, `pid`).
    pub fn controller_table(&self, name: &str) -> Option<&toml::Table> {
        self.controller.get(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = "name = \"x\"\nts = 0.1\nduration = 1.0\n[plant]\nmodel = \"external\"\n";

    #[test]
    fn a_minimal_external_loop_is_accepted() {
        let sc = Scenario::from_toml_str(MINIMAL, "test").unwrap();
        assert!(sc.is_external());
        assert_eq!(sc.n_samples(), 11);
    }

    #[test]
    fn general_rules_name_their_key() {
        let refused = |text: &str, field: &str| {
            let e = Scenario::from_toml_str(text, "test").unwrap_err();
            assert_eq!(e.field(), Some(field), "{e}");
        };
        refused(&MINIMAL.replace("ts = 0.1", "ts = 1e-300"), "duration");
        refused(&MINIMAL.replace("ts = 0.1", "ts = -1"), "ts");
        refused(&MINIMAL.replace("model = \"external\"", "model = 3"), "plant.model");
        refused(&MINIMAL.replace("model = \"external\"", "x = 3"), "plant.model");
        refused(&format!("{MINIMAL}[limits]\ndu_min = 1.0\n"), "limits.du_min");
        refused(&format!("u_ss = 5\n{MINIMAL}[limits]\nu_max = 1.0\n"), "u_ss");
        refused(&format!("{MINIMAL}[[events]]\nt = 2.0\nkind = \"marker\"\nlabel = \"late\"\n"), "events[0].t");
        refused(&format!("{MINIMAL}[[setpoints]]\nt = 0.5\nr = 1\n[[setpoints]]\nt = 0.2\nr = 2\n"), "setpoints[1].t");
        refused(&format!("y_unit = \"{}\"\n{MINIMAL}", "m".repeat(MAX_UNIT_CHARS + 1)), "y_unit");
        refused(&format!("u_unit = \"V\\n\"\n{MINIMAL}"), "u_unit");
        let e = Scenario::from_toml_str(&MINIMAL.replace("ts = 0.1", "ts = 1e-300"), "test").unwrap_err();
        assert!(e.to_string().len() < 200, "numbers print readably: {e}");
    }

    #[test]
    fn units_are_optional_and_kept() {
        let sc = Scenario::from_toml_str(MINIMAL, "test").unwrap();
        assert_eq!((sc.y_unit.as_str(), sc.u_unit.as_str()), ("", ""));
        let sc = Scenario::from_toml_str(&format!("y_unit = \"mol/L\"\nu_unit = \"L/min\"\n{MINIMAL}"), "test").unwrap();
        assert_eq!((sc.y_unit.as_str(), sc.u_unit.as_str()), ("mol/L", "L/min"));
    }

    #[test]
    fn markers_are_events_without_values() {
        let sc = Scenario::from_toml_str(&format!("{MINIMAL}[[events]]\nt = 0.5\nkind = \"marker\"\nlabel = \"valve opened\"\n"), "test")
            .unwrap();
        assert_eq!(sc.event_schedule(), vec![(5, PlantEvent::Marker { label: "valve opened".into() })]);
    }
}
