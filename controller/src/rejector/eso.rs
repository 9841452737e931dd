//! Current-type extended state observer of the modified plant (docs/method.md §4, \[21\]–\[25\]).
//!
//! Extended state `xh = [y, y', f]`: the modified plant's output, its rate, and the total
//! perturbation `f` that lumps everything the real plant does differently.

use super::model::ModifiedPlant;
use nalgebra::{Matrix3, Vector3};

/// Why observer gains were refused at start-up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EsoError {
    /// The characteristic polynomial of the error matrix `Ao - l Co Ao` deviates from the
    /// designed `(z - zo)^3` by more than the tolerance (docs/method.md §2, §4).
    #[error(
        "observer gains are numerically unreliable for Ts = {ts}, tau = {tau}, wo = {wo}: \
         the characteristic polynomial of Ao - l Co Ao deviates from (z - zo)^3 by {deviation:e} \
         (tolerance {tolerance:e}); Ts/tau or wo*Ts is too small or too large"
    )]
    PolynomialMismatch {
        /// Sample time `Ts`.
        ts: f64,
        /// Apparent time constant `tau` of the modified plant.
        tau: f64,
        /// ESO bandwidth `wo` (rad per time unit).
        wo: f64,
        /// Largest deviation of a coefficient from the design.
        deviation: f64,
        /// The tolerance `1e-9 (1 + max|l_i| (|g1| + |g2| + 1))`, scaled with the gains.
        tolerance: f64,
    },
    /// A gain \[23\]–\[25\] is not finite (`tau (1 - a)` underflows).
    #[error("observer gains are not finite for Ts = {ts}, tau = {tau}, wo = {wo} (tau*(1-a) underflows)")]
    NonFinite {
        /// Sample time `Ts`.
        ts: f64,
        /// Apparent time constant `tau` of the modified plant.
        tau: f64,
        /// ESO bandwidth `wo` (rad per time unit).
        wo: f64,
    },
}

/// Relative tolerance of the start-up polynomial check (times `1 + max|l_i| (|g1| + |g2| + 1)`).
pub const POLYNOMIAL_TOLERANCE: f64 = 1e-12;

/// The current ESO with all three error poles at `zo = exp(-wo Ts)`.
#[derive(Debug, Clone, PartialEq)]
pub struct CurrentEso {
    model: ModifiedPlant,
    /// Observer pole.
    zo: f64,
    /// Gains `[l1, l2, l3]` of [23]–[25].
    l: Vector3<f64>,
    ao: Matrix3<f64>,
    bo: Vector3<f64>,
    xh: Vector3<f64>,
}

/// Coefficients `[c2, c1, c0]` of the monic characteristic polynomial
/// `z^3 + c2 z^2 + c1 z + c0` of a 3x3 matrix (Faddeev–LeVerrier, exact for 3x3).
pub fn characteristic_polynomial(m: &Matrix3<f64>) -> [f64; 3] {
    let tr = m.trace();
    let m2 = m * m;
    let c2 = -tr;
    let c1 = 0.5 * (tr * tr - m2.trace());
    let c0 = -m.determinant();
    [c2, c1, c0]
}

impl CurrentEso {
    /// Gains \[23\]–\[25\] for the triple pole `zo = exp(-wo Ts)`, verified against the
    /// characteristic polynomial (docs/method.md §4).
    pub fn new(model: ModifiedPlant, wo: f64) -> Result<Self, EsoError> {
        let ModifiedPlant { ts, tau, a, g1, g2, b0, .. } = model;
        let one_minus_a = model.one_minus_a();
        let zo = (-wo * ts).exp();
        let l1 = 1.0 - zo.powi(3) / a;
        let l3 = (1.0 - zo).powi(3) / (tau * ts * one_minus_a);
        let l2 = (2.0 * a - l1 * (1.0 + a) + l3 * (tau * tau * one_minus_a - a * tau * ts) - 3.0 * zo * zo + 1.0) / (tau * one_minus_a);
        let l = Vector3::new(l1, l2, l3);
        if !(l1.is_finite() && l2.is_finite() && l3.is_finite()) {
            return Err(EsoError::NonFinite { ts, tau, wo });
        }
        let ao = Matrix3::new(1.0, g2, g1, 0.0, a, g2, 0.0, 0.0, 1.0);
        let bo = Vector3::new(b0 * g1, b0 * g2, 0.0);
        let eso = CurrentEso { model, zo, l, ao, bo, xh: Vector3::zeros() };
        // Start-up check of docs/method.md §4: the error matrix must have the designed triple pole.
        let got = characteristic_polynomial(&eso.error_matrix());
        let want = [-3.0 * zo, 3.0 * zo * zo, -zo.powi(3)];
        let deviation = got.iter().zip(want.iter()).map(|(g, w)| (g - w).abs()).fold(0.0, f64::max);
        // The gains are O(1/(tau Ts (1-a))); rounding of the products scales with them. Well-posed
        // tunings match to a few ulp of `scale` (<= 4.4e-16 * scale, measured over Ts/tau from
        // 1e-8 to 1 and wo Ts up to 2 pi); the deviation grows past 1e-12 * scale only when
        // tau/Ts exceeds ~1e9 (a = exp(-Ts/tau) within 1e-10 of 1), where the gains are noise.
        let scale = 1.0 + l.amax() * (g1.abs() + g2.abs() + 1.0);
        let tolerance = POLYNOMIAL_TOLERANCE * scale;
        if !(deviation <= tolerance) {
            return Err(EsoError::PolynomialMismatch { ts, tau, wo, deviation, tolerance });
        }
        Ok(eso)
    }

