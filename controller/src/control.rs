//! The interface every controller of this crate offers: one deterministic, transport-agnostic
//! `step` per sample. The same `step` runs in the in-process simulation (`madrpc sim`) and behind
//! shared memory (`madrpc run`).

use crate::predictive::backend::QpBudget;

/// Which path produced the applied input of a step (docs/method.md §5, §5a, and the fault rules).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum StepPath {
    /// The QP was solved to optimality.
    Optimal = 0,
    /// The nominal QP was infeasible; the per-row terminal-slack QP was solved.
    SlackFallback = 1,
    /// The solver stopped without a solution (budget, iterations, numerics): constraint-only
    /// warm point applied.
    WarmPoint = 2,
    /// Last resort: the previously applied input is held.
    Hold = 3,
    /// A control law without optimisation (LADRC, PID).
    Law = 4,
    /// The measurement was rejected (NaN, out of range, stale, …): observer predicted only, input
    /// held.
    RejectedSample = 5,
    /// Too many consecutive rejected or missing samples: the plant is declared lost, input held.
    PlantLost = 6,
}

impl StepPath {
    /// Every path, in discriminant order.
    pub const ALL: [StepPath; 7] = [
        StepPath::Optimal,
        StepPath::SlackFallback,
        StepPath::WarmPoint,
        StepPath::Hold,
        StepPath::Law,
        StepPath::RejectedSample,
        StepPath::PlantLost,
    ];

    /// The name used in traces, reports and on the wire.
    pub const fn as_str(self) -> &'static str {
        match self {
            StepPath::Optimal => "optimal",
            StepPath::SlackFallback => "slack_fallback",
            StepPath::WarmPoint => "warm_point",
            StepPath::Hold => "hold",
            StepPath::Law => "law",
            StepPath::RejectedSample => "rejected_sample",
            StepPath::PlantLost => "plant_lost",
        }
    }

    /// Inverse of the `repr(u8)` discriminant (for the wire).
    pub fn from_u8(v: u8) -> Option<StepPath> {
        StepPath::ALL.get(v as usize).copied()
    }
}

/// What a controller is given at sample `k`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInput {
    /// Measured output `y_k`; `None` when the sample was rejected or is missing (the observer
    /// then only predicts and the input is held).
    pub y: Option<f64>,
    /// Reference `r_k`.
    pub r: f64,
    /// The input the plant really applied over the last interval, `u_{k-1}` (in simulation the
    /// previous step's output, over IPC the plant's echo).
    pub u_applied_prev: f64,
    /// Solver budget of this step.
    pub budget: QpBudget,
}

/// Everything a step reports. `Copy` and fixed-size, so the hot loop never allocates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutput {
    /// The input to apply, within the hard limits.
    pub u: f64,
    /// MPC output `u0_k` (re-based so that `u = u0 - ur`); NaN for controllers without one.
    pub u0: f64,
    /// Observer state `[xh1, xh2, xh3]`; NaN where a controller has no such state.
    pub xh: [f64; 3],
    /// Which path produced `u`.
    pub path: StepPath,
    /// Solver iterations of the step (all solves added up).
    pub qp_iterations: u32,
    /// Optimal cost `J` of the solved QP (NaN when no QP solution was used).
    pub cost: f64,
    /// Predicted terminal outputs `y_{k+p+1}, y_{k+p+2}` of the applied plan (NaN if none).
    pub terminal: [f64; 2],
    /// First move `du0_0` of the plan actually applied, after re-basing (so
    /// `u0_k = u0_{k-1} + du0_first`); the whole plan is [`Controller::planned_moves`]. NaN for
    /// controllers without a plan.
    pub du0_first: f64,
    /// Whether the final guard had to clamp `u` by more than 1e-9 (a defect signal).
    pub guard_clamped: bool,
}

/// What a controller hands to its successor for a bumpless swap between two samples (a re-tune
/// or new limits of a running loop, docs/method.md §5b): the observer estimate and the input
/// applied last. The successor continues the estimate and starts its plan from that input, so
/// its first input is within the rate limit of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandOver {
    /// Observer estimate `xh = [y, y', f]` after the last step.
    pub xh: [f64; 3],
    /// The input applied over the last interval.
    pub u_prev: f64,
}

/// Where the time of the last step went (ns), for the latency histograms of `madrpc run`
/// (measured only while [`Controller::set_step_timing`] is on; zero otherwise).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StepTiming {
    /// Observer update and compensation.
    pub observer_ns: u64,
    /// QP solve(s), the slack fallback included.
    pub qp_ns: u64,
}

