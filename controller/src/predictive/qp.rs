//! Assembly of the MADRPC QP (docs/method.md §5, \[37\], \[40\]–\[44\], \[50\]–\[52\]).
//!
//! Decision vector `z = [du0_0 .. du0_{c-1}, xi1, xi2]` (nominal, one terminal slack shared by
//! both terminal rows) or `z = [du0, xi1, xi2_1, xi2_2]` (the slack-variable fallback, one slack
//! per terminal row). The matrices are constant and built here once; per step only `q`,
//! `b_ineq`, `b_eq` are filled, in O(p c).
//!
//! Inequality rows, in this order, each block present only when its limit is:
//!
//! | block | rows | left-hand side | right-hand side |
//! |---|---|---|---|
//! | `u_max` | c | `L du0` | `u_max - u0_{k-1} + ur_k` |
//! | `u_min` | c | `-L du0` | `-u_min + u0_{k-1} - ur_k` |
//! | `du_max` | c | `du0_i` | `du_max (+ u_{k-1} - u0_{k-1} + ur_k for i = 0)` |
//! | `du_min` | c | `-du0_i` | `-du_min (- u_{k-1} + u0_{k-1} - ur_k for i = 0)` |
//! | `y_max` | p | `G du0 - xi1` | `y_max - y_free` |
//! | `y_min` | p | `-G du0 - xi1` | `-y_min + y_free` |
//! | `xi1 >= 0` | 1 | `-xi1` | `0` |
//!
//! Equality rows (`n_t`, the number of terminal samples: 2 for MADRPC, the model order for
//! OF-MPC): `Gt du0 - xi2 = yr - yt_free`.
//!
//! The comparison OF-MPC (docs/method.md §6) uses the same rows "without compensation": `ur = 0` and
//! `u0_{k-1} = u_{k-1}`.

use super::active_set::Dot2;
use super::backend::{ParametricVectors, QpStructure};
use super::prediction::PredictionMatrices;
use nalgebra::{DMatrix, DVector};
use shared_types::Limits;

/// Cost weights of \[51\]/\[52\].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Weights {
    /// Weight `gamma` on the tracking error `||yr - y_f||^2`.
    pub gamma: f64,
    /// Weight `lambda` on the moves `||du0||^2`.
    pub lambda: f64,
    /// Weight `eps1` of the output-limit slack `xi1` (cost term `p eps1 xi1^2`).
    pub eps1: f64,
    /// Weight `eps2` of the terminal slack (`2 eps2 xi2^2` shared, `eps2 sum xi2_i^2` per row).
    pub eps2: f64,
}

/// How the terminal equality is softened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TerminalSlack {
    /// One slack `xi2` for both rows (the paper's \[52\]).
    Shared,
    /// One slack per row: the always-feasible fallback of docs/method.md §5.
    PerRow,
}

/// First row of each present inequality block.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct RowLayout {
    u_max: Option<usize>,
    u_min: Option<usize>,
    du_max: Option<usize>,
    du_min: Option<usize>,
    y_max: Option<usize>,
    y_min: Option<usize>,
    xi1: usize,
}

/// Per-step data the vectors depend on.
#[derive(Debug, Clone, Copy)]
pub struct StepVectors<'a> {
    /// Free response over the horizon, `P x_k + V u0_{k-1}` (length p).
    pub y_free: &'a [f64],
    /// Free terminal response `Pt x_k + Vt u0_{k-1}` (length `n_t`).
    pub yt_free: &'a [f64],
    /// Reference over the horizon (constant: no preview).
    pub r: f64,
    /// Last MPC output `u0_{k-1}`.
    pub u0_prev: f64,
    /// The input actually applied over the last interval, `u_{k-1}`.
    pub u_applied_prev: f64,
    /// Compensation `ur_k = xh3_k / b0`.
    pub ur: f64,
    /// The state `x_k` and the input `u_in` the free response was computed from, when known:
    /// `q` is then a (c x (n+2)) map of `(r, x, u_in)` instead of a (c x p) product.
    pub state: Option<(&'a [f64], f64)>,
}

