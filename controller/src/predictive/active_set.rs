//! Dense Goldfarb–Idnani dual active-set QP backend.
//!
//! Solves
//!
//! ```text
//! minimise   1/2 z' H z + q' z
//! subject to A_ineq z <= b_ineq,   A_eq z = b_eq
//! ```
//!
//! with the dual method of Goldfarb & Idnani (1983), the algorithm behind `quadprog` and
//! `eiquadprog`. `H = L L'` is factorised once at construction and `J0 = L^{-T}` is kept. The
//! solver maintains `J = L^{-T} Q` and the upper-triangular `R` of the QR factorisation
//! `L^{-1} N = Q [R; 0]` of the active constraint normals `N`; constraints are added and dropped
//! with Givens (Householder 2x2 reflection) updates of `J` and `R`.
//!
//! # Internal conventions
//!
//! Every row is normalised to unit Euclidean norm at construction and turned into the
//! "`n'z >= r`" form used by the dual method: an inequality `a'z <= b` becomes
//! `(-a/|a|)'z >= -b/|a|`, an equality `a'z = b` becomes `(a/|a|)'z = b/|a|`. Constraint
//! index `k < m_ineq` is inequality `k`, `k >= m_ineq` is equality `k - m_ineq`. The
//! normalisation makes the feasibility tolerance a distance in `z`-space and the
//! linear-dependence test scale-free; multipliers are mapped back to the caller's rows.
//!
//! # Memory layout
//!
//! * constraint normals: row-major, one contiguous `n`-slice per constraint (`d = J'n` is a
//!   contiguous dot product),
//! * `J`, `R`: column-major, so `z = J2 d2`, the Givens updates of `J` and the back-substitution
//!   with `R` all run over contiguous columns.
//!
//! All buffers are allocated in [`DenseActiveSet::new`]; [`QpBackend::solve`] never allocates.
//!
//! # Precomputation (what makes a solve cheap)
//!
//! * **Equality phase.** The equalities are always added first, in the same order, and `J`, `R`
//!   after them depend only on the constant normals; the point and multipliers after them are
//!   linear in `(q, b_eq)`. Both are precomputed (`EqualityPhase`): a solve starts from
//!   `x = X_q q + X_r b_eq` (one `n x (n + m_eq)` product) and `J`, `R` are copied in only when
//!   an inequality has to be added. For the MPC QPs most steps have no active inequality, so a
//!   solve is that product plus one violation scan.
//! * **Structured rows.** The violation scan evaluates each normalised inequality by its kind
//!   (`RowKind`): `±e_i` rows (rate limits) and `±(1..1, 0..0)` rows (magnitude limits `±L`) in
//!   O(1) with the prefix sums of `x`, other rows (outputs `±G_i - xi1`) as dots over their
//!   nonzero range only.
//! * **Pruned scan.** With unit-norm rows, `s_k(x) >= s_k(x_ref) - (rhs_k - rhs_ref_k) -
//!   |x - x_ref|`: rows whose bound is non-negative cannot be violated and are not evaluated.
//!   The reference (`x_ref`, all slacks there) carries over from solve to solve and moves when
//!   more than half of the rows had to be evaluated in the previous scan. The row chosen is the one a full scan
//!   would choose, so the iterates are the same as without pruning.
//! * **Screened start.** Given the vectors' parametrisation ([`ParametricVectors`]: for the MPC
//!   QPs `q`, `b_eq` and the output rows are affine in `theta = (r, x_k, u0_{k-1})`,
//!   docs/method.md §5), the start point and the dense rows' slacks there are affine in `theta`
//!   too: `solve_parametric` bounds them with a rigorous rounding margin — a block of eight
//!   consecutive rows at once, then row by row (`m` products each) where the block's bound is
//!   negative — re-anchors the scan there, and the first scan evaluates only
//!   the rows whose bound is negative (none, when no output limit is near). The screen alone
//!   keeps the iterates bit for bit.
//! * **Parametric start** ([`ActiveSetSettings::parametric_start`], on by default). The start
//!   point itself is formed from `theta`: `x = T theta + t0` (`n m` products; `T` composed at
//!   start-up in twice the working precision) instead of `X_q q + X_r b_eq` (`n (n + m_eq)`);
//!   the equality multipliers still come from `q`, `b_eq`. The same point in real arithmetic;
//!   in floating point the iterates move in the last bits (the MADRPC closed loops agree with
//!   the plain start to 2e-12 of each quantity's size, `tests/tests/parametric_start.rs`).
//! * The objective at the optimum is `1/2 (q'x + sum_A u_p n_p'x)` (from `Hx + q = N_A u`),
//!   O(n |A|) instead of O(n^2).
//!
//! # Warm start
//!
//! The dual method starts from the unconstrained minimiser, so the primal `warm` point of
//! [`QpBackend::solve`] is **ignored**. Instead (when [`ActiveSetSettings::warm_start`] is on)
//! the active set of the last `Optimal` solve is re-used: after the equalities, each of those
//! inequalities is tentatively added in its old order as if it were an equality; it is kept only
//! if it is linearly independent of the constraints already active, currently violated or
//! tight, and the step keeps every inequality multiplier non-negative (the dual-feasibility
//! invariant of the method). Otherwise it is skipped. The ordinary GI iterations then continue
//! from that dual-feasible pair, so the result is the exact optimum either way. If the warm
//! attempt ends in a numerical error, the solve is restarted cold once.
//! The iteration budget is shared by both attempts; `iterations` counts every add and drop
//! (equalities and warm re-adds included).
//!
//! # Degenerate and infeasible problems
//!
//! * Linear dependence is decided on the step direction: with `d = J'n`, the constraint is
//!   dependent on the active ones when `|d2| <= lin_dep_tol * |d|` (scale-free because rows are
//!   normalised and the test is relative). A dependent violated inequality takes a pure dual step
//!   and drops the blocking active inequality (standard GI); if no active inequality can be
//!   dropped, the problem is `Infeasible`. Duplicate, scaled-duplicate and redundant rows, and
//!   more than `n` rows through one point, are handled by this rule; rows that are satisfied to
//!   the tolerance are never added.
//! * A dependent equality is skipped when consistent and reported `Infeasible` otherwise.
//! * All-zero rows are checked once (`0 <= b`, `0 = b`) and then ignored; `b_ineq = +inf` rows
//!   are never active, `-inf` is `Infeasible`.
//! * Non-finite `q`/`b_eq`, NaN in `b_ineq`, wrong slice lengths, or non-finite iterates give
//!   `NumericalError`; nothing in `solve` panics on bad data.

use super::backend::{ParametricVectors, QpBackend, QpBudget, QpReport, QpSetupError, QpStatus, QpStructure};
use std::time::Instant;

const NAME: &str = "active_set";

/// Settings of [`DenseActiveSet`]. Build with `ActiveSetSettings::default().with_…(…)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActiveSetSettings {
    /// Primal feasibility tolerance. Row `i` counts as satisfied when
    /// `(a_i'z - b_i)/|a_i| <= feas_tol * (1 + |b_i|/|a_i|)` (inequalities; `|…|` for
    /// equalities), i.e. a distance in `z`-space, relative to the row's offset.
    /// Default `1e-9`.
    pub feas_tol: f64,
    /// Linear-dependence tolerance: a constraint is treated as linearly dependent on the
    /// active ones when the part of `L^{-1} n` orthogonal to the active normals is shorter than
    /// `lin_dep_tol * |L^{-1} n|` (the sine of the angle, in the metric of `H`). The effective
    /// value is raised to `10 n eps sqrt(cond(H))` (estimate) when that is larger.
    /// Default `1e-10`.
    pub lin_dep_tol: f64,
    /// Iteration cap (one iteration = one constraint added or dropped). `None` means
    /// `10 * (n + m_ineq + m_eq)`. The cap actually used is the smaller of this and
    /// [`QpBudget::max_iter`]. Default `None`.
    pub max_iter: Option<u32>,
    /// Re-use the active set of the last optimal solve. Default `true`.
    pub warm_start: bool,
    /// When a deadline is given, `Instant::now()` is read every this many iterations (and at
    /// the start). Default `4`.
    pub time_check_every: u32,
    /// With a parametrisation ([`QpBackend::set_parametrisation`]), `solve_parametric` starts
    /// from the affine map of `theta` (`n m` products) instead of `X_q q + X_r b_eq`
    /// (`n (n + m_eq)`): the same start point in real arithmetic, to rounding in floating point
    /// (see the module docs). Off: the start of `solve`, bit for bit. Default `true`.
    pub parametric_start: bool,
    /// With the parametric start, answer a solve whose start point satisfies every row without
    /// the general iteration (`DenseActiveSet::solve_at_start_point`; the same answer bit for
    /// bit). Off: always the general path (for the tests of that equality). Default `true`.
    pub start_point_shortcut: bool,
}

impl Default for ActiveSetSettings {
    fn default() -> Self {
        Self {
            feas_tol: 1e-9,
            lin_dep_tol: 1e-10,
            max_iter: None,
            warm_start: true,
            time_check_every: 4,
            parametric_start: true,
            start_point_shortcut: true,
        }
    }
}

impl ActiveSetSettings {
    /// Set [`ActiveSetSettings::feas_tol`].
    pub fn with_feas_tol(mut self, tol: f64) -> Self {
        self.feas_tol = tol;
        self
    }
    /// Set [`ActiveSetSettings::lin_dep_tol`].
    pub fn with_lin_dep_tol(mut self, tol: f64) -> Self {
        self.lin_dep_tol = tol;
        self
    }
    /// Set [`ActiveSetSettings::max_iter`].
    pub fn with_max_iter(mut self, max_iter: u32) -> Self {
        self.max_iter = Some(max_iter);
        self
    }
    /// Set [`ActiveSetSettings::warm_start`].
    pub fn with_warm_start(mut self, on: bool) -> Self {
        self.warm_start = on;
        self
    }
    /// Set [`ActiveSetSettings::parametric_start`].
    pub fn with_parametric_start(mut self, on: bool) -> Self {
        self.parametric_start = on;
        self
    }
    /// Set [`ActiveSetSettings::start_point_shortcut`].
    pub fn with_start_point_shortcut(mut self, on: bool) -> Self {
        self.start_point_shortcut = on;
        self
    }
    /// Set [`ActiveSetSettings::time_check_every`] (values below 1 are treated as 1).
    pub fn with_time_check_every(mut self, every: u32) -> Self {
        self.time_check_every = every.max(1);
        self
    }
}

/// Why the inner solve stopped early.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stop {
    Infeasible,
    IterationLimit,
    TimeLimit,
    Numerical,
}

impl Stop {
    fn status(self) -> QpStatus {
        match self {
            Stop::Infeasible => QpStatus::Infeasible,
            Stop::IterationLimit => QpStatus::IterationLimit,
            Stop::TimeLimit => QpStatus::TimeLimit,
            Stop::Numerical => QpStatus::NumericalError,
        }
    }
}

/// Per-solve work counters and limits.
struct Counter {
    iters: u32,
    limit: u32,
    deadline: Option<Instant>,
    every: u32,
    since_check: u32,
}

