//! The benchmark plants of spec §7.
//!
//! * [`linear`]: generic strictly proper SISO plant with exact ZOH (matrix exponential).
//! * [`models`]: DC motor, `G_F`, `G_R` as parametrised linear plants.
//! * [`cstr`]: the non-linear CSTR, integrated with [`rk`] (adaptive Dormand–Prince 5(4)).
//! * [`params`]: named parameters and their validity rules.

pub mod cstr;
pub mod linear;
pub mod models;
pub mod params;
pub mod rk;

pub use cstr::{Cstr, CstrSteadyState};
pub use linear::{LinearPlant, StateSpace};
pub use models::{dc_motor, gf, gr};