    /// The observer error matrix `Ao - l Co Ao` of the current form \[21\].
    pub fn error_matrix(&self) -> Matrix3<f64> {
        let co_ao = self.ao.row(0).into_owned();
        self.ao - self.l * co_ao
    }

    /// The observer gains `l = [l1, l2, l3]` of \[23\]–\[25\].
    pub fn gains(&self) -> Vector3<f64> {
        self.l
    }
    /// The triple error pole `zo = exp(-wo Ts)`.
    pub fn pole(&self) -> f64 {
        self.zo
    }
    /// The modified plant the observer is built on.
    pub fn model(&self) -> &ModifiedPlant {
        &self.model
    }
    /// The current estimate `xh = [xh1, xh2, xh3]` of `[y, y', f]`.
    pub fn state(&self) -> Vector3<f64> {
        self.xh
    }
    /// `Ao`, the modified plant's `A` extended with the constant perturbation `f` (docs/method.md §4).
    pub fn ao(&self) -> &Matrix3<f64> {
        &self.ao
    }
    /// `Bo = b0 [g1, g2, 0]'` (docs/method.md §4).
    pub fn bo(&self) -> &Vector3<f64> {
        &self.bo
    }

    /// Set the estimate (start-up: `[y0, 0, -b0 u_ss]`, docs/method.md §7 conventions).
    pub fn reset(&mut self, xh: Vector3<f64>) {
        self.xh = xh;
    }

    /// Prediction with the applied input of the previous interval: `Ao xh + Bo u_{k-1}`.
    pub fn predict(&self, u_applied_prev: f64) -> Vector3<f64> {
        self.ao * self.xh + self.bo * u_applied_prev
    }

    /// One update of \[21\] in its two-stage form: predict, then correct with the innovation
    /// `y_k - xp[0]`.
    pub fn update(&mut self, y: f64, u_applied_prev: f64) -> Vector3<f64> {
        let xp = self.predict(u_applied_prev);
        self.xh = xp + self.l * (y - xp[0]);
        self.xh
    }