/// The constant QP of one variant plus what is needed to fill its vectors.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcQp {
    /// The constant `H`, `A_ineq`, `A_eq` a backend is built from.
    pub structure: QpStructure,
    /// Whether the terminal rows share one slack (nominal) or have one each (fallback).
    pub slack: TerminalSlack,
    /// Prediction horizon `p` (samples).
    pub p: usize,
    /// Control horizon `c`: the first `c` entries of `z` are the moves `du0`.
    pub c: usize,
    limits: Limits,
    layout: RowLayout,
    /// `-2 gamma G'` (c x p), so `q_du = neg2_gamma_gt (r - y_free)`.
    neg2_gamma_gt: DMatrix<f64>,
    /// `q_du = M [r; x; u_in]` with `M = -2 gamma G' [1, -P, -V]` (c x (n+2)), precomputed.
    q_map: DMatrix<f64>,
    /// `q_map` row-major (the per-step product runs over contiguous rows).
    q_rows: Vec<f64>,
    /// `q`, `b_eq` and the output rows of `b_ineq` as affine maps of `theta = (r, x, u_in)`
    /// (the same products `fill_vectors` forms with a known state), for the backends.
    parametric: ParametricVectors,
    gamma: f64,
    /// The cost offset as a quadratic form of the state (see [`TrackingForm`]); `None` when the
    /// model is not of that form.
    tracking: Option<TrackingForm>,
}

/// `sum_i (r - y_free_i)^2` as a quadratic form of `w = (r - x_1, x_2, u_in)` for a two-state
/// model whose free response reads `x_1` with weight one (`P_i1 = 1` exactly, the modified
/// plant's integrator, docs/method.md §5): `r - y_free_i = w_0 - P_i2 w_1 - V_i w_2 = b_i'w`, so
/// the sum is `w'Gw` with `G = sum_i b_i b_i'` (3 x 3, summed at start-up in twice the working
/// precision). The terms of `w` go to zero with the tracking error, the velocity and the MPC
/// output at rest, so the form keeps its accuracy relative to the error it measures; it costs
/// nine products instead of the free response over the horizon and its sum.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingForm {
    /// `[G00, G11, G22, 2 G01, 2 G02, 2 G12]`.
    g: [f64; 6],
}

impl TrackingForm {
    /// The form of `P`, `V` (`None` unless two states with `P_i1 = 1` for every row).
    pub fn new(p_mat: &DMatrix<f64>, v: &DVector<f64>) -> Option<Self> {
        if p_mat.ncols() != 2 || (0..p_mat.nrows()).any(|i| p_mat[(i, 0)] != 1.0) {
            return None;
        }
        let mut acc = [Dot2::default(); 6];
        for i in 0..p_mat.nrows() {
            let b = [1.0, -p_mat[(i, 1)], -v[i]];
            for (k, (a, c)) in [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)].into_iter().enumerate() {
                acc[k].add_product(b[a], b[c]);
            }
        }
        let g = [acc[0].value(), acc[1].value(), acc[2].value(), 2.0 * acc[3].value(), 2.0 * acc[4].value(), 2.0 * acc[5].value()];
        g.iter().all(|v| v.is_finite()).then_some(TrackingForm { g })
    }

    /// `sum_i (r - y_free_i)^2` at `r`, `x = (x_1, x_2)`, `u_in`.
    #[inline]
    pub fn eval(&self, r: f64, x: [f64; 2], u_in: f64) -> f64 {
        let (w0, w1, w2) = (r - x[0], x[1], u_in);
        let g = &self.g;
        ((g[0] * w0 * w0 + g[1] * w1 * w1) + g[2] * w2 * w2) + ((g[3] * w0 * w1 + g[4] * w0 * w2) + g[5] * w1 * w2)
    }
}

