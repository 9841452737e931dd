//! In-process closed-loop simulation (`madrpc sim`): plant and controller in one process, no
//! IPC, no computation delay (spec §7 conventions). Deterministic: the QP budget is the
//! iteration limit only (spec §5a).

use crate::config::ConfigError;
use crate::control::{Controller, StepInput};
use crate::factory::{build_controller, ControllerKind};
use crate::predictive::QpBudget;
use crate::trace::{Trace, TraceRow};
use plant_process::{PlantError, Scenario};

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("plant: {0}")]
    Plant(#[from] PlantError),
}

/// The budget of a deterministic step: the controller's own iteration limit, no clock.
pub const DETERMINISTIC_BUDGET: QpBudget = QpBudget { max_iter: u32::MAX, deadline: None };

/// Run a scenario with a controller built from its tuning. Returns the trace and the
/// controller's start-up warnings.
pub fn run(scenario: &Scenario, kind: ControllerKind) -> Result<(Trace, Vec<String>), SimError> {
    let plant = scenario.plant()?;
    let (mut controller, warnings) = build_controller(kind, scenario, plant.output())?;
    Ok((run_with(scenario, plant, controller.as_mut())?, warnings))
}

/// Run a scenario with a given plant and controller.
pub fn run_with(scenario: &Scenario, mut plant: Box<dyn plant_process::Plant>, controller: &mut dyn Controller) -> Result<Trace, SimError> {
    let n = scenario.n_samples();
    let schedule = scenario.event_schedule();
    let mut next_event = 0;
    let y0 = plant.output();
    let mut u_prev = scenario.u_ss;
    let mut trace = Trace { rows: Vec::with_capacity(n) };
    for k in 0..n {
        while next_event < schedule.len() && schedule[next_event].0 <= k {
            plant.apply(&schedule[next_event].1)?;
            next_event += 1;
        }
        let y = plant.output();
        let r = scenario.reference_at(k, y0);
        if controller.wants_plant_state() {
            controller.set_plant_state(plant.state());
        }
        let out = controller.step(&StepInput { y: Some(y), r, u_applied_prev: u_prev, budget: DETERMINISTIC_BUDGET });
        trace.rows.push(TraceRow { k, t: k as f64 * scenario.ts, r, y, step: out });
        plant.advance(out.u);
        u_prev = out.u;
    }
    Ok(trace)
}