impl Counter {
    /// Called before every add/drop.
    #[inline]
    fn tick(&mut self) -> Result<(), Stop> {
        if self.iters >= self.limit {
            return Err(Stop::IterationLimit);
        }
        if let Some(deadline) = self.deadline {
            self.since_check += 1;
            if self.since_check >= self.every {
                self.since_check = 0;
                if Instant::now() >= deadline {
                    return Err(Stop::TimeLimit);
                }
            }
        }
        self.iters += 1;
        Ok(())
    }
}

/// How the violation scan evaluates the normalised normal `n_k'x` of an inequality row. The MPC
/// rows are mostly structured: rate rows `±e_i` ([`RowKind::Unit`]), magnitude rows `±L`
/// (equal entries on columns `0..=i`, [`RowKind::Prefix`], O(1) with the prefix sums of `x`),
/// output rows `±G_i` and `-xi1` (dense over their nonzero range only).
#[derive(Debug, Clone, Copy, PartialEq)]
enum RowKind {
    Zero,
    Unit { col: usize, val: f64 },
    Prefix { last: usize, val: f64 },
    Dense { lo: usize, len: usize, off: usize },
}

/// Classify a normalised row and append its values to `dense` when it is dense.
fn classify(row: &[f64], dense: &mut Vec<f64>) -> RowKind {
    let nz: Vec<usize> = (0..row.len()).filter(|&c| row[c] != 0.0).collect();
    match nz.as_slice() {
        [] => RowKind::Zero,
        [c] => RowKind::Unit { col: *c, val: row[*c] },
        _ if nz[0] == 0 && nz.len() == nz[nz.len() - 1] + 1 && nz.iter().all(|&c| row[c] == row[0]) => {
            RowKind::Prefix { last: nz.len() - 1, val: row[0] }
        }
        _ => {
            let (lo, hi) = (nz[0], nz[nz.len() - 1] + 1);
            let off = dense.len();
            dense.extend_from_slice(&row[lo..hi]);
            RowKind::Dense { lo, len: hi - lo, off }
        }
    }
}

/// The inequality rows by [`RowKind`], for the violation scan (zero rows are left out).
#[derive(Debug, Clone, Default)]
struct RowGroups {
    /// `(row, col, val)` of the unit rows.
    unit: Vec<(usize, usize, f64)>,
    /// `(row, last, val)` of the prefix rows.
    prefix: Vec<(usize, usize, f64)>,
    /// `(row, lo, len, off)` of the dense rows.
    dense: Vec<(usize, usize, usize, usize)>,
    /// The unit rows as runs of consecutive rows on consecutive columns (and the prefix rows as
    /// runs on consecutive prefix sums), for the flag pass over contiguous slices.
    unit_runs: Vec<Run>,
    prefix_runs: Vec<Run>,
    /// Row values of the runs, `run_vals[off..off + len]`.
    run_vals: Vec<f64>,
    /// The runs regrouped for the start-point test ([`DenseActiveSet::solve_at_start_point`]):
    /// two runs on the same entries of the same source (the upper and lower rows of a rate or
    /// magnitude limit) are tested in one pass over that source, the rest alone.
    start_pairs: Vec<(RunSource, Run, Run)>,
    start_singles: Vec<(RunSource, Run)>,
}

/// What the rows of a [`Run`] read: `x` (unit rows) or its prefix sums (prefix rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RunSource {
    X,
    Prefix,
}

/// Runs tested in pairs and alone, [`RowGroups::start_pairs`] and [`RowGroups::start_singles`].
type PairedRuns = (Vec<(RunSource, Run, Run)>, Vec<(RunSource, Run)>);

/// Pair the runs that read the same entries of the same source (over their common length; what
/// is left of a run beyond it stays a single), for [`RowGroups::start_pairs`].
fn pair_runs(runs: &[(RunSource, Run)]) -> PairedRuns {
    let mut paired = vec![false; runs.len()];
    let (mut pairs, mut singles) = (Vec::new(), Vec::new());
    let tail = |r: Run, len: usize| Run { k0: r.k0 + len, j0: r.j0 + len, len: r.len - len, off: r.off + len };
    for a in 0..runs.len() {
        if paired[a] {
            continue;
        }
        let (src, ra) = runs[a];
        let partner = (a + 1..runs.len()).find(|&b| !paired[b] && runs[b].0 == src && runs[b].1.j0 == ra.j0);
        match partner {
            Some(b) => {
                paired[b] = true;
                let rb = runs[b].1;
                let len = ra.len.min(rb.len);
                pairs.push((src, Run { len, ..ra }, Run { len, ..rb }));
                for r in [ra, rb] {
                    if r.len > len {
                        singles.push((src, tail(r, len)));
                    }
                }
            }
            None => singles.push((src, ra)),
        }
    }
    (pairs, singles)
}

/// Rows `k0 .. k0 + len` reading `x` (unit rows) or the prefix sums (prefix rows) at
/// `j0 .. j0 + len`, with values `run_vals[off .. off + len]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Run {
    k0: usize,
    j0: usize,
    len: usize,
    off: usize,
}

/// Split `(row, index, val)` entries (ascending rows) into [`Run`]s, their values into `vals`.
fn runs(entries: &[(usize, usize, f64)], vals: &mut Vec<f64>) -> Vec<Run> {
    let mut out: Vec<Run> = Vec::new();
    for &(k, j, val) in entries {
        match out.last_mut() {
            Some(r) if r.k0 + r.len == k && r.j0 + r.len == j => r.len += 1,
            _ => out.push(Run { k0: k, j0: j, len: 1, off: vals.len() }),
        }
        vals.push(val);
    }
    out
}

/// Whether a row of one [`Run`] may be violated (or is NaN, or its right-hand side NaN or `-inf`)
/// at the start point, from the caller's right-hand sides: `!(val x_j - rhs_k >= 0)` with
/// `rhs_k = -b_k / |a_k|`. The left side is the first scan's `val x_j - rhs_k` bit for bit (with
/// `rhs_k` formed as the normalisation pass forms it, `x - (-c) = x + c` exactly), tested against
/// 0 instead of `-tol_k <= 0`: a row that passes here passes the scan, and a row inside its
/// tolerance only sends the solve to the general path (the same answer). A NaN or `-inf`
/// right-hand side makes the left side NaN or `-inf`, which fails.
#[inline]
#[allow(clippy::needless_range_loop)] // one index over equal-length slices is what vectorises
fn run_flagged(vals: &[f64], xs: &[f64], b: &[f64], inv: &[f64]) -> bool {
    let n = vals.len();
    let (xs, b, inv) = (&xs[..n], &b[..n], &inv[..n]);
    let mut flagged = false;
    for i in 0..n {
        flagged |= start_row_flagged(vals[i], xs[i], b[i], inv[i]);
    }
    flagged
}

/// The test of one row of [`run_flagged`]: `!(val x + b inv >= 0)`.
#[inline(always)]
fn start_row_flagged(val: f64, x: f64, b: f64, inv: f64) -> bool {
    !(val * x + b * inv >= 0.0)
}

/// [`run_flagged`] of two runs on the same source entries `xs` (the upper and lower rows of one
/// limit), in one pass.
#[inline]
#[allow(clippy::needless_range_loop, clippy::too_many_arguments)] // as run_flagged
fn pair_flagged(va: &[f64], vb: &[f64], xs: &[f64], ba: &[f64], bb: &[f64], ia: &[f64], ib: &[f64]) -> bool {
    let n = xs.len();
    let (va, vb, ba, bb, ia, ib) = (&va[..n], &vb[..n], &ba[..n], &bb[..n], &ia[..n], &ib[..n]);
    let mut flagged = false;
    for i in 0..n {
        let x = xs[i];
        flagged |= start_row_flagged(va[i], x, ba[i], ia[i]) | start_row_flagged(vb[i], x, bb[i], ib[i]);
    }
    flagged
}

impl RowGroups {
    fn new(kinds: &[RowKind]) -> Self {
        let mut g = RowGroups::default();
        for (k, &kind) in kinds.iter().enumerate() {
            match kind {
                RowKind::Zero => {}
                RowKind::Unit { col, val } => g.unit.push((k, col, val)),
                RowKind::Prefix { last, val } => g.prefix.push((k, last, val)),
                RowKind::Dense { lo, len, off } => g.dense.push((k, lo, len, off)),
            }
        }
        let mut vals = Vec::new();
        g.unit_runs = runs(&g.unit, &mut vals);
        g.prefix_runs = runs(&g.prefix, &mut vals);
        g.run_vals = vals;
        let all: Vec<(RunSource, Run)> =
            (g.unit_runs.iter().map(|&r| (RunSource::X, r))).chain(g.prefix_runs.iter().map(|&r| (RunSource::Prefix, r))).collect();
        (g.start_pairs, g.start_singles) = pair_runs(&all);
        g
    }

    /// Whether a row of the runs is violated (or NaN) at `x` with prefix sums `prefix`:
    /// `!(val x_j - rhs_k >= -tol_k)` for some row, the same test as the choice makes.
    #[inline]
    fn any_flagged(&self, x: &[f64], prefix: &[f64], rhs: &[f64], tol: &[f64]) -> bool {
        let mut flagged = false;
        for (runs, src) in [(&self.unit_runs, x), (&self.prefix_runs, prefix)] {
            for r in runs {
                let vals = &self.run_vals[r.off..r.off + r.len];
                let xs = &src[r.j0..r.j0 + r.len];
                let (rh, tl) = (&rhs[r.k0..r.k0 + r.len], &tol[r.k0..r.k0 + r.len]);
                for (((&v, &xj), &rk), &tk) in vals.iter().zip(xs).zip(rh).zip(tl) {
                    flagged |= !(v * xj - rk >= -tk);
                }
            }
        }
        flagged
    }
}

/// The equality phase of every solve, precomputed at construction. The equalities are always
/// added first and in the same order, and `J`, `R` after them depend on the (constant) normals
/// only; the point and the multipliers after them are linear in `(q, rhs_eq)`:
///
/// ```text
/// W  = N' H^{-1} N                          (N: normalised equality normals, n x me)
/// u  = W^{-1} (rhs_eq + N' H^{-1} q)        = U_q q + U_r rhs_eq
/// x  = H^{-1} (N u - q)                     = X_q q + X_r rhs_eq
/// ```
///
/// so a solve starts from `x`, `u` with one `n x (n + me)` and one `me x (n + me)` product
/// instead of `me` Givens sweeps over `J`.
#[derive(Debug, Clone)]
struct EqualityPhase {
    /// `J`, `R` after the equalities (column-major `n x n`).
    j: Vec<f64>,
    r: Vec<f64>,
    /// `[X_q X_r]`, row-major `n x (n + me)`.
    x_map: Vec<f64>,
    /// `[U_q U_r]`, row-major `me x (n + me)`.
    u_map: Vec<f64>,
}

/// Relative size of the margin of [`SlackScreen`]: the screened value and the solver's own value
/// of a slack are both within `k eps` (k = the depth of their sums, at most a few times `n + m`)
/// of the same real number, scaled by the sum of the absolute values of their terms; `1e-12`
/// leaves a factor of about 50 over that for the sizes this crate builds (`n + m <= 210`).
const SCREEN_MARGIN: f64 = 1e-12;

