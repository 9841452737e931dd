//! The open-loop experiment (docs/method.md §10.1) as a [`Controller`]: it plays the test
//! signal from `u_ss`, respecting the input magnitude and rate limits at every sample, watches
//! the output guard, follows the response to decide when the test is long enough, and ramps the
//! input back to `u_ss` at the rate limit at the end or on an abort. Because it is a
//! `Controller`, the in-process loop and `madrpc run`'s two-process loop (lockstep or real time,
//! with its fault handling) drive it unchanged.

use crate::control::{Controller, StepInput, StepOutput, StepPath};
use serde::Serialize;
use shared_types::Limits;

/// The test signal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Signal {
    /// `u_ss + du` until the response has settled.
    Step,
    /// `u_ss + du` until settled, then `u_ss - du` for as long, then back.
    Doublet,
    /// A pseudo-random binary sequence `u_ss ± du` (7-bit LFSR), each bit held `hold` samples,
    /// for the maximum duration.
    Prbs,
    /// A staircase across the operating range (docs/method.md §10.1): from `u_ss`, steps of
    /// `du` each held until the response settles, in the direction of `du` until the output has
    /// passed the far end of [`ExperimentConfig::span`] in that direction (or the input reached
    /// its magnitude limit), then back the other way until the output has passed the other end;
    /// every stage is fitted on its own (an operating point of a non-linear plant).
    Staircase,
}

impl std::str::FromStr for Signal {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "step" => Ok(Signal::Step),
            "doublet" => Ok(Signal::Doublet),
            "prbs" => Ok(Signal::Prbs),
            "staircase" => Ok(Signal::Staircase),
            _ => Err(format!("unknown signal {s:?} (expected `step`, `doublet`, `prbs` or `staircase`)")),
        }
    }
}

/// What the experiment is told.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ExperimentConfig {
    /// Sample time `Ts` of the loop (its time unit); copied into the [`super::Record`].
    pub ts: f64,
    /// The steady input the plant rests under (input units): held during the baseline, the
    /// centre of the test signal, and where the input returns to at the end.
    pub u_ss: f64,
    /// The loop's input limits: every applied input stays within the magnitude limits
    /// `[u_min, u_max]` and moves by at most `du_max` (at least `du_min`) per sample.
    pub limits: Limits,
    /// Which test signal to play.
    pub signal: Signal,
    /// Amplitude of the test (signed, input units); the target `u_ss + du` is clamped to the
    /// magnitude limits. Default: [`ExperimentConfig::default_du`].
    pub du: f64,
    /// Lower bound of the output guard (output units; `None`: no lower bound): an output below
    /// it aborts the test and starts the return ramp.
    pub y_min: Option<f64>,
    /// Upper bound of the output guard (output units; `None`: no upper bound): an output above
    /// it aborts the test and starts the return ramp.
    pub y_max: Option<f64>,
    /// Samples at rest before the test (the noise estimate and the operating point).
    pub baseline_samples: usize,
    /// The test never lasts longer than this many samples (the return ramp comes after).
    pub max_samples: usize,
    /// PRBS: samples per bit.
    pub prbs_hold: usize,
    /// Staircase: the output range `(low, high)` to cover (the loop file's setpoints and the
    /// operating point at rest); `None`: one stage in each direction.
    pub span: Option<(f64, f64)>,
}

/// The most stages a staircase plays (its record is preallocated).
pub const MAX_STAGES: usize = 32;

/// The level band of a staircase's stage, a fraction of its largest deviation.
pub const STAGE_LEVEL_BAND: f64 = 0.002;

/// One stage of a staircase (or the single stage of a step): the input moved from `u_from`
/// towards `u_to` at sample `start` and was held there until sample `end` (exclusive).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stage {
    /// First sample of the stage (its input differs from the previous stage's level).
    pub start: usize,
    /// One past its last sample.
    pub end: usize,
    /// The level the input left (input units).
    pub u_from: f64,
    /// The level the input was held at (input units, within the magnitude limits).
    pub u_to: f64,
    /// Whether its response settled (else the test's maximum duration or the guard ended it).
    pub settled: bool,
}

