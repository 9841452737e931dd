//! The controllers the paper compares MADRPC with (docs/method.md §6), behind the same
//! [`Controller`](crate::Controller) interface, the same limits and the same audit:
//!
//! - [`ladrc`]: linear ADRC, second-order integrator-chain current ESO, law \[17\];
//! - [`ofmpc`]: offset-free state-space MPC on the plant's own discretised linear model, with
//!   the same QP structure and step logic as MADRPC ([`mpc_core`](crate::predictive::mpc_core));
//! - [`pid`]: the SIMC-tuned PID of the DC motor experiment.
//!
//! [`linalg`] holds the small pole-placement helpers (characteristic polynomials, Ackermann's
//! formula for a current observer) their start-up checks and tests use.

pub mod ladrc;
pub mod linalg;
pub mod ofmpc;
pub mod pid;

pub use ladrc::{Ladrc, LadrcConfig};
pub use ofmpc::{OfMpc, OfmpcConfig};
pub use pid::{Pid, PidConfig};

use crate::config::ConfigError;
use serde::de::DeserializeOwned;

/// Parse a `[controller.<name>]` table into its configuration type; errors name the table.
pub(crate) fn parse_table<T: DeserializeOwned>(name: &str, table: &toml::Table) -> Result<T, ConfigError> {
    T::deserialize(toml::Value::Table(table.clone())).map_err(|e| ConfigError::new(format!("controller.{name}"), "(table)", e.to_string()))
}

/// `v` must be finite and `> 0`; the error names `controller.<table>.<field>`.
pub(crate) fn positive(table: &str, field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(format!("controller.{table}.{field}"), v, "must be a finite number > 0"))
    }
}

/// An observer bandwidth: refused above `2 pi / Ts`, warned about above a fifth of it (docs/method.md §2).
pub(crate) fn observer_bandwidth(table: &str, wo: f64, ts: f64, warnings: &mut Vec<String>) -> Result<(), ConfigError> {
    positive(table, "wo", wo)?;
    let limit = 2.0 * std::f64::consts::PI / ts;
    if wo > limit {
        return Err(ConfigError::new(
            format!("controller.{table}.wo"),
            wo,
            format!("must be <= 2*pi/Ts = {limit:.4}: a faster observer than the sampling supports"),
        ));
    }
    if wo > limit / 5.0 {
        warnings.push(format!(
            "controller.{table}.wo = {wo} is above (2*pi/Ts)/5 = {:.4}: observers are best kept five to ten times slower than the sampling",
            limit / 5.0
        ));
    }
    Ok(())
}
