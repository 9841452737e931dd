//! Prediction matrices of the modified plant (spec §5, [31], [49]), built once.
//!
//! ```text
//! y_f  = P x_k + V u0_{k-1} + G du0      samples k+1 .. k+p
//! yt_f = Pt x_k + Vt u0_{k-1} + Gt du0   samples k+p+1 .. k+p+n, n = 2
//! P_i = C A^i,  V_i = sum_{j<i} C A^j B,  G_{i,j} = sum_{m=0}^{i-1-j} C A^m B  (j < min(i, c))
//! ```

use crate::rejector::ModifiedPlant;
use nalgebra::{DMatrix, DVector};

/// Number of extra terminal samples (the model order, spec §2).
pub const TERMINAL_SAMPLES: usize = 2;

#[derive(Debug, Clone, PartialEq)]
pub struct PredictionMatrices {
    pub p: usize,
    pub c: usize,
    /// `p x 2`.
    pub p_mat: DMatrix<f64>,
    /// `p`.
    pub v: DVector<f64>,
    /// `p x c`.
    pub g: DMatrix<f64>,
    /// `2 x 2`.
    pub pt: DMatrix<f64>,
    /// `2`.
    pub vt: DVector<f64>,
    /// `2 x c`.
    pub gt: DMatrix<f64>,
}

impl PredictionMatrices {
    pub fn new(model: &ModifiedPlant, p: usize, c: usize) -> Self {
        let a = model.a_matrix();
        let b = model.b_vector();
        let total = p + TERMINAL_SAMPLES;
        // Rows i = 1..p+2 of C A^i and the step-response coefficients s_i = sum_{m<i} C A^m B.
        let mut ca = vec![[0.0; 2]; total + 1];
        let mut step = vec![0.0; total + 1];
        let mut a_pow = nalgebra::Matrix2::identity();
        for i in 0..=total {
            ca[i] = [a_pow[(0, 0)], a_pow[(0, 1)]];
            if i > 0 {
                let cam1b = ca[i - 1][0] * b[0] + ca[i - 1][1] * b[1];
                step[i] = step[i - 1] + cam1b;
            }
            a_pow *= a;
        }
        let rows = |range: std::ops::Range<usize>| {
            let n = range.len();
            let mut pm = DMatrix::zeros(n, 2);
            let mut v = DVector::zeros(n);
            let mut g = DMatrix::zeros(n, c);
            for (r, i) in range.enumerate() {
                pm[(r, 0)] = ca[i][0];
                pm[(r, 1)] = ca[i][1];
                v[r] = step[i];
                for j in 0..c.min(i) {
                    g[(r, j)] = step[i - j];
                }
            }
            (pm, v, g)
        };
        let (p_mat, v, g) = rows(1..p + 1);
        let (pt, vt, gt) = rows(p + 1..total + 1);
        PredictionMatrices { p, c, p_mat, v, g, pt, vt, gt }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Brute force: simulate the modified plant step by step with u0 = u0_prev + cumsum(du0).
    fn simulate(model: &ModifiedPlant, x0: [f64; 2], u0_prev: f64, du0: &[f64], steps: usize) -> Vec<f64> {
        let (a, b) = (model.a_matrix(), model.b_vector());
        let mut x = nalgebra::Vector2::new(x0[0], x0[1]);
        let mut u0 = u0_prev;
        let mut ys = Vec::new();
        for k in 0..steps {
            if k < du0.len() {
                u0 += du0[k];
            }
            x = a * x + b * u0;
            ys.push(x[0]);
        }
        ys
    }

    proptest! {
        #[test]
        fn predictions_equal_step_by_step_simulation(
            ts in 0.01f64..0.2, tau in 0.3f64..3.0, b0 in -5.0f64..5.0,
            c in 2usize..12, extra in 0usize..30,
            x0 in prop::array::uniform2(-3.0f64..3.0), u0_prev in -5.0f64..5.0,
            seed in prop::collection::vec(-1.0f64..1.0, 12),
        ) {
            let p = c + extra;
            let model = ModifiedPlant::new(ts, tau, b0);
            let m = PredictionMatrices::new(&model, p, c);
            let du0 = &seed[..c];
            let sim = simulate(&model, x0, u0_prev, du0, p + 2);
            let x = DVector::from_column_slice(&x0);
            let d = DVector::from_column_slice(du0);
            let yf = &m.p_mat * &x + &m.v * u0_prev + &m.g * &d;
            let yt = &m.pt * &x + &m.vt * u0_prev + &m.gt * &d;
            for i in 0..p {
                prop_assert!((yf[i] - sim[i]).abs() < 1e-9 * (1.0 + sim[i].abs()), "row {}", i);
            }
            for i in 0..2 {
                prop_assert!((yt[i] - sim[p + i]).abs() < 1e-9 * (1.0 + sim[p + i].abs()));
            }
        }
    }
}