impl ExperimentConfig {
    /// The default amplitude: 10 % of the input range, upwards when there is room for it
    /// (else downwards); without magnitude limits 10 % of `|u_ss|`, or 1.
    pub fn default_du(u_ss: f64, limits: &Limits) -> f64 {
        match (limits.u_min, limits.u_max) {
            (Some(lo), Some(hi)) => {
                let a = 0.1 * (hi - lo);
                if hi - u_ss >= a || hi - u_ss >= u_ss - lo {
                    a.min(hi - u_ss)
                } else {
                    -a.min(u_ss - lo)
                }
            }
            (None, Some(hi)) if hi <= u_ss => -(0.1 * u_ss.abs()).max(1.0),
            _ => {
                let a = 0.1 * u_ss.abs();
                if a > 0.0 {
                    a
                } else {
                    1.0
                }
            }
        }
    }
}

/// Phase of the experiment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// At rest under `u_ss` for [`ExperimentConfig::baseline_samples`] samples: the operating
    /// point `y0` and the noise estimate.
    Baseline,
    /// The test signal (a step, the first half of a doublet, or the PRBS) until the response
    /// settles or [`ExperimentConfig::max_samples`] pass.
    Test,
    /// The second half of a doublet.
    Reverse,
    /// Ramping the input back to `u_ss` at the rate limit, after the test or on a guard abort.
    Returning,
    /// Back at `u_ss`: the experiment reports `finished()` and the loop stops.
    Done,
}

/// How the test ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum TestEnd {
    /// The response settled (level or slope steady) at this sample; for a doublet, its second
    /// half ended here.
    Settled {
        /// Sample index, counted from the experiment's first sample.
        k: usize,
    },
    /// The maximum duration was reached.
    MaxDuration {
        /// Sample index, counted from the experiment's first sample.
        k: usize,
    },
    /// The output left the guard band at sample `k` with value `y`.
    GuardAbort {
        /// Sample index of the measurement outside the guard, from the experiment's first sample.
        k: usize,
        /// That measurement (output units).
        y: f64,
    },
}

/// The experiment controller.
pub struct Experiment {
    cfg: ExperimentConfig,
    k: usize,
    phase: Phase,
    test_start: usize,
    reverse_len: usize,
    reverse_start: usize,
    end: Option<TestEnd>,
    ys: Vec<f64>,
    lfsr: u8,
    bit: bool,
    level_steady: usize,
    slope_steady: usize,
    stages: Vec<Stage>,
    stage_start: usize,
    stage_ref: f64,
    level: f64,
    level_from: f64,
    dir: f64,
    reversed: bool,
    gain_sign: f64,
}

impl Experiment {
    /// An experiment about to start its baseline at sample 0.
    pub fn new(cfg: ExperimentConfig) -> Experiment {
        Experiment {
            cfg,
            k: 0,
            phase: Phase::Baseline,
            test_start: cfg.baseline_samples,
            reverse_len: 0,
            reverse_start: 0,
            end: None,
            ys: Vec::with_capacity(cfg.baseline_samples + cfg.max_samples + 64),
            lfsr: 0x5a,
            bit: true,
            level_steady: 0,
            slope_steady: 0,
            stages: Vec::with_capacity(MAX_STAGES),
            stage_start: cfg.baseline_samples,
            stage_ref: f64::NAN,
            level: cfg.u_ss,
            level_from: cfg.u_ss,
            dir: 1.0,
            reversed: false,
            gain_sign: 0.0,
        }
    }

    /// The stages played so far (a staircase's; empty for the other signals).
    pub fn stages(&self) -> &[Stage] {
        &self.stages
    }
    /// The sample count so far (the index of the next sample).
    pub fn samples(&self) -> usize {
        self.k
    }