/// Lower bounds on the slacks of the dense inequality rows at the start point of a solve, from
/// the parameter `theta` of [`ParametricVectors`] (see [`DenseActiveSet::set_parametrisation`]):
/// the start point `x = X_q q + X_r rhs_eq` and the normalised slack `s_k = n_k'x - rhs_k` are
/// affine in `theta`, so `s_k = S_k theta + c_k` costs `m` products instead of a dot over the
/// row's nonzero range. The bound `S_k theta + c_k - margin_k` (margin from the absolute values
/// of every term, [`SCREEN_MARGIN`]) is rigorous, so a row whose bound is `>= 0` is not
/// evaluated and the iterates are those of the full scan, bit for bit.
#[derive(Debug, Clone)]
struct SlackScreen {
    m: usize,
    /// Screened inequality rows (dense rows described by the parametrisation).
    rows: Vec<usize>,
    /// `S`, row-major `rows.len() x m`, and `c`.
    s: Vec<f64>,
    c: Vec<f64>,
    /// `margin_k = smax_k |theta|_1 + cabs_k` (both already times [`SCREEN_MARGIN`]).
    smax: Vec<f64>,
    cabs: Vec<f64>,
    /// For `m = 4`: `[S_k0, S_k1, S_k2, S_k3, c_k, smax_k, cabs_k]` per row, one contiguous stream.
    packed4: Vec<[f64; 7]>,
    /// Consecutive screened rows, [`SCREEN_BLOCK`] at a time, bounded together first.
    blocks: Vec<ScreenBlock>,
}

/// Screened rows bounded together before one by one.
const SCREEN_BLOCK: usize = 8;

/// One bound for the screened rows `start..end` (positions in [`SlackScreen::rows`]): with the
/// rows' `S_k` within `radius` of `centre` entry by entry,
/// `S_k theta + c_k - margin_k >= centre theta - radius |theta| + c_min - (margin_l1 |theta|_1 + margin_c)`
/// for every row of the block (`radius` and `margin_c` also cover the rounding of this bound's
/// own sums, [`SCREEN_MARGIN`] times its terms). When it is non-negative no row of the block can
/// be violated at the start point and the rows are not bounded one by one. Consecutive rows are
/// outputs at neighbouring samples: their `S_k` differ little.
#[derive(Debug, Clone)]
struct ScreenBlock {
    start: usize,
    end: usize,
    centre: Vec<f64>,
    radius: Vec<f64>,
    c_min: f64,
    margin_l1: f64,
    margin_c: f64,
}

/// The lower bound of [`SlackScreen`] for one row at `theta` (`m = 4`, the packed form):
/// `S_k theta + c_k - (smax_k |theta|_1 + cabs_k)`.
#[inline]
fn row_bound4(e: &[f64; 7], t: [f64; 4], theta_l1: f64) -> f64 {
    let sk = (e[0] * t[0] + e[1] * t[1]) + (e[2] * t[2] + e[3] * t[3]) + e[4];
    sk - (e[5] * theta_l1 + e[6])
}

impl ScreenBlock {
    /// The block's bound at `theta` (`m = 4`; see [`ScreenBlock`]).
    #[inline]
    fn bound4(&self, t: [f64; 4], theta_l1: f64) -> f64 {
        let (ce, ra) = (&self.centre[..4], &self.radius[..4]);
        let a = [t[0].abs(), t[1].abs(), t[2].abs(), t[3].abs()];
        let sk = ((ce[0] * t[0] + ce[1] * t[1]) + (ce[2] * t[2] + ce[3] * t[3])) + self.c_min;
        let w = ((ra[0] * a[0] + ra[1] * a[1]) + (ra[2] * a[2] + ra[3] * a[3])) + (self.margin_l1 * theta_l1 + self.margin_c);
        sk - w
    }
}

impl SlackScreen {
    /// The lower bound for the screened row at position `r` at `theta` (any `m`).
    #[inline]
    fn row_bound(&self, r: usize, theta: &[f64], theta_l1: f64) -> f64 {
        let sk = dot(&self.s[r * self.m..(r + 1) * self.m], theta) + self.c[r];
        sk - (self.smax[r] * theta_l1 + self.cabs[r])
    }

    /// Whether every screened row's bound at `theta` is non-negative (no row can be violated
    /// at the start point), by the same bounds as [`DenseActiveSet::anchor_at_start`]; nothing
    /// is stored. `theta` must fit (length `m`, finite).
    fn clears(&self, theta: &[f64]) -> bool {
        let theta_l1: f64 = theta.iter().map(|v| v.abs()).sum();
        match theta {
            &[t0, t1, t2, t3] if self.packed4.len() == self.rows.len() => {
                let t = [t0, t1, t2, t3];
                self.blocks
                    .iter()
                    .all(|b| b.bound4(t, theta_l1) >= 0.0 || self.packed4[b.start..b.end].iter().all(|e| row_bound4(e, t, theta_l1) >= 0.0))
            }
            _ => (0..self.rows.len()).all(|r| self.row_bound(r, theta, theta_l1) >= 0.0),
        }
    }

    /// The [`ScreenBlock`]s of the screen's rows.
    fn blocks(&self) -> Vec<ScreenBlock> {
        let m = self.m;
        let mut out = Vec::new();
        let mut start = 0;
        while start < self.rows.len() {
            let end = (start + SCREEN_BLOCK).min(self.rows.len());
            let row = |r: usize| &self.s[r * m..(r + 1) * m];
            let centre: Vec<f64> = (0..m)
                .map(|j| {
                    let (lo, hi) =
                        (start..end).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), r| (lo.min(row(r)[j]), hi.max(row(r)[j])));
                    0.5 * (lo + hi)
                })
                .collect();
            let radius = (0..m)
                .map(|j| {
                    let spread = (start..end).fold(0.0f64, |a, r| a.max((row(r)[j] - centre[j]).abs()));
                    spread * (1.0 + SCREEN_MARGIN) + SCREEN_MARGIN * centre[j].abs()
                })
                .collect();
            let c_min = self.c[start..end].iter().fold(f64::INFINITY, |a, &v| a.min(v));
            let margin_l1 = self.smax[start..end].iter().fold(0.0f64, |a, &v| a.max(v));
            let margin_c = self.cabs[start..end].iter().fold(0.0f64, |a, &v| a.max(v)) + SCREEN_MARGIN * c_min.abs();
            out.push(ScreenBlock { start, end, centre, radius, c_min, margin_l1, margin_c });
            start = end;
        }
        out
    }
}

/// The start point of a solve as an affine map of the parametrisation's `theta`
/// ([`ParametricVectors`]): `x = T theta + t0` (row-major `n x m`), the composition of the
/// equality phase's map with the vectors' ([`EqualityPhase`]). `n m` products instead of `n (n + m_eq)`; the same point in real
/// arithmetic, to rounding in floating point. `T_abs`, `t0_abs`: the sums of the absolute values
/// of the terms (for the screen's margins).
#[derive(Debug, Clone)]
struct AffineStart {
    m: usize,
    t: Vec<f64>,
    /// For `m = 4`: `T` column-major (`t_cols[j * n + i] = T_ij`), so `x` is formed by one
    /// vectorised pass with the same sums as the row-major form.
    t_cols: Vec<f64>,
    t_abs: Vec<f64>,
    t0: Vec<f64>,
    t0_abs: Vec<f64>,
}

/// Dense Goldfarb–Idnani dual active-set solver (see the module docs).
#[derive(Debug, Clone)]
pub struct DenseActiveSet {
    n: usize,
    mi: usize,
    me: usize,
    settings: ActiveSetSettings,
    lin_dep_tol: f64,
    default_max_iter: u32,
    /// Normalised normals in `>=` form, row-major `(mi + me) x n`.
    nrm: Vec<f64>,
    /// How the violation scan evaluates each inequality row (see [`RowKind`]).
    kinds: Vec<RowKind>,
    /// The same rows grouped by kind (see [`RowGroups`]).
    groups: RowGroups,
    /// Nonzero ranges of the [`RowKind::Dense`] rows, packed.
    dense_vals: Vec<f64>,
    /// Inequality rows that are all zero (checked once per solve, never active).
    zero_rows: Vec<usize>,
    /// Prefix sums of `x` (work buffer of the scan).
    prefix: Vec<f64>,
    /// Reference point of the pruned violation scan: every inequality's slack `s_ref` was
    /// evaluated exactly at `x_ref` with right-hand sides `rhs_ref` (see [`Self::most_violated`]).
    x_ref: Vec<f64>,
    s_ref: Vec<f64>,
    rhs_ref: Vec<f64>,
    ref_valid: bool,
    /// The last pruned scan had to evaluate more than half of the rows: re-anchor next time.
    reanchor: bool,
    /// `1 / |a_k|` of the original rows (`0` for all-zero rows).
    inv_norm: Vec<f64>,
    /// `L^{-T}`, column-major.
    j0: Vec<f64>,
    /// The equality phase, precomputed (see [`EqualityPhase`]); `None` when an equality row is
    /// zero or dependent on the others (the generic path then handles them every solve).
    eq_phase: Option<EqualityPhase>,
    /// Lower bounds on the dense rows' slacks at the start point from the vectors'
    /// parametrisation (see [`SlackScreen`]); `None` without one.
    screen: Option<SlackScreen>,
    /// The start point from `theta` (see [`AffineStart`]), when [`ActiveSetSettings::parametric_start`]
    /// is on and a parametrisation was given.
    affine: Option<AffineStart>,
    /// Rows evaluated exactly by the violation scans of the last solve (for tests of the pruning).
    evaluated: usize,
    /// Positions in `groups.dense` of the rows the screen could not rule out at the start point
    /// (`cand[..cand_len]`), valid while `x` has not moved since ([`Self::anchor_at_start`]).
    cand: Vec<usize>,
    cand_len: usize,
    cand_valid: bool,
    /// Whether `j` / `r` currently hold the factorisation of the active set (lazily restored
    /// from the equality phase only when an inequality must be added).
    factor_valid: bool,

    // ---- work buffers (reset every solve) ----
    /// `J = L^{-T} Q`, column-major.
    j: Vec<f64>,
    /// Upper-triangular `R`, column-major `n x n`.
    r: Vec<f64>,
    x: Vec<f64>,
    d: Vec<f64>,
    zd: Vec<f64>,
    rd: Vec<f64>,
    /// Multipliers of the active constraints in `>=` form (position `iq` = pending one).
    u: Vec<f64>,
    /// Active constraint indices (position `iq` = pending one).
    act: Vec<usize>,
    iq: usize,
    /// Normalised right-hand sides, `mi + me`.
    rhs: Vec<f64>,
    /// Per-row feasibility tolerance, `mi + me`.
    tol: Vec<f64>,
    is_active: Vec<bool>,

    // ---- results of the last solve ----
    out_active: Vec<usize>,
    out_active_len: usize,
    lam_ineq: Vec<f64>,
    nu_eq: Vec<f64>,
    /// Active inequalities of the last *optimal* solve, in the order they were added.
    warm_set: Vec<usize>,
    warm_len: usize,
}

fn setup_err(message: impl Into<String>) -> QpSetupError {
    QpSetupError::Setup { backend: NAME, message: message.into() }
}

