//! Performance metrics per servo segment and regulatory window, and the constraint audit
//! (docs/method.md §8), computed from the samples of a run.

use crate::control::StepPath;
use crate::trace::{Trace, TraceRow};
use serde::Serialize;
use shared_types::{Limits, Scenario};

/// One reported segment (docs/method.md §8). Times are in the scenario's time unit; `t_end`
/// is exclusive (the time of the first sample after the segment).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Segment {
    /// A setpoint step: from the sample where the reference changes (or sample 0 if a setpoint
    /// is scheduled there) up to, excluding, the next event of any kind, or the end of the run.
    /// Steps of size 0 are not reported.
    Servo {
        /// Time `k_s Ts` of the step's sample.
        t_start: f64,
        /// Time of the next event's sample (or of the end of the run): the segment is `[t_start, t_end)`.
        t_end: f64,
        /// Reference before the step (`y_0` for a setpoint scheduled at sample 0).
        r_from: f64,
        /// Reference after the step.
        r_to: f64,
        /// Settling time to 2 % of the step; `None` (JSON `null`) if it never settles.
        t98: Option<f64>,
        /// Overshoot, `100 · max(0, max_k dir·(y_k − r_to)) / |step|` (percent of the step, `dir`
        /// its sign).
        os_pct: f64,
        /// Undershoot (inverse response), `max(0, max_k −dir·(y_k − r_from))`, in output units.
        us: f64,
        /// Total variation of the applied input, `Σ |u_k − u_{k−1}|` over the segment, the jump
        /// into its first sample included (`u_{-1} = u_ss`).
        tv: f64,
    },
    /// A regulatory window: from the sample where a plant event or a marker takes effect up to,
    /// excluding, the next setpoint step, or the end of the run. Events at the same sample share
    /// one window.
    Regulatory {
        /// Time `t_d` of the event's sample.
        t_start: f64,
        /// Time of the next setpoint step's sample (or of the end of the run), exclusive.
        t_end: f64,
        /// Maximum deviation `100 · max |y_k − r_k| / |r|`, with `r` the reference at the
        /// window's first sample (percent; NaN if `r = 0`).
        md_pct: f64,
        /// `Σ (t_k − t_d) |y_k − r_k| Ts` over the window.
        itae: f64,
        /// Total variation of the applied input over the window, as for [`Segment::Servo`].
        tv: f64,
    },
}

/// Largest violations of the limits by the applied input and the output, and the counts of
/// every defect signal and fallback.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Audit {
    /// Largest amount by which an applied input left `[u_min, u_max]` (0 if never; must be 0
    /// up to 1e-9 for every controller).
    pub u_violation_max: f64,
    /// Largest amount by which an applied increment `u_k − u_{k−1}` (from `u_{-1} = u_ss`) left
    /// `[du_min, du_max]` (must be 0 up to 1e-9, except for the PID, which has no rate limiter).
    pub du_violation_max: f64,
    /// Largest amount by which the output left `[y_min, y_max]` (the output limits are soft).
    pub y_violation_max: f64,
    /// Steps whose final guard clamped `u` by more than 1e-9 (a defect signal; 0 in every built-in run).
    pub guard_clamps: usize,
    /// Steps on the [`StepPath::SlackFallback`] path.
    pub slack_fallbacks: usize,
    /// Steps on the [`StepPath::WarmPoint`] path.
    pub warm_point_uses: usize,
    /// Steps on the [`StepPath::Hold`] path.
    pub hold_uses: usize,
    /// Steps on the [`StepPath::RejectedSample`] path.
    pub rejected_samples: usize,
    /// Steps on the [`StepPath::PlantLost`] path.
    pub plant_lost_steps: usize,
    /// Solves accepted at reduced accuracy (clarabel's `AlmostSolved`).
    pub almost_solved: u64,
    /// Solves reported infeasible at reduced accuracy (clarabel's `AlmostPrimalInfeasible`).
    pub almost_infeasible: u64,
    /// Numerical failures of the active set re-solved by clarabel.
    pub numerical_rescues: u64,
}