    /// The phase the experiment is in (after the last [`Controller::step`]).
    pub fn phase(&self) -> Phase {
        self.phase
    }
    /// How the test ended (`None` while it runs).
    pub fn end(&self) -> Option<TestEnd> {
        self.end
    }
    /// What the experiment was told.
    pub fn config(&self) -> &ExperimentConfig {
        &self.cfg
    }

    fn target(&self) -> f64 {
        let raw = match self.phase {
            Phase::Baseline | Phase::Returning | Phase::Done => self.cfg.u_ss,
            Phase::Test => match self.cfg.signal {
                Signal::Prbs => self.cfg.u_ss + if self.bit { self.cfg.du } else { -self.cfg.du },
                Signal::Staircase => self.level,
                _ => self.cfg.u_ss + self.cfg.du,
            },
            Phase::Reverse => self.cfg.u_ss - self.cfg.du,
        };
        let l = &self.cfg.limits;
        raw.max(l.u_min.unwrap_or(f64::NEG_INFINITY)).min(l.u_max.unwrap_or(f64::INFINITY))
    }

    /// Whether the response of the current phase has settled. After at least 24 samples since
    /// the phase's first clear response (5 % of its largest deviation), with `w` = a quarter of
    /// them and `m0, m1, m2, m3` the means of the last four windows of `w` samples (newest
    /// first), and `e = 1 % of the largest deviation + 3 sigma/sqrt(w)` (sigma: the noise of the
    /// baseline): the level is steady when `|m0 - m1| <= e` (self-regulating), the slope when
    /// the three differences `m0 - m1`, `m1 - m2`, `m2 - m3` agree — `|a - b| + 3 sigma
    /// sqrt(6/w) <= 2 % of the larger + 1 % of the largest deviation`: the noise band counts
    /// against a steady slope — and are clearly non-zero (integrating). The test ends when the level has been steady for 5
    /// samples in a row, or the slope for a third of the response so far (an inflection point
    /// passes quickly, an integrator's ramp does not).
    fn settled(&self, from: usize) -> (bool, bool, usize) {
        let ys = &self.ys[from.min(self.ys.len())..];
        if ys.is_empty() {
            return (false, false, 0);
        }
        let base = &self.ys[..self.test_start.min(self.ys.len())];
        let nb = base.iter().filter(|v| v.is_finite()).count();
        let y_base = if nb > 0 { base.iter().filter(|v| v.is_finite()).sum::<f64>() / nb as f64 } else { ys[0] };
        // A later stage of a staircase responds from the level the previous one settled at.
        let y_ref = if self.stage_ref.is_finite() { self.stage_ref } else { y_base };
        let sigma = if nb >= 5 {
            (base.iter().filter(|v| v.is_finite()).map(|v| (v - y_base).powi(2)).sum::<f64>() / (nb - 1) as f64).sqrt()
        } else {
            0.0
        };
        // Missing samples count as the reference (no allocation: this runs every sample).
        let dev = |i: usize| if ys[i].is_finite() { ys[i] - y_ref } else { 0.0 };
        let big = (0..ys.len()).fold(0.0f64, |m, i| m.max(dev(i).abs()));
        if !(big > 6.0 * sigma) {
            return (false, false, 0);
        }
        let Some(first) = (0..ys.len()).position(|i| dev(i).abs() > 0.05 * big) else { return (false, false, 0) };
        let n = ys.len();
        let len = n - first;
        if len < 24 {
            return (false, false, len);
        }
        let w = len / 4;
        let mean = |j: usize| (n - (j + 1) * w..n - j * w).map(dev).sum::<f64>() / w as f64;
        let noise = 3.0 * sigma / (w as f64).sqrt();
        let (m0, m1, m2, m3) = (mean(0), mean(1), mean(2), mean(3));
        // A staircase's stage is the start of the next one: its tail must be still, or the
        // next stage's fit sees it as part of its own response.
        let level_band = if self.cfg.signal == Signal::Staircase { STAGE_LEVEL_BAND } else { 0.01 } * big;
        let level = (m0 - m1).abs() <= level_band + noise;
        let (s0, s1, s2) = (m0 - m1, m1 - m2, m2 - m3);
        // A steady slope is a claim that the response does not bend, so the noise must make it
        // harder to make, not easier: the difference of two successive differences of window
        // means has the noise std `sigma sqrt(6/w)`, and three of it count against the
        // agreement (on a slow S-shaped response the near-straight middle, seen through
        // noise, passed for an integrator's ramp). Without noise the rule is unchanged.
        let noise_band = 3.0 * sigma * (6.0 / w as f64).sqrt();
        let agree = |a: f64, b: f64| (a - b).abs() + noise_band <= 0.02 * a.abs().max(b.abs()) + 0.01 * big;
        (level, s0.abs() > 0.05 * big && agree(s0, s1) && agree(s1, s2), len)
    }