#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 4];
    let mut ca = a.chunks_exact(4);
    let mut cb = b.chunks_exact(4);
    for (x, y) in (&mut ca).zip(&mut cb) {
        acc[0] += x[0] * y[0];
        acc[1] += x[1] * y[1];
        acc[2] += x[2] * y[2];
        acc[3] += x[3] * y[3];
    }
    let mut tail = 0.0;
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        tail += x * y;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// `x = T theta + t0` for `m = 4` with `T` column-major in `t_cols` (the columns `n = x.len()`
/// long): `((T_i0 a + T_i1 b) + (T_i2 c + T_i3 d)) + t0_i`, the row-major form's sums. The
/// slices as separate arguments do not alias, so the loop is vectorised without run-time checks.
#[inline]
#[allow(clippy::needless_range_loop)] // one index over equal-length slices is what vectorises
fn affine4(x: &mut [f64], t_cols: &[f64], t0: &[f64], theta: [f64; 4]) {
    let n = x.len();
    let [a, b, c, d] = theta;
    let (c0, c1, c2, c3, t0) = (&t_cols[..n], &t_cols[n..2 * n], &t_cols[2 * n..3 * n], &t_cols[3 * n..4 * n], &t0[..n]);
    for i in 0..n {
        x[i] = ((c0[i] * a + c1[i] * b) + (c2[i] * c + c3[i] * d)) + t0[i];
    }
}

/// `a b` as the rounded product and its exact error (`a b = p + e`).
fn two_product(a: f64, b: f64) -> (f64, f64) {
    let p = a * b;
    (p, a.mul_add(b, -p))
}

/// A sum of products in twice the working precision (Ogita, Rump & Oishi's `Dot2`), for the
/// maps and forms built at start-up (also `qp::TrackingForm`).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Dot2 {
    sum: f64,
    err: f64,
}

impl Dot2 {
    pub(crate) fn add_product(&mut self, a: f64, b: f64) {
        let (p, pe) = two_product(a, b);
        // Knuth's TwoSum of sum and p.
        let s = self.sum + p;
        let bb = s - self.sum;
        let se = (self.sum - (s - bb)) + (p - bb);
        self.sum = s;
        self.err += pe + se;
    }

    pub(crate) fn value(self) -> f64 {
        self.sum + self.err
    }
}

#[inline]
fn axpy(alpha: f64, x: &[f64], y: &mut [f64]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += alpha * xi;
    }
}

/// `sqrt(a^2 + b^2)`; the operands are entries of `d` / `R`, far from overflow, and `hypot`
/// showed up in profiles.
#[inline]
fn pythag(a: f64, b: f64) -> f64 {
    (a * a + b * b).sqrt()
}

/// Apply the 2x2 reflection `[c s; s -c]` to the pair of slices `(a, b)`.
#[inline]
fn reflect(c: f64, s: f64, a: &mut [f64], b: &mut [f64]) {
    for (ai, bi) in a.iter_mut().zip(b.iter_mut()) {
        let (t1, t2) = (*ai, *bi);
        *ai = c * t1 + s * t2;
        *bi = s * t1 - c * t2;
    }
}