impl MpcQp {
    /// Build the constant QP of one variant (docs/method.md §5): `H`, the inequality blocks of
    /// the limits present (in the order of the module documentation), the `n_t` terminal
    /// equality rows, and the precomputed maps that fill `q` per step.
    pub fn new(pred: &PredictionMatrices, w: &Weights, limits: &Limits, slack: TerminalSlack) -> Self {
        let (p, c) = (pred.p, pred.c);
        let n_slack2 = match slack {
            TerminalSlack::Shared => 1,
            TerminalSlack::PerRow => pred.n_terminal,
        };
        let n = c + 1 + n_slack2;
        let xi1 = c;
        let xi2 = c + 1;

        // H = blockdiag(2 (gamma G'G + lambda I), 2 p eps1, slack-2 block).
        let mut h = DMatrix::zeros(n, n);
        let gtg = pred.g.transpose() * &pred.g;
        for i in 0..c {
            for j in 0..c {
                h[(i, j)] = 2.0 * w.gamma * gtg[(i, j)];
            }
            h[(i, i)] += 2.0 * w.lambda;
        }
        h[(xi1, xi1)] = 2.0 * p as f64 * w.eps1;
        match slack {
            // n_t eps2 xi2^2 = 1/2 (2 n_t eps2) xi2^2 (the paper's 2 eps2 xi2^2 for n_t = 2; equal to
            // the per-row cost when all rows share the slack's value).
            TerminalSlack::Shared => h[(xi2, xi2)] = 2.0 * pred.n_terminal as f64 * w.eps2,
            // eps2 (xi2_1^2 + .. + xi2_nt^2)
            TerminalSlack::PerRow => {
                for i in 0..pred.n_terminal {
                    h[(xi2 + i, xi2 + i)] = 2.0 * w.eps2;
                }
            }
        }

        let mut rows: Vec<Vec<f64>> = Vec::new();
        let mut layout = RowLayout::default();
        let block = |present: bool, slot: &mut Option<usize>, rows: &mut Vec<Vec<f64>>, make: &dyn Fn(usize) -> Vec<f64>, count: usize| {
            if present {
                *slot = Some(rows.len());
                for i in 0..count {
                    rows.push(make(i));
                }
            }
        };
        let lower_ones = |sign: f64| move |i: usize| (0..n).map(|j| if j <= i { sign } else { 0.0 }).collect::<Vec<_>>();
        let unit = |sign: f64| move |i: usize| (0..n).map(|j| if j == i { sign } else { 0.0 }).collect::<Vec<_>>();
        let g = &pred.g;
        let output = |sign: f64| {
            move |i: usize| {
                (0..n)
                    .map(|j| {
                        if j < c {
                            sign * g[(i, j)]
                        } else if j == xi1 {
                            -1.0
                        } else {
                            0.0
                        }
                    })
                    .collect::<Vec<_>>()
            }
        };
        block(limits.u_max.is_some(), &mut layout.u_max, &mut rows, &lower_ones(1.0), c);
        block(limits.u_min.is_some(), &mut layout.u_min, &mut rows, &lower_ones(-1.0), c);
        block(limits.du_max.is_some(), &mut layout.du_max, &mut rows, &unit(1.0), c);
        block(limits.du_min.is_some(), &mut layout.du_min, &mut rows, &unit(-1.0), c);
        block(limits.y_max.is_some(), &mut layout.y_max, &mut rows, &output(1.0), p);
        block(limits.y_min.is_some(), &mut layout.y_min, &mut rows, &output(-1.0), p);
        layout.xi1 = rows.len();
        rows.push((0..n).map(|j| if j == xi1 { -1.0 } else { 0.0 }).collect());

        let a_ineq = DMatrix::from_fn(rows.len(), n, |i, j| rows[i][j]);
        let a_eq = DMatrix::from_fn(pred.n_terminal, n, |i, j| {
            if j < c {
                pred.gt[(i, j)]
            } else {
                match slack {
                    TerminalSlack::Shared if j == xi2 => -1.0,
                    TerminalSlack::PerRow if j == xi2 + i => -1.0,
                    _ => 0.0,
                }
            }
        });
        let q_map = {
            let nx = pred.p_mat.ncols();
            let mut basis = DMatrix::zeros(p, nx + 2);
            for i in 0..p {
                basis[(i, 0)] = 1.0;
                for j in 0..nx {
                    basis[(i, 1 + j)] = -pred.p_mat[(i, j)];
                }
                basis[(i, nx + 1)] = -pred.v[i];
            }
            pred.g.transpose() * basis * (-2.0 * w.gamma)
        };
        let parametric = Self::parametrisation(pred, &q_map, n, limits, &layout);
        MpcQp {
            structure: QpStructure { h, a_ineq, a_eq },
            slack,
            p,
            c,
            limits: *limits,
            layout,
            neg2_gamma_gt: pred.g.transpose() * (-2.0 * w.gamma),
            q_rows: (0..q_map.nrows()).flat_map(|j| q_map.row(j).iter().copied().collect::<Vec<_>>()).collect(),
            q_map,
            parametric,
            gamma: w.gamma,
            tracking: TrackingForm::new(&pred.p_mat, &pred.v),
        }
    }

