//! The linear benchmark plants of docs/method.md §7, as physically meaningful realisations (so that a
//! parameter change keeps the physical state):
//!
//! * DC motor `K/(s (T s + 1))`: `x = [angle, speed]`, `angle' = speed`, `T speed' = K u - speed`.
//! * `G_F = K/((s+1)(b s+1)(b^2 s+1)(b^3 s+1))`: a cascade of four lags, `x_i` = output of lag `i`.
//! * `G_R = (1 - b s)/(T s + 1)^order`: a cascade of `order` lags `1/(T s + 1)` followed by the
//!   zero, `y = x_n - b x_n'` with `x_n' = (x_{n-1} - x_n)/T`. `order >= 2` (order 1 would have a
//!   direct feedthrough, which a sampled plant read before its input is applied cannot represent).

use nalgebra::{DMatrix, DVector};

use super::linear::{LinearPlant, StateSpace, MAX_ORDER};
use super::params::{def, ParamDef, Rule};
use shared_types::PlantError;

/// Parameters of the DC motor: gain `k`, time constant `t`.
pub const DC_MOTOR_PARAMS: &[ParamDef] = &[def("k", Rule::NonZero), def("t", Rule::Positive)];
/// Parameters of `G_F`: gain `k`, ratio `b`.
pub const GF_PARAMS: &[ParamDef] = &[def("k", Rule::NonZero), def("b", Rule::Positive)];
/// Parameters of `G_R`: zero time constant `b` (any sign; `b > 0` is non-minimum phase), lag `t`.
pub const GR_PARAMS: &[ParamDef] = &[def("b", Rule::Finite), def("t", Rule::Positive)];

/// Realisation of the DC motor, `values = [k, t]`.
pub fn dc_motor_ss(values: &[f64]) -> Result<StateSpace, String> {
    let (k, t) = (values[0], values[1]);
    let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, -1.0 / t]);
    let b = DVector::from_column_slice(&[0.0, k / t]);
    let c = DVector::from_column_slice(&[1.0, 0.0]);
    StateSpace::new(a, b, c)
}

/// Realisation of `G_F`, `values = [k, b]`.
pub fn gf_ss(values: &[f64]) -> Result<StateSpace, String> {
    let (k, bb) = (values[0], values[1]);
    let taus = [1.0, bb, bb * bb, bb * bb * bb];
    let mut a = DMatrix::zeros(4, 4);
    for (i, &tau) in taus.iter().enumerate() {
        a[(i, i)] = -1.0 / tau;
        if i > 0 {
            a[(i, i - 1)] = 1.0 / tau;
        }
    }
    let mut b = DVector::zeros(4);
    b[0] = k / taus[0];
    let mut c = DVector::zeros(4);
    c[3] = 1.0;
    StateSpace::new(a, b, c)
}

/// Realisation of `G_R` of the given order, `values = [b, t]`.
pub fn gr_ss(values: &[f64], order: usize) -> Result<StateSpace, String> {
    let (bz, t) = (values[0], values[1]);
    if !(2..=MAX_ORDER).contains(&order) {
        return Err(format!("G_R order {order} must be within 2..={MAX_ORDER}"));
    }
    let n = order;
    let mut a = DMatrix::zeros(n, n);
    for i in 0..n {
        a[(i, i)] = -1.0 / t;
        if i > 0 {
            a[(i, i - 1)] = 1.0 / t;
        }
    }
    let mut b = DVector::zeros(n);
    b[0] = 1.0 / t;
    // y = x_n - b (x_{n-1} - x_n)/T
    let mut c = DVector::zeros(n);
    c[n - 1] = 1.0 + bz / t;
    c[n - 2] = -bz / t;
    StateSpace::new(a, b, c)
}

macro_rules! gr_order_fn {
    ($($n:literal => $f:ident),*) => {
        $(fn $f(v: &[f64]) -> Result<StateSpace, String> { gr_ss(v, $n) })*
        fn gr_realise(order: usize) -> Option<super::linear::Realise> {
            match order { $($n => Some($f as super::linear::Realise),)* _ => None }
        }
    };
}
gr_order_fn!(2 => gr2, 3 => gr3, 4 => gr4, 5 => gr5, 6 => gr6, 7 => gr7, 8 => gr8, 9 => gr9,
    10 => gr10, 11 => gr11, 12 => gr12, 13 => gr13, 14 => gr14, 15 => gr15, 16 => gr16);

/// The DC motor `K/(s (T s + 1))` (model `dc_motor`); integrating, so `u_ss` must be 0.
pub fn dc_motor(k: f64, t: f64, ts: f64, u_ss: f64) -> Result<LinearPlant, PlantError> {
    LinearPlant::with_params("dc_motor", DC_MOTOR_PARAMS, vec![k, t], dc_motor_ss, ts, u_ss)
}

/// `G_F` (model `gf`).
pub fn gf(k: f64, b: f64, ts: f64, u_ss: f64) -> Result<LinearPlant, PlantError> {
    LinearPlant::with_params("gf", GF_PARAMS, vec![k, b], gf_ss, ts, u_ss)
}

/// Check a `G_R` order.
pub fn check_gr_order(order: u32) -> Result<usize, PlantError> {
    let o = order as usize;
    if (2..=MAX_ORDER).contains(&o) {
        Ok(o)
    } else {
        Err(PlantError::InvalidParam {
            model: "gr",
            param: "order".to_owned(),
            value: f64::from(order),
            rule: "must be within 2..=16 (order 1 has a direct feedthrough)",
        })
    }
}

/// `G_R` of the given order (model `gr`).
pub fn gr(b: f64, t: f64, order: u32, ts: f64, u_ss: f64) -> Result<LinearPlant, PlantError> {
    let o = check_gr_order(order)?;
    let realise = gr_realise(o).expect("orders 2..=MAX_ORDER have a realisation");
    LinearPlant::with_params("gr", GR_PARAMS, vec![b, t], realise, ts, u_ss)
}
