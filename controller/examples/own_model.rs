//! Step a MADRPC controller against one's own plant model in a plain loop: no loop file, no
//! plant crate, no processes. The plant here is a heated tank written out by hand — a lag with
//! a transport delay of two samples — which the controller does not know: it only gets `tau`
//! and `b0` of the modified plant (docs/method.md §9.4) and the actuator's limits.
//!
//! `cargo run --release -p madrpc --example own_model`

use madrpc::prelude::*;

/// The user's plant: `T y' = -y + K u(t - 2 Ts)`, sampled exactly, plus a load disturbance.
struct Tank {
    y: f64,
    a: f64,
    k: f64,
    pipe: [f64; 2],
}

impl Tank {
    fn new(ts: f64) -> Tank {
        Tank { y: 20.0, a: (-ts / 8.0_f64).exp(), k: 0.5, pipe: [0.0; 2] }
    }
    /// Hold `u` over one sample and return the output at the next sample instant.
    fn advance(&mut self, u: f64, load: f64) -> f64 {
        let arriving = self.pipe[0];
        self.pipe = [self.pipe[1], u];
        // Ambient 20 degC; the heater adds K u at steady state.
        self.y = 20.0 + self.a * (self.y - 20.0) + (1.0 - self.a) * (self.k * arriving - load);
        self.y
    }
}

fn main() -> Result<(), ConfigError> {
    let ts = 0.5;
    // Heater power 0..100 %, at most 5 %-points per sample; temperature at most 60 degC (soft).
    let limits = Limits { u_min: Some(0.0), u_max: Some(100.0), du_min: Some(-5.0), du_max: Some(5.0), y_min: None, y_max: Some(60.0) };
    // The modified plant (docs/method.md §9.4): a lag's step response starts as a ramp of slope
    // K/T = 0.0625 per unit input, which the modified plant's ramp b0 tau reproduces; tau = 1 s
    // covers the dead time and the sampling. The observer is kept well below the sampling
    // frequency (2 pi/Ts = 12.6 rad/s) and slow against the dead time (docs/method.md §9.5).
    let cfg = MadrpcConfig {
        tau: 1.0,
        b0: 0.0625,
        wo: 1.0,
        p: 40,
        c: 6,
        gamma: 1.0,
        lambda: 0.05,
        eps1: 1e5,
        eps2: 1e5,
        max_iter: 200,
        backend: BackendKind::ActiveSet,
    };
    let mut plant = Tank::new(ts);
    let mut controller = Madrpc::new(cfg, LoopSetup { ts, limits, u_ss: 0.0, y0: plant.y })?;
    for w in controller.warnings() {
        eprintln!("warning: {w}");
    }
    let (mut y, mut u_applied) = (plant.y, 0.0);
    println!("{:>6} {:>8} {:>8} {:>8} {:>14}", "t [s]", "r", "y", "u", "path");
    for k in 0..=400 {
        let t = k as f64 * ts;
        let r = if t < 100.0 { 40.0 } else { 35.0 };
        let load = if t >= 60.0 { 5.0 } else { 0.0 };
        let out = controller.step(&StepInput { y: Some(y), r, u_applied_prev: u_applied, budget: DETERMINISTIC_BUDGET });
        assert!((0.0..=100.0).contains(&out.u) && (out.u - u_applied).abs() <= 5.0 + 1e-9, "the applied input keeps its limits");
        if k % 20 == 0 {
            println!("{t:6.1} {r:8.2} {y:8.3} {:8.3} {:>14}", out.u, out.path.as_str());
        }
        u_applied = out.u;
        y = plant.advance(out.u, load);
    }
    println!("final: y = {y:.3} for r = 35 (offset-free despite the unknown load and dead time)");
    Ok(())
}