    /// The vectors as affine maps of `theta = (r, x_1 .. x_nx, u_in)` (docs/method.md §5):
    /// `q_du = M theta`, `b_eq = r - Pt x - Vt u_in`, output rows `y_max - P_i x - V_i u_in` and
    /// `-y_min + P_i x + V_i u_in`. The magnitude and rate rows also depend on `u_{k-1}` and `ur_k`
    /// and are not described.
    fn parametrisation(
        pred: &PredictionMatrices,
        q_map: &DMatrix<f64>,
        n: usize,
        limits: &Limits,
        layout: &RowLayout,
    ) -> ParametricVectors {
        let (p, c, nx) = (pred.p, pred.c, pred.order());
        let m = nx + 2;
        let mut q = DMatrix::zeros(n, m);
        q.view_mut((0, 0), (c, m)).copy_from(q_map);
        let b_eq = DMatrix::from_fn(pred.n_terminal, m, |i, j| match j {
            0 => 1.0,
            j if j == m - 1 => -pred.vt[i],
            j => -pred.pt[(i, j - 1)],
        });
        let (mut rows, mut fi, mut i0) = (Vec::new(), Vec::new(), Vec::new());
        for (start, bound, sign) in [(layout.y_max, limits.y_max, 1.0), (layout.y_min, limits.y_min.map(|v| -v), -1.0)] {
            let (Some(r0), Some(bound)) = (start, bound) else { continue };
            for i in 0..p {
                rows.push(r0 + i);
                i0.push(bound);
                fi.push(0.0);
                fi.extend((0..nx).map(|j| -sign * pred.p_mat[(i, j)]));
                fi.push(-sign * pred.v[i]);
            }
        }
        let b_ineq = DMatrix::from_row_slice(rows.len(), m, &fi);
        ParametricVectors { q, b_eq, b_eq0: vec![0.0; pred.n_terminal], rows, b_ineq, b_ineq0: i0 }
    }

    /// The parametrisation of the vectors (see [`ParametricVectors`]); `theta` by [`MpcQp::theta`].
    pub fn parametric(&self) -> &ParametricVectors {
        &self.parametric
    }

    /// `theta = (r, x, u_in)` of a step whose vectors are filled from a known state (the form
    /// [`MpcQp::parametric`] describes); false (and `out` untouched) otherwise.
    pub fn theta(&self, s: &StepVectors<'_>, out: &mut [f64]) -> bool {
        match s.state {
            Some((x, u_in)) if x.len() + 2 == self.q_map.ncols() && out.len() == x.len() + 2 => {
                out[0] = s.r;
                out[1..=x.len()].copy_from_slice(x);
                out[x.len() + 1] = u_in;
                true
            }
            _ => false,
        }
    }

    /// Number of decision variables: `c + 2` (shared terminal slack) or `c + 1 + n_t` (per row).
    pub fn n(&self) -> usize {
        self.structure.n()
    }

    /// Fill `q` (length n), `b_ineq` (m_ineq) and `b_eq` (`n_t`) for one step. Allocation-free.
    pub fn fill_vectors(&self, s: &StepVectors<'_>, q: &mut [f64], b_ineq: &mut [f64], b_eq: &mut [f64]) {
        self.fill_step_vectors(s, q, b_ineq, b_eq, true);
    }