impl Audit {
    /// Add the controller's solver counts (not visible in the trace).
    pub fn with_solver_counts(mut self, c: crate::predictive::mpc_core::SolverCounts) -> Self {
        self.almost_solved = c.almost_solved;
        self.almost_infeasible = c.almost_infeasible;
        self.numerical_rescues = c.numerical_rescues;
        self
    }
}

/// The content of `metrics.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    /// Name of the scenario the run came from.
    pub scenario: String,
    /// Name of the controller (as [`Controller::name`](crate::Controller::name): `madrpc`, `ofmpc`, …).
    pub controller: String,
    /// Servo segments and regulatory windows, in order of their start time.
    pub segments: Vec<Segment>,
    /// The whole-run constraint audit.
    pub audit: Audit,
}

/// Sample index of every boundary, from the schedule (docs/method.md §8): the setpoint steps
/// `(sample, r_from, r_to)` of non-zero size (a schedule entry that does not change the reference
/// opens nothing), and the samples where events (plant events and markers) take effect. Before
/// the first setpoint the reference is the initial output `y_0`; several entries at one sample
/// count as one step to the last of them.
fn boundaries(scenario: &Scenario, trace: &Trace, u_len: usize) -> (Vec<(usize, f64, f64)>, Vec<usize>) {
    let mut steps: Vec<(usize, f64, f64)> = Vec::new();
    let mut sched: Vec<(usize, f64)> = scenario.setpoints.iter().map(|s| (scenario.sample_of(s.t), s.r)).filter(|s| s.0 < u_len).collect();
    sched.sort_by_key(|s| s.0);
    let mut current = trace.rows.first().map_or(f64::NAN, |r| r.y);
    let mut i = 0;
    while i < sched.len() {
        let k = sched[i].0;
        // The last entry at this sample is the one in force.
        while i + 1 < sched.len() && sched[i + 1].0 == k {
            i += 1;
        }
        let r = sched[i].1;
        if r != current {
            steps.push((k, current, r));
        }
        current = r;
        i += 1;
    }
    let mut disturbances: Vec<usize> = scenario.events.iter().map(|e| scenario.sample_of(e.t)).filter(|&k| k < u_len).collect();
    disturbances.sort_unstable();
    disturbances.dedup();
    (steps, disturbances)
}

fn total_variation(trace: &Trace, u_ss: f64, range: std::ops::Range<usize>) -> f64 {
    range
        .map(|k| {
            let prev = if k == 0 { u_ss } else { trace.rows[k - 1].step.u };
            (trace.rows[k].step.u - prev).abs()
        })
        .sum()
}