impl DenseActiveSet {
    /// Build the solver: checks dimensions and finiteness, factorises `H` (must be symmetric
    /// positive definite), normalises the rows and allocates every work buffer.
    pub fn new(structure: &QpStructure, settings: ActiveSetSettings) -> Result<Self, QpSetupError> {
        let n = structure.n();
        let mi = structure.m_ineq();
        let me = structure.m_eq();
        if n == 0 {
            return Err(setup_err("no decision variables"));
        }
        if structure.h.ncols() != n {
            return Err(setup_err(format!("H is {}x{}, not square", n, structure.h.ncols())));
        }
        if structure.a_ineq.ncols() != n && mi > 0 {
            return Err(setup_err(format!("A_ineq has {} columns, expected {n}", structure.a_ineq.ncols())));
        }
        if structure.a_eq.ncols() != n && me > 0 {
            return Err(setup_err(format!("A_eq has {} columns, expected {n}", structure.a_eq.ncols())));
        }
        if structure.h.iter().any(|v| !v.is_finite())
            || structure.a_ineq.iter().any(|v| !v.is_finite())
            || structure.a_eq.iter().any(|v| !v.is_finite())
        {
            return Err(setup_err("non-finite entry in H, A_ineq or A_eq"));
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(settings.feas_tol) || !positive(settings.lin_dep_tol) {
            return Err(setup_err("tolerances must be positive and finite"));
        }
        let hmax = structure.h.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let hs = (&structure.h + structure.h.transpose()) * 0.5;
        let asym = (&structure.h - &hs).iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if asym > 1e-10 * hmax.max(f64::MIN_POSITIVE) {
            return Err(setup_err("H is not symmetric"));
        }
        let chol = hs.clone().cholesky().ok_or_else(|| setup_err("H is not positive definite"))?;
        let l = chol.l();
        let (mut dmin, mut dmax) = (f64::INFINITY, 0.0f64);
        for i in 0..n {
            dmin = dmin.min(l[(i, i)]);
            dmax = dmax.max(l[(i, i)]);
        }
        if !(dmin > 0.0 && dmin.is_finite() && dmax.is_finite()) {
            return Err(setup_err("H is not (numerically) positive definite"));
        }
        // L^{-T} = (L^{-1})': solve L X = I.
        let linv = l.solve_lower_triangular(&nalgebra::DMatrix::identity(n, n)).ok_or_else(|| setup_err("Cholesky factor is singular"))?;
        let mut j0 = vec![0.0; n * n];
        for c in 0..n {
            for rr in 0..n {
                // J0[rr, c] = (L^{-1})[c, rr]
                j0[c * n + rr] = linv[(c, rr)];
            }
        }
        if j0.iter().any(|v| !v.is_finite()) {
            return Err(setup_err("H is too ill-conditioned"));
        }
        let cond_sqrt = dmax / dmin; // lower bound of sqrt(cond(H))
        let lin_dep_tol = settings.lin_dep_tol.max(10.0 * n as f64 * f64::EPSILON * cond_sqrt);

        let mt = mi + me;
        let mut nrm = vec![0.0; mt * n];
        let mut inv_norm = vec![0.0; mt];
        for k in 0..mt {
            let (row, sign) =
                if k < mi { (structure.a_ineq.row(k).clone_owned(), -1.0) } else { (structure.a_eq.row(k - mi).clone_owned(), 1.0) };
            let norm = row.norm();
            if norm > 0.0 && norm.is_finite() {
                inv_norm[k] = 1.0 / norm;
                for c in 0..n {
                    nrm[k * n + c] = sign * row[c] / norm;
                }
            }
        }
        let mut dense_vals = Vec::new();
        let kinds: Vec<RowKind> = (0..mi).map(|k| classify(&nrm[k * n..(k + 1) * n], &mut dense_vals)).collect();
        let zero_rows = (0..mi).filter(|&k| kinds[k] == RowKind::Zero).collect();
        let total = (n + mt) as u64 * 10;
        let default_max_iter = total.min(u32::MAX as u64) as u32;
        let mut solver = Self {
            n,
            mi,
            me,
            settings,
            lin_dep_tol,
            default_max_iter,
            nrm,
            groups: RowGroups::new(&kinds),
            kinds,
            dense_vals,
            zero_rows,
            prefix: vec![0.0; n],
            x_ref: vec![0.0; n],
            s_ref: vec![0.0; mi],
            rhs_ref: vec![0.0; mi],
            ref_valid: false,
            reanchor: false,
            inv_norm,
            j: j0.clone(),
            j0,
            r: vec![0.0; n * n],
            x: vec![0.0; n],
            d: vec![0.0; n],
            zd: vec![0.0; n],
            rd: vec![0.0; n + 1],
            u: vec![0.0; n + 1],
            act: vec![0; n + 1],
            iq: 0,
            rhs: vec![0.0; mt],
            tol: vec![0.0; mt],
            is_active: vec![false; mi],
            out_active: vec![0; n],
            out_active_len: 0,
            lam_ineq: vec![0.0; mi],
            nu_eq: vec![0.0; me],
            warm_set: vec![0; n],
            warm_len: 0,
            eq_phase: None,
            screen: None,
            affine: None,
            evaluated: 0,
            cand: Vec::new(),
            cand_len: 0,
            cand_valid: false,
            factor_valid: false,
        };
        solver.eq_phase = solver.precompute_equality_phase();
        Ok(solver)
    }

    /// Run the equality phase once on the constant normals (see [`EqualityPhase`]). `None` when
    /// an equality row is zero or linearly dependent, or the maps are not finite.
    fn precompute_equality_phase(&mut self) -> Option<EqualityPhase> {
        let (n, mi, me) = (self.n, self.mi, self.me);
        if me == 0 || me > n {
            return None;
        }
        self.j.copy_from_slice(&self.j0);
        self.r.fill(0.0);
        self.iq = 0;
        for k in mi..mi + me {
            if self.inv_norm[k] == 0.0 {
                return None;
            }
            let (nd2, nd) = self.directions(k);
            if !self.independent(nd2, nd) {
                return None;
            }
            self.act[self.iq] = k;
            self.add_constraint().ok()?;
        }
        // With J = [J1 J2] (J1: me columns) and R (me x me) after the equalities, N'J1 = R',
        // N'J2 = 0, J J' = H^{-1}:  x = -J2 J2' q + J1 R^{-T} rhs,  u = R^{-1} (J1' q + R^{-T} rhs)
        // (Hx + q = N u). Built from the orthogonal factors, as accurate as the sequential adds.
        let jm = nalgebra::DMatrix::from_fn(n, n, |i, c| self.j[c * n + i]);
        let rm = nalgebra::DMatrix::from_fn(me, me, |i, c| if i <= c { self.r[c * n + i] } else { 0.0 });
        let j1 = jm.columns(0, me).clone_owned();
        let j2 = jm.columns(me, n - me).clone_owned();
        let r_inv = rm.clone().solve_upper_triangular(&nalgebra::DMatrix::identity(me, me))?;
        let x_q = -(&j2 * j2.transpose());
        let x_r = &j1 * r_inv.transpose();
        let u_q = &r_inv * j1.transpose();
        let w_inv = &r_inv * r_inv.transpose();
        let w = n + me;
        let mut x_map = vec![0.0; n * w];
        let mut u_map = vec![0.0; me * w];
        for i in 0..n {
            for c in 0..n {
                x_map[i * w + c] = x_q[(i, c)];
            }
            for e in 0..me {
                x_map[i * w + n + e] = x_r[(i, e)];
            }
        }
        for e in 0..me {
            for c in 0..n {
                u_map[e * w + c] = u_q[(e, c)];
            }
            for f in 0..me {
                u_map[e * w + n + f] = w_inv[(e, f)];
            }
        }
        if x_map.iter().chain(&u_map).any(|v| !v.is_finite()) {
            return None;
        }
        Some(EqualityPhase { j: self.j.clone(), r: self.r.clone(), x_map, u_map })
    }

    /// The start point of a solve as an affine map of `theta` (see [`AffineStart`]): `None` without a precomputed equality phase, when the dimensions of the
    /// parametrisation do not match, or a map is not finite.
    #[allow(clippy::needless_range_loop)] // index loops read like the products they form
    fn affine_start(&self, p: &ParametricVectors) -> Option<AffineStart> {
        let (n, mi, me) = (self.n, self.mi, self.me);
        let m = p.m();
        let eq = self.eq_phase.as_ref()?;
        let dims_ok = p.q.nrows() == n
            && p.b_eq.nrows() == me
            && p.b_eq.ncols() == m
            && p.b_eq0.len() == me
            && p.b_ineq.nrows() == p.rows.len()
            && p.b_ineq.ncols() == m
            && p.b_ineq0.len() == p.rows.len()
            && p.rows.iter().all(|&k| k < mi);
        if !dims_ok || m == 0 {
            return None;
        }
        // x_start = X_q q + X_r rhs_eq with q = Fq theta, rhs_eq = D (Fe theta + e0), D = diag(1/|a_e|):
        // x_start = T theta + t0, and |x_start| <= T_abs |theta| + t0_abs term by term.
        // The entries are sums of terms that may cancel: they are summed in twice the working
        // precision (`Dot2`), so each stored entry is the composition of the stored maps to about
        // one rounding, and the start point is as accurate as the plain one.
        let w = n + me;
        let map = |rows: usize, src: &[f64]| {
            let (mut t, mut t_abs) = (vec![0.0; rows * m], vec![0.0; rows * m]);
            let (mut t0, mut t0_abs) = (vec![0.0; rows], vec![0.0; rows]);
            for i in 0..rows {
                let row = &src[i * w..(i + 1) * w];
                for j in 0..m {
                    let (mut acc, mut acc_abs) = (Dot2::default(), 0.0);
                    for c in 0..n {
                        acc.add_product(row[c], p.q[(c, j)]);
                        acc_abs += (row[c] * p.q[(c, j)]).abs();
                    }
                    for e in 0..me {
                        let (f, f_err) = two_product(self.inv_norm[mi + e], p.b_eq[(e, j)]);
                        acc.add_product(row[n + e], f);
                        acc.add_product(row[n + e], f_err);
                        acc_abs += (row[n + e] * f).abs();
                    }
                    t[i * m + j] = acc.value();
                    t_abs[i * m + j] = acc_abs;
                }
                let mut acc = Dot2::default();
                for e in 0..me {
                    let (f, f_err) = two_product(self.inv_norm[mi + e], p.b_eq0[e]);
                    acc.add_product(row[n + e], f);
                    acc.add_product(row[n + e], f_err);
                    t0_abs[i] += (row[n + e] * f).abs();
                }
                t0[i] = acc.value();
            }
            (t, t_abs, t0, t0_abs)
        };
        let (t, t_abs, t0, t0_abs) = map(n, &eq.x_map);
        let finite = t.iter().chain(&t_abs).chain(&t0).chain(&t0_abs).all(|v| v.is_finite());
        let t_cols = if m == 4 { (0..m * n).map(|k| t[(k % n) * m + k / n]).collect() } else { Vec::new() };
        finite.then_some(AffineStart { m, t, t_cols, t_abs, t0, t0_abs })
    }

    /// The [`SlackScreen`] of a parametrisation from its [`AffineStart`]: `None` when no dense
    /// row is described or a bound is not finite.
    #[allow(clippy::needless_range_loop)] // index loops read like the products they form
    fn build_screen(&self, p: &ParametricVectors, start: &AffineStart) -> Option<SlackScreen> {
        let (n, m) = (self.n, start.m);
        let (t, t_abs, t0, t0_abs) = (&start.t, &start.t_abs, &start.t0, &start.t0_abs);
        // s_k = n_k'x - rhs_k, rhs_k = -b_k / |a_k|, b_k = Fi theta + i0.
        let mut screen = SlackScreen {
            m,
            rows: Vec::new(),
            s: Vec::new(),
            c: Vec::new(),
            smax: Vec::new(),
            cabs: Vec::new(),
            packed4: Vec::new(),
            blocks: Vec::new(),
        };
        for (r, &k) in p.rows.iter().enumerate() {
            if !matches!(self.kinds[k], RowKind::Dense { .. }) {
                continue;
            }
            let nk = self.row(k);
            let inv = self.inv_norm[k];
            let mut smax = 0.0f64;
            for j in 0..m {
                let (mut acc, mut acc_abs) = (inv * p.b_ineq[(r, j)], (inv * p.b_ineq[(r, j)]).abs());
                for i in 0..n {
                    acc += nk[i] * t[i * m + j];
                    acc_abs += nk[i].abs() * t_abs[i * m + j];
                }
                screen.s.push(acc);
                smax = smax.max(acc_abs);
            }
            let (mut c, mut c_abs) = (inv * p.b_ineq0[r], (inv * p.b_ineq0[r]).abs());
            for i in 0..n {
                c += nk[i] * t0[i];
                c_abs += nk[i].abs() * t0_abs[i];
            }
            screen.rows.push(k);
            screen.c.push(c);
            screen.smax.push(SCREEN_MARGIN * smax);
            screen.cabs.push(SCREEN_MARGIN * c_abs);
        }
        if m == 4 {
            screen.packed4 = (0..screen.rows.len())
                .map(|r| {
                    let s = &screen.s[4 * r..4 * r + 4];
                    [s[0], s[1], s[2], s[3], screen.c[r], screen.smax[r], screen.cabs[r]]
                })
                .collect();
        }
        screen.blocks = SlackScreen::blocks(&screen);
        let finite = screen.s.iter().chain(&screen.c).chain(&screen.smax).chain(&screen.cabs).all(|v| v.is_finite())
            && screen
                .blocks
                .iter()
                .all(|b| b.centre.iter().chain(&b.radius).chain([&b.c_min, &b.margin_l1, &b.margin_c]).all(|v| v.is_finite()));
        (finite && !screen.rows.is_empty()).then_some(screen)
    }

    /// Anchor the pruned scan at the start point of this solve: the dense rows of the screen get
    /// their lower bound from `theta`, every other row is evaluated by the first scan (`-inf`).
    /// Returns false (nothing changed) when `theta` does not fit or is not finite.
    fn anchor_at_start(&mut self, theta: &[f64]) -> bool {
        let Some(sc) = self.screen.as_ref() else { return false };
        if theta.len() != sc.m || !theta.iter().all(|v| v.is_finite()) {
            return false;
        }
        let theta_l1: f64 = theta.iter().map(|v| v.abs()).sum();
        // When the screen covers every dense row (the same rows in the same order as
        // `groups.dense`), the first scan from this point evaluates only the dense rows whose
        // bound is negative: they are listed here. (Only dense rows' `s_ref` are read.)
        let list = sc.rows.len() == self.groups.dense.len();
        if !list {
            self.s_ref.fill(f64::NEG_INFINITY);
        }
        let mut negative = false;
        match theta {
            // The modified plant (docs/method.md §5): theta = (r, x1, x2, u_in).
            &[t0, t1, t2, t3] if sc.packed4.len() == sc.rows.len() => {
                let t = [t0, t1, t2, t3];
                for b in &sc.blocks {
                    let block_bound = b.bound4(t, theta_l1);
                    if block_bound >= 0.0 {
                        for &k in &sc.rows[b.start..b.end] {
                            self.s_ref[k] = block_bound;
                        }
                        continue;
                    }
                    for (&k, e) in sc.rows[b.start..b.end].iter().zip(&sc.packed4[b.start..b.end]) {
                        let bound = row_bound4(e, t, theta_l1);
                        self.s_ref[k] = bound;
                        negative |= bound < 0.0;
                    }
                }
            }
            _ => {
                for (r, &k) in sc.rows.iter().enumerate() {
                    let bound = sc.row_bound(r, theta, theta_l1);
                    self.s_ref[k] = bound;
                    negative |= bound < 0.0;
                }
            }
        }
        // Rows the bound could not rule out (usually none): listed for the first scan.
        self.cand_len = 0;
        if list && negative {
            for (r, &k) in sc.rows.iter().enumerate() {
                if self.s_ref[k] < 0.0 {
                    self.cand[self.cand_len] = r;
                    self.cand_len += 1;
                }
            }
        }
        self.cand_valid = list;
        self.rhs_ref.copy_from_slice(&self.rhs[..self.mi]);
        self.x_ref.copy_from_slice(&self.x);
        self.ref_valid = true;
        self.reanchor = false;
        true
    }

    /// Rows the violation scans of the last solve evaluated exactly (the others were pruned).
    pub fn last_evaluated_rows(&self) -> usize {
        self.evaluated
    }

    /// Make `j` / `r` hold the factorisation of the current active set (after the precomputed
    /// equality phase they are restored only when first needed).
    #[inline]
    fn ensure_factor(&mut self) {
        if !self.factor_valid {
            if let Some(eq) = &self.eq_phase {
                self.j.copy_from_slice(&eq.j);
                self.r.copy_from_slice(&eq.r);
            }
            self.factor_valid = true;
        }
    }

    /// The settings this solver was built with.
    pub fn settings(&self) -> &ActiveSetSettings {
        &self.settings
    }

    /// Indices of the inequality rows active at the end of the last solve (in the order they
    /// were added). Meaningful after an `Optimal` solve.
    pub fn active_set(&self) -> &[usize] {
        &self.out_active[..self.out_active_len]
    }

    /// Multipliers `λ >= 0` of the inequality rows of the last solve (length `m_ineq`, zero for
    /// inactive rows), in the convention `H z + q + A_ineq' λ + A_eq' ν = 0`.
    pub fn multipliers_ineq(&self) -> &[f64] {
        &self.lam_ineq
    }

    /// Multipliers `ν` of the equality rows of the last solve (length `m_eq`), in the
    /// convention `H z + q + A_ineq' λ + A_eq' ν = 0`.
    pub fn multipliers_eq(&self) -> &[f64] {
        &self.nu_eq
    }

    /// Forget the remembered active set (the next solve starts cold).
    pub fn reset_warm_start(&mut self) {
        self.warm_len = 0;
    }

    #[inline]
    fn row(&self, k: usize) -> &[f64] {
        &self.nrm[k * self.n..(k + 1) * self.n]
    }

    /// `d = J' n_k`, `zd = J2 d2`, `rd = R^{-1} d1`. Returns `(|d2|, |d|)`.
    fn directions(&mut self, k: usize) -> (f64, f64) {
        let n = self.n;
        let iq = self.iq;
        let np = &self.nrm[k * n..(k + 1) * n];
        // d = J'n_k by the row's kind: only its nonzeros are touched.
        let kind = if k < self.mi { self.kinds[k] } else { RowKind::Dense { lo: 0, len: n, off: usize::MAX } };
        let mut dd = 0.0;
        let mut d2 = 0.0;
        for c in 0..n {
            let jc = &self.j[c * n..(c + 1) * n];
            let v = match kind {
                RowKind::Unit { col, val } => val * jc[col],
                RowKind::Prefix { last, val } => val * jc[..=last].iter().sum::<f64>(),
                RowKind::Dense { lo, len, off } if off != usize::MAX => dot(&jc[lo..lo + len], &self.dense_vals[off..off + len]),
                _ => dot(jc, np),
            };
            self.d[c] = v;
            dd += v * v;
            if c >= iq {
                d2 += v * v;
            }
        }
        // zd = sum_{c >= iq} d[c] J[:, c]
        self.zd.fill(0.0);
        for c in iq..n {
            axpy(self.d[c], &self.j[c * n..(c + 1) * n], &mut self.zd);
        }
        // R rd = d[0..iq], column-oriented back substitution.
        self.rd[..iq].copy_from_slice(&self.d[..iq]);
        for c in (0..iq).rev() {
            let col = &self.r[c * n..c * n + c + 1];
            let v = self.rd[c] / col[c];
            self.rd[c] = v;
            if v != 0.0 {
                for (ri, &rc) in self.rd[..c].iter_mut().zip(&col[..c]) {
                    *ri -= rc * v;
                }
            }
        }
        (d2.sqrt(), dd.sqrt())
    }

    /// Append the pending constraint (already in `act[iq]`) to the factorisation, using `d`
    /// from the last [`Self::directions`] call.
    fn add_constraint(&mut self) -> Result<(), Stop> {
        let n = self.n;
        let iq = self.iq;
        for jj in (iq + 1..n).rev() {
            let (a, b) = (self.d[jj - 1], self.d[jj]);
            if b == 0.0 {
                continue;
            }
            let hyp = pythag(a, b);
            let (c, s) = (a / hyp, b / hyp);
            self.d[jj - 1] = hyp;
            self.d[jj] = 0.0;
            let (left, right) = self.j.split_at_mut(jj * n);
            reflect(c, s, &mut left[(jj - 1) * n..], &mut right[..n]);
        }
        let diag = self.d[iq];
        if diag == 0.0 || !diag.is_finite() {
            return Err(Stop::Numerical);
        }
        self.r[iq * n..iq * n + iq + 1].copy_from_slice(&self.d[..iq + 1]);
        self.iq += 1;
        if self.act[iq] < self.mi {
            self.is_active[self.act[iq]] = true;
        }
        Ok(())
    }

    /// Remove the active constraint at position `pos` (< iq); the pending entry at `iq` moves
    /// down with the others.
    fn drop_constraint(&mut self, pos: usize) {
        let n = self.n;
        let iq = self.iq;
        let k = self.act[pos];
        if k < self.mi {
            self.is_active[k] = false;
        }
        for i in pos..iq {
            self.act[i] = self.act[i + 1];
            self.u[i] = self.u[i + 1];
        }
        for c in pos..iq - 1 {
            self.r.copy_within((c + 1) * n..(c + 2) * n, c * n);
        }
        self.r[(iq - 1) * n..iq * n].fill(0.0);
        self.iq -= 1;
        let iq = self.iq;
        // Restore triangularity: column c in pos..iq has a sub-diagonal entry R[c+1, c].
        for c in pos..iq {
            let a = self.r[c * n + c];
            let b = self.r[c * n + c + 1];
            if b == 0.0 {
                continue;
            }
            let hyp = pythag(a, b);
            let (cc, ss) = (a / hyp, b / hyp);
            self.r[c * n + c] = hyp;
            self.r[c * n + c + 1] = 0.0;
            for col in c + 1..iq {
                let base = col * n;
                let (t1, t2) = (self.r[base + c], self.r[base + c + 1]);
                self.r[base + c] = cc * t1 + ss * t2;
                self.r[base + c + 1] = ss * t1 - cc * t2;
            }
            let (left, right) = self.j.split_at_mut((c + 1) * n);
            reflect(cc, ss, &mut left[c * n..], &mut right[..n]);
        }
    }

    /// Primal/dual step of length `t` along the current directions for the pending constraint.
    #[inline]
    fn step(&mut self, t: f64, primal: bool) {
        let iq = self.iq;
        if primal {
            axpy(t, &self.zd, &mut self.x);
            self.cand_valid = false;
        }
        for p in 0..iq {
            let v = self.u[p] - t * self.rd[p];
            self.u[p] = if self.act[p] < self.mi { v.max(0.0) } else { v };
        }
        self.u[iq] += t;
    }

    /// Smallest ratio `u_p / rd_p` over active inequalities with `rd_p > 0`.
    fn partial_step(&self) -> (f64, usize) {
        let mut t1 = f64::INFINITY;
        let mut pos = usize::MAX;
        for p in 0..self.iq {
            if self.act[p] < self.mi && self.rd[p] > 0.0 {
                let ratio = self.u[p] / self.rd[p];
                if ratio < t1 {
                    t1 = ratio;
                    pos = p;
                }
            }
        }
        (t1, pos)
    }

    /// Linear-independence test on the output of [`Self::directions`] (false for NaN).
    #[inline]
    fn independent(&self, nd2: f64, nd: f64) -> bool {
        nd2 > self.lin_dep_tol * nd
    }

    #[inline]
    fn slack(&self, k: usize) -> f64 {
        dot(self.row(k), &self.x) - self.rhs[k]
    }

    fn x_finite(&self) -> bool {
        self.x.iter().all(|v| v.is_finite())
    }

    /// The inactive inequality with the most negative normalised slack beyond its tolerance
    /// (`usize::MAX` when none), and that slack; of equal slacks the lowest row index, so the
    /// choice does not depend on the order in which the rows are visited.
    ///
    /// The rows are visited by kind ([`RowGroups`]): unit and prefix rows cost O(1) each and are
    /// always evaluated. Dense rows are pruned: rows are normalised, so
    /// `|n_k'(x - x_ref)| <= |x - x_ref|` and `s_k >= s_ref_k - (rhs_k - rhs_ref_k) - |x - x_ref|`.
    /// A row whose bound is `>= 0` cannot be violated (rounding of the bound is ~1e-13, far below
    /// the feasibility tolerance) and is not evaluated; the others are evaluated exactly. When
    /// more than half of the dense rows had to be evaluated, the next scan is a full pass that
    /// moves the reference to its `x`. The row chosen is the one a full scan would choose, so the
    /// iterates do not depend on the pruning.
    fn most_violated(&mut self) -> Result<(usize, f64), Stop> {
        let mi = self.mi;
        if !self.groups.prefix.is_empty() {
            let mut acc = 0.0;
            for (p, &x) in self.prefix.iter_mut().zip(&self.x) {
                acc += x;
                *p = acc;
            }
        }
        let delta = if self.groups.dense.is_empty() {
            0.0 // no row to prune
        } else if self.ref_valid {
            let mut d2 = 0.0;
            for (a, b) in self.x.iter().zip(&self.x_ref) {
                d2 += (a - b) * (a - b);
            }
            // Rounding of the bound itself: a relative margin on the distance.
            d2.sqrt() * (1.0 + 1e-12) + 1e-300
        } else {
            f64::INFINITY
        };
        let full = !delta.is_finite() || self.reanchor;
        let (x, prefix, dense) = (&self.x[..], &self.prefix[..], &self.dense_vals[..]);
        let (rhs, tol, is_active) = (&self.rhs[..mi], &self.tol[..mi], &self.is_active[..]);
        let mut best = 0.0;
        let mut ip = usize::MAX;
        let mut nan = false;
        let mut consider = |k: usize, sk: f64| {
            nan |= sk.is_nan();
            if sk < -tol[k] && (sk < best || (sk == best && k < ip)) && !is_active[k] {
                best = sk;
                ip = k;
            }
        };
        let g = &self.groups;
        // Unit and prefix rows: a first pass only asks whether any row is violated (or NaN),
        // `!(s >= -tol)`; the rows are visited again for the choice only then.
        if g.any_flagged(x, prefix, rhs, tol) {
            for &(k, col, val) in &g.unit {
                consider(k, val * x[col] - rhs[k]);
            }
            for &(k, last, val) in &g.prefix {
                consider(k, val * prefix[last] - rhs[k]);
            }
        }
        let mut evaluated = g.unit.len() + g.prefix.len();
        let mut dense_evaluated = 0usize;
        if self.cand_valid && !full {
            // First scan from the screened start point: only the rows it could not rule out.
            self.cand_valid = false;
            for &r in &self.cand[..self.cand_len] {
                let (k, lo, len, off) = g.dense[r];
                dense_evaluated += 1;
                consider(k, dot(&dense[off..off + len], &x[lo..lo + len]) - rhs[k]);
            }
        } else {
            for &(k, lo, len, off) in &g.dense {
                if !full && self.s_ref[k] - (rhs[k] - self.rhs_ref[k]) - delta >= 0.0 {
                    continue;
                }
                dense_evaluated += 1;
                let sk = dot(&dense[off..off + len], &x[lo..lo + len]) - rhs[k];
                if full {
                    self.s_ref[k] = sk;
                }
                consider(k, sk);
            }
        }
        evaluated += dense_evaluated;
        self.evaluated += evaluated;
        if nan {
            return Err(Stop::Numerical);
        }
        if full {
            self.rhs_ref.copy_from_slice(&self.rhs[..mi]);
            self.x_ref.copy_from_slice(&self.x);
            self.ref_valid = true;
            self.reanchor = false;
        } else {
            // Poor pruning: the next scan is a full pass that re-anchors (no row is evaluated twice).
            self.reanchor = 2 * dense_evaluated > g.dense.len();
        }
        Ok((ip, best))
    }

    /// Start of a solve with the precomputed equality phase: `x`, `u` of the equality-constrained
    /// optimum from the linear maps; `J`, `R` restored lazily ([`Self::ensure_factor`]).
    fn start_after_equalities(&mut self, q: &[f64], ctr: &mut Counter) -> Result<(), Stop> {
        let (n, mi, me) = (self.n, self.mi, self.me);
        let eq = self.eq_phase.as_ref().expect("equality phase");
        let w = n + me;
        let rhs_eq = &self.rhs[mi..mi + me];
        for (xi, row) in self.x.iter_mut().zip(eq.x_map.chunks_exact(w)) {
            *xi = dot(&row[..n], q) + dot(&row[n..], rhs_eq);
        }
        self.finish_equality_start(q, ctr)
    }

    /// The rest of both starts once `x` is set: the equality multipliers `u` from `q`, `b_eq`
    /// (with large slack weights their map of theta has large entries that cancel, while q and
    /// b_eq are formed at their own scale), the equalities active, `J`, `R` to be restored
    /// lazily, and one iteration per equality as in the sequential phase (`x` is already this
    /// solve's dual-feasible iterate if the budget stops here).
    fn finish_equality_start(&mut self, q: &[f64], ctr: &mut Counter) -> Result<(), Stop> {
        self.equality_multipliers(q);
        if !self.x_finite() || self.u[..self.me].iter().any(|v| !v.is_finite()) {
            return Err(Stop::Numerical);
        }
        for _ in 0..self.me {
            ctr.tick()?;
        }
        Ok(())
    }

    /// The equalities active with their multipliers `u = U_q q + U_r rhs_eq` ([`EqualityPhase`]),
    /// `J`, `R` to be restored lazily.
    #[inline]
    fn equality_multipliers(&mut self, q: &[f64]) {
        let (n, mi, me) = (self.n, self.mi, self.me);
        let eq = self.eq_phase.as_ref().expect("equality phase");
        let w = n + me;
        let rhs_eq = &self.rhs[mi..mi + me];
        for (e, row) in eq.u_map.chunks_exact(w).enumerate() {
            self.u[e] = dot(&row[..n], q) + dot(&row[n..], rhs_eq);
            self.act[e] = mi + e;
        }
        self.iq = me;
        self.factor_valid = false;
    }

    /// Start of a solve from the parameter `theta` ([`AffineStart`]): `x` of the
    /// equality-constrained optimum with `n m` products, its multipliers `u` from `q`, `b_eq`; `J`, `R` restored lazily as
    /// after [`Self::start_after_equalities`]. `Ok(false)` (nothing done) without the map or when
    /// `theta` does not fit or is not finite.
    fn start_from_theta(&mut self, theta: &[f64], q: &[f64], ctr: &mut Counter) -> Result<bool, Stop> {
        if !self.x_from_theta(theta) {
            return Ok(false);
        }
        // The multipliers as in the plain start.
        self.finish_equality_start(q, ctr)?;
        Ok(true)
    }

    /// `x = T theta + t0` ([`AffineStart`]); false (nothing done) without the map or when
    /// `theta` does not fit or is not finite.
    #[inline]
    fn x_from_theta(&mut self, theta: &[f64]) -> bool {
        let Some(st) = self.affine.as_ref() else { return false };
        if theta.len() != st.m || !theta.iter().all(|v| v.is_finite()) {
            return false;
        }
        match theta {
            // The modified plant (docs/method.md §5): theta = (r, x1, x2, u_in).
            &[a, b, c, d] => affine4(&mut self.x, &st.t_cols, &st.t0, [a, b, c, d]),
            _ => {
                for ((xi, t), &t0) in self.x.iter_mut().zip(st.t.chunks_exact(st.m)).zip(&st.t0) {
                    *xi = dot(t, theta) + t0;
                }
            }
        }
        true
    }

    /// Start of a solve without precomputation: unconstrained minimiser, then the equalities one
    /// by one.
    fn start_generic(&mut self, q: &[f64], ctr: &mut Counter) -> Result<(), Stop> {
        let n = self.n;
        let mi = self.mi;
        self.j.copy_from_slice(&self.j0);
        self.r.fill(0.0);
        self.factor_valid = true;
        self.iq = 0;
        // Unconstrained minimiser x = -J0 J0' q.
        for c in 0..n {
            self.d[c] = dot(&self.j0[c * n..(c + 1) * n], q);
        }
        self.x.fill(0.0);
        for c in 0..n {
            axpy(-self.d[c], &self.j0[c * n..(c + 1) * n], &mut self.x);
        }
        if !self.x_finite() {
            return Err(Stop::Numerical);
        }
        for k in mi..mi + self.me {
            let s = self.slack(k);
            if self.inv_norm[k] == 0.0 {
                // 0 = b: checked up front.
                continue;
            }
            let (nd2, nd) = self.directions(k);
            if !self.independent(nd2, nd) {
                if !nd2.is_finite() || !nd.is_finite() {
                    return Err(Stop::Numerical);
                }
                // Dependent on the previous equalities: consistent or infeasible.
                if s.abs() > self.tol[k] {
                    return Err(Stop::Infeasible);
                }
                continue;
            }
            ctr.tick()?;
            let t2 = -s / (nd2 * nd2);
            if !t2.is_finite() {
                return Err(Stop::Numerical);
            }
            self.act[self.iq] = k;
            self.u[self.iq] = 0.0;
            self.step(t2, true);
            self.add_constraint()?;
        }
        Ok(())
    }

    /// One complete GI run. On success the optimum is in `self.x` / `self.u` / `self.act`.
    fn run(&mut self, q: &[f64], theta: Option<&[f64]>, warm: bool, ctr: &mut Counter) -> Result<(), Stop> {
        let n = self.n;
        let mi = self.mi;
        // Only the rows of the last run can be marked active.
        for &k in &self.act[..self.iq] {
            if k < mi {
                self.is_active[k] = false;
            }
        }
        self.cand_valid = false;
        if self.eq_phase.is_some() {
            let from_theta = match theta {
                Some(theta) => self.start_from_theta(theta, q, ctr)?,
                None => false,
            };
            if !from_theta {
                self.start_after_equalities(q, ctr)?;
            }
            // The scan's reference moves to this start point, with the screen's bounds.
            if let Some(theta) = theta {
                self.anchor_at_start(theta);
            }
        } else {
            self.start_generic(q, ctr)?;
        }

        // Warm start: re-add the previous optimal active set where dual feasibility allows.
        if warm {
            for w in 0..self.warm_len {
                let k = self.warm_set[w];
                if k >= mi || self.is_active[k] || self.inv_norm[k] == 0.0 || self.iq >= n {
                    continue;
                }
                let s = self.slack(k);
                if s > 0.0 {
                    continue; // strictly satisfied: would need a negative multiplier
                }
                self.ensure_factor();
                let (nd2, nd) = self.directions(k);
                if !self.independent(nd2, nd) {
                    continue;
                }
                let t2 = -s / (nd2 * nd2);
                if !t2.is_finite() {
                    return Err(Stop::Numerical);
                }
                let mut ok = true;
                for p in 0..self.iq {
                    if self.act[p] < mi && self.u[p] - t2 * self.rd[p] < 0.0 {
                        ok = false;
                        break;
                    }
                }
                if !ok {
                    continue;
                }
                ctr.tick()?;
                self.act[self.iq] = k;
                self.u[self.iq] = 0.0;
                self.step(t2, true);
                self.add_constraint()?;
            }
            if !self.x_finite() {
                return Err(Stop::Numerical);
            }
        }

        loop {
            // Step 1: most violated inequality (normalised violation), each row evaluated by its
            // kind: O(1) for unit and prefix rows, a dot over the nonzero range for dense ones.
            let (ip, best) = self.most_violated()?;
            if ip == usize::MAX {
                return Ok(());
            }
            if self.inv_norm[ip] == 0.0 {
                return Err(Stop::Infeasible); // 0 <= b with b < 0 (normally caught up front)
            }
            let mut s_ip = best;
            self.ensure_factor();
            self.act[self.iq] = ip;
            self.u[self.iq] = 0.0;
            // Step 2: add ip, dropping constraints as needed.
            loop {
                let (nd2, nd) = self.directions(ip);
                if !nd.is_finite() || !nd2.is_finite() {
                    return Err(Stop::Numerical);
                }
                let (t1, pos) = self.partial_step();
                let dependent = !self.independent(nd2, nd) || self.iq >= n;
                let t2 = if dependent {
                    f64::INFINITY
                } else {
                    // Clamped: roundoff after partial steps may leave s_ip marginally >= 0;
                    // then the constraint is added with a zero-length primal step.
                    (-s_ip / (nd2 * nd2)).max(0.0)
                };
                if t2.is_nan() || t1.is_nan() {
                    return Err(Stop::Numerical);
                }
                if t1 == f64::INFINITY && t2 == f64::INFINITY {
                    return Err(Stop::Infeasible);
                }
                ctr.tick()?;
                if t2 == f64::INFINITY {
                    // Dual step only, then drop the blocking constraint.
                    self.step(t1, false);
                    self.drop_constraint(pos);
                    continue;
                }
                if t2 <= t1 {
                    self.step(t2, true);
                    if !self.x_finite() {
                        return Err(Stop::Numerical);
                    }
                    self.add_constraint()?;
                    break;
                }
                self.step(t1, true);
                if !self.x_finite() {
                    return Err(Stop::Numerical);
                }
                self.drop_constraint(pos);
                s_ip = self.slack(ip);
                if s_ip.is_nan() {
                    return Err(Stop::Numerical);
                }
            }
        }
    }

    /// Results of an optimal run (the multiplier buffers were cleared by [`Self::clear_results`]).
    #[inline]
    fn write_results(&mut self, z: &mut [f64]) {
        self.out_active_len = 0;
        for p in 0..self.iq {
            let k = self.act[p];
            if k < self.mi {
                self.lam_ineq[k] = self.u[p] * self.inv_norm[k];
                self.out_active[self.out_active_len] = k;
                self.out_active_len += 1;
            } else {
                self.nu_eq[k - self.mi] = -self.u[p] * self.inv_norm[k];
            }
        }
        z.copy_from_slice(&self.x);
    }

    /// `1/2 x'Hx + q'x` at the optimum of the active set, with `Hx = N_A u - q` (the run's
    /// invariant): `= 1/2 (q'x + sum_p u_p n_p'x)`, O(n * |A|) instead of O(n^2).
    #[inline]
    fn objective(&self, q: &[f64]) -> f64 {
        let mut nu = 0.0;
        for p in 0..self.iq {
            nu += self.u[p] * dot(self.row(self.act[p]), &self.x);
        }
        0.5 * (dot(q, &self.x) + nu)
    }

    /// Zero the multipliers of the last solve (only the entries it set).
    fn clear_results(&mut self) {
        for &k in &self.out_active[..self.out_active_len] {
            self.lam_ineq[k] = 0.0;
        }
        self.nu_eq.fill(0.0);
        self.out_active_len = 0;
    }
}

impl QpBackend for DenseActiveSet {
    fn name(&self) -> &'static str {
        NAME
    }

