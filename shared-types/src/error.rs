//! Protocol errors: what a receiver found wrong with a message, with enough context to say what
//! differs.

use core::fmt;

/// Which wire struct a [`ProtocolError`] is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WireStruct {
    Header,
    Measurement,
    Actuation,
    PlantHello,
    ControllerHello,
}

impl WireStruct {
    /// The iceoryx2 type name of the struct.
    pub const fn type_name(self) -> &'static str {
        match self {
            WireStruct::Header => "madrpc::Header::v1",
            WireStruct::Measurement => "madrpc::Measurement::v1",
            WireStruct::Actuation => "madrpc::Actuation::v1",
            WireStruct::PlantHello => "madrpc::PlantHello::v1",
            WireStruct::ControllerHello => "madrpc::ControllerHello::v1",
        }
    }
}

impl fmt::Display for WireStruct {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.type_name())
    }
}

/// A message that must not be used. `Copy` and allocation-free, so a receiver can produce and
/// count them in its hot path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ProtocolError {
    /// Not a MADRPC message at all.
    BadMagic { wire: WireStruct, expected: u32, got: u32 },
    /// Another protocol version.
    BadVersion { wire: WireStruct, expected: u16, got: u16 },
    /// Same version, but built from a different wire layout.
    BadFingerprint { wire: WireStruct, expected: u64, got: u64 },
    /// The header's kind does not match the service's struct.
    WrongKind { wire: WireStruct, expected: u16, got: u16 },
    /// A message of another run (session).
    WrongSession { wire: WireStruct, expected: u64, got: u64 },
    /// NaN or infinite where a finite number is required.
    NonFinite { wire: WireStruct, field: &'static str, value: f64 },
    /// An integer/enum/flags field out of its domain.
    InvalidField { wire: WireStruct, field: &'static str, value: u64, rule: &'static str },
    /// A float field out of its domain.
    InvalidValue { wire: WireStruct, field: &'static str, value: f64, rule: &'static str },
}

impl ProtocolError {
    /// Short, stable name of the error kind (for counters and JSON reports).
    pub const fn kind_str(&self) -> &'static str {
        match self {
            ProtocolError::BadMagic { .. } => "bad_magic",
            ProtocolError::BadVersion { .. } => "bad_version",
            ProtocolError::BadFingerprint { .. } => "bad_fingerprint",
            ProtocolError::WrongKind { .. } => "wrong_kind",
            ProtocolError::WrongSession { .. } => "wrong_session",
            ProtocolError::NonFinite { .. } => "non_finite",
            ProtocolError::InvalidField { .. } => "invalid_field",
            ProtocolError::InvalidValue { .. } => "invalid_value",
        }
    }

    /// Whether the peer speaks another protocol (magic, version, fingerprint, kind): a
    /// configuration error, not a fault of one sample.
    pub const fn is_incompatible_peer(&self) -> bool {
        matches!(
            self,
            ProtocolError::BadMagic { .. }
                | ProtocolError::BadVersion { .. }
                | ProtocolError::BadFingerprint { .. }
                | ProtocolError::WrongKind { .. }
        )
    }
}

impl fmt::Display for ProtocolError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            ProtocolError::BadMagic { wire, expected, got } => write!(
                f,
                "{wire}: bad protocol magic: expected {expected:#010x} (\"MDRP\"), got {got:#010x} \
                 (not a MADRPC message)"
            ),
            ProtocolError::BadVersion { wire, expected, got } => write!(
                f,
                "{wire}: protocol version mismatch: expected {expected}, got {got} \
                 (rebuild both sides from the same shared-types)"
            ),
            ProtocolError::BadFingerprint { wire, expected, got } => write!(
                f,
                "{wire}: layout fingerprint mismatch: expected {expected:#018x}, got {got:#018x} \
                 (the peer was built from a different wire layout; rebuild both sides from the \
                 same shared-types)"
            ),
            ProtocolError::WrongKind { wire, expected, got } => {
                write!(f, "{wire}: wrong message kind in header: expected {expected}, got {got}")
            }
            ProtocolError::WrongSession { wire, expected, got } => write!(
                f,
                "{wire}: session mismatch: expected {expected:#018x}, got {got:#018x} \
                 (a message of another run)"
            ),
            ProtocolError::NonFinite { wire, field, value } => {
                write!(f, "{wire}: field `{field}` must be finite, got {value}")
            }
            ProtocolError::InvalidField { wire, field, value, rule } => {
                write!(f, "{wire}: field `{field}` = {value}: {rule}")
            }
            ProtocolError::InvalidValue { wire, field, value, rule } => {
                write!(f, "{wire}: field `{field}` = {value}: {rule}")
            }
        }
    }
}

impl std::error::Error for ProtocolError {}