impl StepOutput {
    /// The output of a control law without optimisation (no `u0`, QP cost or plan): `xh` is the
    /// law's observer state, NaN where it has none.
    pub fn law(u: f64, path: StepPath, xh: [f64; 3]) -> StepOutput {
        StepOutput {
            u,
            u0: f64::NAN,
            xh,
            path,
            qp_iterations: 0,
            cost: f64::NAN,
            terminal: [f64::NAN; 2],
            du0_first: f64::NAN,
            guard_clamped: false,
        }
    }
}

/// A sampled controller.
pub trait Controller: Send {
    /// Short name (`madrpc`, `ladrc`, `ofmpc`, `pid`).
    fn name(&self) -> &'static str;
    /// One control step. Deterministic given its inputs and the controller's state; allocation-free.
    fn step(&mut self, input: &StepInput) -> StepOutput;
    /// The planned moves of the last step (`du0_0 .. du0_{c-1}` for MPCs; empty otherwise).
    fn planned_moves(&self) -> &[f64] {
        &[]
    }
    /// Timing of the last step (zero where a controller does not measure it, or when its step
    /// timing is off, see [`Controller::set_step_timing`]).
    fn last_timing(&self) -> StepTiming {
        StepTiming::default()
    }
    /// Read the clock in [`Controller::step`] and [`Controller::hold`] for
    /// [`Controller::last_timing`] (`on`), or not (the default: a step then reads no clock unless
    /// its budget has a deadline, and `last_timing` is zero). The loop of `madrpc run` turns it
    /// on for its observer/QP histograms. Returns whether the controller measures its steps.
    fn set_step_timing(&mut self, on: bool) -> bool {
        let _ = on;
        false
    }
    /// Whether the controller reads the plant's state (OF-MPC with `full_state`, docs/method.md §6). The
    /// in-process loop then calls [`Controller::set_plant_state`] before every `step`.
    fn wants_plant_state(&self) -> bool {
        false
    }
    /// The plant's state at this sample (only called when `wants_plant_state`).
    fn set_plant_state(&mut self, x: &[f64]) {
        let _ = x;
    }
    /// Whether the controller has nothing more to do (the identification experiment after
    /// its input is back at `u_ss`): the loop then ends the session. Controllers never finish.
    fn finished(&self) -> bool {
        false
    }
    /// Take over a running plant (docs/method.md §4, "Taking over a running plant"): restart
    /// the controller's state as if the plant were at rest under the applied input `u_applied`
    /// with output `y`, so that its first input continues from `u_applied`. `Err` names why a
    /// controller cannot (the loop then refuses the take-over).
    fn initialise_at(&mut self, y: f64, u_applied: f64) -> Result<(), &'static str> {
        let _ = (y, u_applied);
        Err("this controller cannot be initialised from a running plant's state")
    }
    /// Solver outcomes the paths do not show, counted over the run (zero for the laws).
    fn solver_counts(&self) -> crate::predictive::mpc_core::SolverCounts {
        Default::default()
    }
    /// The state a successor needs for a bumpless swap ([`HandOver`]); `None` when the
    /// controller does not support it (only MADRPC does).
    fn hand_over(&self) -> Option<HandOver> {
        None
    }
    /// Continue from a predecessor's [`HandOver`] (before this controller's first step); false
    /// when not supported.
    fn take_over(&mut self, state: &HandOver) -> bool {
        let _ = state;
        false
    }
    /// One step whose input is decided elsewhere (`hold` of a running loop): the observer is
    /// updated as in [`Controller::step`], `u_hold` is applied, and the next step starts its plan
    /// from it. The default steps and replaces the input (exact for MADRPC's override).
    fn hold(&mut self, input: &StepInput, u_hold: f64) -> StepOutput {
        let mut out = self.step(input);
        out.u = u_hold;
        out.path = StepPath::Hold;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The wire carries `StepPath as u8`; the protocol crate names the codes.
    #[test]
    fn wire_path_names_match_the_step_paths() {
        assert_eq!(shared_types::STEP_PATH_NAMES.len(), StepPath::ALL.len());
        for p in StepPath::ALL {
            assert_eq!(shared_types::STEP_PATH_NAMES[p as usize], p.as_str());
            assert_eq!(StepPath::from_u8(p as u8), Some(p));
        }
        assert_eq!(StepPath::from_u8(StepPath::ALL.len() as u8), None);
    }
}