/// Compute the metrics of docs/method.md §8 from the samples of `trace`, with the segment
/// boundaries taken from `scenario`'s setpoints and events; `controller` is only recorded.
///
/// A unit step at `t = 2` on a hand-made trace (`Ts = 1`):
///
/// ```
/// use madrpc::metrics::Segment;
/// use madrpc::prelude::*;
/// use madrpc::trace::TraceRow;
///
/// let scenario = Scenario::from_toml_str(
///     r#"
///     name = "doc"
///     ts = 1.0
///     duration = 5.0
///     [plant]
///     model = "gf"
///     k = 1.0
///     b = 0.5
///     [[setpoints]]
///     t = 2.0
///     r = 1.0
///     "#,
///     "doc",
/// )?;
/// let (r, y, u) = ([0.0, 0.0, 1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.5, 1.1, 1.0, 1.0], [0.0, 0.0, 2.0, 1.0, 1.0, 1.0]);
/// let rows = (0..6).map(|k| TraceRow {
///     k,
///     t: k as f64,
///     r: r[k],
///     y: y[k],
///     step: StepOutput::law(u[k], StepPath::Law, [f64::NAN; 3]),
/// });
/// let m = compute_metrics(&scenario, "example", &Trace { rows: rows.collect() });
///
/// let Segment::Servo { t_start, t_end, t98, os_pct, tv, .. } = m.segments[0] else { unreachable!() };
/// assert_eq!((t_start, t_end), (2.0, 5.0)); // the segment ends at the last sample's time
/// assert_eq!(t98, Some(2.0)); // inside ±0.02 from k = 4 on
/// assert!((os_pct - 10.0).abs() < 1e-9); // y = 1.1 on a unit step
/// assert_eq!(tv, 3.0); // |2 - 0| + |1 - 2|
/// assert_eq!(m.audit.u_violation_max, 0.0); // the scenario has no limits
/// # Ok::<(), ScenarioError>(())
/// ```
pub fn compute(scenario: &Scenario, controller: &str, trace: &Trace) -> Metrics {
    let n = trace.rows.len();
    let ts = scenario.ts;
    let (steps, disturbances) = boundaries(scenario, trace, n);
    let mut segments = Vec::new();
    let mut all_bounds: Vec<usize> = steps.iter().map(|s| s.0).chain(disturbances.iter().copied()).collect();
    all_bounds.sort_unstable();
    let next_after = |k: usize, set: &[usize]| set.iter().copied().find(|&b| b > k).unwrap_or(n);
    // `t_end`: the excluded boundary, at most the last sample's time.
    let t_end_of = |ke: usize| ke.min(n.saturating_sub(1)) as f64 * ts;
    for &(ks, r_from, r_to) in &steps {
        let step = r_to - r_from;
        let ke = next_after(ks, &all_bounds);
        let dir = step.signum();
        let band = 0.02 * step.abs();
        let mut k98 = None;
        for k in (ks..ke).rev() {
            if (trace.rows[k].y - r_to).abs() <= band {
                k98 = Some(k);
            } else {
                break;
            }
        }
        let mut os: f64 = 0.0;
        let mut us: f64 = 0.0;
        for row in &trace.rows[ks..ke] {
            os = os.max(dir * (row.y - r_to));
            us = us.max(-dir * (row.y - r_from));
        }
        segments.push(Segment::Servo {
            t_start: ks as f64 * ts,
            t_end: t_end_of(ke),
            r_from,
            r_to,
            t98: k98.map(|k| (k - ks) as f64 * ts),
            os_pct: 100.0 * os / step.abs(),
            us,
            tv: total_variation(trace, scenario.u_ss, ks..ke),
        });
    }
    let step_samples: Vec<usize> = steps.iter().map(|s| s.0).collect();
    for &kd in &disturbances {
        let ke = next_after(kd, &step_samples);
        let td = kd as f64 * ts;
        let r_ref = trace.rows[kd].r;
        let mut md: f64 = 0.0;
        let mut itae = 0.0;
        for row in &trace.rows[kd..ke] {
            let e = (row.y - row.r).abs();
            md = md.max(e);
            itae += (row.t - td) * e * ts;
        }
        segments.push(Segment::Regulatory {
            t_start: td,
            t_end: t_end_of(ke),
            md_pct: if r_ref != 0.0 { 100.0 * md / r_ref.abs() } else { f64::NAN },
            itae,
            tv: total_variation(trace, scenario.u_ss, kd..ke),
        });
    }
    segments.sort_by(|a, b| start(a).total_cmp(&start(b)));
    Metrics {
        scenario: scenario.name.clone(),
        controller: controller.to_owned(),
        segments,
        audit: audit(&scenario.limits, scenario.u_ss, trace),
    }
}

fn start(s: &Segment) -> f64 {
    match s {
        Segment::Servo { t_start, .. } | Segment::Regulatory { t_start, .. } => *t_start,
    }
}

/// The constraint audit of docs/method.md §8.
pub fn audit(limits: &Limits, u_ss: f64, trace: &Trace) -> Audit {
    let mut a = Audit::default();
    let mut prev = u_ss;
    for row in &trace.rows {
        audit_row(&mut a, limits, prev, row);
        prev = row.step.u;
    }
    a
}

