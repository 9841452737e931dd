//! Linear models of the loop's plant for a model-based controller (the OF-MPC comparison of
//! docs/method.md §6): the plant's own realisation sampled with an exact ZOH at `Ts`, or the
//! CSTR linearised at its operating point, with the operating point.

use nalgebra::{DMatrix, DVector};

use crate::plants::{cstr, linear::StateSpace, models};
use crate::spec::PlantSpec;

/// A discrete linear model `x+ = A x + B u`, `y = C x` in deviation variables around the
/// operating point `(x_op, u_op, y_op)`.
#[derive(Debug, Clone, PartialEq)]
pub struct DiscreteModel {
    pub a: DMatrix<f64>,
    pub b: DVector<f64>,
    pub c: DVector<f64>,
    pub x_op: DVector<f64>,
    pub u_op: f64,
    pub y_op: f64,
    /// Where the model came from (for reports).
    pub source: String,
}

/// Which linear model of the CSTR to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CstrLinearisation {
    /// Our exact-ZOH linearisation at the operating point.
    Own,
    /// The matrices printed in the paper (docs/method.md §7).
    Paper,
}

/// The model of `plant` at sample time `ts`, around the steady state under `u_ss`.
pub fn linear_model(plant: &PlantSpec, cstr_model: CstrLinearisation, ts: f64, u_ss: f64) -> Result<DiscreteModel, String> {
    let ss = match plant {
        PlantSpec::DcMotor { k, t } => models::dc_motor_ss(&[*k, *t])?,
        PlantSpec::Gf { k, b } => models::gf_ss(&[*k, *b])?,
        PlantSpec::Gr { b, t, order } => {
            let o = models::check_gr_order(*order).map_err(|e| e.to_string())?;
            models::gr_ss(&[*b, *t], o)?
        }
        PlantSpec::TransferFunction(tf) => {
            tf.check(ts).map_err(|e| e.to_string())?;
            if tf.delay != 0.0 {
                return Err("a linear model with a dead time is not supported: give the plant without `delay`".into());
            }
            StateSpace::from_transfer_function(&tf.num, &tf.den)?
        }
        PlantSpec::External {} => return Err("an external plant has no model here: give `nominal_plant` (e.g. a transfer_function)".into()),
        PlantSpec::Cstr(p) => {
            let st = cstr::steady_state(p, u_ss)?;
            let (a, b, source) = match cstr_model {
                CstrLinearisation::Own => {
                    let (a, b) = cstr::linearise_zoh(p, &st.x, u_ss, ts)?;
                    (a, b, format!("CSTR, own exact-ZOH linearisation at q = {u_ss}, CA = {:.6}, T = {:.4}", st.x[0], st.x[1]))
                }
                CstrLinearisation::Paper => (cstr::PAPER_CSTR_A, cstr::PAPER_CSTR_B, "CSTR, the paper's printed linear model".to_owned()),
            };
            return Ok(DiscreteModel {
                a: DMatrix::from_row_slice(2, 2, &[a[0][0], a[0][1], a[1][0], a[1][1]]),
                b: DVector::from_column_slice(&b),
                c: DVector::from_column_slice(&[1.0, 0.0]),
                x_op: DVector::from_column_slice(&st.x),
                u_op: u_ss,
                y_op: st.x[0],
                source,
            });
        }
    };
    let (a, b) = ss.zoh(ts)?;
    let x_op = ss.steady_state(u_ss)?;
    let y_op = ss.c.dot(&x_op);
    let source = format!("{plant:?}, exact ZOH at Ts = {ts}");
    Ok(DiscreteModel { a, b, c: ss.c.clone(), x_op, u_op: u_ss, y_op, source })
}
