//! Pole-placement helpers for single-output observers: characteristic polynomials, polynomials
//! from (complex) roots, the pole pattern of \[54\]–\[55\], and Ackermann's formula for a current
//! (predictor–corrector) observer.

use nalgebra::{Complex, DMatrix, DVector};

/// Coefficients `[1, c_{n-1}, .., c_0]` (descending powers) of the monic characteristic
/// polynomial `det(z I - M)`, by Faddeev–LeVerrier (exact in exact arithmetic).
pub fn characteristic_polynomial(m: &DMatrix<f64>) -> Vec<f64> {
    let n = m.nrows();
    let mut coeffs = vec![1.0; n + 1];
    let mut mk = DMatrix::<f64>::zeros(n, n);
    let id = DMatrix::<f64>::identity(n, n);
    for k in 1..=n {
        mk = m * &mk + &id * coeffs[k - 1];
        coeffs[k] = -(m * &mk).trace() / k as f64;
    }
    coeffs
}

/// Coefficients (descending, monic) of `prod (z - r_i)`; the imaginary parts cancel for
/// conjugate pairs and are dropped.
pub fn polynomial_from_roots(roots: &[Complex<f64>]) -> Vec<f64> {
    let mut c = vec![Complex::new(1.0, 0.0)];
    for &r in roots {
        let mut next = vec![Complex::new(0.0, 0.0); c.len() + 1];
        for (i, &ci) in c.iter().enumerate() {
            next[i] += ci;
            next[i + 1] -= ci * r;
        }
        c = next;
    }
    c.into_iter().map(|v| v.re).collect()
}

/// The `m` stable roots of `(s/wo)^(2m) = (-1)^(m+1)` (\[54\]): a Butterworth pattern of radius
/// `wo` (with a real root `-wo` when `m` is odd), in order of increasing angle.
pub fn butterworth_poles(m: usize, wo: f64) -> Vec<Complex<f64>> {
    let sign_phase = if (m + 1).is_multiple_of(2) { 0.0 } else { std::f64::consts::PI };
    (0..2 * m)
        .map(|k| (sign_phase + 2.0 * std::f64::consts::PI * k as f64) / (2 * m) as f64)
        .map(|theta| Complex::from_polar(wo, theta))
        .filter(|s| s.re < -1e-12 * wo)
        .collect()
}

/// `z = exp(s Ts)` (\[55\]).
pub fn discretise_poles(s: &[Complex<f64>], ts: f64) -> Vec<Complex<f64>> {
    s.iter().map(|&s| (s * ts).exp()).collect()
}

/// The bilinear (Tustin) map `z = (1 + s Ts/2) / (1 - s Ts/2)`, an alternative to \[55\].
pub fn discretise_poles_tustin(s: &[Complex<f64>], ts: f64) -> Vec<Complex<f64>> {
    let one = Complex::new(1.0, 0.0);
    s.iter().map(|&s| (one + s * (ts / 2.0)) / (one - s * (ts / 2.0))).collect()
}

/// Gain `L` of the prediction observer `x_{k+1|k} = A x_{k|k-1} + B u_k + L (y_k - C x_{k|k-1})`
/// whose error matrix `A - L C` has the characteristic polynomial `desired`: Ackermann's formula
/// `L = phi(A) O^{-1} e_n` with `O = [C; C A; ..; C A^{n-1}]`. `None` if `O` is singular.
pub fn ackermann_prediction(a: &DMatrix<f64>, c: &DVector<f64>, desired: &[f64]) -> Option<DVector<f64>> {
    ackermann(a, c.clone(), desired)
}

/// Gain `L` of the current observer `x_k = xp + L (y_k - C xp)`, `xp = A x_{k-1} + B u_{k-1}`,
/// whose error matrix `A - L C A` has the characteristic polynomial `desired` (descending,
/// monic, degree n): Ackermann's formula on the pair `(A, C A)`,
/// `L = phi(A) O^{-1} e_n` with `O = [C A; C A^2; ..; C A^n]`. `None` if `O` is singular
/// (the augmented model is not observable).
pub fn ackermann_current(a: &DMatrix<f64>, c: &DVector<f64>, desired: &[f64]) -> Option<DVector<f64>> {
    ackermann(a, a.transpose() * c, desired)
}