    fn clamp_u(&self, u: f64) -> f64 {
        let l = &self.cfg.limits;
        u.max(l.u_min.unwrap_or(f64::NEG_INFINITY)).min(l.u_max.unwrap_or(f64::INFINITY))
    }

    /// Mean of the finite outputs among the last `n` samples (NaN if none).
    fn recent_mean(&self, n: usize) -> f64 {
        let tail = &self.ys[self.ys.len().saturating_sub(n)..];
        let (s, c) = tail.iter().filter(|v| v.is_finite()).fold((0.0, 0usize), |(s, c), v| (s + v, c + 1));
        if c > 0 {
            s / c as f64
        } else {
            f64::NAN
        }
    }

    fn close_stage(&mut self, k: usize, settled: bool) {
        if self.stages.len() < MAX_STAGES {
            self.stages.push(Stage { start: self.stage_start, end: k, u_from: self.level_from, u_to: self.level, settled });
        }
    }

    fn finish(&mut self, end: TestEnd) {
        self.end = Some(end);
        self.phase = Phase::Returning;
    }

    /// One sample of the staircase's test phase (docs/method.md §10.1): close the stage when
    /// its response has settled and choose the next level, or end the test.
    fn staircase_step(&mut self, k: usize) {
        let elapsed = k - self.test_start;
        let (level, slope, len) = if self.ys.len() == self.k { self.settled(self.stage_start) } else { (false, false, 0) };
        self.level_steady = if level { self.level_steady + 1 } else { 0 };
        self.slope_steady = if slope { self.slope_steady + 1 } else { 0 };
        if elapsed >= self.cfg.max_samples {
            self.close_stage(k, false);
            return self.finish(TestEnd::MaxDuration { k });
        }
        if len > 0 && self.slope_steady >= (len / 3).max(8) {
            // An integrating plant has no operating points to step between: one stage.
            self.close_stage(k, true);
            return self.finish(TestEnd::Settled { k });
        }
        if self.level_steady < 5 {
            return;
        }
        let y_now = self.recent_mean(5);
        self.close_stage(k, true);
        if self.gain_sign == 0.0 {
            let y_ref = if self.stage_ref.is_finite() { self.stage_ref } else { self.recent_mean_of(0, self.test_start) };
            let g = (y_now - y_ref) * (self.level - self.level_from);
            self.gain_sign = if g < 0.0 { -1.0 } else { 1.0 };
        }
        let y_ref = if self.stage_ref.is_finite() { self.stage_ref } else { self.recent_mean_of(0, self.test_start) };
        // The secant gain of the stage just closed (output per input).
        let moved = self.level - self.level_from;
        let gain = if moved != 0.0 { (y_now - y_ref) / moved } else { 0.0 };
        let (next, reverse) = self.next_level(y_now, gain);
        let next = if reverse {
            if self.reversed {
                return self.finish(TestEnd::Settled { k });
            }
            self.reversed = true;
            self.dir = -self.dir;
            let (n, again) = self.next_level(y_now, gain);
            if again || n == self.level {
                return self.finish(TestEnd::Settled { k });
            }
            n
        } else {
            next
        };
        if self.stages.len() >= MAX_STAGES {
            return self.finish(TestEnd::Settled { k });
        }
        self.level_from = self.level;
        self.level = next;
        self.stage_start = k;
        self.stage_ref = y_now;
        self.level_steady = 0;
        self.slope_steady = 0;
    }

