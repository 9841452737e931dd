//! Building a controller of a given kind from a scenario's `[controller.<name>]` table.

use crate::comparison::{Ladrc, LadrcConfig, OfMpc, OfmpcConfig, Pid, PidConfig};
use crate::config::{ConfigError, LoopSetup, MadrpcConfig};
use crate::control::Controller;
use crate::madrpc::Madrpc;
use plant_process::Scenario;

/// The controllers this crate offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum ControllerKind {
    /// Modified Active Disturbance Rejection Predictive Control (the method of this project).
    Madrpc,
    /// Linear ADRC (comparison, spec §6).
    Ladrc,
    /// Offset-free state-space MPC on the plant's own linear model (comparison, spec §6).
    Ofmpc,
    /// SIMC-tuned PID (comparison, DC motor only, spec §6).
    Pid,
}

impl ControllerKind {
    /// Every kind, in display order.
    pub const ALL: [ControllerKind; 4] = [ControllerKind::Madrpc, ControllerKind::Ofmpc, ControllerKind::Ladrc, ControllerKind::Pid];

    pub fn as_str(self) -> &'static str {
        match self {
            ControllerKind::Madrpc => "madrpc",
            ControllerKind::Ladrc => "ladrc",
            ControllerKind::Ofmpc => "ofmpc",
            ControllerKind::Pid => "pid",
        }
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

/// Build and validate a controller (spec §2); warnings are returned beside it.
pub fn build_controller(kind: ControllerKind, scenario: &Scenario, y0: f64) -> Result<(Box<dyn Controller>, Vec<String>), ConfigError> {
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
            let c = OfMpc::new(OfmpcConfig::from_table(tuning(scenario, "ofmpc")?)?, &scenario.plant, setup)?;
            let w = c.warnings().to_vec();
            Ok((Box::new(c), w))
        }
        ControllerKind::Pid => Ok((Box::new(Pid::new(PidConfig::from_table(tuning(scenario, "pid")?)?, setup)?), Vec::new())),
    }
}