/// Ackermann's formula `L = phi(A) O^{-1} e_n` with the observability rows
/// `O = [r; r A; ..; r A^{n-1}]` starting from `first_row'` (`C` for the prediction observer,
/// `C A` for the current one).
fn ackermann(a: &DMatrix<f64>, first_row: DVector<f64>, desired: &[f64]) -> Option<DVector<f64>> {
    let n = a.nrows();
    assert_eq!(desired.len(), n + 1);
    let mut obs = DMatrix::zeros(n, n);
    let mut row = first_row;
    for i in 0..n {
        obs.set_row(i, &row.transpose());
        row = a.transpose() * row;
    }
    // phi(A) by Horner.
    let mut phi = DMatrix::<f64>::identity(n, n) * desired[0];
    for &coef in &desired[1..] {
        phi = &phi * a + DMatrix::<f64>::identity(n, n) * coef;
    }
    let mut en = DVector::zeros(n);
    en[n - 1] = 1.0;
    let w = obs.lu().solve(&en)?;
    let l = phi * w;
    l.iter().all(|v| v.is_finite()).then_some(l)
}

/// Largest coefficient difference of two polynomials of the same degree.
pub fn polynomial_distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn butterworth_pattern_has_m_stable_roots_of_radius_wo() {
        for m in 1..7 {
            let p = butterworth_poles(m, 3.0);
            assert_eq!(p.len(), m, "m = {m}");
            for s in &p {
                assert!((s.norm() - 3.0).abs() < 1e-12 && s.re < 0.0);
                // (s/wo)^(2m) = (-1)^(m+1)
                let v = (s / 3.0).powu(2 * m as u32);
                let want = if (m + 1).is_multiple_of(2) { 1.0 } else { -1.0 };
                assert!((v.re - want).abs() < 1e-9 && v.im.abs() < 1e-9);
            }
        }
        // m odd: the real root -wo is in the set.
        assert!(butterworth_poles(3, 2.0).iter().any(|s| (s.re + 2.0).abs() < 1e-12 && s.im.abs() < 1e-12));
    }

    #[test]
    fn ackermann_prediction_places_the_poles_of_a_minus_lc() {
        let a = DMatrix::from_row_slice(3, 3, &[0.9, 0.1, 0.0, 0.0, 0.8, 0.2, 0.1, 0.0, 0.7]);
        let c = DVector::from_column_slice(&[1.0, 0.0, 0.0]);
        let want = polynomial_from_roots(&discretise_poles_tustin(&butterworth_poles(3, 4.0), 0.1));
        let l = ackermann_prediction(&a, &c, &want).unwrap();
        let err = &a - &l * c.transpose();
        assert!(polynomial_distance(&characteristic_polynomial(&err), &want) < 1e-12);
    }

    #[test]
    fn tustin_maps_the_left_half_plane_into_the_unit_disc() {
        let z = discretise_poles_tustin(&butterworth_poles(4, 12.0), 0.1);
        for (z, s) in z.iter().zip(butterworth_poles(4, 12.0)) {
            assert!(z.norm() < 1.0);
            // inverse map s = (2/Ts) (z - 1)/(z + 1)
            let back = (z - 1.0) / (z + 1.0) * (2.0 / 0.1);
            assert!((back - s).norm() < 1e-12);
        }
    }

    #[test]
    fn characteristic_polynomial_of_a_companion_matrix() {
        // Companion of z^3 - 0.5 z^2 + 0.2 z - 0.1.
        let m = DMatrix::from_row_slice(3, 3, &[0.5, -0.2, 0.1, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        let c = characteristic_polynomial(&m);
        assert!(polynomial_distance(&c, &[1.0, -0.5, 0.2, -0.1]) < 1e-14, "{c:?}");
    }

    #[test]
    fn ackermann_places_the_poles_of_a_random_observable_pair() {
        let a = DMatrix::from_row_slice(3, 3, &[0.9, 0.1, 0.0, 0.0, 0.8, 0.2, 0.1, 0.0, 0.7]);
        let c = DVector::from_column_slice(&[1.0, 0.0, 0.0]);
        let want = polynomial_from_roots(&discretise_poles(&butterworth_poles(3, 4.0), 0.1));
        let l = ackermann_current(&a, &c, &want).unwrap();
        let err = &a - &l * (c.transpose() * &a);
        assert!(polynomial_distance(&characteristic_polynomial(&err), &want) < 1e-12);
    }
}
