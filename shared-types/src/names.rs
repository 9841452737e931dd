//! Loop names and the service names derived from them.

use core::fmt;

/// Longest accepted loop name.
pub const MAX_LOOP_NAME_LEN: usize = 64;

/// Why a loop name was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoopNameError {
    pub name: String,
    pub rule: &'static str,
}

impl fmt::Display for LoopNameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "invalid loop name {:?}: {}", self.name, self.rule)
    }
}

impl std::error::Error for LoopNameError {}

/// Check a loop name: 1..=64 characters of `[A-Za-z0-9_-]`, starting with a letter or digit (no
/// `/`, so that it is exactly one segment of the service names).
pub fn validate_loop_name(name: &str) -> Result<(), LoopNameError> {
    let err = |rule| Err(LoopNameError { name: name.to_owned(), rule });
    if name.is_empty() {
        return err("must not be empty");
    }
    if name.len() > MAX_LOOP_NAME_LEN {
        return err("longer than 64 characters");
    }
    if !name.as_bytes()[0].is_ascii_alphanumeric() {
        return err("must start with an ASCII letter or digit");
    }
    if !name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-') {
        return err("only ASCII letters, digits, `_` and `-` are allowed");
    }
    Ok(())
}

/// A validated loop name.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct LoopName(String);

impl LoopName {
    pub fn new(name: &str) -> Result<LoopName, LoopNameError> {
        validate_loop_name(name)?;
        Ok(LoopName(name.to_owned()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The names of every service of this loop.
    pub fn services(&self) -> ServiceNames {
        ServiceNames::of(self)
    }
}

impl fmt::Display for LoopName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl core::str::FromStr for LoopName {
    type Err = LoopNameError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        LoopName::new(s)
    }
}

/// Default loop name.
pub const DEFAULT_LOOP_NAME: &str = "default";

/// The iceoryx2 service names of one loop.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// `madrpc/<loop>/hello` — [`crate::PlantHello`], plant → controller.
    pub plant_hello: String,
    /// `madrpc/<loop>/controller_hello` — [`crate::ControllerHello`], controller → plant.
    pub controller_hello: String,
    /// `madrpc/<loop>/measurement` — [`crate::Measurement`], plant → controller.
    pub measurement: String,
    /// `madrpc/<loop>/actuation` — [`crate::Actuation`], controller → plant.
    pub actuation: String,
    /// `madrpc/<loop>/measurement_event` — event service, notified by the plant after every
    /// hello and measurement.
    pub measurement_event: String,
    /// `madrpc/<loop>/actuation_event` — event service, notified by the controller after every
    /// controller hello and actuation.
    pub actuation_event: String,
    /// `madrpc/<loop>/command` — request-response, [`crate::CommandRequest`] → [`crate::CommandReply`]:
    /// live commands to the controller (docs/protocol.md §11).
    pub command: String,
}

impl ServiceNames {
    pub fn of(loop_name: &LoopName) -> ServiceNames {
        let p = |s: &str| format!("madrpc/{}/{s}", loop_name.as_str());
        ServiceNames {
            plant_hello: p("hello"),
            controller_hello: p("controller_hello"),
            measurement: p("measurement"),
            actuation: p("actuation"),
            measurement_event: p("measurement_event"),
            actuation_event: p("actuation_event"),
            command: p("command"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loop_names() {
        for ok in ["default", "dc-motor_1", "A", "0abc"] {
            assert!(validate_loop_name(ok).is_ok(), "{ok}");
        }
        for bad in ["", "-x", "_x", "a/b", "a b", "é", &"x".repeat(65)] {
            let e = validate_loop_name(bad).unwrap_err();
            assert!(e.to_string().contains("invalid loop name"), "{e}");
        }
        let n = LoopName::new("gf").unwrap().services();
        assert_eq!(n.measurement, "madrpc/gf/measurement");
        assert_eq!(n.actuation, "madrpc/gf/actuation");
        assert_eq!(n.plant_hello, "madrpc/gf/hello");
        assert_eq!(n.controller_hello, "madrpc/gf/controller_hello");
        assert_eq!(n.measurement_event, "madrpc/gf/measurement_event");
        assert_eq!(n.actuation_event, "madrpc/gf/actuation_event");
        assert_eq!(n.command, "madrpc/gf/command");
    }
}