    /// [`MpcQp::fill_vectors`]; with `constant_parts = false` the entries that do not depend on
    /// the step (the slacks' zero cost terms, the rate rows after the first, the `xi1 >= 0` row)
    /// are left as they are: for buffers this QP filled before.
    pub fn fill_step_vectors(&self, s: &StepVectors<'_>, q: &mut [f64], b_ineq: &mut [f64], b_eq: &mut [f64], constant_parts: bool) {
        let (c, p) = (self.c, self.p);
        // Only the moves have a linear cost term.
        if constant_parts {
            q[c..].fill(0.0);
        }
        match s.state {
            // The modified plant (docs/method.md §5), unrolled: the same sums as the loop below.
            Some((&[x0, x1], u_in)) if self.q_map.ncols() == 4 => {
                for (qj, m) in q.iter_mut().zip(self.q_rows.chunks_exact(4)) {
                    let mut acc = m[0] * s.r + m[3] * u_in;
                    acc += m[1] * x0;
                    acc += m[2] * x1;
                    *qj = acc;
                }
            }
            Some((x, u_in)) if x.len() + 2 == self.q_map.ncols() => {
                let nx = x.len();
                // Row-major rows of the map: the same sum as M_j0 r + M_j,last u_in + sum_k M_j,1+k x_k.
                for (qj, m) in q.iter_mut().zip(self.q_rows.chunks_exact(nx + 2)) {
                    let mut acc = m[0] * s.r + m[nx + 1] * u_in;
                    for (mk, xk) in m[1..=nx].iter().zip(x) {
                        acc += mk * xk;
                    }
                    *qj = acc;
                }
            }
            _ => {
                for (j, qj) in q.iter_mut().enumerate().take(c) {
                    let row = self.neg2_gamma_gt.row(j);
                    let mut acc = 0.0;
                    for i in 0..p {
                        acc += row[i] * (s.r - s.y_free[i]);
                    }
                    *qj = acc;
                }
            }
        }
        let l = &self.limits;
        // Applied first increment = du0_0 + u0_{k-1} - ur_k - u_{k-1}  ([40]-[42], docs/method.md §5.2).
        let first_move_shift = s.u_applied_prev - s.u0_prev + s.ur;
        if let (Some(r0), Some(v)) = (self.layout.u_max, l.u_max) {
            b_ineq[r0..r0 + c].fill(v - s.u0_prev + s.ur);
        }
        if let (Some(r0), Some(v)) = (self.layout.u_min, l.u_min) {
            b_ineq[r0..r0 + c].fill(-v + s.u0_prev - s.ur);
        }
        if let (Some(r0), Some(v)) = (self.layout.du_max, l.du_max) {
            if constant_parts {
                b_ineq[r0..r0 + c].fill(v);
            }
            b_ineq[r0] = v + first_move_shift;
        }
        if let (Some(r0), Some(v)) = (self.layout.du_min, l.du_min) {
            if constant_parts {
                b_ineq[r0..r0 + c].fill(-v);
            }
            b_ineq[r0] = -v - first_move_shift;
        }
        if let (Some(r0), Some(v)) = (self.layout.y_max, l.y_max) {
            for i in 0..p {
                b_ineq[r0 + i] = v - s.y_free[i];
            }
        }
        if let (Some(r0), Some(v)) = (self.layout.y_min, l.y_min) {
            for i in 0..p {
                b_ineq[r0 + i] = -v + s.y_free[i];
            }
        }
        if constant_parts {
            b_ineq[self.layout.xi1] = 0.0;
        }
        for (i, b) in b_eq.iter_mut().enumerate() {
            *b = s.r - s.yt_free[i];
        }
    }

    /// The constant that turns the QP objective into the cost `J` of \[51\]:
    /// `J = 1/2 z'Hz + q'z + gamma ||yr - y_free||^2`.
    pub fn cost_offset(&self, s: &StepVectors<'_>) -> f64 {
        self.gamma * s.y_free.iter().map(|y| (s.r - y) * (s.r - y)).sum::<f64>()
    }

    /// Whether the vectors read the free response over the horizon: only for output limits
    /// (their right-hand sides) or when `q` is formed from it (no state given).
    pub fn reads_free_response(&self, s: &StepVectors<'_>) -> bool {
        self.layout.y_max.is_some() || self.layout.y_min.is_some() || s.state.is_none()
    }

    /// [`MpcQp::cost_offset`] from the state by the [`TrackingForm`] (no free response needed);
    /// `None` when the model has no such form.
    pub fn cost_offset_from_state(&self, r: f64, x: &[f64], u_in: f64) -> Option<f64> {
        match (self.tracking, x) {
            (Some(t), &[x0, x1]) => Some(self.gamma * t.eval(r, [x0, x1], u_in)),
            _ => None,
        }
    }

    /// [`MpcQp::cost_offset`] from the tracking error `sum_i (r - y_free_i)^2` already summed
    /// (by [`free_response_and_error`]).
    pub fn cost_offset_from_error(&self, tracking_error: f64) -> f64 {
        self.gamma * tracking_error
    }

