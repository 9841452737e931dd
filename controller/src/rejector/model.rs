//! The modified plant (docs/method.md §3, \[18\]–\[20\], \[28\]): a first-order lag plus integrator with
//! apparent time constant `tau` and nominal critical gain `b0`, discretised with zero-order
//! hold at `Ts`.

use nalgebra::{Matrix2, Vector2};

/// ZOH discretisation of `x1' = x2`, `x2' = -x2/tau + b0 u0`, `y = x1`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModifiedPlant {
    /// Sample time `Ts` (time unit of the scenario).
    pub ts: f64,
    /// Apparent time constant `tau` of the lag.
    pub tau: f64,
    /// Critical gain `b0 = K/tau`; its sign is the plant gain's.
    pub b0: f64,
    /// `a = exp(-Ts/tau)`.
    pub a: f64,
    /// `g1 = tau Ts - tau^2 (1 - a)`.
    pub g1: f64,
    /// `g2 = tau (1 - a)`.
    pub g2: f64,
}

impl ModifiedPlant {
    /// Discretise at `ts` with the closed forms of docs/method.md §3 (`1 - a` from `expm1`).
    /// Nothing is validated here: [`MadrpcConfig::validate`](crate::MadrpcConfig::validate) checks the values.
    pub fn new(ts: f64, tau: f64, b0: f64) -> Self {
        let a = (-ts / tau).exp();
        // `1 - a` via exp_m1 keeps its relative accuracy when Ts << tau.
        let one_minus_a = -(-ts / tau).exp_m1();
        let g1 = tau * ts - tau * tau * one_minus_a;
        let g2 = tau * one_minus_a;
        ModifiedPlant { ts, tau, b0, a, g1, g2 }
    }

    /// `1 - a`, computed accurately.
    pub fn one_minus_a(&self) -> f64 {
        -(-self.ts / self.tau).exp_m1()
    }

    /// State matrix `A` of \[28\].
    pub fn a_matrix(&self) -> Matrix2<f64> {
        Matrix2::new(1.0, self.g2, 0.0, self.a)
    }

    /// Input vector `B = b0 [g1, g2]'`.
    pub fn b_vector(&self) -> Vector2<f64> {
        Vector2::new(self.b0 * self.g1, self.b0 * self.g2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    /// The closed forms equal the matrix exponential of the augmented continuous model
    /// `[[Ac, Bc],[0, 0]] Ts`, an independent computation of the ZOH.
    #[test]
    fn discretisation_equals_matrix_exponential() {
        for &(ts, tau, b0) in &[(0.05, 0.9, 2.8), (0.1, 1.0, 2.4), (0.1, 1.62, 4.5), (0.083, 1.0, 0.03), (1e-4, 3.0, -7.0)] {
            let m = ModifiedPlant::new(ts, tau, b0);
            let aug = Matrix3::new(0.0, 1.0, 0.0, 0.0, -1.0 / tau, b0, 0.0, 0.0, 0.0) * ts;
            let e = aug.exp();
            let a = m.a_matrix();
            let b = m.b_vector();
            for i in 0..2 {
                for j in 0..2 {
                    assert!((a[(i, j)] - e[(i, j)]).abs() < 1e-12, "A[{i},{j}] at ts={ts}");
                }
                let scale = b[i].abs().max(1e-300);
                assert!((b[i] - e[(i, 2)]).abs() / scale < 1e-9, "B[{i}] at ts={ts}: {} vs {}", b[i], e[(i, 2)]);
            }
        }
    }
}