    /// The next level of the staircase from the output `y_now` where the last stage settled and
    /// its secant gain `gain` (docs/method.md §10.1), and whether the current direction is
    /// done instead: it is when the output is already within 2 % of the span of its far end
    /// (or past it), or the input at its magnitude limit. A full step `|du|` whose predicted
    /// end (`y_now + gain x step`) would pass the far end is shortened to end there (at least
    /// 10 % of `|du|`): the test does not drive a non-linear plant far beyond the range it
    /// will be controlled in. Without a span every direction is one stage.
    fn next_level(&self, y_now: f64, gain: f64) -> (f64, bool) {
        let full = self.cfg.du.abs();
        let Some((lo, hi)) = self.cfg.span else { return (self.level, true) };
        let towards_hi = self.gain_sign * self.dir > 0.0;
        let far = if towards_hi { hi } else { lo };
        let room = if towards_hi { far - y_now } else { y_now - far };
        if room <= 0.02 * (hi - lo) {
            return (self.level, true);
        }
        let mut step = full;
        let predicted = (gain * step).abs();
        if gain != 0.0 && predicted > room {
            step = (room / gain.abs()).max(0.1 * full);
        }
        let next = self.clamp_u(self.level + self.dir * step);
        (next, next == self.level)
    }

    /// Mean of the finite outputs of samples `a..b`.
    fn recent_mean_of(&self, a: usize, b: usize) -> f64 {
        let w = &self.ys[a.min(self.ys.len())..b.min(self.ys.len())];
        let (s, c) = w.iter().filter(|v| v.is_finite()).fold((0.0, 0usize), |(s, c), v| (s + v, c + 1));
        if c > 0 {
            s / c as f64
        } else {
            f64::NAN
        }
    }

    /// The output guard: the loop's (or `--y-guard`'s) bounds; for a staircase also the span
    /// widened by a quarter of its width on each side.
    fn guard_violated(&self, y: f64) -> bool {
        let span_out = match (self.cfg.signal, self.cfg.span) {
            (Signal::Staircase, Some((lo, hi))) => y > hi + 0.25 * (hi - lo) || y < lo - 0.25 * (hi - lo),
            _ => false,
        };
        span_out || self.cfg.y_max.is_some_and(|m| y > m) || self.cfg.y_min.is_some_and(|m| y < m)
    }
}

