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

static MAX_MEMORY: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(shared_types::loop_file::DEFAULT_MAX_MEMORY);

/// Set the memory bound every loop file loaded from now on is checked against (`--max-memory`).
pub fn set_max_memory(bytes: u64) {
    MAX_MEMORY.store(bytes, std::sync::atomic::Ordering::Relaxed);
}

/// The memory bound loop files are checked against.
pub fn max_memory() -> u64 {
    MAX_MEMORY.load(std::sync::atomic::Ordering::Relaxed)
}

static TRACE_STREAMED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether the run streams its trace to disk (`madrpc run` without `--plot`): its memory then
/// does not grow with the number of samples, so `duration / ts` is not counted against
/// `--max-memory`.
pub fn set_trace_streamed(streamed: bool) {
    TRACE_STREAMED.store(streamed, std::sync::atomic::Ordering::Relaxed);
}

/// Model order assumed for the OF-MPC's memory (the largest a `transfer_function` plant may have).
const OFMPC_ORDER_BOUND: usize = 16;

/// What a loop's run may hold, by the key that drives it: the samples (`duration` / `ts`) and
/// each MPC tuning's horizons (docs/method.md §2's bounds keep each of them small). Tables that
/// do not parse are left to their own validation.
pub fn memory_estimate(s: &Scenario) -> Vec<(String, u64)> {
    let mut parts = Vec::new();
    if !TRACE_STREAMED.load(std::sync::atomic::Ordering::Relaxed) {
        parts.push(shared_types::loop_file::sample_memory(s));
    }
    if let Some(t) = s.controller.get("madrpc") {
        if let Ok(c) = madrpc::config::MadrpcConfig::from_table(t) {
            parts.push(("controller.madrpc.p".to_owned(), c.memory_estimate()));
        }
    }
    if let Some(t) = s.controller.get("ofmpc") {
        if let Ok(c) = OfmpcConfig::from_table(t) {
            parts.push(("controller.ofmpc.p".to_owned(), madrpc::config::mpc_memory_estimate(c.p, c.c, OFMPC_ORDER_BOUND)));
        }
    }
    parts
}

fn checked(lp: plant_process::LoopPlant, origin: &str) -> Result<Scenario, ScenarioError> {
    factory::validate_tunings(&lp.scenario).map_err(|e| tuning_error(origin, e))?;
    shared_types::loop_file::check_memory(origin, &memory_estimate(&lp.scenario), max_memory())?;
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

/// Loop-file bytes (not necessarily UTF-8), with every rule checked.
pub fn from_toml_bytes(bytes: &[u8], origin: &str) -> Result<Scenario, ScenarioError> {
    match std::str::from_utf8(bytes) {
        Ok(text) => from_toml_str(text, origin),
        Err(_) => Err(Scenario::from_toml_bytes(bytes, origin).expect_err("not UTF-8")),
    }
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
