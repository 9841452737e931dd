//! A loop file as the application uses it: checked by every rule before anything runs (the
//! file format's, the plant's and every controller tuning's, used or not), controllers built
//! for it, and the closed loop simulated in this process.

use madrpc::comparison::ofmpc::{model_error, LinearModel, Linearisation, OfmpcConfig};
use madrpc::config::ConfigError;
use madrpc::factory::{self, ControllerKind};
use madrpc::predictive::mpc_core::SolverCounts;
use madrpc::sim::SimError;
use madrpc::trace::Trace;
use madrpc::Controller;
use plant_process::nominal::{self, CstrLinearisation};
use plant_process::{scenarios, PlantSpec};
use shared_types::{Scenario, ScenarioError};

fn tuning_error(origin: &str, e: ConfigError) -> ScenarioError {
    ScenarioError::Invalid { origin: origin.to_owned(), field: e.field, value: e.value, rule: e.rule }
}

fn checked(lp: plant_process::LoopPlant, origin: &str) -> Result<Scenario, ScenarioError> {
    factory::validate_tunings(&lp.scenario).map_err(|e| tuning_error(origin, e))?;
    Ok(lp.scenario)
}

/// A built-in scenario by name, or a loop file by path, with every rule checked.
pub fn load(name_or_path: &str) -> Result<Scenario, ScenarioError> {
    checked(scenarios::load(name_or_path)?, &format!("`{name_or_path}`"))
}

/// A built-in scenario, with every rule checked.
pub fn builtin(name: &str) -> Result<Scenario, ScenarioError> {
    checked(scenarios::builtin(name)?, &format!("builtin `{name}`"))
}

/// Loop-file text, with every rule checked.
pub fn from_toml_str(text: &str, origin: &str) -> Result<Scenario, ScenarioError> {
    checked(scenarios::from_toml_str(text, origin)?, origin)
}

/// The plant of a loop file (its `[plant]` table interpreted).
pub fn plant_spec(scenario: &Scenario) -> Result<PlantSpec, ScenarioError> {
    PlantSpec::from_table(&scenario.plant, &format!("`{}`", scenario.name))
}

/// The loop's plant, at rest under its `u_ss` (an external plant is refused).
pub fn build_plant(scenario: &Scenario) -> Result<Box<dyn shared_types::Plant>, shared_types::PlantError> {
    let spec = plant_spec(scenario).map_err(|e| shared_types::PlantError::InvalidModel { model: "plant", message: e.to_string() })?;
    spec.build(scenario.ts, scenario.u_ss)
}

/// The OF-MPC's linear model: the `nominal_plant` of its tuning, else the loop's plant,
/// sampled at the loop's `Ts` around the steady state under `u_ss`.
pub fn ofmpc_model(scenario: &Scenario, cfg: &OfmpcConfig) -> Result<LinearModel, ConfigError> {
    let spec = match &cfg.nominal_plant {
        Some(t) => PlantSpec::from_table(t, "controller.ofmpc.nominal_plant").map_err(model_error)?,
        None => plant_spec(scenario).map_err(model_error)?,
    };
    let lin = match cfg.linearisation {
        Linearisation::Own => CstrLinearisation::Own,
        Linearisation::Paper => CstrLinearisation::Paper,
    };
    let m = nominal::linear_model(&spec, lin, scenario.ts, scenario.u_ss).map_err(model_error)?;
    Ok(LinearModel { a: m.a, b: m.b, c: m.c, x_op: m.x_op, u_op: m.u_op, y_op: m.y_op, source: m.source })
}

/// Build and validate a controller of `kind` for the loop (with the OF-MPC's model from the
/// plant side); warnings beside it.
pub fn build_controller(kind: ControllerKind, scenario: &Scenario, y0: f64) -> Result<(Box<dyn Controller>, Vec<String>), ConfigError> {
    let model = match kind {
        ControllerKind::Ofmpc => Some(ofmpc_model(scenario, &OfmpcConfig::from_table(factory::tuning(scenario, "ofmpc")?)?)?),
        _ => None,
    };
    factory::build_controller(kind, scenario, y0, model)
}

/// Errors of the in-process simulation.
#[derive(Debug, thiserror::Error)]
pub enum SimulateError {
    /// The loop's plant cannot be simulated (an external plant) or built.
    #[error("scenario `{scenario}`: {message}")]
    Plant { scenario: String, message: String },
    /// The controller refused its tuning.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The simulation itself failed (an event the plant refused).
    #[error(transparent)]
    Sim(#[from] SimError),
}

/// Simulate the loop with a controller of `kind` built from its tuning, in this process.
/// Returns the trace and the controller's start-up warnings. An external plant is refused.
pub fn simulate(scenario: &Scenario, kind: ControllerKind) -> Result<(Trace, Vec<String>), SimulateError> {
    simulate_counted(scenario, kind).map(|(t, w, _)| (t, w))
}

/// [`simulate`], plus the controller's solver counts (for the audit).
pub fn simulate_counted(scenario: &Scenario, kind: ControllerKind) -> Result<(Trace, Vec<String>, SolverCounts), SimulateError> {
    let plant_err = |message: String| SimulateError::Plant { scenario: scenario.name.clone(), message };
    let spec = plant_spec(scenario).map_err(|e| plant_err(e.to_string()))?;
    let mut plant = spec.build(scenario.ts, scenario.u_ss).map_err(|e| plant_err(e.to_string()))?;
    let (mut controller, warnings) = build_controller(kind, scenario, plant.output())?;
    let trace = madrpc::sim::run_with(scenario, plant.as_mut(), controller.as_mut())?;
    Ok((trace, warnings, controller.solver_counts()))
}
