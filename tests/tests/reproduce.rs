//! `madrpc reproduce --quick` runs end to end and writes every row, file and figure.

use madrpc_cli::reproduce::{experiments, run, Options};

#[test]
fn quick_reproduce_writes_every_row_and_figure() {
    let out = std::env::temp_dir().join(format!("madrpc-reproduce-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = run(&Options { out: out.clone(), quick: true, progress: false }).unwrap();
    let exps = experiments();
    let n: usize = exps.iter().map(|e| e.1.len()).sum();
    assert_eq!(o.runs.len(), n);
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for (name, kinds) in &exps {
        for k in kinds {
            // The audit table has one row per run.
            let row = format!("| {name} | {} |", k.as_str());
            assert!(report.contains(&row), "report lacks the audit row {row}");
            // And the servo table one row per servo segment.
            assert!(report.contains(&format!(" | {} | ", k.as_str())), "{name} {}", k.as_str());
            let dir = out.join(name).join(k.as_str());
            assert!(dir.join("trace.csv").is_file() && dir.join("metrics.json").is_file(), "{}", dir.display());
        }
    }
    for section in [
        "## Servo performance",
        "## Regulatory performance",
        "## Constraint audit",
        "## Rejector check",
        "## Stability check",
        "## CSTR: our linearisation",
        "## Parameters and defaults",
    ] {
        assert!(report.contains(section), "missing {section}");
    }
    // Every parameter block is real TOML with the loop file's tables, and the report names the
    // default QP backend.
    let blocks: Vec<&str> = report.split("```toml\n").skip(1).map(|b| b.split("```").next().unwrap()).collect();
    assert_eq!(blocks.len(), exps.len(), "one parameter block per scenario");
    for b in &blocks {
        let t: toml::Table = toml::from_str(b).unwrap_or_else(|e| panic!("not TOML: {e}\n{b}"));
        assert!(t["plant"]["model"].is_str() && t["controller"].is_table(), "{b}");
    }
    assert!(report.contains("default `active_set`"), "report names the default backend");
    let all: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let arr = all.as_array().unwrap();
    assert_eq!(arr.len(), n);
    assert!(arr.iter().all(|m| m["segments"].is_array() && m["audit"].is_object() && m["controller"].is_string()));
    // Same schema as `madrpc sim`'s metrics.json.
    let one: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("gf").join("ofmpc").join("metrics.json")).unwrap()).unwrap();
    assert_eq!(arr.iter().find(|m| m["scenario"] == "gf" && m["controller"] == "ofmpc").unwrap(), &one);
    // One figure per scenario, the CSTR's zoom panels, the two rejector checks, the stability
    // check, the CSTR open loop; each as PNG and as SVG.
    let png: Vec<_> = o.figures.iter().filter(|f| f.extension().is_some_and(|e| e == "png")).collect();
    assert_eq!(png.len(), exps.len() + 1 + 4, "{:?}", o.figures);
    assert_eq!(o.figures.len(), 2 * png.len());
    for f in png {
        let bytes = std::fs::read(f).unwrap();
        assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 5000, "{}", f.display());
        let svg = std::fs::read_to_string(f.with_extension("svg")).unwrap();
        assert!(svg.contains("<svg") && svg.contains("</svg>") && svg.contains("<text"), "{}", f.display());
    }
    // Units from the loop file in the axis labels.
    let cstr = std::fs::read_to_string(out.join("fig-cstr.svg")).unwrap();
    assert!(cstr.contains("mol/L") && cstr.contains("L/min") && cstr.contains("t [min]"));
    // The OF-MPC variants side by side.
    assert!(report.contains("## OF-MPC: the design choices side by side"));
    for v in madrpc_cli::reproduce::variants::VARIANTS {
        assert!(report.contains(&format!("| {} | ", v.name)), "report lacks the variant {}", v.name);
    }
    let _ = std::fs::remove_dir_all(&out);
}
