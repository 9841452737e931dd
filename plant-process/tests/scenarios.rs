//! Scenario loading, validation (one test per rule, the field must be named), schedules, and a
//! fuzzed-input test (never a panic).

use plant_process::scenarios;
use plant_process::PlantEvent;
use plant_process::{LoopPlant as Scenario, PlantSpec, ScenarioError, SetpointStep};
use proptest::prelude::*;

fn field_of(r: Result<(), ScenarioError>) -> String {
    match r {
        Err(ScenarioError::Invalid { field, .. }) => field,
        other => panic!("expected an Invalid error, got {other:?}"),
    }
}

fn refused(sc: &Scenario, field: &str) {
    let err = sc.validate().unwrap_err();
    let text = err.to_string();
    assert!(text.contains(&format!("`{field}`")), "message names `{field}`: {text}");
    assert_eq!(field_of(Err(err)), field);
}

fn gf() -> Scenario {
    scenarios::builtin("gf").unwrap()
}

#[test]
fn every_builtin_loads_and_validates() {
    let names = scenarios::builtin_names();
    assert_eq!(names, &["dcmotor", "dcmotor-uncertain", "gf", "gf-uncertain", "gf-uncertain-plus", "gr", "gr-uncertain", "cstr"]);
    for name in names {
        let sc = scenarios::builtin(name).unwrap();
        assert_eq!(&sc.name, name);
        sc.validate().unwrap();
        assert_eq!(scenarios::load(name).unwrap(), sc);
        for c in ["madrpc", "ofmpc"] {
            let t = sc.controller_table(c).unwrap_or_else(|| panic!("{name}: [controller.{c}]"));
            assert_eq!(t["eps1"].as_float(), Some(1e5));
            assert_eq!(t["eps2"].as_float(), Some(1e5));
        }
        let src = scenarios::builtin_source(name).unwrap();
        assert!(src.starts_with('#') && src.contains("docs/method.md §7"), "{name}: header comment");
    }
}

#[test]
fn builtin_contents_follow_the_spec() {
    let sc = scenarios::builtin("dcmotor").unwrap();
    assert_eq!(sc.plant, PlantSpec::DcMotor { k: 2.5, t: 0.9 });
    assert_eq!(sc.n_samples(), 301);
    assert_eq!(sc.setpoint_schedule(), vec![(0, 15.0), (100, 30.0), (200, 15.0)]);
    assert_eq!(sc.reference_at(99, 0.0), 15.0);
    assert_eq!(sc.reference_at(100, 0.0), 30.0);
    assert_eq!(sc.limits.u_max, Some(24.0));
    assert_eq!(sc.limits.y_max, None);
    let pid = sc.controller_table("pid").unwrap();
    assert_eq!(pid["kc"].as_float(), Some(1.6));
    assert_eq!(sc.controller_table("ofmpc").unwrap()["full_state"].as_bool(), Some(true));
    let u = scenarios::builtin("dcmotor-uncertain").unwrap();
    assert_eq!(u.plant, PlantSpec::DcMotor { k: 2.0, t: 1.08 });
    assert_eq!(u.controller, sc.controller, "uncertain keeps the nominal tuning");

    let sc = gf();
    assert_eq!(sc.n_samples(), 301);
    assert_eq!(sc.event_schedule(), vec![(150, PlantEvent::InputDisturbance { value: 1.0 })]);
    assert_eq!(sc.events_at(150).count(), 1);
    assert_eq!(sc.events_at(149).count(), 0);
    assert_eq!(scenarios::builtin("gf-uncertain").unwrap().plant, PlantSpec::Gf { k: 1.0, b: 0.4 });
    assert_eq!(scenarios::builtin("gf-uncertain-plus").unwrap().plant, PlantSpec::Gf { k: 1.0, b: 0.6 });

    let sc = scenarios::builtin("gr").unwrap();
    assert_eq!(sc.plant, PlantSpec::Gr { b: 1.0, t: 1.0, order: 3 });
    assert_eq!(sc.n_samples(), 501);
    assert_eq!(sc.event_schedule()[0].0, 250);
    assert_eq!(scenarios::builtin("gr-uncertain").unwrap().plant, PlantSpec::Gr { b: 1.2, t: 0.98, order: 3 });

    let sc = scenarios::builtin("cstr").unwrap();
    assert_eq!(sc.time_unit, "min");
    assert_eq!(sc.u_ss, 103.0);
    assert_eq!(sc.n_samples(), (400.0f64 / 0.083).round() as usize + 1);
    let y0 = sc.build().unwrap().output();
    assert_eq!(sc.reference_at(0, y0), y0, "first setpoint = initial steady state");
    assert_eq!(sc.reference_at(sc.sample_of(50.0) - 1, y0), y0);
    assert_eq!(sc.reference_at(sc.sample_of(50.0), y0), 0.11);
    assert_eq!(sc.reference_at(sc.n_samples() - 1, y0), 0.05);
    let ev = sc.event_schedule();
    assert_eq!(ev.len(), 3);
    assert_eq!(ev[0].0, (125.0f64 / 0.083).round() as usize);
    assert_eq!(ev[2], ((270.0f64 / 0.083).round() as usize, PlantEvent::SetParam { param: "tc".into(), value: 352.0 }));
    // `model = "cstr"` alone gives the paper's parameters.
    let text = scenarios::builtin_source("cstr").unwrap();
    let start = text.find("[plant]").unwrap();
    let end = text.find("[limits]").unwrap();
    let short = format!("{}[plant]\nmodel = \"cstr\"\n\n{}", &text[..start], &text[end..]);
    assert_eq!(scenarios::from_toml_str(&short, "short").unwrap().plant, sc.plant);
}

