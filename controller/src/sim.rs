//! In-process closed-loop simulation: plant and controller in one process, no IPC, no
//! computation delay (docs/method.md §7 conventions). Deterministic: the QP budget is the
//! iteration limit only (docs/method.md §5a).

use crate::config::ConfigError;
use crate::control::{Controller, StepInput};
use crate::predictive::QpBudget;
use crate::trace::{Trace, TraceRow};
use shared_types::{Plant, PlantError, Scenario};

/// Why a simulated run could not be set up or completed.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A configuration was refused (for callers that build the controller before the loop;
    /// [`run_with`] itself takes a built one).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A plant error: an event of the schedule the plant refuses (e.g. an unknown parameter),
    /// or, for callers that build the plant, a plant that could not be built.
    #[error("plant: {0}")]
    Plant(#[from] PlantError),
}

/// The budget of a deterministic step: the controller's own iteration limit, no clock.
pub const DETERMINISTIC_BUDGET: QpBudget = QpBudget { max_iter: u32::MAX, deadline: None };

/// Run the loop of `scenario` (its sample time, length, setpoint schedule and events) with
/// `plant` and `controller` in this process: per sample `k`, apply the events of `k` to the
/// plant (markers only close metrics segments), read `y_k`, step the controller with the input
/// applied over the last interval, hold its `u_k` over the next one (docs/method.md §7
/// conventions). The plant must be at rest under the loop's `u_ss`.
pub fn run_with(scenario: &Scenario, plant: &mut dyn Plant, controller: &mut dyn Controller) -> Result<Trace, SimError> {
    let n = scenario.n_samples();
    let schedule = scenario.event_schedule();
    let mut next_event = 0;
    let y0 = plant.output();
    let mut u_prev = scenario.u_ss;
    let mut trace = Trace { rows: Vec::with_capacity(n) };
    for k in 0..n {
        while next_event < schedule.len() && schedule[next_event].0 <= k {
            if schedule[next_event].1.acts_on_plant() {
                plant.apply(&schedule[next_event].1)?;
            }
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
