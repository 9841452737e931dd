//! Loop files independent of the built-in plant models: a `transfer_function` plant simulated
//! and controlled from its loop file, `model = "external"` refused where a plant must be
//! simulated, marker events that window a regulatory segment, and every tuning validated
//! whether a command uses it or not.

use madrpc::metrics::{self, Segment};
use madrpc::ControllerKind;
use madrpc_cli::loops;
use shared_types::{Scenario, ScenarioError};

const TWO_LAGS: &str = include_str!("../../controller/examples/two_lags.toml");

fn refused_field(text: &str) -> String {
    match loops::from_toml_str(text, "test") {
        Err(ScenarioError::Invalid { field, .. }) => field,
        Err(e) => panic!("refused without naming a key: {e}"),
        Ok(_) => panic!("accepted:\n{text}"),
    }
}

#[test]
fn a_transfer_function_plant_has_the_step_response_of_its_transfer_function() {
    // Open loop through the loop-file path: the plant built from `[plant]` holds a unit step;
    // 1/(2s^2 + 3s + 1) = 1/((2s + 1)(s + 1)) has y(t) = 1 - 2 e^{-t/2} + e^{-t} (partial
    // fractions by hand), and with `delay = 0.3` the same response 3 samples later.
    for (delay, shift) in [(0.0, 0usize), (0.3, 3)] {
        let text = TWO_LAGS.replace("den = [2.0, 3.0, 1.0]", &format!("den = [2.0, 3.0, 1.0]\ndelay = {delay}"));
        let sc = loops::from_toml_str(&text, "tf").unwrap();
        let mut plant = loops::build_plant(&sc).unwrap();
        for k in 0..200 {
            let t = (k as f64 - shift as f64) * sc.ts;
            let exact = if t <= 0.0 { 0.0 } else { 1.0 - 2.0 * (-t / 2.0).exp() + (-t).exp() };
            assert!((plant.output() - exact).abs() < 1e-12, "delay {delay}, k = {k}: {} vs {exact}", plant.output());
            plant.advance(1.0);
        }
    }
}

#[test]
fn a_transfer_function_loop_is_controlled_within_its_limits_and_tracks_its_setpoints() {
    let sc = loops::from_toml_str(TWO_LAGS, "two_lags").unwrap();
    let (trace, _) = loops::simulate(&sc, ControllerKind::Madrpc).unwrap();
    let m = metrics::compute(&sc, "madrpc", &trace);
    let a = &m.audit;
    assert!(a.u_violation_max <= 1e-9 && a.du_violation_max <= 1e-9, "{a:?}");
    assert_eq!((a.guard_clamps, a.hold_uses, a.rejected_samples), (0, 0, 0), "{a:?}");
    let servo = m.segments.iter().filter(|s| matches!(s, Segment::Servo { .. })).count();
    assert_eq!(servo, 2, "{:?}", m.segments);
    for seg in &m.segments {
        if let Segment::Servo { t98, os_pct, .. } = seg {
            assert!(t98.is_some(), "settles: {seg:?}");
            assert!(*os_pct < 1.0, "no overshoot to speak of: {seg:?}");
        }
    }
    // Offset-free at the end of each segment, also after the input disturbance at t = 12.
    for t_end in [11.9, 24.9, 40.0] {
        let row = &trace.rows[sc.sample_of(t_end)];
        assert!((row.y - row.r).abs() < 1e-3 * row.r.abs().max(1.0), "t = {t_end}: y {} r {}", row.y, row.r);
    }
}

#[test]
fn transfer_function_keys_are_checked_by_name() {
    assert_eq!(refused_field(&TWO_LAGS.replace("den = [2.0, 3.0, 1.0]", "den = [0.0, 3.0, 1.0]")), "plant.den");
    assert_eq!(refused_field(&TWO_LAGS.replace("num = [1.0]", "num = [1.0, 2.0, 3.0, 4.0]")), "plant.num");
    assert_eq!(refused_field(&TWO_LAGS.replace("num = [1.0]", "num = [nan]")), "plant.num");
    assert_eq!(refused_field(&TWO_LAGS.replace("den = [2.0, 3.0, 1.0]", "den = [2.0, 3.0, 1.0]\ndelay = 0.25")), "plant.delay");
    // An unknown key of the model is refused by the parser, which names it.
    let e = loops::from_toml_str(&TWO_LAGS.replace("num = [1.0]", "num = [1.0]\ngain = 2"), "test").unwrap_err();
    assert!(e.to_string().contains("gain"), "{e}");
    // A transfer function has no parameters for events to change.
    let text = format!("{TWO_LAGS}\n[[events]]\nt = 30.0\nkind = \"set_param\"\nparam = \"k\"\nvalue = 2.0\n");
    assert_eq!(refused_field(&text), "events[1].param");
}