/// Account one row in the audit; `prev` is the applied input of the row before (`u_ss` first).
fn audit_row(a: &mut Audit, limits: &Limits, prev: f64, row: &TraceRow) {
    let over = |v: f64, lo: Option<f64>, hi: Option<f64>| {
        let mut worst: f64 = 0.0;
        if let Some(hi) = hi {
            worst = worst.max(v - hi);
        }
        if let Some(lo) = lo {
            worst = worst.max(lo - v);
        }
        worst
    };
    let u = row.step.u;
    a.u_violation_max = a.u_violation_max.max(over(u, limits.u_min, limits.u_max));
    a.du_violation_max = a.du_violation_max.max(over(u - prev, limits.du_min, limits.du_max));
    a.y_violation_max = a.y_violation_max.max(over(row.y, limits.y_min, limits.y_max));
    a.guard_clamps += row.step.guard_clamped as usize;
    match row.step.path {
        StepPath::SlackFallback => a.slack_fallbacks += 1,
        StepPath::WarmPoint => a.warm_point_uses += 1,
        StepPath::Hold => a.hold_uses += 1,
        StepPath::RejectedSample => a.rejected_samples += 1,
        StepPath::PlantLost => a.plant_lost_steps += 1,
        StepPath::Optimal | StepPath::Law => {}
    }
}

/// One servo segment being accumulated by [`OnlineMetrics`] (row indices, as [`compute`]).
#[derive(Debug, Clone, Copy)]
struct ServoAcc {
    ks: usize,
    /// The next boundary of any kind after `ks` (unbounded: `usize::MAX`), before the run's end.
    next: usize,
    r_from: f64,
    r_to: f64,
    os: f64,
    us: f64,
    tv: f64,
    /// The last row inside `[ks, next)` outside the 2 % band.
    last_out: Option<usize>,
}

/// One regulatory window being accumulated by [`OnlineMetrics`].
#[derive(Debug, Clone, Copy)]
struct RegAcc {
    kd: usize,
    /// The next setpoint step after `kd` (`usize::MAX`: none).
    next: usize,
    r_ref: f64,
    md: f64,
    itae: f64,
    tv: f64,
}

/// The metrics of [`compute`], accumulated one row at a time, so a run of any length needs no
/// trace in memory: [`OnlineMetrics::push`] every row in order, [`OnlineMetrics::finish`] at the
/// end gives exactly (bit for bit) the [`Metrics`] that [`compute`] gives on the same rows. The
/// schedule is read once in [`OnlineMetrics::new`] (every buffer is sized there); `push` does not
/// allocate.
#[derive(Debug, Clone)]
pub struct OnlineMetrics {
    scenario: String,
    controller: String,
    ts: f64,
    limits: Limits,
    /// The setpoint schedule `(sample, r)`, sorted by sample (stable).
    sched: Vec<(usize, f64)>,
    /// Samples of events, sorted, without repeats.
    disturbances: Vec<usize>,
    servo: Vec<ServoAcc>,
    reg: Vec<RegAcc>,
    /// Scratch for the boundaries, sized in `new`.
    bounds: Vec<usize>,
    rows: usize,
    prev_u: f64,
    audit: Audit,
}

impl OnlineMetrics {
    /// An accumulator for a run of `scenario` (its schedule and limits); `controller` is only
    /// recorded.
    pub fn new(scenario: &Scenario, controller: &str) -> OnlineMetrics {
        let mut sched: Vec<(usize, f64)> = scenario.setpoints.iter().map(|s| (scenario.sample_of(s.t), s.r)).collect();
        sched.sort_by_key(|s| s.0);
        let mut disturbances: Vec<usize> = scenario.events.iter().map(|e| scenario.sample_of(e.t)).collect();
        disturbances.sort_unstable();
        disturbances.dedup();
        let (ns, nd) = (sched.len(), disturbances.len());
        OnlineMetrics {
            scenario: scenario.name.clone(),
            controller: controller.to_owned(),
            ts: scenario.ts,
            limits: scenario.limits,
            sched,
            disturbances,
            servo: Vec::with_capacity(ns),
            reg: Vec::with_capacity(nd),
            bounds: Vec::with_capacity(ns + nd),
            rows: 0,
            prev_u: scenario.u_ss,
            audit: Audit::default(),
        }
    }