#[test]
fn load_by_path_and_unknown_name() {
    let dir = std::env::temp_dir().join(format!("plant-process-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("my.toml");
    std::fs::write(&path, scenarios::builtin_source("gr").unwrap().replace("name = \"gr\"", "name = \"mine\"")).unwrap();
    let sc = scenarios::load(path.to_str().unwrap()).unwrap();
    assert_eq!(sc.name, "mine");
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(matches!(scenarios::load("nosuch"), Err(ScenarioError::Unknown { .. })));
    assert!(matches!(scenarios::builtin("nosuch"), Err(ScenarioError::Unknown { .. })));
    assert!(matches!(scenarios::load("/nonexistent/x.toml"), Err(ScenarioError::Io { .. })));
    let bad = scenarios::builtin_source("gf").unwrap().replace("ts = 0.1", "ts = 0.1\nbogus = 1");
    assert!(matches!(scenarios::from_toml_str(&bad, "bad"), Err(ScenarioError::Parse { .. })));
}

#[test]
fn refuses_nonpositive_ts() {
    let mut sc = gf();
    sc.ts = 0.0;
    refused(&sc, "ts");
    sc.ts = -0.1;
    refused(&sc, "ts");
}

#[test]
fn refuses_nonfinite_ts() {
    let mut sc = gf();
    sc.ts = f64::NAN;
    refused(&sc, "ts");
    sc.ts = f64::INFINITY;
    refused(&sc, "ts");
}

#[test]
fn refuses_nonpositive_duration() {
    let mut sc = gf();
    sc.duration = 0.0;
    refused(&sc, "duration");
    sc.duration = f64::NAN;
    refused(&sc, "duration");
}

#[test]
fn refuses_duration_without_a_sample() {
    let mut sc = gf();
    sc.setpoints.clear();
    sc.events.clear();
    sc.duration = 0.04; // round(0.04/0.1) = 0
    refused(&sc, "duration");
}

#[test]
fn refuses_nonfinite_setpoint_time() {
    let mut sc = gf();
    sc.setpoints[0].t = f64::NAN;
    refused(&sc, "setpoints[0].t");
}

#[test]
fn refuses_setpoint_time_outside_the_run() {
    let mut sc = gf();
    sc.setpoints[0].t = -1.0;
    refused(&sc, "setpoints[0].t");
    sc.setpoints[0].t = 31.0;
    refused(&sc, "setpoints[0].t");
}

#[test]
fn refuses_unsorted_setpoints() {
    let mut sc = scenarios::builtin("dcmotor").unwrap();
    sc.setpoints.swap(1, 2);
    sc.setpoints[1] = SetpointStep { t: 10.0, r: 15.0 };
    sc.setpoints[2] = SetpointStep { t: 5.0, r: 30.0 };
    refused(&sc, "setpoints[2].t");
}

#[test]
fn refuses_nonfinite_setpoint_value() {
    let mut sc = gf();
    sc.setpoints[0].r = f64::INFINITY;
    refused(&sc, "setpoints[0].r");
}

#[test]
fn refuses_event_time_outside_the_run() {
    let mut sc = gf();
    sc.events[0].t = 30.5;
    refused(&sc, "events[0].t");
    sc.events[0].t = f64::NEG_INFINITY;
    refused(&sc, "events[0].t");
}

#[test]
fn refuses_unsorted_events() {
    let mut sc = scenarios::builtin("cstr").unwrap();
    sc.events[1].t = 100.0;
    refused(&sc, "events[1].t");
}

#[test]
fn refuses_unknown_event_param() {
    let mut sc = scenarios::builtin("cstr").unwrap();
    sc.events[0].event = PlantEvent::ScaleParam { param: "ca_f".into(), factor: 0.98 };
    refused(&sc, "events[0].param");
    let text = sc.validate().unwrap_err().to_string();
    assert!(text.contains("ca_f") && text.contains("caf, v, k0"), "{text}");
}

#[test]
fn refuses_nonfinite_event_value() {
    let mut sc = scenarios::builtin("cstr").unwrap();
    sc.events[0].event = PlantEvent::ScaleParam { param: "caf".into(), factor: f64::NAN };
    refused(&sc, "events[0].factor");
    let mut sc = gf();
    sc.events[0].event = PlantEvent::InputDisturbance { value: f64::INFINITY };
    refused(&sc, "events[0].value");
}

#[test]
fn refuses_event_that_makes_a_parameter_invalid() {
    let mut sc = scenarios::builtin("cstr").unwrap();
    sc.events[2].event = PlantEvent::SetParam { param: "tc".into(), value: -1.0 };
    refused(&sc, "events[2].tc");
}

#[test]
fn refuses_limits_min_not_below_max() {
    let mut sc = gf();
    sc.limits.u_min = Some(1.2);
    refused(&sc, "limits.u_min");
    let mut sc = gf();
    sc.limits.y_min = Some(2.0);
    refused(&sc, "limits.y_min");
    let mut sc = gf();
    sc.limits.du_min = Some(-0.5);
    sc.limits.du_max = Some(-0.5);
    // du_max < 0 is caught by the ordering rule first only if du_min >= du_max; here both apply.
    refused(&sc, "limits.du_min");
}

#[test]
fn refuses_nonfinite_limit() {
    let mut sc = gf();
    sc.limits.y_max = Some(f64::NAN);
    refused(&sc, "limits.y_max");
}

#[test]
fn refuses_positive_du_min() {
    let mut sc = gf();
    sc.limits.du_min = Some(0.1);
    refused(&sc, "limits.du_min");
}

#[test]
fn refuses_negative_du_max() {
    let mut sc = gf();
    sc.limits.du_min = None;
    sc.limits.du_max = Some(-0.1);
    refused(&sc, "limits.du_max");
}

#[test]
fn refuses_u_ss_outside_limits() {
    let mut sc = scenarios::builtin("cstr").unwrap();
    sc.u_ss = 120.0;
    refused(&sc, "u_ss");
    sc.u_ss = 79.0;
    refused(&sc, "u_ss");
    sc.u_ss = f64::NAN;
    refused(&sc, "u_ss");
}

#[test]
fn refuses_u_ss_without_steady_state() {
    let mut sc = scenarios::builtin("dcmotor").unwrap();
    sc.u_ss = 1.0;
    refused(&sc, "u_ss");
    assert!(sc.validate().unwrap_err().to_string().contains("integrating"));
}

#[test]
fn refuses_invalid_plant_parameters() {
    let mut sc = scenarios::builtin("dcmotor").unwrap();
    sc.plant = PlantSpec::DcMotor { k: 2.5, t: 0.0 };
    refused(&sc, "plant.t");
    sc.plant = PlantSpec::DcMotor { k: 0.0, t: 0.9 };
    refused(&sc, "plant.k");
    let mut sc = gf();
    sc.plant = PlantSpec::Gf { k: 1.0, b: -0.5 };
    refused(&sc, "plant.b");
    let mut sc = scenarios::builtin("gr").unwrap();
    sc.plant = PlantSpec::Gr { b: 1.0, t: -1.0, order: 3 };
    refused(&sc, "plant.t");
    sc.plant = PlantSpec::Gr { b: 1.0, t: 1.0, order: 1 };
    refused(&sc, "plant.order");
    sc.plant = PlantSpec::Gr { b: 1.0, t: 1.0, order: 4_000_000_000 };
    refused(&sc, "plant.order");
    let mut sc = scenarios::builtin("cstr").unwrap();
    if let PlantSpec::Cstr(p) = &mut sc.plant {
        p.v = 0.0;
    }
    refused(&sc, "plant.v");
    let mut sc = scenarios::builtin("cstr").unwrap();
    if let PlantSpec::Cstr(p) = &mut sc.plant {
        p.rtol = f64::NAN;
    }
    refused(&sc, "plant.rtol");
}

#[test]
fn refuses_unknown_time_unit() {
    let mut sc = gf();
    sc.time_unit = "h".into();
    refused(&sc, "time_unit");
}

#[test]
fn reference_before_first_setpoint_is_y0() {
    let mut sc = gf();
    assert_eq!(sc.reference_at(0, 0.3), 1.0);
    sc.setpoints.clear();
    assert_eq!(sc.reference_at(10, 0.3), 0.3);
    // Two setpoints on the same sample: the later one is in force.
    sc.setpoints = vec![SetpointStep { t: 1.0, r: 2.0 }, SetpointStep { t: 1.0, r: 3.0 }];
    assert_eq!(sc.reference_at(9, 0.0), 0.0);
    assert_eq!(sc.reference_at(10, 0.0), 3.0);
    assert_eq!(sc.sample_of(1.04), 10);
    assert_eq!(sc.sample_of(1.06), 11);
}

/// Exercise a parsed scenario's helpers (must not panic either).
fn exercise(sc: &Scenario) {
    let n = sc.n_samples();
    let _ = sc.reference_at(n.saturating_sub(1), 0.0);
    let _ = sc.event_schedule();
    let _ = sc.build();
}

const TOKENS: &[&str] = &[
    "",
    "-",
    "0",
    "1",
    "-1.0",
    "1e400",
    "nan",
    "inf",
    "-inf",
    "1e-300",
    "1e300",
    "=",
    "[",
    "]",
    "[[",
    "\n",
    "\"",
    "#",
    "order = 1",
    "order = 99999999",
    "kind = \"set_param\"",
    "param = \"zz\"",
    "model = \"gr\"",
    "t = 1e9",
    "[plant]",
    "[[events]]",
    "[controller.madrpc]",
    ".",
    ",",
    "{",
    "}",
    "'",
    "\\",
    "\u{feff}",
    "é",
];

fn mutate(src: &str, ops: &[(usize, usize, usize)]) -> String {
    let mut s = src.to_owned();
    for &(kind, pos, tok) in ops {
        let mut p = pos % (s.len() + 1);
        while !s.is_char_boundary(p) {
            p -= 1;
        }
        match kind % 4 {
            0 => s.truncate(p),
            1 => s.insert_str(p, TOKENS[tok % TOKENS.len()]),
            2 => {
                let mut e = (p + 1 + tok % 20).min(s.len());
                while !s.is_char_boundary(e) {
                    e += 1;
                }
                s.replace_range(p..e, "");
            }
            _ => {
                let mut e = (p + 1 + tok % 8).min(s.len());
                while !s.is_char_boundary(e) {
                    e += 1;
                }
                s.replace_range(p..e, TOKENS[tok % TOKENS.len()]);
            }
        }
    }
    s
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, .. ProptestConfig::default() })]

    #[test]
    fn random_strings_never_panic(text in any::<String>()) {
        if let Ok(sc) = scenarios::from_toml_str(&text, "fuzz") {
            exercise(&sc);
        }
    }

    #[test]
    fn tomlish_strings_never_panic(text in "([a-z_]{1,8} = (-?[0-9.e]{1,6}|\"[a-z_]{0,6}\"|true)\n|\\[[a-z.]{1,10}\\]\n|\\[\\[events\\]\\]\n){0,20}") {
        if let Ok(sc) = scenarios::from_toml_str(&text, "fuzz") {
            exercise(&sc);
        }
    }

    #[test]
    fn mutated_builtins_never_panic(
        which in 0usize..8,
        ops in proptest::collection::vec((0usize..4, any::<usize>(), any::<usize>()), 1..6),
    ) {
        let name = scenarios::builtin_names()[which];
        let text = mutate(scenarios::builtin_source(name).unwrap(), &ops);
        if let Ok(sc) = scenarios::from_toml_str(&text, "fuzz") {
            exercise(&sc);
        }
    }
}