    /// Solve with new `q`, `b_ineq`, `b_eq`. `warm` (a primal point) is ignored — see the module
    /// docs for how the previous active set is reused instead. On `IterationLimit` /
    /// `TimeLimit` `z` receives the last (dual-feasible, generally primal-infeasible) iterate;
    /// on `Infeasible` / `NumericalError` it is left unchanged.
    fn solve(&mut self, q: &[f64], b_ineq: &[f64], b_eq: &[f64], _warm: Option<&[f64]>, budget: QpBudget, z: &mut [f64]) -> QpReport {
        self.solve_with(None, q, b_ineq, b_eq, budget, z)
    }

    fn set_parametric_start(&mut self, on: bool) {
        self.settings.parametric_start = on;
    }

    /// Use the parametrisation (when the equality phase is precomputed) for a screen of the
    /// dense rows' slacks (when it describes at least one dense row) and, with
    /// [`ActiveSetSettings::parametric_start`], for the start point (see the module docs).
    fn set_parametrisation(&mut self, p: &ParametricVectors) -> bool {
        let start = self.affine_start(p);
        self.screen = start.as_ref().and_then(|st| self.build_screen(p, st));
        self.affine = start.filter(|_| self.settings.parametric_start);
        self.cand = vec![0; self.groups.dense.len()];
        self.cand_valid = false;
        self.screen.is_some() || self.affine.is_some()
    }

