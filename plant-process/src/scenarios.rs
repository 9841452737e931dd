//! The built-in loop files (the paper's experiments, docs/method.md §7), embedded in the
//! binaries, and loading a loop file by built-in name or path with the plant's rules checked.

use shared_types::{Scenario, ScenarioError};

use crate::spec::LoopPlant;

/// The built-in scenarios: name and embedded TOML source.
const BUILTIN: &[(&str, &str)] = &[
    ("dcmotor", include_str!("../scenarios/dcmotor.toml")),
    ("dcmotor-uncertain", include_str!("../scenarios/dcmotor-uncertain.toml")),
    ("gf", include_str!("../scenarios/gf.toml")),
    ("gf-uncertain", include_str!("../scenarios/gf-uncertain.toml")),
    ("gf-uncertain-plus", include_str!("../scenarios/gf-uncertain-plus.toml")),
    ("gr", include_str!("../scenarios/gr.toml")),
    ("gr-uncertain", include_str!("../scenarios/gr-uncertain.toml")),
    ("cstr", include_str!("../scenarios/cstr.toml")),
];

const BUILTIN_NAMES: &[&str] = &["dcmotor", "dcmotor-uncertain", "gf", "gf-uncertain", "gf-uncertain-plus", "gr", "gr-uncertain", "cstr"];

/// Names of the built-in scenarios.
pub fn builtin_names() -> &'static [&'static str] {
    BUILTIN_NAMES
}

/// The embedded TOML source of a built-in scenario.
pub fn builtin_source(name: &str) -> Option<&'static str> {
    BUILTIN.iter().find(|(n, _)| *n == name).map(|(_, s)| *s)
}

fn unknown(name: &str) -> ScenarioError {
    ScenarioError::Unknown { name: name.to_owned(), known: BUILTIN_NAMES.join(", ") }
}

/// Parse TOML text and check the format's and the plant's rules.
pub fn from_toml_str(text: &str, origin: &str) -> Result<LoopPlant, ScenarioError> {
    let sc = Scenario::from_toml_str(text, origin)?;
    let plant = crate::spec::plant_spec(&sc, origin)?;
    Ok(LoopPlant { scenario: sc, plant })
}

/// A built-in scenario, parsed and checked.
pub fn builtin(name: &str) -> Result<LoopPlant, ScenarioError> {
    let src = builtin_source(name).ok_or_else(|| unknown(name))?;
    from_toml_str(src, &format!("builtin `{name}`"))
}

/// A built-in scenario by name, or else a loop file by path, parsed and checked.
pub fn load(name_or_path: &str) -> Result<LoopPlant, ScenarioError> {
    if builtin_source(name_or_path).is_some() {
        return builtin(name_or_path);
    }
    let path = std::path::Path::new(name_or_path);
    if !path.exists() && !name_or_path.contains(['/', '\\', '.']) {
        return Err(unknown(name_or_path));
    }
    let sc = Scenario::from_path(path)?;
    let plant = crate::spec::plant_spec(&sc, &path.display().to_string())?;
    Ok(LoopPlant { scenario: sc, plant })
}
