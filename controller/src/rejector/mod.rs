//! The disturbance rejector (docs/method.md §4): the current ESO plus the compensation `ur = xh3/b0` that
//! forces the unknown plant to behave like the modified plant of docs/method.md §3.

pub mod eso;
pub mod model;

pub use eso::{CurrentEso, EsoError};
pub use model::ModifiedPlant;

use nalgebra::Vector3;

/// ESO + compensation \[26\]: `u_k = u0_k - ur_k`, `ur_k = xh3_k / b0`.
#[derive(Debug, Clone, PartialEq)]
pub struct DisturbanceRejector {
    eso: CurrentEso,
}

impl DisturbanceRejector {
    /// The current ESO of `model` with bandwidth `wo` (rad per time unit), refused when its
    /// gains fail the start-up check of docs/method.md §4. The estimate starts at zero; call
    /// [`DisturbanceRejector::reset`] before the first sample.
    pub fn new(model: ModifiedPlant, wo: f64) -> Result<Self, EsoError> {
        Ok(DisturbanceRejector { eso: CurrentEso::new(model, wo)? })
    }

    /// Start from `[y0, 0, -b0 u_ss]`: at rest under `u_ss` with `u0 = 0` (docs/method.md §7 conventions).
    pub fn reset(&mut self, y0: f64, u_ss: f64) {
        let b0 = self.eso.model().b0;
        self.eso.reset(Vector3::new(y0, 0.0, -b0 * u_ss));
    }

    /// Continue from another rejector's estimate (a bumpless swap, docs/method.md §5b).
    pub fn set_estimate(&mut self, xh: Vector3<f64>) {
        self.eso.reset(xh);
    }

    /// Observer update with the measurement (or prediction only when it is missing), fed the
    /// input actually applied over the last interval. Returns the new estimate.
    pub fn observe(&mut self, y: Option<f64>, u_applied_prev: f64) -> Vector3<f64> {
        match y {
            Some(y) => self.eso.update(y, u_applied_prev),
            None => self.eso.update_without_measurement(u_applied_prev),
        }
    }

    /// The rejector's contribution `ur = xh3 / b0`.
    pub fn compensation(&self) -> f64 {
        self.eso.state()[2] / self.eso.model().b0
    }

    /// The current ESO (gains, pole, estimate).
    pub fn eso(&self) -> &CurrentEso {
        &self.eso
    }

    /// The modified plant (`Ts`, `tau`, `b0`) the rejector enforces.
    pub fn model(&self) -> &ModifiedPlant {
        self.eso.model()
    }
}
