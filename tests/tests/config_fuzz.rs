//! A fuzzed scenario file never panics anywhere on the way to a running controller: it is
//! either refused with an error or yields a controller whose first steps respect the limits.

use madrpc::{ControllerKind, StepInput};
use madrpc_cli::loops::build_controller;
use proptest::prelude::*;

fn mutate(text: &str, cuts: &[(usize, u8, u8)]) -> String {
    let mut bytes = text.as_bytes().to_vec();
    for &(pos, op, ch) in cuts {
        if bytes.is_empty() {
            break;
        }
        let i = pos % bytes.len();
        match op % 4 {
            0 => bytes[i] = b"0123456789.-+eE=\"[]\n "[ch as usize % 21],
            1 => {
                bytes.remove(i);
            }
            2 => bytes.insert(i, b"0123456789.-+eE=\"[]\n "[ch as usize % 21]),
            _ => bytes.truncate(i),
        }
    }
    String::from_utf8_lossy(&bytes).into_owned()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, failure_persistence: None, .. ProptestConfig::default() })]
    #[test]
    fn mutated_scenarios_never_panic(which in 0usize..8, cuts in prop::collection::vec((0usize..5000, 0u8..4, 0u8..21), 1..6)) {
        let name = plant_process::scenarios::builtin_names()[which % plant_process::scenarios::builtin_names().len()];
        let text = mutate(plant_process::scenarios::builtin_source(name).unwrap(), &cuts);
        let Ok(s) = madrpc_cli::loops::from_toml_str(&text, "fuzz") else { return Ok(()) };
        let Ok(plant) = madrpc_cli::loops::build_plant(&s) else { return Ok(()) };
        let y0 = plant.output();
        if let Ok((mut c, _)) = build_controller(ControllerKind::Madrpc, &s, y0) {
            let mut u = s.u_ss;
            for k in 0..3 {
                let out = c.step(&StepInput { y: Some(y0), r: s.reference_at(k, y0), u_applied_prev: u, budget: madrpc::sim::DETERMINISTIC_BUDGET });
                prop_assert!(out.u.is_finite());
                if let Some(hi) = s.limits.u_max { prop_assert!(out.u <= hi + 1e-9); }
                if let Some(lo) = s.limits.u_min { prop_assert!(out.u >= lo - 1e-9); }
                u = out.u;
            }
        }
    }
}
