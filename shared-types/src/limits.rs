//! The loop's limits: the actuator's hard limits (magnitude, rate) and the soft output limits,
//! their validation (docs/method.md §2) and their numeric form. Every rule about limits lives
//! here, used by the loop file, the controller's configuration and the plant's actuator.

/// Hard limits of the actuator and the (soft) output limits; an absent limit is infinite and,
/// in the controller's QP, adds no row.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// Lowest input the actuator accepts.
    pub u_min: Option<f64>,
    /// Highest input the actuator accepts.
    pub u_max: Option<f64>,
    /// Largest decrease of the input per sample (`<= 0`).
    pub du_min: Option<f64>,
    /// Largest increase of the input per sample (`>= 0`).
    pub du_max: Option<f64>,
    /// Lowest output wanted (softened by a slack in the QP).
    pub y_min: Option<f64>,
    /// Highest output wanted (softened by a slack in the QP).
    pub y_max: Option<f64>,
}

/// A limit that breaks a rule: the key (`limits.u_min`, `u_ss`), its value and the rule.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{field}` = {value}: {rule}")]
pub struct LimitError {
    /// The key, as written in a loop file (`limits.du_min`, `u_ss`).
    pub field: String,
    /// The refused value, printed readably.
    pub value: String,
    /// The rule it breaks.
    pub rule: String,
}

fn err(field: &str, value: f64, rule: String) -> LimitError {
    LimitError { field: field.to_owned(), value: crate::number::readable(value), rule }
}

/// The limits as numbers, an absent limit as `±inf`: what the QP rows, the warm point, the guard
/// and the plant's clamp compare against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub u_min: f64,
    pub u_max: f64,
    pub du_min: f64,
    pub du_max: f64,
    pub y_min: f64,
    pub y_max: f64,
}

impl Bounds {
    /// `u` clamped to the magnitude limits and to the rate limits around `prev`; the rate limit
    /// wins where the two disagree only if `prev` itself is outside the magnitude limits (it
    /// never is for an input that went through this clamp).
    pub fn clamp_input(&self, u: f64, prev: f64) -> f64 {
        let lo = self.u_min.max(prev + self.du_min);
        let hi = self.u_max.min(prev + self.du_max);
        u.max(lo).min(hi)
    }
}

impl Limits {
    /// The limits as numbers, absent ones infinite.
    pub fn bounds(&self) -> Bounds {
        Bounds {
            u_min: self.u_min.unwrap_or(f64::NEG_INFINITY),
            u_max: self.u_max.unwrap_or(f64::INFINITY),
            du_min: self.du_min.unwrap_or(f64::NEG_INFINITY),
            du_max: self.du_max.unwrap_or(f64::INFINITY),
            y_min: self.y_min.unwrap_or(f64::NEG_INFINITY),
            y_max: self.y_max.unwrap_or(f64::INFINITY),
        }
    }

    /// The rules of docs/method.md §2: every limit given is finite, `min < max` for each pair,
    /// and `du_min <= 0 <= du_max` (holding the input must always be allowed: that is what
    /// makes the hold plan feasible).
    pub fn validate(&self) -> Result<(), LimitError> {
        for (field, v) in [
            ("limits.u_min", self.u_min),
            ("limits.u_max", self.u_max),
            ("limits.du_min", self.du_min),
            ("limits.du_max", self.du_max),
            ("limits.y_min", self.y_min),
            ("limits.y_max", self.y_max),
        ] {
            if let Some(v) = v {
                if !v.is_finite() {
                    return Err(err(field, v, "must be finite (omit the key for no limit)".to_owned()));
                }
            }
        }
        for (lo_name, lo, hi_name, hi) in [
            ("limits.u_min", self.u_min, "limits.u_max", self.u_max),
            ("limits.du_min", self.du_min, "limits.du_max", self.du_max),
            ("limits.y_min", self.y_min, "limits.y_max", self.y_max),
        ] {
            if let (Some(lo), Some(hi)) = (lo, hi) {
                if lo >= hi {
                    return Err(err(lo_name, lo, format!("must be < {hi_name} = {}", crate::number::readable(hi))));
                }
            }
        }
        if let Some(v) = self.du_min {
            if v > 0.0 {
                return Err(err("limits.du_min", v, "must be <= 0 (holding the input must be allowed)".to_owned()));
            }
        }
        if let Some(v) = self.du_max {
            if v < 0.0 {
                return Err(err("limits.du_max", v, "must be >= 0 (holding the input must be allowed)".to_owned()));
            }
        }
        Ok(())
    }

    /// The initial input `u_ss` (the input applied before the first sample) is finite and within
    /// `[u_min, u_max]`.
    pub fn validate_initial_input(&self, u_ss: f64) -> Result<(), LimitError> {
        if !u_ss.is_finite() {
            return Err(err("u_ss", u_ss, "must be finite".to_owned()));
        }
        if let Some(lo) = self.u_min {
            if u_ss < lo {
                return Err(err("u_ss", u_ss, format!("initial input must be >= limits.u_min = {}", crate::number::readable(lo))));
            }
        }
        if let Some(hi) = self.u_max {
            if u_ss > hi {
                return Err(err("u_ss", u_ss, format!("initial input must be <= limits.u_max = {}", crate::number::readable(hi))));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn motor() -> Limits {
        Limits { u_min: Some(-24.0), u_max: Some(24.0), du_min: Some(-5.0), du_max: Some(5.0), y_min: None, y_max: None }
    }

    #[test]
    fn each_rule_names_its_key() {
        assert!(motor().validate().is_ok());
        let refused = |l: Limits, field: &str| assert_eq!(l.validate().unwrap_err().field, field);
        refused(Limits { u_min: Some(f64::NAN), ..motor() }, "limits.u_min");
        refused(Limits { y_max: Some(f64::INFINITY), ..motor() }, "limits.y_max");
        refused(Limits { u_min: Some(30.0), ..motor() }, "limits.u_min");
        refused(Limits { du_min: Some(0.5), ..motor() }, "limits.du_min");
        refused(Limits { du_max: Some(-0.5), du_min: Some(-1.0), ..motor() }, "limits.du_max");
        refused(Limits { y_min: Some(2.0), y_max: Some(1.0), ..motor() }, "limits.y_min");
        assert_eq!(motor().validate_initial_input(25.0).unwrap_err().field, "u_ss");
        assert_eq!(motor().validate_initial_input(-25.0).unwrap_err().field, "u_ss");
        assert_eq!(motor().validate_initial_input(f64::NAN).unwrap_err().field, "u_ss");
        assert!(motor().validate_initial_input(24.0).is_ok());
    }

    #[test]
    fn absent_limits_are_infinite_and_the_clamp_holds_both_kinds() {
        let b = Limits::default().bounds();
        assert_eq!((b.u_min, b.u_max, b.du_min, b.du_max), (f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY));
        assert_eq!(b.clamp_input(1e300, 0.0), 1e300);
        let b = motor().bounds();
        assert_eq!(b.clamp_input(30.0, 22.0), 24.0);
        assert_eq!(b.clamp_input(30.0, 10.0), 15.0);
        assert_eq!(b.clamp_input(-30.0, -10.0), -15.0);
        assert_eq!(b.clamp_input(3.0, 1.0), 3.0);
    }
}