    /// Slack values that make the soft rows of a given move plan feasible (used to complete a
    /// warm point): `xi1` the largest output-row violation (or 0), `xi2` the terminal residuals.
    pub fn complete_slacks(&self, du0: &[f64], b_ineq: &[f64], b_eq: &[f64], z: &mut [f64]) {
        let c = self.c;
        z[..c].copy_from_slice(&du0[..c]);
        let a = &self.structure.a_ineq;
        let mut xi1: f64 = 0.0;
        for block in [self.layout.y_max, self.layout.y_min].into_iter().flatten() {
            for i in block..block + self.p {
                let mut lhs = 0.0;
                for j in 0..c {
                    lhs += a[(i, j)] * du0[j];
                }
                xi1 = xi1.max(lhs - b_ineq[i]);
            }
        }
        z[c] = xi1;
        let ae = &self.structure.a_eq;
        let nt = b_eq.len();
        if self.slack == TerminalSlack::Shared {
            z[c + 1] = 0.0;
        }
        for (i, b) in b_eq.iter().enumerate() {
            let mut lhs = 0.0;
            for j in 0..c {
                lhs += ae[(i, j)] * du0[j];
            }
            let r = lhs - b;
            match self.slack {
                // The mean residual (least squares for one shared slack).
                TerminalSlack::Shared => z[c + 1] += r / nt as f64,
                TerminalSlack::PerRow => z[c + 1 + i] = r,
            }
        }
    }
}

/// `y = P x + V u0_prev` into a preallocated slice, for the free responses (no temporaries).
///
/// `P` is column-major, so its columns are contiguous slices and the loop runs without index
/// checks; every entry is summed in the same order as `((P_i0 x_0 + P_i1 x_1) + ..) + V_i u0_prev`,
/// so the result is bit for bit the row-by-row formula.
#[allow(clippy::needless_range_loop)] // one index over equal-length slices is what vectorises
pub fn free_response(p_mat: &DMatrix<f64>, v: &DVector<f64>, x: &[f64], u0_prev: f64, out: &mut [f64]) {
    let rows = out.len();
    let cols = p_mat.as_slice();
    let v = &v.as_slice()[..rows];
    match x {
        // The modified plant (docs/method.md §5): two states, the common case, unrolled.
        [x0, x1] if p_mat.nrows() == rows && p_mat.ncols() == 2 => {
            // Equal-length slices indexed in one loop: no bounds checks, vectorised.
            let (c0, c1) = (&cols[..rows], &cols[rows..2 * rows]);
            for i in 0..rows {
                out[i] = (0.0 + c0[i] * x0 + c1[i] * x1) + v[i] * u0_prev;
            }
        }
        _ => {
            for (i, o) in out.iter_mut().enumerate() {
                let mut acc = 0.0;
                for (j, xj) in x.iter().enumerate() {
                    acc += p_mat[(i, j)] * xj;
                }
                *o = acc + v[i] * u0_prev;
            }
        }
    }
}