    /// A step without a measurement (rejected or missing sample): prediction only.
    pub fn update_without_measurement(&mut self, u_applied_prev: f64) -> Vector3<f64> {
        self.xh = self.predict(u_applied_prev);
        self.xh
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn polynomial_of_roots(z: f64) -> [f64; 3] {
        [-3.0 * z, 3.0 * z * z, -z * z * z]
    }

    /// Independent: expand det(zI - M) numerically at four points and fit the cubic.
    fn polynomial_by_evaluation(m: &Matrix3<f64>) -> [f64; 3] {
        // p(z) = z^3 + c2 z^2 + c1 z + c0; p(0) = c0, p(1), p(-1), solve for c2, c1.
        let p = |z: f64| (Matrix3::identity() * z - m).determinant();
        let c0 = p(0.0);
        let p1 = p(1.0) - 1.0 - c0; // c2 + c1
        let pm1 = p(-1.0) + 1.0 - c0; // c2 - c1
        [(p1 + pm1) / 2.0, (p1 - pm1) / 2.0, c0]
    }

    #[test]
    fn error_matrix_has_the_triple_pole_for_the_paper_tunings() {
        for &(ts, tau, b0, wo) in
            &[(0.05, 0.9, 2.8, 20.0), (0.05, 0.9, 2.8, 5.0), (0.1, 1.0, 2.4, 5.0), (0.1, 1.62, 4.5, 12.0), (0.083, 1.0, 0.03, 15.0)]
        {
            let eso = CurrentEso::new(ModifiedPlant::new(ts, tau, b0), wo).unwrap();
            let zo = (-wo * ts).exp();
            let want = polynomial_of_roots(zo);
            let got = characteristic_polynomial(&eso.error_matrix());
            let by_eval = polynomial_by_evaluation(&eso.error_matrix());
            for i in 0..3 {
                assert!((got[i] - want[i]).abs() < 1e-12, "coef {i}: {} vs {}", got[i], want[i]);
                assert!((by_eval[i] - want[i]).abs() < 1e-12, "coef {i} by evaluation");
            }
        }
    }

    /// A numeric pole placement (Ackermann's formula on the observer pair (Ao, Co Ao)) gives
    /// the same gains as the closed forms [23]–[25].
    #[test]
    fn gains_equal_ackermann_pole_placement() {
        for &(ts, tau, b0, wo) in &[(0.05, 0.9, 2.8, 20.0), (0.1, 1.62, 4.5, 12.0), (0.083, 1.0, 0.03, 15.0)] {
            let eso = CurrentEso::new(ModifiedPlant::new(ts, tau, b0), wo).unwrap();
            let ao = *eso.ao();
            let c = ao.row(0).into_owned(); // Co Ao
                                            // Observability matrix of (Ao, C): rows C, C Ao, C Ao^2.
            let obs = Matrix3::from_rows(&[c, c * ao, c * ao * ao]);
            let zo = (-wo * ts).exp();
            let phi = (ao - Matrix3::identity() * zo).pow(3);
            let l = phi * obs.try_inverse().unwrap() * nalgebra::Vector3::new(0.0, 0.0, 1.0);
            let want = eso.gains();
            for i in 0..3 {
                assert!((l[i] - want[i]).abs() <= 1e-8 * want[i].abs().max(1.0), "l{}: {} vs {}", i + 1, l[i], want[i]);
            }
        }
    }

    /// `Ao`, `Bo` are the ZOH of the extended continuous model `x1' = x2`,
    /// `x2' = -x2/tau + b0 u + f`, `f' = 0`: the matrix exponential of the augmented 4x4 system.
    #[test]
    fn extended_model_equals_matrix_exponential() {
        for &(ts, tau, b0) in &[(0.05, 0.9, 2.8), (0.1, 1.62, 4.5), (0.083, 1.0, 0.03)] {
            let eso = CurrentEso::new(ModifiedPlant::new(ts, tau, b0), 5.0).unwrap();
            #[rustfmt::skip]
            let aug = nalgebra::Matrix4::new(
                0.0, 1.0, 0.0, 0.0,
                0.0, -1.0 / tau, 1.0, b0,
                0.0, 0.0, 0.0, 0.0,
                0.0, 0.0, 0.0, 0.0,
            ) * ts;
            let e = aug.exp();
            for i in 0..3 {
                for j in 0..3 {
                    assert!((eso.ao()[(i, j)] - e[(i, j)]).abs() < 1e-12, "Ao[{i},{j}]");
                }
                assert!((eso.bo()[i] - e[(i, 3)]).abs() < 1e-12 * (1.0 + e[(i, 3)].abs()), "Bo[{i}]");
            }
        }
    }

    #[test]
    fn observer_converges_to_a_constant_perturbation() {
        // Simulate the modified plant with an unknown constant f; the ESO must recover y, y', f.
        let m = ModifiedPlant::new(0.05, 0.9, 2.8);
        let mut eso = CurrentEso::new(m, 20.0).unwrap();
        let f = 0.7; // enters like b0*u
        let (a, b) = (m.a_matrix(), m.b_vector());
        let mut x = nalgebra::Vector2::new(0.3, 0.0);
        let u = 0.2;
        for _ in 0..400 {
            x = a * x + b * (u + f / m.b0);
            eso.update(x[0], u);
        }
        let xh = eso.state();
        assert!((xh[0] - x[0]).abs() < 1e-8 && (xh[1] - x[1]).abs() < 1e-8);
        assert!((xh[2] - f).abs() < 1e-8, "f estimate {}", xh[2]);
    }

    #[test]
    fn refuses_gains_that_fail_the_polynomial_check() {
        // tau/Ts = 1e10: a = exp(-Ts/tau) is within 1e-11 of 1, the gains are finite but their
        // rounding puts the error polynomial ~1e-10 (relative) off the design: the polynomial
        // branch, not the non-finite one.
        let r = CurrentEso::new(ModifiedPlant::new(0.1, 1e9, 1.0), 0.5);
        assert!(matches!(r, Err(EsoError::PolynomialMismatch { .. })), "{r:?}");
        // Just inside: tau/Ts = 1e6 passes.
        assert!(CurrentEso::new(ModifiedPlant::new(0.1, 1e5, 1.0), 0.5).is_ok());
        // Ts/tau so small that tau (1 - a) underflows: the non-finite branch.
        let r = CurrentEso::new(ModifiedPlant::new(1e-300, 1.0, 1.0), 1.0);
        assert!(matches!(r, Err(EsoError::NonFinite { .. })), "{r:?}");
    }
}
