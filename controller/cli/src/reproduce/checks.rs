//! The paper's checks beside the closed-loop experiments:
//!
//! - [`rejector_check`] (Figs. 5/7): ESO + compensation in closed loop with a unit step as `u0`
//!   instead of the MPC output; the plant must then behave like the FOPI model
//!   `K/(s (tau s + 1))`, `K = b0 tau`: `y(t) = K (t - tau (1 - exp(-t/tau)))`.
//! - [`stability_check`] (Fig. 6): during the nominal DC motor transient the predicted outputs
//!   at `p+1, p+2` sit on the setpoint and the optimal cost falls.
//! - [`cstr_open_loop`] (Fig. 10): the CSTR's response to coolant-flow steps.

use madrpc::config::MadrpcConfig;
use madrpc::control::{Controller, StepInput};
use madrpc::factory::{loop_setup, tuning};
use madrpc::madrpc::Madrpc;
use madrpc::rejector::{DisturbanceRejector, ModifiedPlant};
use madrpc::sim::{SimError, DETERMINISTIC_BUDGET};
use plant_process::PlantSpec;
use shared_types::Scenario;

/// One observer bandwidth of the rejector check.
#[derive(Debug, Clone)]
pub struct RejectorRun {
    pub wo: f64,
    /// Output change `y - y0` of the real plant.
    pub y: Vec<f64>,
    /// Backward-difference rate of `y`.
    pub rate: Vec<f64>,
    /// `max |y - y_ideal| / max |y_ideal|` over the window.
    pub error: f64,
    /// The same for the rate.
    pub rate_error: f64,
}

/// Result of the rejector check on one plant.
#[derive(Debug, Clone)]
pub struct RejectorCheck {
    pub scenario: String,
    pub tau: f64,
    pub b0: f64,
    pub t: Vec<f64>,
    pub ideal_y: Vec<f64>,
    pub ideal_rate: Vec<f64>,
    pub runs: Vec<RejectorRun>,
}

fn backward_rate(y: &[f64], ts: f64) -> Vec<f64> {
    (0..y.len()).map(|k| if k == 0 { 0.0 } else { (y[k] - y[k - 1]) / ts }).collect()
}

fn rel_max_error(a: &[f64], b: &[f64]) -> f64 {
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-300);
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max) / scale
}

/// Run the rejector alone (no limits, no events) on the scenario's plant with the scenario's
/// MADRPC `tau`, `b0` and each `wo`, for `duration` time units.
pub fn rejector_check(scenario: &Scenario, wos: &[f64], duration: f64) -> Result<RejectorCheck, SimError> {
    let cfg = MadrpcConfig::from_table(tuning(scenario, "madrpc")?)?;
    let ts = scenario.ts;
    let n = (duration / ts).round() as usize + 1;
    let t: Vec<f64> = (0..n).map(|k| k as f64 * ts).collect();
    let k_gain = cfg.b0 * cfg.tau;
    // Sample k shows the response to the unit u0 applied from sample 0 on.
    let ideal_y: Vec<f64> = t.iter().map(|&t| k_gain * (t - cfg.tau * (1.0 - (-t / cfg.tau).exp()))).collect();
    let ideal_rate = backward_rate(&ideal_y, ts);
    let mut runs = Vec::new();
    for &wo in wos {
        let mut plant = crate::loops::build_plant(scenario)?;
        let model = ModifiedPlant::new(ts, cfg.tau, cfg.b0);
        let mut rej =
            DisturbanceRejector::new(model, wo).map_err(|e| madrpc::config::ConfigError::new("controller.madrpc.wo", wo, e.to_string()))?;
        let y0 = plant.output();
        rej.reset(y0, scenario.u_ss);
        let mut u_prev = scenario.u_ss;
        let mut y = Vec::with_capacity(n);
        for _ in 0..n {
            let yk = plant.output();
            y.push(yk - y0);
            rej.observe(Some(yk), u_prev);
            let u = 1.0 - rej.compensation();
            plant.advance(u);
            u_prev = u;
        }
        let rate = backward_rate(&y, ts);
        let error = rel_max_error(&y, &ideal_y);
        let rate_error = rel_max_error(&rate, &ideal_rate);
        runs.push(RejectorRun { wo, y, rate, error, rate_error });
    }
    Ok(RejectorCheck { scenario: scenario.name.clone(), tau: cfg.tau, b0: cfg.b0, t, ideal_y, ideal_rate, runs })
}

