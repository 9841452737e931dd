//! The `[plant]` table of a loop file, interpreted: which model, with which parameters, and
//! every rule that depends on the model (parameter values, a steady state under `u_ss`, events
//! that the model can take). The file format itself and its plant-independent rules are
//! `shared_types::loop_file`'s.

use shared_types::loop_file::{invalid, EXTERNAL_MODEL};
use shared_types::number::readable;
use shared_types::{Plant, PlantError, PlantEvent, Scenario, ScenarioError};

use crate::plants::{self, cstr::CstrParams, models, transfer_function::TransferFunctionSpec};

/// The plant model of a loop file and its parameters.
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
    /// The CSTR of docs/method.md §7 ([56]–[57]); output `CA`, input coolant flow `q`.
    Cstr(CstrParams),
    /// A linear plant of one's own: `num(s)/den(s) exp(-delay s)`.
    TransferFunction(TransferFunctionSpec),
    /// A plant process of one's own (any language, docs/protocol.md): nothing here can simulate
    /// it; `madrpc run --external-plant` controls it.
    External {},
}

fn default_gr_order() -> u32 {
    3
}

impl PlantSpec {
    /// Parse a `[plant]` table (`origin` names the source in errors).
    pub fn from_table(table: &toml::Table, origin: &str) -> Result<PlantSpec, ScenarioError> {
        toml::Value::Table(table.clone())
            .try_into()
            .map_err(|e: toml::de::Error| ScenarioError::Parse { origin: origin.to_owned(), message: format!("[plant]: {}", e.message()) })
    }

    /// The model name, as returned by [`Plant::model`].
    pub fn model_name(&self) -> &'static str {
        match self {
            PlantSpec::DcMotor { .. } => "dc_motor",
            PlantSpec::Gf { .. } => "gf",
            PlantSpec::Gr { .. } => "gr",
            PlantSpec::Cstr(_) => "cstr",
            PlantSpec::TransferFunction(_) => plants::transfer_function::MODEL,
            PlantSpec::External {} => EXTERNAL_MODEL,
        }
    }

    /// Parameters that events may change.
    pub fn param_names(&self) -> Vec<&'static str> {
        let defs = match self {
            PlantSpec::DcMotor { .. } => models::DC_MOTOR_PARAMS,
            PlantSpec::Gf { .. } => models::GF_PARAMS,
            PlantSpec::Gr { .. } => models::GR_PARAMS,
            PlantSpec::Cstr(_) => plants::cstr::CSTR_PARAMS,
            PlantSpec::TransferFunction(_) | PlantSpec::External {} => &[],
        };
        defs.iter().map(|d| d.name).collect()
    }

    /// Whether this process can simulate the plant (every model but `external`).
    pub fn is_simulated(&self) -> bool {
        !matches!(self, PlantSpec::External {})
    }

    /// The plant, in steady state under the input `u_ss`, sampled at `ts`.
    ///
    /// Integrating plants (the DC motor) have a steady state only for `u_ss = 0` (the zero
    /// state); any other `u_ss` is refused with [`PlantError::NoSteadyState`]. The CSTR starts in
    /// its high-temperature steady state (Newton from `CA = 0.1, T = 439`).
    pub fn build(&self, ts: f64, u_ss: f64) -> Result<Box<dyn Plant>, PlantError> {
        Ok(match self {
            PlantSpec::DcMotor { k, t } => Box::new(models::dc_motor(*k, *t, ts, u_ss)?),
            PlantSpec::Gf { k, b } => Box::new(models::gf(*k, *b, ts, u_ss)?),
            PlantSpec::Gr { b, t, order } => Box::new(models::gr(*b, *t, *order, ts, u_ss)?),
            PlantSpec::Cstr(p) => Box::new(plants::Cstr::new(p.clone(), ts, u_ss)?),
            PlantSpec::TransferFunction(tf) => Box::new(plants::TransferFunctionPlant::new(tf, ts, u_ss)?),
            PlantSpec::External {} => {
                return Err(PlantError::InvalidModel {
                    model: EXTERNAL_MODEL,
                    message: "an external plant is a process of its own: it cannot be simulated here (run `madrpc run --external-plant` against it, or describe the plant as `model = \"transfer_function\"` to simulate it)".into(),
                })
            }
        })
    }
}