impl Controller for Experiment {
    fn name(&self) -> &'static str {
        "identify"
    }

    fn finished(&self) -> bool {
        self.phase == Phase::Done
    }

    fn step(&mut self, input: &StepInput) -> StepOutput {
        let k = self.k;
        self.k += 1;
        let y = input.y.unwrap_or(f64::NAN);
        if self.ys.len() < self.ys.capacity() {
            self.ys.push(y);
        }
        let u_prev = if input.u_applied_prev.is_finite() { input.u_applied_prev } else { self.cfg.u_ss };
        // Phase transitions on this sample's measurement.
        if matches!(self.phase, Phase::Test | Phase::Reverse | Phase::Baseline) && y.is_finite() && self.guard_violated(y) {
            if self.phase == Phase::Test && self.cfg.signal == Signal::Staircase {
                self.close_stage(k, false);
            }
            self.finish(TestEnd::GuardAbort { k, y });
        }
        match self.phase {
            Phase::Baseline if k >= self.cfg.baseline_samples => {
                self.phase = Phase::Test;
                self.test_start = k;
                self.stage_start = k;
                self.level_from = self.cfg.u_ss;
                self.level = self.clamp_u(self.cfg.u_ss + self.cfg.du);
                self.dir = if self.cfg.du < 0.0 { -1.0 } else { 1.0 };
            }
            Phase::Test if self.cfg.signal == Signal::Staircase => self.staircase_step(k),
            Phase::Test => {
                let elapsed = k - self.test_start;
                if self.cfg.signal == Signal::Prbs && elapsed.is_multiple_of(self.cfg.prbs_hold.max(1)) {
                    // x^7 + x^6 + 1.
                    let b = ((self.lfsr >> 6) ^ (self.lfsr >> 5)) & 1;
                    self.lfsr = ((self.lfsr << 1) | b) & 0x7f;
                    self.bit = b == 1;
                }
                let long_enough = elapsed >= self.cfg.max_samples / if self.cfg.signal == Signal::Doublet { 2 } else { 1 };
                let from = if self.phase == Phase::Reverse { self.reverse_start } else { self.test_start };
                let (level, slope, len) =
                    if self.cfg.signal != Signal::Prbs && self.ys.len() == self.k { self.settled(from) } else { (false, false, 0) };
                self.level_steady = if level { self.level_steady + 1 } else { 0 };
                self.slope_steady = if slope { self.slope_steady + 1 } else { 0 };
                let settled = self.level_steady >= 5 || (len > 0 && self.slope_steady >= (len / 3).max(8));
                if long_enough || settled {
                    if self.cfg.signal == Signal::Doublet {
                        self.phase = Phase::Reverse;
                        self.reverse_start = k;
                        self.reverse_len = elapsed;
                    } else {
                        self.end = Some(if settled { TestEnd::Settled { k } } else { TestEnd::MaxDuration { k } });
                        self.phase = Phase::Returning;
                    }
                }
            }
            Phase::Reverse if k - self.reverse_start >= self.reverse_len => {
                self.end = Some(TestEnd::Settled { k });
                self.phase = Phase::Returning;
            }
            _ => {}
        }
        let l = &self.cfg.limits;
        let lo = l.u_min.unwrap_or(f64::NEG_INFINITY).max(u_prev + l.du_min.unwrap_or(f64::NEG_INFINITY));
        let hi = l.u_max.unwrap_or(f64::INFINITY).min(u_prev + l.du_max.unwrap_or(f64::INFINITY));
        let target = self.target();
        let u = if lo <= hi {
            target.max(lo).min(hi)
        } else {
            target.max(l.u_min.unwrap_or(f64::NEG_INFINITY)).min(l.u_max.unwrap_or(f64::INFINITY))
        };
        if self.phase == Phase::Returning && (u - self.cfg.u_ss).abs() <= 1e-12 {
            self.phase = Phase::Done;
        }
        StepOutput::law(u, StepPath::Law, [f64::NAN; 3])
    }
}

/// Run the experiment against a plant in this process, until it is done or `max_total`
/// samples; returns the applied inputs and the measured outputs (the [`super::Record`]).
pub fn run_in_process(plant: &mut dyn shared_types::Plant, exp: &mut Experiment, max_total: usize) -> super::Record {
    let cfg = *exp.config();
    let mut u_prev = cfg.u_ss;
    let (mut us, mut ys) = (Vec::new(), Vec::new());
    for _ in 0..max_total {
        let y = plant.output();
        let out = exp.step(&StepInput { y: Some(y), r: f64::NAN, u_applied_prev: u_prev, budget: crate::sim::DETERMINISTIC_BUDGET });
        ys.push(y);
        us.push(out.u);
        plant.advance(out.u);
        u_prev = out.u;
        if exp.finished() {
            break;
        }
    }
    super::Record { ts: cfg.ts, u_ss: cfg.u_ss, u: us, y: ys }
}
