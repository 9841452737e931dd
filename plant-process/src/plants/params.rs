//! Named scalar parameters with validity rules, shared by every plant.

use shared_types::PlantError;

/// Validity rule of a plant parameter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    /// Any finite value.
    Finite,
    /// Finite and `> 0` (time constants, volumes, tolerances, absolute temperatures…).
    Positive,
    /// Finite and `>= 0`.
    NonNegative,
    /// Finite and `!= 0` (gains).
    NonZero,
}

impl Rule {
    /// The rule as text, for error messages.
    pub fn text(self) -> &'static str {
        match self {
            Rule::Finite => "must be finite",
            Rule::Positive => "must be finite and > 0",
            Rule::NonNegative => "must be finite and >= 0",
            Rule::NonZero => "must be finite and != 0",
        }
    }

    /// Whether `v` satisfies the rule.
    pub fn holds(self, v: f64) -> bool {
        v.is_finite()
            && match self {
                Rule::Finite => true,
                Rule::Positive => v > 0.0,
                Rule::NonNegative => v >= 0.0,
                Rule::NonZero => v != 0.0,
            }
    }
}

/// A named parameter and its rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParamDef {
    pub name: &'static str,
    pub rule: Rule,
}

/// Shorthand constructor for tables of [`ParamDef`].
pub const fn def(name: &'static str, rule: Rule) -> ParamDef {
    ParamDef { name, rule }
}

/// Comma-separated parameter names, for [`PlantError::UnknownParam`].
pub fn known_list(defs: &[ParamDef]) -> String {
    if defs.is_empty() {
        return "none".to_owned();
    }
    defs.iter().map(|d| d.name).collect::<Vec<_>>().join(", ")
}

/// Index of `param` in `defs`, or [`PlantError::UnknownParam`].
pub fn index_of(model: &'static str, defs: &[ParamDef], param: &str) -> Result<usize, PlantError> {
    defs.iter().position(|d| d.name == param).ok_or_else(|| PlantError::UnknownParam {
        model,
        param: param.to_owned(),
        known: known_list(defs),
    })
}

/// Check `value` against the rule of `defs[i]`.
pub fn check(model: &'static str, d: &ParamDef, value: f64) -> Result<(), PlantError> {
    if d.rule.holds(value) {
        Ok(())
    } else {
        Err(PlantError::InvalidParam { model, param: d.name.to_owned(), value, rule: d.rule.text() })
    }
}

/// Check every value of a parameter vector (same order as `defs`).
pub fn check_all(model: &'static str, defs: &[ParamDef], values: &[f64]) -> Result<(), PlantError> {
    defs.iter().zip(values).try_for_each(|(d, &v)| check(model, d, v))
}

/// The new value of a parameter under a `SetParam`/`ScaleParam` event; refuses a non-finite factor.
pub fn new_value(model: &'static str, d: &ParamDef, old: f64, event: &shared_types::PlantEvent) -> Result<f64, PlantError> {
    use shared_types::PlantEvent;
    let v = match event {
        PlantEvent::SetParam { value, .. } => *value,
        PlantEvent::ScaleParam { factor, .. } => {
            if !factor.is_finite() {
                return Err(PlantError::InvalidParam {
                    model,
                    param: d.name.to_owned(),
                    value: *factor,
                    rule: "scale factor must be finite",
                });
            }
            old * factor
        }
        PlantEvent::InputDisturbance { .. } | PlantEvent::Marker { .. } => old,
    };
    check(model, d, v)?;
    Ok(v)
}

/// Refuse a non-finite input disturbance.
pub fn check_disturbance(model: &'static str, value: f64) -> Result<(), PlantError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(PlantError::InvalidParam { model, param: "input_disturbance".to_owned(), value, rule: "must be finite" })
    }
}
