//! The plants.
//!
//! * [`linear`]: generic SISO plant with exact ZOH (matrix exponential).
//! * [`models`]: DC motor, `G_F`, `G_R` as parametrised linear plants.
//! * [`transfer_function`]: a user's own `num(s)/den(s) exp(-delay s)`.
//! * [`cstr`]: the non-linear CSTR, integrated with [`rk`] (adaptive Dormand–Prince 5(4)).
//! * [`params`]: named parameters and their validity rules.

pub mod cstr;
pub mod linear;
pub mod models;
pub mod params;
pub mod rk;
pub mod transfer_function;

pub use cstr::{Cstr, CstrParams, CstrSteadyState};
pub use linear::{LinearPlant, StateSpace};
pub use models::{dc_motor, gf, gr};
pub use transfer_function::{TransferFunctionPlant, TransferFunctionSpec};