fn external() -> String {
    TWO_LAGS
        .replace("model = \"transfer_function\"\nnum = [1.0]\nden = [2.0, 3.0, 1.0]", "model = \"external\"")
        .replace("kind = \"input_disturbance\"\nvalue = 0.3", "kind = \"marker\"\nlabel = \"the user's own disturbance\"")
}

#[test]
fn an_external_plant_is_accepted_but_never_simulated() {
    let sc: Scenario = loops::from_toml_str(&external(), "ext").unwrap();
    assert!(sc.is_external());
    let e = loops::simulate(&sc, ControllerKind::Madrpc).unwrap_err();
    assert!(e.to_string().contains("external") && e.to_string().contains("--external-plant"), "{e}");
    // Other keys are refused, and plant events have no meaning for a plant of one's own.
    let e = loops::from_toml_str(&external().replace("model = \"external\"", "model = \"external\"\nk = 1"), "x").unwrap_err();
    assert!(e.to_string().contains('k'), "{e}");
    let text = external().replace("kind = \"marker\"\nlabel = \"the user's own disturbance\"", "kind = \"input_disturbance\"\nvalue = 1.0");
    assert_eq!(refused_field(&text), "events[0].kind");
}

#[test]
fn a_marker_closes_the_servo_segment_and_opens_a_regulatory_window() {
    // The same loop with the disturbance replaced by a marker: the metrics have the same
    // windows, and the plant is untouched by the marker (same trace as without any event).
    let with_marker = TWO_LAGS.replace("kind = \"input_disturbance\"\nvalue = 0.3", "kind = \"marker\"\nlabel = \"look here\"");
    let sc = loops::from_toml_str(&with_marker, "marker").unwrap();
    let (trace, _) = loops::simulate(&sc, ControllerKind::Madrpc).unwrap();
    let m = metrics::compute(&sc, "madrpc", &trace);
    let windows: Vec<(f64, f64)> = m
        .segments
        .iter()
        .map(|s| match s {
            Segment::Servo { t_start, t_end, .. } | Segment::Regulatory { t_start, t_end, .. } => (*t_start, *t_end),
        })
        .collect();
    assert!(windows.iter().any(|w| (w.0 - 0.0).abs() < 1e-9 && (w.1 - 12.0).abs() < 1e-9), "{windows:?}");
    assert!(
        m.segments.iter().any(|s| matches!(s, Segment::Regulatory { t_start, .. } if (*t_start - 12.0).abs() < 1e-9)),
        "{:?}",
        m.segments
    );
    let mut no_event = loops::from_toml_str(&with_marker, "marker").unwrap();
    no_event.events.clear();
    let (plain, _) = loops::simulate(&no_event, ControllerKind::Madrpc).unwrap();
    assert_eq!(trace.to_csv(), plain.to_csv(), "a marker changes nothing in the loop");
}

#[test]
fn tunings_a_command_does_not_use_are_still_validated() {
    let ladrc = "\n[controller.ladrc]\nb0 = nan\nwo = 5.0\nwc = 1.0\n";
    assert_eq!(refused_field(&format!("{TWO_LAGS}{ladrc}")), "controller.ladrc.b0");
    let ofmpc = "\n[controller.ofmpc]\np = 5\nc = 10\ngamma = 1.0\nlambda = 1.0\nwo = 5.0\neps1 = 1e5\neps2 = 1e5\n";
    assert_eq!(refused_field(&format!("{TWO_LAGS}{ofmpc}")), "controller.ofmpc.p");
    assert_eq!(refused_field(&format!("{TWO_LAGS}\n[controller.mystery]\nx = 1\n")), "controller.mystery");
    // A valid unused table is fine, and OF-MPC runs on the transfer function's own model.
    let ok = format!("{TWO_LAGS}{}", ofmpc.replace("p = 5", "p = 30"));
    let sc = loops::from_toml_str(&ok, "ok").unwrap();
    let (trace, _) = loops::simulate(&sc, ControllerKind::Ofmpc).unwrap();
    let m = metrics::compute(&sc, "ofmpc", &trace);
    assert!(m.audit.u_violation_max <= 1e-9 && m.audit.du_violation_max <= 1e-9, "{:?}", m.audit);
}