    /// Rows pushed so far.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The segments, from the first row's output (the reference before the first setpoint, as
    /// in [`boundaries`]); fills the buffers sized in `new`.
    fn open_segments(&mut self, y_first: f64) {
        let mut current = y_first;
        let mut i = 0;
        while i < self.sched.len() {
            let k = self.sched[i].0;
            while i + 1 < self.sched.len() && self.sched[i + 1].0 == k {
                i += 1;
            }
            let r = self.sched[i].1;
            if r != current {
                self.servo.push(ServoAcc { ks: k, next: usize::MAX, r_from: current, r_to: r, os: 0.0, us: 0.0, tv: 0.0, last_out: None });
                self.bounds.push(k);
            }
            current = r;
            i += 1;
        }
        self.bounds.extend_from_slice(&self.disturbances);
        self.bounds.sort_unstable();
        let bounds = &self.bounds;
        for s in &mut self.servo {
            s.next = bounds.iter().copied().find(|&b| b > s.ks).unwrap_or(usize::MAX);
        }
        for &kd in &self.disturbances {
            let next = self.servo.iter().map(|s| s.ks).find(|&b| b > kd).unwrap_or(usize::MAX);
            self.reg.push(RegAcc { kd, next, r_ref: f64::NAN, md: 0.0, itae: 0.0, tv: 0.0 });
        }
    }

    /// Start the accumulation at sample `k0` instead of 0 (a run that took over a running
    /// plant, docs/protocol.md §5a): the same as pushing `k0` rows of unknown output and input
    /// (NaN, the hold path) first, as [`compute`] sees a trace padded with such rows, in work
    /// proportional to the number of segments, not to `k0`. `y0` is the output the schedule
    /// starts from (the reference before the first setpoint). Only before the first row.
    pub fn start_at(&mut self, k0: usize, y0: f64) {
        if self.rows != 0 || k0 == 0 {
            return;
        }
        self.open_segments(f64::NAN);
        for s in &mut self.servo {
            let end = s.next.min(k0);
            if s.ks < end {
                // os, us: max with NaN keeps the value; tv and the settling mark see the gap
                s.tv = f64::NAN;
                s.last_out = Some(end - 1);
            }
        }
        let sched = &self.sched;
        for w in &mut self.reg {
            let end = w.next.min(k0);
            if w.kd < end {
                w.r_ref = sched.iter().take_while(|e| e.0 <= w.kd).last().map_or(y0, |e| e.1);
                w.itae = f64::NAN;
                w.tv = f64::NAN;
            }
        }
        self.audit.hold_uses += k0;
        self.prev_u = f64::NAN;
        self.rows = k0;
    }

    /// Account one row (the next one of the run, in order).
    pub fn push(&mut self, row: &TraceRow) {
        let i = self.rows;
        if i == 0 {
            self.open_segments(row.y);
        }
        let u = row.step.u;
        let du = (u - self.prev_u).abs();
        for s in &mut self.servo {
            if i >= s.ks && i < s.next {
                let dir = (s.r_to - s.r_from).signum();
                s.os = s.os.max(dir * (row.y - s.r_to));
                s.us = s.us.max(-dir * (row.y - s.r_from));
                s.tv += du;
                // outside the band unless provably inside it (a NaN output or band is outside,
                // as in `compute`'s `<= band`)
                if !((row.y - s.r_to).abs() <= 0.02 * (s.r_to - s.r_from).abs()) {
                    s.last_out = Some(i);
                }
            }
        }
        let ts = self.ts;
        for w in &mut self.reg {
            if i == w.kd {
                w.r_ref = row.r;
            }
            if i >= w.kd && i < w.next {
                let e = (row.y - row.r).abs();
                w.md = w.md.max(e);
                w.itae += (row.t - w.kd as f64 * ts) * e * ts;
                w.tv += du;
            }
        }
        audit_row(&mut self.audit, &self.limits, self.prev_u, row);
        self.prev_u = u;
        self.rows += 1;
    }

