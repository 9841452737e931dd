//! `madrpc sim` as a user runs it: files written, their formats, and clear refusals.

use std::path::PathBuf;
use std::process::Command;

fn madrpc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_madrpc"))
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("madrpc-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn sim_writes_trace_and_metrics() {
    let out = temp_dir("sim");
    let o = madrpc().args(["sim", "--scenario", "gf", "--out"]).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("servo") && stdout.contains("regulatory"), "{stdout}");

    let csv = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    for col in ["t", "r", "y", "u", "u0", "xh1", "xh2", "xh3", "path"] {
        assert!(header.contains(&col), "missing column {col}");
    }
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // gf runs to 30 s at Ts = 0.1: round(30/0.1) + 1 samples.
    assert_eq!(rows.len(), 301);
    let path_col = header.iter().position(|c| *c == "path").unwrap();
    let u_col = header.iter().position(|c| *c == "u").unwrap();
    for r in &rows {
        assert_eq!(r.len(), header.len());
        assert!(["optimal", "slack_fallback", "warm_point", "hold"].contains(&r[path_col]));
        let u: f64 = r[u_col].parse().unwrap();
        assert!(u.abs() <= 1.2 + 1e-9);
    }

    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["scenario"], "gf");
    assert_eq!(m["controller"], "madrpc");
    let segs = m["segments"].as_array().unwrap();
    assert_eq!(segs[0]["kind"], "servo");
    for key in ["t_start", "t_end", "r_from", "r_to", "t98", "os_pct", "us", "tv"] {
        assert!(segs[0].get(key).is_some(), "servo segment lacks {key}");
    }
    assert_eq!(segs[1]["kind"], "regulatory");
    for key in ["t_start", "t_end", "md_pct", "itae", "tv"] {
        assert!(segs[1].get(key).is_some(), "regulatory window lacks {key}");
    }
    for key in ["u_violation_max", "du_violation_max", "y_violation_max", "guard_clamps", "slack_fallbacks", "warm_point_uses", "hold_uses"]
    {
        assert!(m["audit"].get(key).is_some(), "audit lacks {key}");
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn trace_values_round_trip_at_full_precision() {
    let out = temp_dir("precision");
    let o = madrpc().args(["sim", "--scenario", "dcmotor", "--out"]).arg(&out).output().unwrap();
    assert!(o.status.success());
    let csv = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let row: Vec<&str> = csv.lines().nth(50).unwrap().split(',').collect();
    let y: f64 = row[2].parse().unwrap();
    assert_eq!(y.to_string(), row[2], "printed value must be the shortest round-trip representation");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn an_invalid_configuration_is_refused_naming_the_field() {
    let dir = temp_dir("invalid");
    std::fs::create_dir_all(&dir).unwrap();
    let text = plant_process::scenarios::builtin_source("dcmotor").unwrap().replace("p = 40", "p = 5");
    assert!(text.contains("p = 5"), "test assumes the dcmotor file says p = 40");
    let file = dir.join("bad.toml");
    std::fs::write(&file, text).unwrap();
    let o = madrpc().args(["sim", "--scenario"]).arg(&file).arg("--out").arg(dir.join("out")).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("controller.madrpc.p") && err.contains("p >= c"), "{err}");
    assert!(!dir.join("out").join("trace.csv").exists(), "nothing may be written for a refused configuration");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_unknown_scenario_lists_the_built_in_ones() {
    let o = madrpc().args(["sim", "--scenario", "no-such-scenario"]).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("dcmotor") && err.contains("cstr"), "{err}");
}
