//! Performance metrics per servo segment and regulatory window, and the constraint audit
//! (spec §8), computed from the samples of a run.

use crate::control::StepPath;
use crate::trace::Trace;
use plant_process::{Limits, Scenario};
use serde::Serialize;

/// One reported segment.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Segment {
    Servo {
        t_start: f64,
        t_end: f64,
        r_from: f64,
        r_to: f64,
        /// Settling time to 2 % of the step; `None` (JSON `null`) if it never settles.
        t98: Option<f64>,
        os_pct: f64,
        us: f64,
        tv: f64,
    },
    Regulatory {
        t_start: f64,
        t_end: f64,
        md_pct: f64,
        itae: f64,
        tv: f64,
    },
}

/// Largest violations of the limits by the applied input and the output, and the counts of
/// every defect signal and fallback.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Audit {
    pub u_violation_max: f64,
    pub du_violation_max: f64,
    pub y_violation_max: f64,
    pub guard_clamps: usize,
    pub slack_fallbacks: usize,
    pub warm_point_uses: usize,
    pub hold_uses: usize,
    pub rejected_samples: usize,
    pub plant_lost_steps: usize,
}

/// The content of `metrics.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    pub scenario: String,
    pub controller: String,
    pub segments: Vec<Segment>,
    pub audit: Audit,
}

/// Sample index of every event boundary: setpoint steps (with old and new reference) and
/// disturbance samples.
fn boundaries(scenario: &Scenario, trace: &Trace, u_len: usize) -> (Vec<(usize, f64, f64)>, Vec<usize>) {
    let mut steps = Vec::new();
    for k in 0..u_len {
        let prev = if k == 0 { None } else { Some(trace.rows[k - 1].r) };
        let r = trace.rows[k].r;
        let is_setpoint_sample = scenario.setpoints.iter().any(|s| scenario.sample_of(s.t) == k);
        match prev {
            Some(p) if p != r => steps.push((k, p, r)),
            None if is_setpoint_sample => steps.push((k, trace.rows[0].y, r)),
            _ => {}
        }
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

/// Compute the metrics of spec §8.
pub fn compute(scenario: &Scenario, controller: &str, trace: &Trace) -> Metrics {
    let n = trace.rows.len();
    let ts = scenario.ts;
    let (steps, disturbances) = boundaries(scenario, trace, n);
    let mut segments = Vec::new();
    let mut all_bounds: Vec<usize> = steps.iter().map(|s| s.0).chain(disturbances.iter().copied()).collect();
    all_bounds.sort_unstable();
    let next_after = |k: usize, set: &[usize]| set.iter().copied().find(|&b| b > k).unwrap_or(n);
    for &(ks, r_from, r_to) in &steps {
        let step = r_to - r_from;
        if step == 0.0 {
            continue;
        }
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
            t_end: ke as f64 * ts,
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
            t_end: ke as f64 * ts,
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

/// The constraint audit of spec §8.
pub fn audit(limits: &Limits, u_ss: f64, trace: &Trace) -> Audit {
    let mut a = Audit::default();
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
    let mut prev = u_ss;
    for row in &trace.rows {
        let u = row.step.u;
        a.u_violation_max = a.u_violation_max.max(over(u, limits.u_min, limits.u_max));
        a.du_violation_max = a.du_violation_max.max(over(u - prev, limits.du_min, limits.du_max));
        a.y_violation_max = a.y_violation_max.max(over(row.y, limits.y_min, limits.y_max));
        prev = u;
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
    a
}