    /// The metrics of the rows pushed (as [`compute`] on them).
    pub fn finish(&self) -> Metrics {
        let n = self.rows;
        let ts = self.ts;
        let t_end_of = |ke: usize| ke.min(n.saturating_sub(1)) as f64 * ts;
        let mut segments = Vec::new();
        for s in self.servo.iter().filter(|s| s.ks < n) {
            let ke = s.next.min(n);
            let k98 = match s.last_out {
                None if ke > s.ks => Some(s.ks),
                Some(k) if k + 1 < ke => Some(k + 1),
                _ => None,
            };
            segments.push(Segment::Servo {
                t_start: s.ks as f64 * ts,
                t_end: t_end_of(ke),
                r_from: s.r_from,
                r_to: s.r_to,
                t98: k98.map(|k| (k - s.ks) as f64 * ts),
                os_pct: 100.0 * s.os / (s.r_to - s.r_from).abs(),
                us: s.us,
                tv: s.tv,
            });
        }
        for w in self.reg.iter().filter(|w| w.kd < n) {
            segments.push(Segment::Regulatory {
                t_start: w.kd as f64 * ts,
                t_end: t_end_of(w.next.min(n)),
                md_pct: if w.r_ref != 0.0 { 100.0 * w.md / w.r_ref.abs() } else { f64::NAN },
                itae: w.itae,
                tv: w.tv,
            });
        }
        segments.sort_by(|a, b| start(a).total_cmp(&start(b)));
        Metrics { scenario: self.scenario.clone(), controller: self.controller.clone(), segments, audit: self.audit.clone() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::StepOutput;
    use crate::trace::TraceRow;

    fn scenario(text: &str) -> Scenario {
        Scenario::from_toml_str(text, "test").unwrap()
    }

    fn row(k: usize, ts: f64, r: f64, y: f64, u: f64) -> TraceRow {
        let step = StepOutput::law(u, StepPath::Optimal, [f64::NAN; 3]);
        TraceRow { k, t: k as f64 * ts, r, y, step }
    }

    const BASE: &str = "name = \"t\"\nts = 1.0\nduration = 9.0\n[plant]\nmodel = \"gf\"\nk = 1.0\nb = 0.5\n";

    /// A hand-made trace whose metrics are computed by hand from the definitions of docs/method.md §8.
    #[test]
    fn servo_metrics_follow_their_definitions() {
        let s = scenario(&format!("{BASE}[[setpoints]]\nt = 0.0\nr = 0.0\n[[setpoints]]\nt = 2.0\nr = 10.0\n"));
        // k:    0  1  2     3     4     5     6     7     8     9
        let y = [0.0, 0.0, -0.5, 3.0, 10.5, 10.1, 9.9, 10.0, 10.1, 10.0];
        let u = [0.0, 0.0, 1.0, 2.0, 1.5, 1.0, 1.0, 1.0, 1.0, 1.0];
        let r = [0.0, 0.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0];
        let trace = Trace { rows: (0..10).map(|k| row(k, 1.0, r[k], y[k], u[k])).collect() };
        let m = compute(&s, "x", &trace);
        assert_eq!(m.segments.len(), 1, "{:?}", m.segments);
        match &m.segments[0] {
            Segment::Servo { t_start, t_end, r_from, r_to, t98, os_pct, us, tv } => {
                // t_end: the run ends at k = 9 (t = 9), not one sample past it.
                assert_eq!((*t_start, *t_end, *r_from, *r_to), (2.0, 9.0, 0.0, 10.0));
                // Band 0.2: from k = 5 on every |y - 10| <= 0.2 (k = 4 is 0.5 off).
                assert_eq!(*t98, Some(3.0));
                assert!((os_pct - 5.0).abs() < 1e-12);
                assert!((us - 0.5).abs() < 1e-12);
                // |1-0| + |2-1| + |1.5-2| + |1-1.5| = 3
                assert!((tv - 3.0).abs() < 1e-12);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn regulatory_metrics_follow_their_definitions() {
        let s =
            scenario(&format!("{BASE}[[setpoints]]\nt = 0.0\nr = 2.0\n[[events]]\nt = 5.0\nkind = \"input_disturbance\"\nvalue = 1.0\n"));
        let y = [2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.4, 2.2, 2.1, 2.0];
        let u = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5, 0.2, 0.1, 0.0];
        let trace = Trace { rows: (0..10).map(|k| row(k, 1.0, 2.0, y[k], u[k])).collect() };
        let m = compute(&s, "x", &trace);
        let reg = m.segments.iter().find(|g| matches!(g, Segment::Regulatory { .. })).unwrap();
        match reg {
            Segment::Regulatory { t_start, t_end, md_pct, itae, tv } => {
                assert_eq!((*t_start, *t_end), (5.0, 9.0));
                assert!((md_pct - 20.0).abs() < 1e-9);
                // sum (t - 5) |e| Ts = 1*0.4 + 2*0.2 + 3*0.1 = 1.1
                assert!((itae - 1.1).abs() < 1e-9);
                assert!((tv - 1.0).abs() < 1e-12);
            }
            _ => unreachable!(),
        }
        // The initial step from y0 = 2 to r = 2 is zero: not reported.
        assert_eq!(m.segments.len(), 1);
    }

    /// Segments come from the schedule: an entry that repeats the reference opens no segment
    /// and closes none, and no segment ends after the last sample.
    #[test]
    fn zero_steps_in_the_schedule_open_no_segment() {
        let s = scenario(&format!(
            "{BASE}[[setpoints]]\nt = 0.0\nr = 0.0\n[[setpoints]]\nt = 2.0\nr = 10.0\n[[setpoints]]\nt = 5.0\nr = 10.0\n"
        ));
        let y = [0.0, 0.0, 2.0, 6.0, 9.0, 10.0, 10.0, 10.0, 10.0, 10.0];
        let r = [0.0, 0.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0];
        let trace = Trace { rows: (0..10).map(|k| row(k, 1.0, r[k], y[k], 1.0)).collect() };
        let m = compute(&s, "x", &trace);
        assert_eq!(m.segments.len(), 1, "{:?}", m.segments);
        match &m.segments[0] {
            Segment::Servo { t_start, t_end, t98, .. } => {
                assert_eq!((*t_start, *t_end), (2.0, 9.0));
                assert_eq!(*t98, Some(3.0));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_step_that_never_settles_has_no_t98_and_audit_measures_violations() {
        let s = scenario(&format!(
            "{BASE}[limits]\nu_min = -1.0\nu_max = 1.0\ndu_min = -0.5\ndu_max = 0.5\ny_max = 0.5\n[[setpoints]]\nt = 0.0\nr = 1.0\n"
        ));
        let u = [0.5, 1.25, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        let trace = Trace { rows: (0..10).map(|k| row(k, 1.0, 1.0, 0.6, u[k])).collect() };
        let m = compute(&s, "x", &trace);
        match &m.segments[0] {
            Segment::Servo { t98, .. } => assert_eq!(*t98, None),
            _ => unreachable!(),
        }
        assert!((m.audit.u_violation_max - 0.25).abs() < 1e-12);
        assert!((m.audit.du_violation_max - 0.25).abs() < 1e-12);
        assert!((m.audit.y_violation_max - 0.1).abs() < 1e-12);
        let json = serde_json::to_value(&m).unwrap();
        assert!(json["segments"][0]["t98"].is_null());
        assert_eq!(json["segments"][0]["kind"], "servo");
    }
}
