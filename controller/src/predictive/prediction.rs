//! Prediction matrices of a linear SISO model (docs/method.md §5, \[31\], \[49\]), built once.
//!
//! ```text
//! y_f  = P x_k + V u0_{k-1} + G du0      samples k+1 .. k+p
//! yt_f = Pt x_k + Vt u0_{k-1} + Gt du0   samples k+p+1 .. k+p+n_t
//! P_i = C A^i,  V_i = sum_{j<i} C A^j B,  G_{i,j} = sum_{m=0}^{i-1-j} C A^m B  (j < min(i, c))
//! ```
//!
//! MADRPC uses the 2-state modified plant with `n_t = 2` ([`PredictionMatrices::new`]); the
//! OF-MPC comparison controller uses the plant's own discretised model of order `n` with
//! `n_t = n` terminal samples ([`PredictionMatrices::from_state_space`]).

use crate::rejector::ModifiedPlant;
use nalgebra::{DMatrix, DVector};

/// Number of extra terminal samples of MADRPC (the order of the modified plant, docs/method.md §2).
pub const TERMINAL_SAMPLES: usize = 2;

/// The constant prediction matrices of a model of order `n` (see the module documentation):
/// the outputs over the horizon and at the terminal samples as affine functions of the state
/// `x_k`, the last MPC output `u0_{k-1}` and the moves `du0`.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictionMatrices {
    /// Prediction horizon `p` (samples): rows of `P, V, G` are the outputs `y_{k+1} .. y_{k+p}`.
    pub p: usize,
    /// Control horizon `c`: columns of `G` and `Gt` are the moves `du0_0 .. du0_{c-1}`.
    pub c: usize,
    /// Number of extra terminal samples `n_t`.
    pub n_terminal: usize,
    /// `P`, `p x n`: row `i` is `C A^i` (`i = 1..p`), the free response to the state.
    pub p_mat: DMatrix<f64>,
    /// `V`, length `p`: the step response `s_i`, the free response to holding `u0_{k-1}`.
    pub v: DVector<f64>,
    /// `G`, `p x c`: the dynamic matrix, `G_{ij} = s_{i-j}` for `j < i`, else 0.
    pub g: DMatrix<f64>,
    /// `Pt`, `n_t x n`: as `P` for the terminal samples `k+p+1 .. k+p+n_t`.
    pub pt: DMatrix<f64>,
    /// `Vt`, length `n_t`: as `V` for the terminal samples.
    pub vt: DVector<f64>,
    /// `Gt`, `n_t x c`: as `G` for the terminal samples.
    pub gt: DMatrix<f64>,
}

impl PredictionMatrices {
    /// The MADRPC predictions on the modified plant (docs/method.md §5): 2 states, 2 terminal samples.
    pub fn new(model: &ModifiedPlant, p: usize, c: usize) -> Self {
        let a = model.a_matrix();
        let b = model.b_vector();
        let a = DMatrix::from_fn(2, 2, |i, j| a[(i, j)]);
        let b = DVector::from_column_slice(&[b[0], b[1]]);
        let c_out = DVector::from_column_slice(&[1.0, 0.0]);
        Self::from_state_space(&a, &b, &c_out, p, c, TERMINAL_SAMPLES)
    }

    /// Predictions of `x_{k+1} = A x_k + B u_k`, `y = C x` (any order `n`) over `p` samples
    /// plus `n_terminal` terminal samples, with `c` moves.
    pub fn from_state_space(a: &DMatrix<f64>, b: &DVector<f64>, c_out: &DVector<f64>, p: usize, c: usize, n_terminal: usize) -> Self {
        let n = a.nrows();
        assert!(a.ncols() == n && b.len() == n && c_out.len() == n, "inconsistent model dimensions");
        let total = p + n_terminal;
        // Rows i = 0..p+n_t of C A^i and the step-response coefficients s_i = sum_{m<i} C A^m B.
        let mut ca = vec![vec![0.0; n]; total + 1];
        let mut step = vec![0.0; total + 1];
        let mut a_pow = DMatrix::<f64>::identity(n, n);
        for i in 0..=total {
            for j in 0..n {
                ca[i][j] = (0..n).map(|m| c_out[m] * a_pow[(m, j)]).sum();
            }
            if i > 0 {
                let cam1b: f64 = (0..n).map(|j| ca[i - 1][j] * b[j]).sum();
                step[i] = step[i - 1] + cam1b;
            }
            a_pow = &a_pow * a;
        }
        let rows = |range: std::ops::Range<usize>| {
            let len = range.len();
            let mut pm = DMatrix::zeros(len, n);
            let mut v = DVector::zeros(len);
            let mut g = DMatrix::zeros(len, c);
            for (r, i) in range.enumerate() {
                for j in 0..n {
                    pm[(r, j)] = ca[i][j];
                }
                v[r] = step[i];
                for j in 0..c.min(i) {
                    g[(r, j)] = step[i - j];
                }
            }
            (pm, v, g)
        };
        let (p_mat, v, g) = rows(1..p + 1);
        let (pt, vt, gt) = rows(p + 1..total + 1);
        PredictionMatrices { p, c, n_terminal, p_mat, v, g, pt, vt, gt }
    }

    /// Model order `n` (columns of `P`).
    pub fn order(&self) -> usize {
        self.p_mat.ncols()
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
        #![proptest_config(ProptestConfig { failure_persistence: None, .. ProptestConfig::default() })]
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

    proptest! {
        #![proptest_config(ProptestConfig { cases: 32, failure_persistence: None, .. ProptestConfig::default() })]
        /// The n-state constructor agrees with a step-by-step simulation of a random model.
        #[test]
        fn general_order_predictions_equal_simulation(
            n in 1usize..6, c in 1usize..6, extra in 0usize..10, nt in 0usize..5,
            entries in prop::collection::vec(-0.6f64..0.6, 36), x0 in prop::collection::vec(-2.0f64..2.0, 6),
            u_prev in -2.0f64..2.0, du in prop::collection::vec(-1.0f64..1.0, 6),
        ) {
            let p = c + extra;
            let a = DMatrix::from_fn(n, n, |i, j| entries[i * 6 + j]);
            let b = DVector::from_fn(n, |i, _| entries[30 + i] + 0.1);
            let cv = DVector::from_fn(n, |i, _| entries[24 + i]);
            let m = PredictionMatrices::from_state_space(&a, &b, &cv, p, c, nt);
            let x = DVector::from_fn(n, |i, _| x0[i]);
            let d = DVector::from_column_slice(&du[..c]);
            let yf = &m.p_mat * &x + &m.v * u_prev + &m.g * &d;
            let yt = &m.pt * &x + &m.vt * u_prev + &m.gt * &d;
            let mut xs = x.clone();
            let mut u = u_prev;
            for k in 0..p + nt {
                if k < c { u += du[k]; }
                xs = &a * &xs + &b * u;
                let y = cv.dot(&xs);
                let got = if k < p { yf[k] } else { yt[k - p] };
                prop_assert!((got - y).abs() < 1e-9 * (1.0 + y.abs()), "sample {}", k);
            }
        }
    }
}