/// [`free_response`] and the tracking error of the free response `sum_i (r - y_i)^2` (the sum
/// of [`MpcQp::cost_offset`] before its weight, summed in the same order), while the response
/// is in cache: both bit for bit the separate computations.
pub fn free_response_and_error(p_mat: &DMatrix<f64>, v: &DVector<f64>, x: &[f64], u0_prev: f64, r: f64, out: &mut [f64]) -> f64 {
    free_response(p_mat, v, x, u0_prev, out);
    out.iter().map(|y| (r - y) * (r - y)).sum::<f64>()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rejector::ModifiedPlant;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { failure_persistence: None, .. ProptestConfig::default() })]
        /// The precomputed map of `(r, x, u_in)` gives the same `q` as `-2 gamma G'(r - y_free)`
        /// with the free response computed from the same state.
        #[test]
        fn state_map_q_equals_the_free_response_q(
            c in 2usize..21, extra in 0usize..70, gamma in 0.001f64..10.0,
            x in prop::array::uniform2(-5.0f64..5.0), u_in in -10.0f64..10.0, r in -5.0f64..5.0,
        ) {
            let p = c + extra;
            let pred = PredictionMatrices::new(&ModifiedPlant::new(0.1, 1.62, 4.5), p, c);
            let w = Weights { gamma, lambda: 1.0, eps1: 1e5, eps2: 1e5 };
            let limits = Limits { u_min: Some(-5.0), u_max: Some(5.0), du_min: Some(-1.0), du_max: Some(1.0), y_min: None, y_max: Some(2.0) };
            let qp = MpcQp::new(&pred, &w, &limits, TerminalSlack::Shared);
            let mut y_free = vec![0.0; p];
            free_response(&pred.p_mat, &pred.v, &x, u_in, &mut y_free);
            let mut yt = vec![0.0; 2];
            free_response(&pred.pt, &pred.vt, &x, u_in, &mut yt);
            let base = StepVectors { y_free: &y_free, yt_free: &yt, r, u0_prev: u_in, u_applied_prev: 0.0, ur: 0.0, state: None };
            let n = qp.n();
            let (mut q1, mut q2) = (vec![0.0; n], vec![0.0; n]);
            let (mut b1, mut b2) = (vec![0.0; qp.structure.m_ineq()], vec![0.0; qp.structure.m_ineq()]);
            let (mut e1, mut e2) = (vec![0.0; 2], vec![0.0; 2]);
            qp.fill_vectors(&base, &mut q1, &mut b1, &mut e1);
            qp.fill_vectors(&StepVectors { state: Some((&x, u_in)), ..base }, &mut q2, &mut b2, &mut e2);
            let scale = q1.iter().fold(1.0f64, |a, v| a.max(v.abs()));
            for j in 0..n {
                prop_assert!((q1[j] - q2[j]).abs() <= 1e-11 * scale, "q[{}]: {} vs {}", j, q1[j], q2[j]);
            }
            // The right-hand sides do not depend on how q is formed; check them against the
            // formulas of docs/method.md §5 (u0_{k-1} = u_in, u_{k-1} = 0, ur = 0: the first
            // rate rows shift by -u_in), for both fillings.
            let mut want = Vec::new();
            want.extend(std::iter::repeat_n(5.0 - u_in, c));
            want.extend(std::iter::repeat_n(5.0 + u_in, c));
            want.push(1.0 - u_in);
            want.extend(std::iter::repeat_n(1.0, c - 1));
            want.push(1.0 + u_in);
            want.extend(std::iter::repeat_n(1.0, c - 1));
            want.extend(y_free.iter().map(|y| 2.0 - y));
            want.push(0.0);
            prop_assert_eq!(want.len(), b1.len());
            for (i, w) in want.iter().enumerate() {
                prop_assert!((b1[i] - w).abs() <= 1e-12 * (1.0 + w.abs()), "b_ineq[{}]: {} vs {}", i, b1[i], w);
                prop_assert!((b2[i] - w).abs() <= 1e-12 * (1.0 + w.abs()), "b_ineq[{}] (state map): {} vs {}", i, b2[i], w);
            }
            for i in 0..2 {
                prop_assert!((e1[i] - (r - yt[i])).abs() <= 1e-12 * (1.0 + r.abs() + yt[i].abs()));
                prop_assert!((e2[i] - (r - yt[i])).abs() <= 1e-12 * (1.0 + r.abs() + yt[i].abs()));
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, .. ProptestConfig::default() })]
        /// The fused pass gives the free response and the cost offset of the separate
        /// computations bit for bit, for the two-state model and for a general order.
        #[test]
        fn fused_free_response_and_error_equal_the_separate_passes(
            c in 2usize..12, extra in 0usize..60, gamma in 0.001f64..10.0,
            x in prop::collection::vec(-5.0f64..5.0, 3), u_in in -10.0f64..10.0, r in -50.0f64..50.0, order3 in any::<bool>(),
        ) {
            let p = c + extra;
            let pred = if order3 {
                let a = DMatrix::from_row_slice(3, 3, &[0.9, 0.1, 0.0, 0.0, 0.8, 0.2, 0.0, 0.0, 0.7]);
                PredictionMatrices::from_state_space(&a, &DVector::from_column_slice(&[0.0, 0.1, 0.3]), &DVector::from_column_slice(&[1.0, 0.0, 0.0]), p, c, 3)
            } else {
                PredictionMatrices::new(&ModifiedPlant::new(0.05, 0.9, 2.8), p, c)
            };
            let x = &x[..pred.order()];
            let w = Weights { gamma, lambda: 1.0, eps1: 1e5, eps2: 1e5 };
            let qp = MpcQp::new(&pred, &w, &Limits::default(), TerminalSlack::Shared);
            let (mut y1, mut y2) = (vec![0.0; p], vec![0.0; p]);
            free_response(&pred.p_mat, &pred.v, x, u_in, &mut y1);
            let err = free_response_and_error(&pred.p_mat, &pred.v, x, u_in, r, &mut y2);
            prop_assert_eq!(&y1, &y2);
            let sv = StepVectors { y_free: &y1, yt_free: &[0.0; 3], r, u0_prev: u_in, u_applied_prev: 0.0, ur: 0.0, state: None };
            prop_assert_eq!(qp.cost_offset(&sv).to_bits(), qp.cost_offset_from_error(err).to_bits());
            // ... and an independent computation of the offset: gamma ||r - P x - V u_in||^2.
            let want: f64 = (0..p).map(|i| {
                let y: f64 = (0..x.len()).map(|j| pred.p_mat[(i, j)] * x[j]).sum::<f64>() + pred.v[i] * u_in;
                (r - y).powi(2)
            }).sum::<f64>() * gamma;
            prop_assert!((qp.cost_offset_from_error(err) - want).abs() <= 1e-12 * (1.0 + want.abs()));
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 128, failure_persistence: None, .. ProptestConfig::default() })]
        /// The tracking form gives the cost offset of the free response computed directly,
        /// `gamma sum_i (r - P_i x - V_i u_in)^2`, to rounding relative to the size of its terms.
        #[test]
        fn tracking_form_equals_the_free_response_sum(
            ts in 0.01f64..0.2, tau in 0.2f64..3.0, b0 in -5.0f64..5.0, c in 2usize..12, extra in 0usize..80,
            gamma in 0.001f64..10.0, x in prop::array::uniform2(-50.0f64..50.0), u_in in -30.0f64..30.0, r in -50.0f64..50.0,
            near in any::<bool>(),
        ) {
            let p = c + extra;
            let pred = PredictionMatrices::new(&ModifiedPlant::new(ts, tau, b0), p, c);
            let w = Weights { gamma, lambda: 1.0, eps1: 1e5, eps2: 1e5 };
            let qp = MpcQp::new(&pred, &w, &Limits::default(), TerminalSlack::Shared);
            // Near rest as well: r = x1, tiny velocity and output (the form's accuracy there).
            let (x, u_in) = if near { ([r, x[1] * 1e-9], u_in * 1e-9) } else { (x, u_in) };
            let got = qp.cost_offset_from_state(r, &x, u_in).expect("the modified plant has the form");
            // Row by row, (a) as the free response is formed (its rounding is relative to the
            // sizes of r and y_free) and (b) from the tracking error r - x1 (relative to it).
            let (mut raw, mut raw_scale, mut centred, mut scale) = (0.0, 0.0, 0.0, 0.0);
            for i in 0..p {
                let (px, vu) = (pred.p_mat[(i, 1)] * x[1], pred.v[i] * u_in);
                let e = r - (pred.p_mat[(i, 0)] * x[0] + px + vu);
                raw += gamma * e * e;
                let t = r.abs() + x[0].abs() + px.abs() + vu.abs();
                raw_scale += gamma * t * t;
                let e = (r - x[0]) - px - vu;
                centred += gamma * e * e;
                let t = (r - x[0]).abs() + px.abs() + vu.abs();
                scale += gamma * t * t;
            }
            prop_assert!((got - raw).abs() <= 1e-13 * raw_scale + 1e-300, "{} vs {} (scale {})", got, raw, raw_scale);
            prop_assert!((got - centred).abs() <= 1e-13 * scale + 1e-300, "{} vs {} (scale {})", got, centred, scale);
        }
    }

    #[test]
    fn tracking_form_needs_the_integrator_row() {
        let a = DMatrix::from_row_slice(2, 2, &[0.9, 0.1, 0.0, 0.8]);
        let pred = PredictionMatrices::from_state_space(
            &a,
            &DVector::from_column_slice(&[0.0, 0.1]),
            &DVector::from_column_slice(&[1.0, 0.0]),
            10,
            3,
            2,
        );
        assert!(TrackingForm::new(&pred.p_mat, &pred.v).is_none());
        let pred = PredictionMatrices::new(&ModifiedPlant::new(0.05, 0.9, 2.8), 40, 9);
        assert!(TrackingForm::new(&pred.p_mat, &pred.v).is_some());
    }
}
