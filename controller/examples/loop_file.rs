//! Build a controller from a loop file and run it against the loop file's own plant — here a
//! `transfer_function` plant — in this process, then print the metrics of every segment.
//!
//! `cargo run --release -p madrpc --example loop_file [-- PATH]` (default: the `two_lags.toml`
//! beside this example).

use madrpc::prelude::*;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args().nth(1).unwrap_or_else(|| concat!(env!("CARGO_MANIFEST_DIR"), "/examples/two_lags.toml").to_owned());
    // The file format's rules (shared-types), then the plant's (plant-process), then every
    // controller tuning in the file (this crate): each refusal names the key.
    let scenario = Scenario::from_path(&path)?;
    let plant_spec = plant_process::plant_spec(&scenario, &path)?;
    for w in validate_tunings(&scenario)? {
        eprintln!("warning: {w}");
    }
    let mut plant = plant_spec.build(scenario.ts, scenario.u_ss)?;
    let (mut controller, _) = build_controller(ControllerKind::Madrpc, &scenario, plant.output(), None)?;
    let trace = simulate(&scenario, plant.as_mut(), controller.as_mut())?;
    let m = compute_metrics(&scenario, "madrpc", &trace);
    println!("{}: {} samples, plant `{}`", scenario.name, trace.rows.len(), plant.model());
    for s in &m.segments {
        match s {
            Segment::Servo { t_start, r_from, r_to, t98, os_pct, .. } => {
                println!("  servo at t = {t_start}: {r_from} -> {r_to}, t98 = {t98:?}, overshoot {os_pct:.2} %")
            }
            Segment::Regulatory { t_start, md_pct, itae, .. } => {
                println!("  regulatory at t = {t_start}: largest deviation {md_pct:.2} % of the setpoint, ITAE {itae:.4}")
            }
        }
    }
    let a = &m.audit;
    println!("  audit: u violation {:e}, du violation {:e}, guard clamps {}", a.u_violation_max, a.du_violation_max, a.guard_clamps);
    assert!(a.u_violation_max <= 1e-9 && a.du_violation_max <= 1e-9 && a.guard_clamps == 0, "hard limits held");
    Ok(())
}