fn plant_error(origin: &str, prefix: &str, e: PlantError) -> ScenarioError {
    match e {
        PlantError::InvalidParam { param, value, rule, .. } => {
            let field = if param == "ts" { "ts".to_owned() } else { format!("{prefix}.{param}") };
            invalid(origin, field, readable(value), rule)
        }
        PlantError::UnknownParam { param, known, .. } => {
            invalid(origin, format!("{prefix}.param"), param, format!("unknown parameter (known: {known})"))
        }
        PlantError::NoSteadyState { u_ss, reason, .. } => invalid(origin, "u_ss", readable(u_ss), reason),
        PlantError::InvalidModel { message, .. } => invalid(origin, prefix, "(model)", message),
    }
}

/// The plant of a loop file, with every model-dependent rule checked: event parameters known to
/// the model, the plant buildable with a steady state under `u_ss`, and every event applicable
/// in order. An external plant takes only marker events (its own disturbances are its own).
pub fn plant_spec(sc: &Scenario, origin: &str) -> Result<PlantSpec, ScenarioError> {
    let spec = PlantSpec::from_table(&sc.plant, origin)?;
    check_plant(sc, &spec, origin)?;
    Ok(spec)
}

/// The model-dependent rules of [`plant_spec`] for an interpreted plant.
pub fn check_plant(sc: &Scenario, spec: &PlantSpec, origin: &str) -> Result<(), ScenarioError> {
    let names = spec.param_names();
    for (i, ev) in sc.events.iter().enumerate() {
        match &ev.event {
            PlantEvent::SetParam { param, .. } | PlantEvent::ScaleParam { param, .. }
                if spec.is_simulated() && !names.contains(&param.as_str()) =>
            {
                let known = if names.is_empty() { "none".to_owned() } else { names.join(", ") };
                return Err(invalid(
                    origin,
                    format!("events[{i}].param"),
                    param,
                    format!("unknown parameter of plant `{}` (known: {known})", spec.model_name()),
                ));
            }
            PlantEvent::Marker { .. } => {}
            _ if !spec.is_simulated() => {
                return Err(invalid(
                    origin,
                    format!("events[{i}].kind"),
                    "(plant event)",
                    "an external plant's disturbances and parameter changes are its own: use `kind = \"marker\"` to window them",
                ))
            }
            _ => {}
        }
    }
    if spec.is_simulated() {
        let mut plant = spec.build(sc.ts, sc.u_ss).map_err(|e| plant_error(origin, "plant", e))?;
        for (i, ev) in sc.events.iter().enumerate() {
            plant.apply(&ev.event).map_err(|e| plant_error(origin, &format!("events[{i}]"), e))?;
        }
    }
    Ok(())
}

/// A loop file checked by the format's and the plant's rules: the file ([`Scenario`], also
/// reached through `Deref`) and its interpreted plant.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopPlant {
    /// The loop file.
    pub scenario: Scenario,
    /// Its plant.
    pub plant: PlantSpec,
}

impl LoopPlant {
    /// Check a parsed loop file's plant.
    pub fn new(scenario: Scenario) -> Result<LoopPlant, ScenarioError> {
        let origin = format!("`{}`", scenario.name);
        let plant = plant_spec(&scenario, &origin)?;
        Ok(LoopPlant { scenario, plant })
    }

    /// The plant, at rest under the loop's `u_ss`; refused for an external plant.
    pub fn build(&self) -> Result<Box<dyn Plant>, PlantError> {
        self.plant.build(self.scenario.ts, self.scenario.u_ss)
    }

    /// Check the file's rules and the plant's again (after a change to either).
    pub fn validate(&self) -> Result<(), ScenarioError> {
        let origin = format!("`{}`", self.scenario.name);
        self.scenario.validate_with_origin(&origin)?;
        check_plant(&self.scenario, &self.plant, &origin)
    }
}

impl std::ops::Deref for LoopPlant {
    type Target = Scenario;
    fn deref(&self) -> &Scenario {
        &self.scenario
    }
}

impl std::ops::DerefMut for LoopPlant {
    fn deref_mut(&mut self) -> &mut Scenario {
        &mut self.scenario
    }
}