/// Result of the stability check (Fig. 6).
#[derive(Debug, Clone)]
pub struct StabilityCheck {
    pub ts: f64,
    pub r: f64,
    pub t: Vec<f64>,
    pub cost: Vec<f64>,
    pub terminal: Vec<[f64; 2]>,
    /// `(t_k, predicted outputs at samples k+1 .. k+p+2)` at the chosen instants.
    pub snapshots: Vec<(f64, Vec<f64>)>,
    /// Largest `J_{k+1} - J_k` over the transient.
    pub max_cost_increase: f64,
    /// Cost at the step.
    pub cost_at_step: f64,
    /// Largest `|yt - r|` of the terminal predictions over the whole transient.
    pub max_terminal_offset: f64,
    /// First sample from which both terminal predictions stay within
    /// [`TERMINAL_BAND`] × step of the setpoint (the first samples may not reach it: the rate
    /// limit makes the terminal equality infeasible there and its slack takes up the rest).
    pub terminal_settled_from: Option<usize>,
}

/// Band (fraction of the step) within which the terminal predictions count as "on the
/// setpoint": the equality is soft (`eps2 = 1e5`), so it holds to about `gradient / eps2`.
pub const TERMINAL_BAND: f64 = 1e-4;

/// MADRPC on the scenario (the nominal DC motor) up to the second setpoint event, recording the
/// optimal cost, the terminal predictions and the whole predicted trajectory at `instants`.
pub fn stability_check(scenario: &Scenario, instants: &[usize]) -> Result<StabilityCheck, SimError> {
    let mut plant = crate::loops::build_plant(scenario)?;
    let y0 = plant.output();
    let cfg = MadrpcConfig::from_table(tuning(scenario, "madrpc")?)?;
    let mut ctl = Madrpc::new(cfg, loop_setup(scenario, y0))?;
    let sched = scenario.setpoint_schedule();
    let end = sched.get(1).map_or(scenario.n_samples(), |s| s.0);
    let r = scenario.reference_at(0, y0);
    let mut u_prev = scenario.u_ss;
    let (mut t, mut cost, mut terminal, mut snapshots) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for k in 0..end {
        let y = plant.output();
        let out = ctl.step(&StepInput { y: Some(y), r, u_applied_prev: u_prev, budget: DETERMINISTIC_BUDGET });
        if instants.contains(&k) {
            let pred = ctl.prediction();
            let free = ctl.last_free_response();
            let du = ctl.planned_moves();
            let mut traj: Vec<f64> = (0..pred.p).map(|i| free[i] + (0..pred.c).map(|j| pred.g[(i, j)] * du[j]).sum::<f64>()).collect();
            traj.extend_from_slice(&out.terminal);
            snapshots.push((k as f64 * scenario.ts, traj));
        }
        t.push(k as f64 * scenario.ts);
        cost.push(out.cost);
        terminal.push(out.terminal);
        plant.advance(out.u);
        u_prev = out.u;
    }
    let max_cost_increase = cost.windows(2).map(|w| w[1] - w[0]).fold(f64::NEG_INFINITY, f64::max);
    let max_terminal_offset = terminal.iter().flat_map(|v| v.iter()).map(|v| (v - r).abs()).fold(0.0, f64::max);
    let step = (r - y0).abs().max(1e-300);
    let on = |v: &[f64; 2]| v.iter().all(|y| (y - r).abs() <= TERMINAL_BAND * step);
    let terminal_settled_from = (0..terminal.len()).rev().take_while(|&k| on(&terminal[k])).last();
    Ok(StabilityCheck {
        ts: scenario.ts,
        r,
        cost_at_step: cost[0],
        t,
        cost,
        terminal,
        snapshots,
        max_cost_increase,
        max_terminal_offset,
        terminal_settled_from,
    })
}

/// Open-loop CSTR responses `(dq, t, CA)` to coolant-flow steps `q0 + dq` at `t = 0`, with
/// the plant in its initial steady state, without events.
/// One open-loop response: `(dq, t, CA)`.
pub type OpenLoopResponse = (f64, Vec<f64>, Vec<f64>);

pub fn cstr_open_loop(scenario: &Scenario, dqs: &[f64], duration: f64) -> Result<Vec<OpenLoopResponse>, SimError> {
    assert!(matches!(crate::loops::plant_spec(scenario), Ok(PlantSpec::Cstr(_))), "the open-loop check is for the CSTR");
    let n = (duration / scenario.ts).round() as usize + 1;
    let mut out = Vec::new();
    for &dq in dqs {
        let mut plant = crate::loops::build_plant(scenario)?;
        let (mut t, mut ca) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for k in 0..n {
            t.push(k as f64 * scenario.ts);
            ca.push(plant.output());
            plant.advance(scenario.u_ss + dq);
        }
        out.push((dq, t, ca));
    }
    Ok(out)
}