    /// As `solve`, the first violation scan pruned by the screen's bounds at `theta` (the same
    /// iterates, bit for bit), the start point formed from `theta` with
    /// [`ActiveSetSettings::parametric_start`] (the same iterates to rounding; module docs).
    fn solve_parametric(
        &mut self,
        theta: &[f64],
        q: &[f64],
        b_ineq: &[f64],
        b_eq: &[f64],
        _warm: Option<&[f64]>,
        budget: QpBudget,
        z: &mut [f64],
    ) -> QpReport {
        self.solve_with(Some(theta), q, b_ineq, b_eq, budget, z)
    }
}

impl DenseActiveSet {
    /// The common case of a solve from `theta`, decided without the general iteration: the
    /// start point from `theta` (the equality-constrained optimum, [`AffineStart`]) satisfies
    /// every inequality row, so it is the optimum. Each structured row is tested on the first
    /// scan's left side `n_k'x - rhs_k` (with `rhs_k` formed as the normalisation pass forms it)
    /// against 0, stricter than the scan's `-tol_k` ([`run_flagged`]; the two rows of a limit in
    /// one pass, [`pair_flagged`]), the dense rows are cleared by the screen's bounds alone
    /// ([`SlackScreen::clears`]); start point, multipliers, iterations and objective are the
    /// general path's, so the answer is the general path's bit for bit. The right-hand sides of
    /// the inequalities are not stored and the scan's reference is not moved (it stays the
    /// consistent one of an earlier solve).
    ///
    /// `None` (the general path then runs; only `x`, `u` and the active list were overwritten,
    /// which it forms anew) when there is no map or no precomputed equality phase, `theta` does
    /// not fit, a row is all zero, a warm start is pending, a right-hand side is NaN or `-inf`, a row may
    /// be violated, the start is not finite, the budget ends within the equalities or the
    /// deadline has passed.
    fn solve_at_start_point(
        &mut self,
        theta: &[f64],
        q: &[f64],
        b_ineq: &[f64],
        b_eq: &[f64],
        budget: QpBudget,
        z: &mut [f64],
    ) -> Option<QpReport> {
        let (mi, me) = (self.mi, self.me);
        let warm = self.settings.warm_start && self.warm_len > 0;
        if !self.settings.start_point_shortcut || self.eq_phase.is_none() || warm || !self.zero_rows.is_empty() {
            return None;
        }
        // A NaN or -inf right-hand side is the general path's to answer (the structured rows'
        // test below flags it; dense rows are checked here, the screen does not read them).
        if !self.groups.dense.is_empty() {
            let mut finite = true;
            for b in b_ineq {
                // false for NaN and -inf, true for +inf (a row that is never active)
                finite &= *b > f64::NEG_INFINITY;
            }
            if !finite {
                return None;
            }
        }
        if !self.x_from_theta(theta) {
            return None;
        }
        if let Some(deadline) = budget.deadline {
            if Instant::now() >= deadline {
                return None;
            }
        }
        let g = &self.groups;
        if !g.prefix.is_empty() {
            let mut acc = 0.0;
            for (p, &x) in self.prefix.iter_mut().zip(&self.x) {
                acc += x;
                *p = acc;
            }
        }
        let ft = self.settings.feas_tol;
        let source = |s: RunSource| match s {
            RunSource::X => &self.x[..],
            RunSource::Prefix => &self.prefix[..],
        };
        let (vals, inv) = (&g.run_vals[..], &self.inv_norm[..]);
        let mut flagged = false;
        for &(src, a, b) in &g.start_pairs {
            let len = a.len;
            flagged |= pair_flagged(
                &vals[a.off..a.off + len],
                &vals[b.off..b.off + len],
                &source(src)[a.j0..a.j0 + len],
                &b_ineq[a.k0..a.k0 + len],
                &b_ineq[b.k0..b.k0 + len],
                &inv[a.k0..a.k0 + len],
                &inv[b.k0..b.k0 + len],
            );
        }
        for &(src, r) in &g.start_singles {
            flagged |= run_flagged(
                &vals[r.off..r.off + r.len],
                &source(src)[r.j0..r.j0 + r.len],
                &b_ineq[r.k0..r.k0 + r.len],
                &inv[r.k0..r.k0 + r.len],
            );
        }
        if flagged {
            return None;
        }
        if !self.groups.dense.is_empty() {
            // Every dense row must be screened (the screen lists them all) and cleared.
            match self.screen.as_ref() {
                Some(sc) if sc.rows.len() == self.groups.dense.len() && sc.clears(theta) => {}
                _ => return None,
            }
        }
        // The equalities as the normalisation pass sets them (no zero row: the phase exists).
        for (e, &b) in b_eq.iter().enumerate() {
            let r = b * self.inv_norm[mi + e];
            self.rhs[mi + e] = r;
            self.tol[mi + e] = ft * (1.0 + r.abs());
        }
        // Only the rows of the last run can be marked active.
        for &k in &self.act[..self.iq] {
            if k < mi {
                self.is_active[k] = false;
            }
        }
        self.equality_multipliers(q);
        if !self.x_finite() || self.u[..me].iter().any(|v| !v.is_finite()) {
            return None;
        }
        let limit = self.settings.max_iter.unwrap_or(self.default_max_iter).min(budget.max_iter);
        let mut ctr = Counter { iters: 0, limit, deadline: budget.deadline, every: self.settings.time_check_every.max(1), since_check: 0 };
        for _ in 0..me {
            ctr.tick().ok()?;
        }
        self.cand_valid = false;
        if self.screen.is_some() {
            self.reanchor = false;
        }
        self.evaluated = self.groups.unit.len() + self.groups.prefix.len();
        self.write_results(z);
        self.warm_len = 0;
        Some(QpReport { status: QpStatus::Optimal, iterations: ctr.iters, objective: self.objective(q) })
    }

