//! Building a controller of a given kind from a scenario's `[controller.<name>]` table.

use crate::comparison::ofmpc::{model_error, LinearModel};
use crate::comparison::{Ladrc, LadrcConfig, OfMpc, OfmpcConfig, Pid, PidConfig};
use crate::config::{ConfigError, LoopSetup, MadrpcConfig};
use crate::control::Controller;
use crate::madrpc::Madrpc;
use shared_types::Scenario;

/// The controllers this crate offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ControllerKind {
    /// Modified Active Disturbance Rejection Predictive Control (the method of this project).
    Madrpc,
    /// Linear ADRC (comparison, docs/method.md §6).
    Ladrc,
    /// Offset-free state-space MPC on the plant's own linear model (comparison, docs/method.md §6).
    Ofmpc,
    /// SIMC-tuned PID (comparison, DC motor only, docs/method.md §6).
    Pid,
}

impl ControllerKind {
    /// Every kind, in display order.
    pub const ALL: [ControllerKind; 4] = [ControllerKind::Madrpc, ControllerKind::Ofmpc, ControllerKind::Ladrc, ControllerKind::Pid];

    /// The name of the controller, as in `[controller.<name>]` and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            ControllerKind::Madrpc => "madrpc",
            ControllerKind::Ladrc => "ladrc",
            ControllerKind::Ofmpc => "ofmpc",
            ControllerKind::Pid => "pid",
        }
    }
}

impl std::str::FromStr for ControllerKind {
    type Err = String;
    /// `madrpc`, `ofmpc`, `ladrc` or `pid`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ControllerKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown controller {s:?} (expected `madrpc`, `ofmpc`, `ladrc` or `pid`)"))
    }
}

/// The scenario's tuning table for a controller, or an error naming the missing table.
pub fn tuning<'a>(scenario: &'a Scenario, name: &str) -> Result<&'a toml::Table, ConfigError> {
    scenario.controller.get(name).ok_or_else(|| {
        ConfigError::new(
            format!("controller.{name}"),
            "(missing)",
            format!("scenario `{}` has no [controller.{name}] table", scenario.name),
        )
    })
}

/// The loop facts of a scenario, with `y0` the plant's output at the first sample.
pub fn loop_setup(scenario: &Scenario, y0: f64) -> LoopSetup {
    LoopSetup { ts: scenario.ts, limits: scenario.limits, u_ss: scenario.u_ss, y0 }
}

/// Build and validate a controller (docs/method.md §2); warnings are returned beside it.
///
/// `ofmpc_model` is the OF-MPC's linear model of the nominal plant (it is a model-based
/// controller: the plant side supplies the model, e.g. `plant_process::nominal::linear_model`);
/// the other controllers need none.
pub fn build_controller(
    kind: ControllerKind,
    scenario: &Scenario,
    y0: f64,
    ofmpc_model: Option<LinearModel>,
) -> Result<(Box<dyn Controller>, Vec<String>), ConfigError> {
    let setup = loop_setup(scenario, y0);
    match kind {
        ControllerKind::Madrpc => {
            let cfg = MadrpcConfig::from_table(tuning(scenario, "madrpc")?)?;
            let c = Madrpc::new(cfg, setup)?;
            let w = c.warnings().to_vec();
            Ok((Box::new(c), w))
        }
        ControllerKind::Ladrc => {
            let c = Ladrc::new(LadrcConfig::from_table(tuning(scenario, "ladrc")?)?, setup)?;
            let w = c.warnings().to_vec();
            Ok((Box::new(c), w))
        }
        ControllerKind::Ofmpc => {
            let cfg = OfmpcConfig::from_table(tuning(scenario, "ofmpc")?)?;
            let model = ofmpc_model.ok_or_else(|| {
                model_error(
                    "OF-MPC is model-based: it needs the plant's linear model (a built-in or transfer_function plant, or `nominal_plant`)",
                )
            })?;
            let c = OfMpc::new(cfg, model, setup)?;
            let w = c.warnings().to_vec();
            Ok((Box::new(c), w))
        }
        ControllerKind::Pid => Ok((Box::new(Pid::new(PidConfig::from_table(tuning(scenario, "pid")?)?, setup)?), Vec::new())),
    }
}

/// Check every `[controller.<name>]` table of a loop file, whether or not a command uses it:
/// the name is one of [`ControllerKind::ALL`], the table parses, and every rule that does not
/// need the plant holds (MADRPC, LADRC and PID are built and thrown away; OF-MPC's model-free
/// rules are checked). `y0` enters no rule; `0` is used. Returns the warnings.
pub fn validate_tunings(scenario: &Scenario) -> Result<Vec<String>, ConfigError> {
    let setup = loop_setup(scenario, 0.0);
    let mut warnings = Vec::new();
    for (name, table) in &scenario.controller {
        let kind: ControllerKind = name.parse().map_err(|e: String| ConfigError::new(format!("controller.{name}"), "(table)", e))?;
        match kind {
            ControllerKind::Madrpc => warnings.extend(Madrpc::new(MadrpcConfig::from_table(table)?, setup)?.warnings().iter().cloned()),
            ControllerKind::Ladrc => warnings.extend(Ladrc::new(LadrcConfig::from_table(table)?, setup)?.warnings().iter().cloned()),
            ControllerKind::Pid => {
                Pid::new(PidConfig::from_table(table)?, setup)?;
            }
            ControllerKind::Ofmpc => warnings.extend(OfmpcConfig::from_table(table)?.validate(&setup)?),
        }
    }
    Ok(warnings)
}