    /// The solve behind [`QpBackend::solve`] and [`QpBackend::solve_parametric`].
    fn solve_with(&mut self, theta: Option<&[f64]>, q: &[f64], b_ineq: &[f64], b_eq: &[f64], budget: QpBudget, z: &mut [f64]) -> QpReport {
        let n = self.n;
        self.evaluated = 0;
        let mi = self.mi;
        let fail = |status| QpReport { status, iterations: 0, objective: f64::NAN };
        self.clear_results();
        if q.len() != n || b_ineq.len() != mi || b_eq.len() != self.me || z.len() != n {
            return fail(QpStatus::NumericalError);
        }
        if q.iter().chain(b_eq).any(|v| !v.is_finite()) {
            return fail(QpStatus::NumericalError);
        }
        if let Some(theta) = theta {
            if let Some(rep) = self.solve_at_start_point(theta, q, b_ineq, b_eq, budget, z) {
                return rep;
            }
        }
        let ft = self.settings.feas_tol;
        // One pass normalises the right-hand sides and notes NaN and -inf (checked after it).
        let mut non_finite = false;
        for (((r, t), &b), &inv) in self.rhs[..mi].iter_mut().zip(&mut self.tol[..mi]).zip(b_ineq).zip(&self.inv_norm[..mi]) {
            non_finite |= !b.is_finite();
            let v = -b * inv;
            *r = v;
            *t = ft * (1.0 + v.abs());
        }
        if non_finite && b_ineq.iter().any(|b| b.is_nan()) {
            return fail(QpStatus::NumericalError);
        }
        // b_ineq = +inf rows are allowed (never active); -inf is infeasible.
        if non_finite {
            for (k, &b) in b_ineq.iter().enumerate() {
                if b == f64::NEG_INFINITY && self.inv_norm[k] != 0.0 {
                    return fail(QpStatus::Infeasible);
                }
            }
        }
        for &k in &self.zero_rows {
            let b = b_ineq[k];
            if b < -ft * (1.0 + b.abs()) {
                return fail(QpStatus::Infeasible);
            }
            self.rhs[k] = 0.0;
            self.tol[k] = f64::INFINITY;
        }
        for (e, &b) in b_eq.iter().enumerate() {
            let k = mi + e;
            if self.inv_norm[k] == 0.0 {
                if b.abs() > ft * (1.0 + b.abs()) {
                    return fail(QpStatus::Infeasible);
                }
                self.rhs[k] = 0.0;
                self.tol[k] = f64::INFINITY;
                continue;
            }
            let r = b * self.inv_norm[k];
            self.rhs[k] = r;
            self.tol[k] = ft * (1.0 + r.abs());
        }

        let limit = self.settings.max_iter.unwrap_or(self.default_max_iter).min(budget.max_iter);
        let mut ctr = Counter { iters: 0, limit, deadline: budget.deadline, every: self.settings.time_check_every.max(1), since_check: 0 };
        if let Some(deadline) = budget.deadline {
            if Instant::now() >= deadline {
                return fail(QpStatus::TimeLimit);
            }
        }
        let warm = self.settings.warm_start && self.warm_len > 0;
        let mut res = self.run(q, theta, warm, &mut ctr);
        if warm && res == Err(Stop::Numerical) {
            res = self.run(q, theta, false, &mut ctr);
        }
        let iterations = ctr.iters;
        match res {
            Ok(()) => {
                if !self.x_finite() || self.u[..self.iq].iter().any(|v| !v.is_finite()) {
                    return QpReport { status: QpStatus::NumericalError, iterations, objective: f64::NAN };
                }
                self.write_results(z);
                self.warm_len = 0;
                for p in 0..self.iq {
                    if self.act[p] < mi {
                        self.warm_set[self.warm_len] = self.act[p];
                        self.warm_len += 1;
                    }
                }
                QpReport { status: QpStatus::Optimal, iterations, objective: self.objective(q) }
            }
            Err(stop) => {
                if matches!(stop, Stop::IterationLimit | Stop::TimeLimit) && self.x_finite() {
                    z.copy_from_slice(&self.x);
                }
                QpReport { status: stop.status(), iterations, objective: f64::NAN }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every row of every run, as `(source, row, column, value offset)`.
    fn rows_of(runs: impl Iterator<Item = (RunSource, Run)>) -> Vec<(RunSource, usize, usize, usize)> {
        let mut out: Vec<_> = runs.flat_map(|(s, r)| (0..r.len).map(move |i| (s, r.k0 + i, r.j0 + i, r.off + i))).collect();
        out.sort_by_key(|&(s, k, j, o)| (k, j, o, s == RunSource::Prefix));
        out
    }

    #[test]
    fn paired_runs_cover_every_row_once_and_pair_only_equal_entries() {
        // The layout of MADRPC's rows with c = 4: magnitude upper/lower on the prefix sums, rate
        // upper/lower on x, the `xi1 >= 0` row (column 4) merged into the last rate run; plus a
        // prefix run with no partner and a unit run starting elsewhere.
        let run = |k0, j0, len, off| Run { k0, j0, len, off };
        let all = vec![
            (RunSource::X, run(8, 0, 4, 0)),
            (RunSource::X, run(12, 0, 5, 4)),
            (RunSource::X, run(20, 2, 3, 9)),
            (RunSource::Prefix, run(0, 0, 4, 12)),
            (RunSource::Prefix, run(4, 0, 4, 16)),
            (RunSource::Prefix, run(17, 1, 2, 20)),
        ];
        let (pairs, singles) = pair_runs(&all);
        for &(_, a, b) in &pairs {
            assert_eq!((a.j0, a.len), (b.j0, b.len), "a pair reads the same entries");
        }
        assert_eq!(pairs.len(), 2);
        let paired = pairs.iter().flat_map(|&(s, a, b)| [(s, a), (s, b)]);
        assert_eq!(rows_of(paired.chain(singles.iter().copied())), rows_of(all.into_iter()));
        // The merged `xi1` row is left alone, as the run that had no partner.
        assert!(singles.contains(&(RunSource::X, run(16, 4, 1, 8))));
        assert!(singles.contains(&(RunSource::Prefix, run(17, 1, 2, 20))));
    }

    #[test]
    fn the_start_test_is_stricter_than_the_scan() {
        // One row `x >= 1` (b = -1, normalised value 1): inside the scan's tolerance below the
        // bound it passes the scan but not the start test; at the bound and above it passes both;
        // NaN and -inf right-hand sides fail.
        let (vals, inv) = ([1.0], [1.0]);
        let tol = 1e-9 * (1.0 + 1.0);
        let scan_passes = |x: f64| 1.0 * x - 1.0 >= -tol;
        for (x, start) in [(1.0 - tol / 2.0, false), (1.0, true), (2.0, true)] {
            assert!(scan_passes(x));
            assert_eq!(!run_flagged(&vals, &[x], &[-1.0], &inv), start, "x = {x}");
        }
        assert!(run_flagged(&vals, &[1.0], &[f64::NAN], &inv));
        assert!(run_flagged(&vals, &[1.0], &[f64::NEG_INFINITY], &inv));
        assert!(!run_flagged(&vals, &[1.0], &[f64::INFINITY], &inv));
        let pair = |x: f64| pair_flagged(&vals, &[-1.0], &[x], &[-1.0], &[3.0], &inv, &inv);
        assert!(!pair(2.0) && pair(0.5) && pair(3.5), "1 <= x <= 3");
    }
}
