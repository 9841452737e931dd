//! The wire structs of the MADRPC sample protocol, their layout descriptions and the layout
//! fingerprint.
//!
//! Every struct is `#[repr(C)]`, 8-byte aligned, has no implicit padding (explicit `_reserved`
//! fields instead) and is checked at compile time: size, alignment and the offset of every field.
//! All integers and floats are in the native byte order of the machine (both processes run on
//! one host; little-endian on x86_64 and aarch64-linux). `f64` is IEEE 754 binary64.
//!
//! See `docs/protocol.md` for the semantics of every field.

use core::mem::{align_of, offset_of, size_of};
use iceoryx2::prelude::ZeroCopySend;

use crate::error::{ProtocolError, WireStruct};

/// Protocol magic: the bytes `M D R P` in memory order (`0x5052444D` as a native little-endian
/// `u32`).
pub const PROTOCOL_MAGIC: u32 = u32::from_le_bytes(*b"MDRP");

/// Protocol version; bumped on any change of layout or semantics. Part of every type name
/// (`madrpc::<Struct>::v<VERSION>`).
pub const PROTOCOL_VERSION: u16 = 1;

/// Length of the fixed-size, NUL-padded UTF-8 name fields (`model`, `controller`).
pub const NAME_LEN: usize = 32;
/// Length of the fixed-size, NUL-padded UTF-8 scenario name field.
pub const SCENARIO_NAME_LEN: usize = 64;

/// Message kind carried in [`Header::kind`] (one per wire struct).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u16)]
pub enum MessageKind {
    PlantHello = 1,
    ControllerHello = 2,
    Measurement = 3,
    Actuation = 4,
}

impl MessageKind {
    /// Inverse of the discriminant.
    pub const fn from_u16(v: u16) -> Option<MessageKind> {
        match v {
            1 => Some(MessageKind::PlantHello),
            2 => Some(MessageKind::ControllerHello),
            3 => Some(MessageKind::Measurement),
            4 => Some(MessageKind::Actuation),
            _ => None,
        }
    }

    /// The wire struct this kind denotes.
    pub const fn wire_struct(self) -> WireStruct {
        match self {
            MessageKind::PlantHello => WireStruct::PlantHello,
            MessageKind::ControllerHello => WireStruct::ControllerHello,
            MessageKind::Measurement => WireStruct::Measurement,
            MessageKind::Actuation => WireStruct::Actuation,
        }
    }
}

/// Timing mode of a run (carried in [`PlantHello::mode`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Mode {
    /// The plant advances only when the actuation answering the current sample has arrived
    /// (deterministic, as fast as both sides can go).
    Lockstep = 0,
    /// The plant advances on its own clock every `Ts_wall`; a missing answer holds the input.
    Realtime = 1,
}

impl Mode {
    pub const fn from_u32(v: u32) -> Option<Mode> {
        match v {
            0 => Some(Mode::Lockstep),
            1 => Some(Mode::Realtime),
            _ => None,
        }
    }
    pub const fn as_str(self) -> &'static str {
        match self {
            Mode::Lockstep => "lockstep",
            Mode::Realtime => "realtime",
        }
    }
}

impl core::str::FromStr for Mode {
    type Err = String;
    /// `lockstep` or `realtime`: the one parser of both command lines.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "lockstep" => Ok(Mode::Lockstep),
            "realtime" => Ok(Mode::Realtime),
            _ => Err(format!("unknown mode {s:?} (expected `lockstep` or `realtime`)")),
        }
    }
}

/// Where the `u_applied` of a [`Measurement`] came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum InputSource {
    /// Sample 0: the steady-state input `u_ss` applied before the first sample.
    Initial = 0,
    /// The controller's actuation answering the previous sample (after the plant's own clamp to
    /// the hard limits; see [`measurement_flags::CLAMPED`]).
    Controller = 1,
    /// No valid actuation arrived by the deadline: the previously applied input was held.
    Held = 2,
    /// The actuator watchdog is active: the input ramps towards the safe input.
    Watchdog = 3,
}

impl InputSource {
    pub const fn from_u32(v: u32) -> Option<InputSource> {
        match v {
            0 => Some(InputSource::Initial),
            1 => Some(InputSource::Controller),
            2 => Some(InputSource::Held),
            3 => Some(InputSource::Watchdog),
            _ => None,
        }
    }
    pub const fn as_str(self) -> &'static str {
        match self {
            InputSource::Initial => "initial",
            InputSource::Controller => "controller",
            InputSource::Held => "held",
            InputSource::Watchdog => "watchdog",
        }
    }
}

/// Bits of [`Measurement::flags`].
pub mod measurement_flags {
    /// The actuation answering the previous sample did not arrive (valid) by its deadline
    /// (realtime mode): `u_applied` is not the controller's.
    pub const DEADLINE_MISS: u32 = 1 << 0;
    /// The actuator watchdog is active (`u_applied_source == Watchdog`).
    pub const WATCHDOG_ACTIVE: u32 = 1 << 1;
    /// The plant clamped the controller's input to the hard limits (magnitude or rate).
    pub const CLAMPED: u32 = 1 << 2;
    /// Final measurement of the run: do not answer it. `seq` is `n_samples`.
    pub const END_OF_RUN: u32 = 1 << 3;
    /// The run was stopped early (signal or give-up); set together with `END_OF_RUN`.
    pub const INTERRUPTED: u32 = 1 << 4;
    /// A scenario event (disturbance, parameter change) took effect at this sample.
    pub const EVENT_APPLIED: u32 = 1 << 5;
    /// Realtime: the plant itself published this measurement more than `Ts_wall / 4` after its
    /// schedule instant `t0 + k Ts_wall` (plant-side overrun).
    pub const PLANT_LATE: u32 = 1 << 6;
    /// Every defined bit; the others are reserved and must be 0.
    pub const ALL: u32 = (1 << 7) - 1;
}

/// Bits of [`Actuation::flags`].
pub mod actuation_flags {
    /// The controller rejected the measurement it answers (NaN, implausible, …) and holds.
    pub const MEASUREMENT_REJECTED: u32 = 1 << 0;
    /// The controller is shutting down; this is its last actuation.
    pub const CONTROLLER_STOPPING: u32 = 1 << 1;
    /// Every defined bit; the others are reserved and must be 0.
    pub const ALL: u32 = (1 << 2) - 1;
}

/// Number of `StepPath` discriminants (`controller::control::StepPath`, `repr(u8)`, 0..=6):
/// optimal, slack_fallback, warm_point, hold, law, rejected_sample, plant_lost.
pub const STEP_PATH_NAMES: [&str; 7] = ["optimal", "slack_fallback", "warm_point", "hold", "law", "rejected_sample", "plant_lost"];

/// Common header of every wire struct (40 bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("madrpc::Header::v1")]
#[repr(C)]
pub struct Header {
    /// [`PROTOCOL_MAGIC`].
    pub magic: u32,
    /// [`PROTOCOL_VERSION`].
    pub version: u16,
    /// [`MessageKind`] discriminant.
    pub kind: u16,
    /// [`LAYOUT_FINGERPRINT`].
    pub fingerprint: u64,
    /// Session (loop run) id chosen by the plant, announced in the [`PlantHello`]; every message of
    /// a run carries it.
    pub session: u64,
    /// Sequence number (see the document: measurement `seq = k`, actuation `seq` = the
    /// controller's own counter).
    pub seq: u64,
    /// The sender's `CLOCK_MONOTONIC` in ns when the message was written (same clock in every
    /// process of the host).
    pub stamp_ns: u64,
}

impl Header {
    /// A header of this build's protocol.
    pub const fn new(kind: MessageKind, session: u64, seq: u64, stamp_ns: u64) -> Header {
        Header {
            magic: PROTOCOL_MAGIC,
            version: PROTOCOL_VERSION,
            kind: kind as u16,
            fingerprint: LAYOUT_FINGERPRINT,
            session,
            seq,
            stamp_ns,
        }
    }

    /// Check magic, version, fingerprint and kind (in this order).
    pub fn check(&self, expected: MessageKind) -> Result<(), ProtocolError> {
        let s = expected.wire_struct();
        if self.magic != PROTOCOL_MAGIC {
            return Err(ProtocolError::BadMagic { wire: s, expected: PROTOCOL_MAGIC, got: self.magic });
        }
        if self.version != PROTOCOL_VERSION {
            return Err(ProtocolError::BadVersion { wire: s, expected: PROTOCOL_VERSION, got: self.version });
        }
        if self.fingerprint != LAYOUT_FINGERPRINT {
            return Err(ProtocolError::BadFingerprint { wire: s, expected: LAYOUT_FINGERPRINT, got: self.fingerprint });
        }
        if self.kind != expected as u16 {
            return Err(ProtocolError::WrongKind { wire: s, expected: expected as u16, got: self.kind });
        }
        Ok(())
    }

    /// Check the session id.
    pub fn check_session(&self, expected: MessageKind, session: u64) -> Result<(), ProtocolError> {
        if self.session != session {
            return Err(ProtocolError::WrongSession { wire: expected.wire_struct(), expected: session, got: self.session });
        }
        Ok(())
    }
}

/// Plant → controller, one per sample `k` (72 bytes).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("madrpc::Measurement::v1")]
#[repr(C)]
pub struct Measurement {
    /// `kind = Measurement`, `seq = k`, `stamp_ns` = plant's publish time.
    pub header: Header,
    /// Measured output `y_k` (plant units).
    pub y: f64,
    /// The input the plant actually applied over `[k-1, k)` (`u_ss` for `k = 0`).
    pub u_applied: f64,
    /// Realtime: `CLOCK_MONOTONIC` ns by which the actuation answering `k` must have arrived
    /// (the plant advances then). Lockstep: 0 (no deadline).
    pub deadline_ns: u64,
    /// [`InputSource`] of `u_applied`.
    pub u_applied_source: u32,
    /// [`measurement_flags`].
    pub flags: u32,
}

/// Controller → plant, one per measurement answered (80 bytes).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("madrpc::Actuation::v1")]
#[repr(C)]
pub struct Actuation {
    /// `kind = Actuation`, `session` = the plant's session, `seq` = the controller's own counter
    /// (0, 1, 2, … per actuation sent), `stamp_ns` = controller's publish time.
    pub header: Header,
    /// `seq` of the measurement this answers (`k`).
    pub answers_seq: u64,
    /// Input to apply over `[k, k+1)`.
    pub u: f64,
    /// Controller's `CLOCK_MONOTONIC` ns when it received measurement `k` (receive-to-send
    /// latency = `header.stamp_ns - recv_ns`).
    pub recv_ns: u64,
    /// Time spent in the control step (ns).
    pub compute_ns: u64,
    /// `StepPath` discriminant of the step (see [`STEP_PATH_NAMES`]).
    pub path: u8,
    /// Must be 0.
    pub _reserved0: [u8; 3],
    /// [`actuation_flags`].
    pub flags: u32,
}

/// Plant → controller, once per run on the hello service (history 1, so a late controller still
/// gets it) (224 bytes).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("madrpc::PlantHello::v1")]
#[repr(C)]
pub struct PlantHello {
    /// `kind = PlantHello`, `session` = the run's session id, `seq = 0`.
    pub header: Header,
    /// Sample time `Ts` in plant time units (`s` or `min`).
    pub ts: f64,
    /// Realtime: wall-clock sample period in ns. Lockstep: 0.
    pub ts_wall_ns: u64,
    /// Number of samples the controller will be asked to answer (`k = 0 .. n_samples-1`).
    pub n_samples: u64,
    /// Hard actuator limits; `-inf` / `+inf` = absent.
    pub u_min: f64,
    pub u_max: f64,
    pub du_min: f64,
    pub du_max: f64,
    /// Input applied before the first sample (the plant starts in steady state under it).
    pub u_ss: f64,
    /// Output at sample 0 (before any event of sample 0 takes effect).
    pub y0: f64,
    /// Input the watchdog ramps to.
    pub safe_input: f64,
    /// [`Mode`].
    pub mode: u32,
    /// Consecutive missing actuations that trigger the watchdog (0 = disabled).
    pub watchdog_misses: u32,
    /// Plant model name, UTF-8, NUL-padded.
    pub model: [u8; NAME_LEN],
    /// Scenario name, UTF-8, NUL-padded (truncated at a char boundary if longer).
    pub scenario: [u8; SCENARIO_NAME_LEN],
}

/// Controller → plant, once per run on the controller-hello service (history 1): "I am
/// subscribed and will answer session `header.session`" (80 bytes).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("madrpc::ControllerHello::v1")]
#[repr(C)]
pub struct ControllerHello {
    /// `kind = ControllerHello`, `session` = the plant's session it answers, `seq = 0`.
    pub header: Header,
    /// Process id of the controller.
    pub pid: u32,
    /// The controller's wake-up strategy (0 = spin, 1 = event), informational.
    pub wait: u32,
    /// Controller name (`madrpc`, `ladrc`, …), UTF-8, NUL-padded.
    pub controller: [u8; NAME_LEN],
}

// ---------------------------------------------------------------------------------------------
// Layout descriptions and the fingerprint
// ---------------------------------------------------------------------------------------------

/// One field of a wire struct.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldLayout {
    pub name: &'static str,
    /// The Rust type as written (`u64`, `f64`, `[u8; 32]`, `Header`).
    pub ty: &'static str,
    pub offset: usize,
    pub size: usize,
}

/// The layout of one wire struct.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StructLayout {
    /// The iceoryx2 type name (`madrpc::Measurement::v1`).
    pub type_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: &'static [FieldLayout],
}

macro_rules! layout {
    ($s:ty, $type_name:literal, { $($f:ident : $t:ty),* $(,)? }) => {{
        // The field list must name the struct's fields with their declared types.
        const _: () = {
            $( let _: fn(&$s) -> &$t = |x: &$s| &x.$f; )*
        };
        StructLayout {
            type_name: $type_name,
            size: size_of::<$s>(),
            align: align_of::<$s>(),
            fields: &[ $( FieldLayout {
                name: stringify!($f),
                ty: stringify!($t),
                offset: offset_of!($s, $f),
                size: size_of::<$t>(),
            } ),* ],
        }
    }};
}

pub const HEADER_LAYOUT: StructLayout = layout!(Header, "madrpc::Header::v1", {
    magic: u32, version: u16, kind: u16, fingerprint: u64, session: u64, seq: u64, stamp_ns: u64,
});

pub const MEASUREMENT_LAYOUT: StructLayout = layout!(Measurement, "madrpc::Measurement::v1", {
    header: Header, y: f64, u_applied: f64, deadline_ns: u64, u_applied_source: u32, flags: u32,
});

pub const ACTUATION_LAYOUT: StructLayout = layout!(Actuation, "madrpc::Actuation::v1", {
    header: Header, answers_seq: u64, u: f64, recv_ns: u64, compute_ns: u64, path: u8,
    _reserved0: [u8; 3], flags: u32,
});

pub const PLANT_HELLO_LAYOUT: StructLayout = layout!(PlantHello, "madrpc::PlantHello::v1", {
    header: Header, ts: f64, ts_wall_ns: u64, n_samples: u64, u_min: f64, u_max: f64,
    du_min: f64, du_max: f64, u_ss: f64, y0: f64, safe_input: f64, mode: u32,
    watchdog_misses: u32, model: [u8; 32], scenario: [u8; 64],
});

pub const CONTROLLER_HELLO_LAYOUT: StructLayout = layout!(ControllerHello, "madrpc::ControllerHello::v1", {
    header: Header, pid: u32, wait: u32, controller: [u8; 32],
});

/// Every wire struct, in the order they enter the fingerprint.
pub const LAYOUTS: [StructLayout; 5] = [HEADER_LAYOUT, MEASUREMENT_LAYOUT, ACTUATION_LAYOUT, PLANT_HELLO_LAYOUT, CONTROLLER_HELLO_LAYOUT];

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

/// FNV-1a 64 of `bytes`, continuing from `h` (start with the FNV offset basis).
pub const fn fnv1a64_continue(mut h: u64, bytes: &[u8]) -> u64 {
    let mut i = 0;
    while i < bytes.len() {
        h ^= bytes[i] as u64;
        h = h.wrapping_mul(FNV_PRIME);
        i += 1;
    }
    h
}

/// FNV-1a 64 of `bytes`.
pub const fn fnv1a64(bytes: &[u8]) -> u64 {
    fnv1a64_continue(FNV_OFFSET, bytes)
}

const fn hash_dec(h: u64, v: usize) -> u64 {
    // decimal digits, most significant first
    let mut digits = [0u8; 20];
    let mut n = 0;
    let mut v = v;
    loop {
        digits[n] = b'0' + (v % 10) as u8;
        n += 1;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    let mut h = h;
    while n > 0 {
        n -= 1;
        h ^= digits[n] as u64;
        h = h.wrapping_mul(FNV_PRIME);
    }
    h
}

/// The fingerprint of the canonical description (see [`canonical_description`]): FNV-1a 64 over
/// the UTF-8 text, computed at compile time.
pub const fn fingerprint_of(layouts: &[StructLayout]) -> u64 {
    let mut h = FNV_OFFSET;
    let mut s = 0;
    while s < layouts.len() {
        let l = &layouts[s];
        h = fnv1a64_continue(h, b"struct ");
        h = fnv1a64_continue(h, l.type_name.as_bytes());
        h = fnv1a64_continue(h, b" size=");
        h = hash_dec(h, l.size);
        h = fnv1a64_continue(h, b" align=");
        h = hash_dec(h, l.align);
        h = fnv1a64_continue(h, b"\n");
        let mut f = 0;
        while f < l.fields.len() {
            let fl = &l.fields[f];
            h = fnv1a64_continue(h, b"  ");
            h = fnv1a64_continue(h, fl.name.as_bytes());
            h = fnv1a64_continue(h, b": ");
            h = fnv1a64_continue(h, fl.ty.as_bytes());
            h = fnv1a64_continue(h, b" @");
            h = hash_dec(h, fl.offset);
            h = fnv1a64_continue(h, b" +");
            h = hash_dec(h, fl.size);
            h = fnv1a64_continue(h, b"\n");
            f += 1;
        }
        s += 1;
    }
    h
}

/// The canonical text the fingerprint is the FNV-1a 64 hash of (one `struct` line per wire
/// struct, then one line per field: `  name: type @offset +size`).
pub fn canonical_description() -> String {
    use core::fmt::Write;
    let mut out = String::new();
    for l in &LAYOUTS {
        let _ = writeln!(out, "struct {} size={} align={}", l.type_name, l.size, l.align);
        for f in l.fields {
            let _ = writeln!(out, "  {}: {} @{} +{}", f.name, f.ty, f.offset, f.size);
        }
    }
    out
}

/// Layout fingerprint of this build: carried in every header, refused on mismatch.
pub const LAYOUT_FINGERPRINT: u64 = fingerprint_of(&LAYOUTS);

/// Compile-time check: fields contiguous from offset 0, no implicit padding anywhere (also not
/// at the end), size a multiple of 8, alignment 8.
const fn check_layout(l: &StructLayout) -> bool {
    let mut next = 0;
    let mut i = 0;
    while i < l.fields.len() {
        if l.fields[i].offset != next {
            return false;
        }
        next += l.fields[i].size;
        i += 1;
    }
    next == l.size && l.align == 8 && l.size.is_multiple_of(8)
}

const _: () = {
    let mut i = 0;
    while i < LAYOUTS.len() {
        assert!(check_layout(&LAYOUTS[i]), "wire struct with implicit padding or misordered fields");
        i += 1;
    }
    // The documented ABI (docs/protocol.md), number by number.
    assert!(size_of::<Header>() == 40 && align_of::<Header>() == 8);
    assert!(offset_of!(Header, magic) == 0);
    assert!(offset_of!(Header, version) == 4);
    assert!(offset_of!(Header, kind) == 6);
    assert!(offset_of!(Header, fingerprint) == 8);
    assert!(offset_of!(Header, session) == 16);
    assert!(offset_of!(Header, seq) == 24);
    assert!(offset_of!(Header, stamp_ns) == 32);

    assert!(size_of::<Measurement>() == 72 && align_of::<Measurement>() == 8);
    assert!(offset_of!(Measurement, header) == 0);
    assert!(offset_of!(Measurement, y) == 40);
    assert!(offset_of!(Measurement, u_applied) == 48);
    assert!(offset_of!(Measurement, deadline_ns) == 56);
    assert!(offset_of!(Measurement, u_applied_source) == 64);
    assert!(offset_of!(Measurement, flags) == 68);

    assert!(size_of::<Actuation>() == 80 && align_of::<Actuation>() == 8);
    assert!(offset_of!(Actuation, header) == 0);
    assert!(offset_of!(Actuation, answers_seq) == 40);
    assert!(offset_of!(Actuation, u) == 48);
    assert!(offset_of!(Actuation, recv_ns) == 56);
    assert!(offset_of!(Actuation, compute_ns) == 64);
    assert!(offset_of!(Actuation, path) == 72);
    assert!(offset_of!(Actuation, _reserved0) == 73);
    assert!(offset_of!(Actuation, flags) == 76);

    assert!(size_of::<PlantHello>() == 224 && align_of::<PlantHello>() == 8);
    assert!(offset_of!(PlantHello, header) == 0);
    assert!(offset_of!(PlantHello, ts) == 40);
    assert!(offset_of!(PlantHello, ts_wall_ns) == 48);
    assert!(offset_of!(PlantHello, n_samples) == 56);
    assert!(offset_of!(PlantHello, u_min) == 64);
    assert!(offset_of!(PlantHello, u_max) == 72);
    assert!(offset_of!(PlantHello, du_min) == 80);
    assert!(offset_of!(PlantHello, du_max) == 88);
    assert!(offset_of!(PlantHello, u_ss) == 96);
    assert!(offset_of!(PlantHello, y0) == 104);
    assert!(offset_of!(PlantHello, safe_input) == 112);
    assert!(offset_of!(PlantHello, mode) == 120);
    assert!(offset_of!(PlantHello, watchdog_misses) == 124);
    assert!(offset_of!(PlantHello, model) == 128);
    assert!(offset_of!(PlantHello, scenario) == 160);

    assert!(size_of::<ControllerHello>() == 80 && align_of::<ControllerHello>() == 8);
    assert!(offset_of!(ControllerHello, header) == 0);
    assert!(offset_of!(ControllerHello, pid) == 40);
    assert!(offset_of!(ControllerHello, wait) == 44);
    assert!(offset_of!(ControllerHello, controller) == 48);
};

// ---------------------------------------------------------------------------------------------
// Names and validation
// ---------------------------------------------------------------------------------------------

/// Encode `s` into a NUL-padded fixed-size buffer, truncated at a char boundary.
pub fn encode_name<const N: usize>(s: &str) -> [u8; N] {
    let mut out = [0u8; N];
    let mut end = s.len().min(N);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&s.as_bytes()[..end]);
    out
}

/// Decode a NUL-padded fixed-size name (up to the first NUL); `None` if not UTF-8.
pub fn decode_name(b: &[u8]) -> Option<&str> {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    core::str::from_utf8(&b[..end]).ok()
}

fn finite(wire: WireStruct, field: &'static str, value: f64) -> Result<(), ProtocolError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ProtocolError::NonFinite { wire, field, value })
    }
}

fn invalid(wire: WireStruct, field: &'static str, value: u64, rule: &'static str) -> ProtocolError {
    ProtocolError::InvalidField { wire, field, value, rule }
}

impl Measurement {
    /// Check the header (magic, version, fingerprint, kind), a finite `y` and `u_applied`, a known
    /// input source and no reserved flag bits. Not the session (see [`Header::check_session`]).
    pub fn check(&self) -> Result<(), ProtocolError> {
        let w = WireStruct::Measurement;
        self.header.check(MessageKind::Measurement)?;
        finite(w, "y", self.y)?;
        finite(w, "u_applied", self.u_applied)?;
        if InputSource::from_u32(self.u_applied_source).is_none() {
            return Err(invalid(w, "u_applied_source", self.u_applied_source as u64, "must be 0..=3"));
        }
        if self.flags & !measurement_flags::ALL != 0 {
            return Err(invalid(w, "flags", self.flags as u64, "reserved bits set"));
        }
        Ok(())
    }

    /// Whether this is the final measurement of the run (do not answer it).
    pub const fn is_end_of_run(&self) -> bool {
        self.flags & measurement_flags::END_OF_RUN != 0
    }
}

impl Actuation {
    /// Check the header, a finite `u`, a known `path`, zero reserved bytes and flag bits. Not the
    /// session nor `answers_seq` (the receiver knows what it expects).
    pub fn check(&self) -> Result<(), ProtocolError> {
        let w = WireStruct::Actuation;
        self.header.check(MessageKind::Actuation)?;
        finite(w, "u", self.u)?;
        if self.path as usize >= STEP_PATH_NAMES.len() {
            return Err(invalid(w, "path", self.path as u64, "StepPath discriminant must be 0..=6"));
        }
        if self._reserved0 != [0; 3] {
            return Err(invalid(w, "_reserved0", 0, "reserved bytes must be 0"));
        }
        if self.flags & !actuation_flags::ALL != 0 {
            return Err(invalid(w, "flags", self.flags as u64, "reserved bits set"));
        }
        Ok(())
    }
}

impl PlantHello {
    /// Check the header, `ts > 0`, consistent limits (`-inf`/`+inf` = absent, NaN refused),
    /// a known mode, a finite `u_ss`, `y0`, `safe_input` and UTF-8 names.
    pub fn check(&self) -> Result<(), ProtocolError> {
        let w = WireStruct::PlantHello;
        self.header.check(MessageKind::PlantHello)?;
        finite(w, "ts", self.ts)?;
        if self.ts <= 0.0 {
            return Err(ProtocolError::InvalidValue { wire: w, field: "ts", value: self.ts, rule: "must be > 0" });
        }
        for (field, v) in [("u_min", self.u_min), ("u_max", self.u_max), ("du_min", self.du_min), ("du_max", self.du_max)] {
            if v.is_nan() {
                return Err(ProtocolError::NonFinite { wire: w, field, value: v });
            }
        }
        if self.u_min >= self.u_max {
            return Err(ProtocolError::InvalidValue { wire: w, field: "u_min", value: self.u_min, rule: "must be < u_max" });
        }
        if self.du_min > 0.0 || self.du_max < 0.0 {
            return Err(ProtocolError::InvalidValue { wire: w, field: "du_min", value: self.du_min, rule: "need du_min <= 0 <= du_max" });
        }
        finite(w, "u_ss", self.u_ss)?;
        finite(w, "y0", self.y0)?;
        finite(w, "safe_input", self.safe_input)?;
        let Some(mode) = Mode::from_u32(self.mode) else {
            return Err(invalid(w, "mode", self.mode as u64, "must be 0 (lockstep) or 1 (realtime)"));
        };
        if mode == Mode::Realtime && self.ts_wall_ns == 0 {
            return Err(invalid(w, "ts_wall_ns", 0, "must be > 0 in realtime mode"));
        }
        if decode_name(&self.model).is_none() {
            return Err(invalid(w, "model", 0, "not UTF-8"));
        }
        if decode_name(&self.scenario).is_none() {
            return Err(invalid(w, "scenario", 0, "not UTF-8"));
        }
        Ok(())
    }

    /// The mode (valid after [`PlantHello::check`]).
    pub fn mode(&self) -> Option<Mode> {
        Mode::from_u32(self.mode)
    }

    pub fn model_name(&self) -> &str {
        decode_name(&self.model).unwrap_or("<invalid utf-8>")
    }

    pub fn scenario_name(&self) -> &str {
        decode_name(&self.scenario).unwrap_or("<invalid utf-8>")
    }
}

impl ControllerHello {
    /// Check the header and the name.
    pub fn check(&self) -> Result<(), ProtocolError> {
        self.header.check(MessageKind::ControllerHello)?;
        if decode_name(&self.controller).is_none() {
            return Err(invalid(WireStruct::ControllerHello, "controller", 0, "not UTF-8"));
        }
        Ok(())
    }

    pub fn controller_name(&self) -> &str {
        decode_name(&self.controller).unwrap_or("<invalid utf-8>")
    }
}

/// A limit from the scenario (`None` = absent) as it goes on the wire (`±inf`).
pub fn limit_to_wire(v: Option<f64>, absent: f64) -> f64 {
    v.unwrap_or(absent)
}

/// A limit from the wire (`±inf` = absent) as an `Option`.
pub fn limit_from_wire(v: f64) -> Option<f64> {
    if v.is_infinite() {
        None
    } else {
        Some(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::ZeroCopySend;

    #[test]
    fn type_names_match_the_layouts() {
        // SAFETY: type_name() has no preconditions beyond being called on a ZeroCopySend type.
        unsafe {
            assert_eq!(Header::type_name(), HEADER_LAYOUT.type_name);
            assert_eq!(Measurement::type_name(), MEASUREMENT_LAYOUT.type_name);
            assert_eq!(Actuation::type_name(), ACTUATION_LAYOUT.type_name);
            assert_eq!(PlantHello::type_name(), PLANT_HELLO_LAYOUT.type_name);
            assert_eq!(ControllerHello::type_name(), CONTROLLER_HELLO_LAYOUT.type_name);
        }
        for (w, l) in [
            (WireStruct::Header, HEADER_LAYOUT),
            (WireStruct::Measurement, MEASUREMENT_LAYOUT),
            (WireStruct::Actuation, ACTUATION_LAYOUT),
            (WireStruct::PlantHello, PLANT_HELLO_LAYOUT),
            (WireStruct::ControllerHello, CONTROLLER_HELLO_LAYOUT),
        ] {
            assert_eq!(w.type_name(), l.type_name);
        }
    }

    #[test]
    fn fingerprint_is_the_hash_of_the_canonical_description() {
        let text = canonical_description();
        println!("{text}");
        println!("LAYOUT_FINGERPRINT = {LAYOUT_FINGERPRINT:#018x}");
        assert_eq!(fnv1a64(text.as_bytes()), LAYOUT_FINGERPRINT);
        // FNV-1a 64 reference vectors.
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
    }

    #[test]
    fn fingerprint_changes_with_the_layout() {
        let mut fields = MEASUREMENT_LAYOUT.fields.to_vec();
        fields.swap(1, 2);
        let leaked: &'static [FieldLayout] = Box::leak(fields.into_boxed_slice());
        let mut layouts = LAYOUTS;
        layouts[1].fields = leaked;
        assert_ne!(fingerprint_of(&layouts), LAYOUT_FINGERPRINT);
    }

    #[test]
    fn the_document_states_this_fingerprint_and_these_sizes() {
        let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/protocol.md")).expect("docs/protocol.md");
        let want = format!("LAYOUT_FINGERPRINT = {LAYOUT_FINGERPRINT:#018x}");
        assert!(doc.contains(&want), "docs/protocol.md must contain `{want}` (update the document)");
        let magic = format!("PROTOCOL_MAGIC = {PROTOCOL_MAGIC:#010x}");
        assert!(doc.contains(&magic), "docs/protocol.md must contain `{magic}`");
        for l in &LAYOUTS {
            let line = format!("`{}` — size {}, align {}", l.type_name, l.size, l.align);
            assert!(doc.contains(&line), "docs/protocol.md must contain `{line}`");
            for f in l.fields {
                let row = format!("| {} | `{}` | {} | {} |", f.offset, f.name, f.ty, f.size);
                assert!(doc.contains(&row), "docs/protocol.md, {}: missing row `{row}`", l.type_name);
            }
        }
        // and the canonical description verbatim
        assert!(doc.contains(&canonical_description()), "docs/protocol.md: canonical description differs");
    }

    fn measurement() -> Measurement {
        Measurement {
            header: Header::new(MessageKind::Measurement, 7, 3, 11),
            y: 1.0,
            u_applied: 0.5,
            deadline_ns: 0,
            u_applied_source: InputSource::Controller as u32,
            flags: measurement_flags::CLAMPED,
        }
    }

    #[test]
    fn measurement_checks_say_what_differs() {
        assert_eq!(measurement().check(), Ok(()));
        let mut m = measurement();
        m.header.fingerprint ^= 1;
        let e = m.check().unwrap_err();
        assert!(matches!(e, ProtocolError::BadFingerprint { wire: WireStruct::Measurement, .. }));
        let msg = e.to_string();
        assert!(msg.contains("madrpc::Measurement::v1"), "{msg}");
        assert!(msg.contains(&format!("{LAYOUT_FINGERPRINT:#018x}")), "{msg}");
        assert!(msg.contains(&format!("{:#018x}", LAYOUT_FINGERPRINT ^ 1)), "{msg}");

        let mut m = measurement();
        m.header.magic = 0;
        assert!(m.check().unwrap_err().to_string().contains("magic"));
        let mut m = measurement();
        m.header.version = 9;
        let msg = m.check().unwrap_err().to_string();
        assert!(msg.contains("expected 1, got 9"), "{msg}");
        let mut m = measurement();
        m.header.kind = MessageKind::Actuation as u16;
        assert!(matches!(m.check(), Err(ProtocolError::WrongKind { .. })));
        let mut m = measurement();
        m.y = f64::NAN;
        assert!(matches!(m.check(), Err(ProtocolError::NonFinite { field: "y", .. })));
        let mut m = measurement();
        m.u_applied_source = 4;
        assert!(m.check().is_err());
        let mut m = measurement();
        m.flags = 1 << 20;
        assert!(m.check().is_err());
        assert!(measurement().header.check_session(MessageKind::Measurement, 7).is_ok());
        let e = measurement().header.check_session(MessageKind::Measurement, 8).unwrap_err();
        assert!(e.to_string().contains("session mismatch"));
    }

    #[test]
    fn actuation_and_hello_checks() {
        let a = Actuation {
            header: Header::new(MessageKind::Actuation, 7, 0, 1),
            answers_seq: 3,
            u: 0.1,
            recv_ns: 0,
            compute_ns: 0,
            path: 6,
            _reserved0: [0; 3],
            flags: 0,
        };
        assert_eq!(a.check(), Ok(()));
        assert!(Actuation { path: 7, ..a }.check().is_err());
        assert!(Actuation { u: f64::INFINITY, ..a }.check().is_err());
        assert!(Actuation { _reserved0: [0, 1, 0], ..a }.check().is_err());

        let h = PlantHello {
            header: Header::new(MessageKind::PlantHello, 7, 0, 1),
            ts: 0.1,
            ts_wall_ns: 0,
            n_samples: 10,
            u_min: f64::NEG_INFINITY,
            u_max: 1.2,
            du_min: -0.5,
            du_max: 0.5,
            u_ss: 0.0,
            y0: 0.0,
            safe_input: 0.0,
            mode: Mode::Lockstep as u32,
            watchdog_misses: 5,
            model: encode_name("gf"),
            scenario: encode_name("gf_nominal"),
        };
        assert_eq!(h.check(), Ok(()));
        assert_eq!(h.model_name(), "gf");
        assert!(PlantHello { ts: 0.0, ..h }.check().is_err());
        assert!(PlantHello { u_max: f64::NAN, ..h }.check().is_err());
        assert!(PlantHello { du_min: 0.1, ..h }.check().is_err());
        assert!(PlantHello { mode: Mode::Realtime as u32, ..h }.check().is_err());
        assert!(PlantHello { mode: 2, ..h }.check().is_err());
    }

    #[test]
    fn names_are_nul_padded_and_truncated_at_char_boundaries() {
        let b: [u8; 4] = encode_name("aéé");
        assert_eq!(decode_name(&b), Some("aé"));
        let b: [u8; 8] = encode_name("dc");
        assert_eq!(&b, b"dc\0\0\0\0\0\0");
        assert_eq!(decode_name(&[0xff, 0]), None);
    }

    #[test]
    fn magic_spells_mdrp() {
        assert_eq!(PROTOCOL_MAGIC.to_le_bytes(), *b"MDRP");
        assert_eq!(PROTOCOL_MAGIC, 0x5052_444d);
    }
}

// ---------------------------------------------------------------------------------------------
// The command protocol of a running loop (docs/protocol.md §11): request-response on
// `madrpc/<loop>/command`, a fingerprint of its own so the sample protocol's is unchanged.
// ---------------------------------------------------------------------------------------------

/// [`Header::kind`] of a [`CommandRequest`].
pub const KIND_COMMAND_REQUEST: u16 = 5;
/// [`Header::kind`] of a [`CommandReply`].
pub const KIND_COMMAND_REPLY: u16 = 6;
/// Number of `f64` arguments of a [`CommandRequest`].
pub const COMMAND_ARGS: usize = 6;
/// Length of the NUL-padded UTF-8 reason / message of a [`CommandReply`].
pub const COMMAND_MESSAGE_LEN: usize = 128;
/// [`CommandReply::applied_k`] of a command that took no effect (refused, or `status`).
pub const NOT_APPLIED: u64 = u64::MAX;

/// What a [`CommandRequest`] asks for ([`CommandRequest::command`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum CommandKind {
    /// The loop's state; changes nothing.
    Status = 1,
    /// `args[0]` = new reference `R`; `args[1]` (optional) = ramp rate, output units per time unit.
    Setpoint = 2,
    /// `args[0..4]` = `u_min, u_max, du_min, du_max` (each optional), inside the plant's hard limits.
    Limits = 3,
    /// `args[0..5]` = `wo, gamma, lambda, p, c` (each optional), the start-up rules apply.
    Tune = 4,
    /// Apply the last input from the next sample on; the observer keeps running.
    Hold = 5,
    /// End a hold: the controller decides again, from the held input.
    Resume = 6,
    /// End the run after the current sample (as SIGTERM).
    Stop = 7,
}

impl CommandKind {
    pub const ALL: [CommandKind; 7] = [
        CommandKind::Status,
        CommandKind::Setpoint,
        CommandKind::Limits,
        CommandKind::Tune,
        CommandKind::Hold,
        CommandKind::Resume,
        CommandKind::Stop,
    ];
    pub const fn from_u32(v: u32) -> Option<CommandKind> {
        match v {
            1 => Some(CommandKind::Status),
            2 => Some(CommandKind::Setpoint),
            3 => Some(CommandKind::Limits),
            4 => Some(CommandKind::Tune),
            5 => Some(CommandKind::Hold),
            6 => Some(CommandKind::Resume),
            7 => Some(CommandKind::Stop),
            _ => None,
        }
    }
    pub const fn as_str(self) -> &'static str {
        match self {
            CommandKind::Status => "status",
            CommandKind::Setpoint => "setpoint",
            CommandKind::Limits => "limits",
            CommandKind::Tune => "tune",
            CommandKind::Hold => "hold",
            CommandKind::Resume => "resume",
            CommandKind::Stop => "stop",
        }
    }
    /// The argument names, by index (`present` bit `i` = `args[i]` given).
    pub const fn arg_names(self) -> &'static [&'static str] {
        match self {
            CommandKind::Setpoint => &["r", "ramp"],
            CommandKind::Limits => &["u_min", "u_max", "du_min", "du_max"],
            CommandKind::Tune => &["wo", "gamma", "lambda", "p", "c"],
            _ => &[],
        }
    }
    /// Arguments that must be present.
    pub const fn required_mask(self) -> u32 {
        match self {
            CommandKind::Setpoint => 1,
            _ => 0,
        }
    }
}

/// Whether a [`CommandReply`] reports an accepted or a refused command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum ReplyStatus {
    Accepted = 0,
    Refused = 1,
}

/// Why a command was refused ([`CommandReply::code`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum RefusalCode {
    /// Not refused.
    None = 0,
    /// Not a well-formed request of this protocol: magic, version, fingerprint, kind, unknown
    /// command, reserved bits or argument slots set, a missing or non-finite argument.
    Malformed = 1,
    /// Well-formed, but an argument breaks a rule (a limit outside the plant's hard limits, a
    /// tuning the start-up rules refuse, a negative ramp, …).
    Forbidden = 2,
    /// Another tune or limits command is still being built.
    Busy = 3,
    /// The running controller cannot do it (a tune of a controller other than MADRPC).
    Unsupported = 4,
    /// Too many requests arrived in one sample: dropped unanswered, counted (never replied with this
    /// code; listed for completeness).
    Overload = 5,
}

impl RefusalCode {
    pub const fn from_u32(v: u32) -> Option<RefusalCode> {
        match v {
            0 => Some(RefusalCode::None),
            1 => Some(RefusalCode::Malformed),
            2 => Some(RefusalCode::Forbidden),
            3 => Some(RefusalCode::Busy),
            4 => Some(RefusalCode::Unsupported),
            5 => Some(RefusalCode::Overload),
            _ => None,
        }
    }
    pub const fn as_str(self) -> &'static str {
        match self {
            RefusalCode::None => "none",
            RefusalCode::Malformed => "malformed",
            RefusalCode::Forbidden => "forbidden",
            RefusalCode::Busy => "busy",
            RefusalCode::Unsupported => "unsupported",
            RefusalCode::Overload => "overload",
        }
    }
}

/// Bits of [`CommandReply::state`].
pub mod reply_state {
    /// The loop holds its input (`hold`).
    pub const HELD: u32 = 1 << 0;
    /// The reference is ramping towards a commanded setpoint.
    pub const RAMPING: u32 = 1 << 1;
    /// A tune or limits command is being built.
    pub const REBUILDING: u32 = 1 << 2;
    /// The loop stops after this sample.
    pub const STOPPING: u32 = 1 << 3;
    /// The reference is the commanded one, not the loop file's schedule.
    pub const SETPOINT_OVERRIDDEN: u32 = 1 << 4;
    pub const ALL: u32 = (1 << 5) - 1;
}

/// Client → controller, one per command (96 bytes).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("madrpc::CommandRequest::v1")]
#[repr(C)]
pub struct CommandRequest {
    /// `kind = 5`, `fingerprint` = [`COMMAND_FINGERPRINT`], `session` = 0 (any run) or the run's,
    /// `seq` = the client's own request id (echoed), `stamp_ns` = client's send time.
    pub header: Header,
    /// [`CommandKind`].
    pub command: u32,
    /// Bit `i` set: `args[i]` is given. Other bits must be 0.
    pub present: u32,
    /// The arguments ([`CommandKind::arg_names`]); slots not given must be 0.
    pub args: [f64; COMMAND_ARGS],
}

/// Controller → client, one per request answered (360 bytes).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("madrpc::CommandReply::v1")]
#[repr(C)]
pub struct CommandReply {
    /// `kind = 6`, `fingerprint` = [`COMMAND_FINGERPRINT`], `session` = the run's, `seq` = the
    /// request's `seq`, `stamp_ns` = controller's send time.
    pub header: Header,
    /// [`ReplyStatus`].
    pub status: u32,
    /// [`RefusalCode`] (0 when accepted).
    pub code: u32,
    /// The sample `k` from which the command is in effect (its first affected step), or
    /// [`NOT_APPLIED`].
    pub applied_k: u64,
    /// The last sample answered (`NOT_APPLIED` before the first).
    pub k: u64,
    /// Output, reference and applied input of sample `k`.
    pub y: f64,
    pub r: f64,
    pub u: f64,
    /// [`reply_state`] bits.
    pub state: u32,
    /// 0.
    pub _reserved0: u32,
    /// Steps per `StepPath` discriminant ([`STEP_PATH_NAMES`]) of this session so far.
    pub paths: [u64; 7],
    /// Answer latency (measurement publish to actuation sent) over the interval since the
    /// previous `status`: p50, p99, p99.9, max, ns.
    pub latency_ns: [u64; 4],
    /// Fault counters of the run: received, handled, rejected (NaN/Inf/implausible/bad header),
    /// lost samples, time-outs, commands refused.
    pub faults: [u64; 6],
    /// The reason of a refusal, or what was done, UTF-8, NUL-padded.
    pub message: [u8; COMMAND_MESSAGE_LEN],
}

pub const COMMAND_REQUEST_LAYOUT: StructLayout = layout!(CommandRequest, "madrpc::CommandRequest::v1", {
    header: Header, command: u32, present: u32, args: [f64; 6],
});

pub const COMMAND_REPLY_LAYOUT: StructLayout = layout!(CommandReply, "madrpc::CommandReply::v1", {
    header: Header, status: u32, code: u32, applied_k: u64, k: u64, y: f64, r: f64, u: f64,
    state: u32, _reserved0: u32, paths: [u64; 7], latency_ns: [u64; 4], faults: [u64; 6],
    message: [u8; 128],
});

/// The structs of the command protocol, in the order they enter [`COMMAND_FINGERPRINT`].
pub const COMMAND_LAYOUTS: [StructLayout; 3] = [HEADER_LAYOUT, COMMAND_REQUEST_LAYOUT, COMMAND_REPLY_LAYOUT];

/// Layout fingerprint of the command protocol (same canonical form and hash as
/// [`LAYOUT_FINGERPRINT`], over [`COMMAND_LAYOUTS`]); carried in every command header.
pub const COMMAND_FINGERPRINT: u64 = fingerprint_of(&COMMAND_LAYOUTS);

/// The canonical text [`COMMAND_FINGERPRINT`] hashes.
pub fn command_canonical_description() -> String {
    use core::fmt::Write;
    let mut out = String::new();
    for l in &COMMAND_LAYOUTS {
        let _ = writeln!(out, "struct {} size={} align={}", l.type_name, l.size, l.align);
        for f in l.fields {
            let _ = writeln!(out, "  {}: {} @{} +{}", f.name, f.ty, f.offset, f.size);
        }
    }
    out
}

const _: () = {
    assert!(check_layout(&COMMAND_REQUEST_LAYOUT) && check_layout(&COMMAND_REPLY_LAYOUT));
    assert!(size_of::<CommandRequest>() == 96 && align_of::<CommandRequest>() == 8);
    assert!(offset_of!(CommandRequest, command) == 40);
    assert!(offset_of!(CommandRequest, present) == 44);
    assert!(offset_of!(CommandRequest, args) == 48);
    assert!(size_of::<CommandReply>() == 360 && align_of::<CommandReply>() == 8);
    assert!(offset_of!(CommandReply, status) == 40);
    assert!(offset_of!(CommandReply, applied_k) == 48);
    assert!(offset_of!(CommandReply, state) == 88);
    assert!(offset_of!(CommandReply, paths) == 96);
    assert!(offset_of!(CommandReply, latency_ns) == 152);
    assert!(offset_of!(CommandReply, faults) == 184);
    assert!(offset_of!(CommandReply, message) == 232);
};

/// Why a request is malformed: the field and the rule (allocation-free).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MalformedRequest {
    pub field: &'static str,
    pub rule: &'static str,
}

impl core::fmt::Display for MalformedRequest {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "malformed request: `{}` {}", self.field, self.rule)
    }
}

impl CommandRequest {
    /// A request of this build's command protocol.
    pub fn new(command: CommandKind, seq: u64, stamp_ns: u64) -> CommandRequest {
        let mut header = Header::new(MessageKind::PlantHello, 0, seq, stamp_ns);
        header.kind = KIND_COMMAND_REQUEST;
        header.fingerprint = COMMAND_FINGERPRINT;
        CommandRequest { header, command: command as u32, present: 0, args: [0.0; COMMAND_ARGS] }
    }

    /// Give argument `i`.
    pub fn with_arg(mut self, i: usize, v: f64) -> CommandRequest {
        self.args[i] = v;
        self.present |= 1 << i;
        self
    }

    /// Argument `i`, if given.
    pub fn arg(&self, i: usize) -> Option<f64> {
        (i < COMMAND_ARGS && self.present & (1 << i) != 0).then(|| self.args[i])
    }

    /// Check the header (magic, version, [`COMMAND_FINGERPRINT`], kind), a known command, the
    /// `present` bits (only the command's arguments, the required ones), zero slots for absent
    /// arguments and finite given ones. Not the rules of the values (the controller knows them).
    pub fn check(&self) -> Result<CommandKind, MalformedRequest> {
        let bad = |field, rule| Err(MalformedRequest { field, rule });
        if self.header.magic != PROTOCOL_MAGIC {
            return bad("header.magic", "must be PROTOCOL_MAGIC 0x5052444d");
        }
        if self.header.version != PROTOCOL_VERSION {
            return bad("header.version", "must be PROTOCOL_VERSION 1");
        }
        if self.header.fingerprint != COMMAND_FINGERPRINT {
            return bad("header.fingerprint", "must be COMMAND_FINGERPRINT (another layout of the command structs)");
        }
        if self.header.kind != KIND_COMMAND_REQUEST {
            return bad("header.kind", "must be 5 (CommandRequest)");
        }
        let Some(kind) = CommandKind::from_u32(self.command) else {
            return bad("command", "unknown command (must be 1..=7)");
        };
        let allowed = (1u32 << kind.arg_names().len()) - 1;
        if self.present & !allowed != 0 {
            return bad("present", "names an argument this command does not take");
        }
        if self.present & kind.required_mask() != kind.required_mask() {
            return bad("present", "a required argument is missing");
        }
        for (i, v) in self.args.iter().enumerate() {
            let given = self.present & (1 << i) != 0;
            if !given && v.to_bits() != 0 {
                return bad("args", "a slot not given must be 0");
            }
            if given && !v.is_finite() {
                return bad("args", "must be finite");
            }
        }
        Ok(kind)
    }
}

impl CommandReply {
    /// An empty reply to `request_seq` of session `session`.
    pub fn new(session: u64, request_seq: u64, stamp_ns: u64) -> CommandReply {
        let mut header = Header::new(MessageKind::PlantHello, session, request_seq, stamp_ns);
        header.kind = KIND_COMMAND_REPLY;
        header.fingerprint = COMMAND_FINGERPRINT;
        CommandReply {
            header,
            status: ReplyStatus::Accepted as u32,
            code: RefusalCode::None as u32,
            applied_k: NOT_APPLIED,
            k: NOT_APPLIED,
            y: f64::NAN,
            r: f64::NAN,
            u: f64::NAN,
            state: 0,
            _reserved0: 0,
            paths: [0; 7],
            latency_ns: [0; 4],
            faults: [0; 6],
            message: [0; COMMAND_MESSAGE_LEN],
        }
    }

    /// Check the header of a reply (client side).
    pub fn check(&self) -> Result<(), MalformedRequest> {
        let bad = |field, rule| Err(MalformedRequest { field, rule });
        if self.header.magic != PROTOCOL_MAGIC || self.header.version != PROTOCOL_VERSION {
            return bad("header", "not a MADRPC v1 reply");
        }
        if self.header.fingerprint != COMMAND_FINGERPRINT {
            return bad("header.fingerprint", "the controller was built with another command protocol");
        }
        if self.header.kind != KIND_COMMAND_REPLY {
            return bad("header.kind", "must be 6 (CommandReply)");
        }
        if ReplyStatus::Accepted as u32 != self.status && ReplyStatus::Refused as u32 != self.status {
            return bad("status", "must be 0 or 1");
        }
        Ok(())
    }

    pub fn message_text(&self) -> &str {
        decode_name(&self.message).unwrap_or("<invalid utf-8>")
    }
}

/// A fixed-capacity UTF-8 text buffer for [`CommandReply::message`]: `write!` into it without
/// allocating; what does not fit is cut at a character boundary.
#[derive(Debug, Clone, Copy)]
pub struct MessageBuf {
    pub bytes: [u8; COMMAND_MESSAGE_LEN],
    pub len: usize,
}

impl MessageBuf {
    /// The text written so far.
    pub fn as_str(&self) -> &str {
        core::str::from_utf8(&self.bytes[..self.len]).unwrap_or("")
    }
}

impl Default for MessageBuf {
    fn default() -> Self {
        MessageBuf { bytes: [0; COMMAND_MESSAGE_LEN], len: 0 }
    }
}

impl core::fmt::Write for MessageBuf {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        let room = COMMAND_MESSAGE_LEN - self.len;
        let mut end = s.len().min(room);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        self.bytes[self.len..self.len + end].copy_from_slice(&s.as_bytes()[..end]);
        self.len += end;
        Ok(())
    }
}

#[cfg(test)]
mod command_tests {
    use super::*;
    use core::fmt::Write;

    #[test]
    fn command_fingerprint_is_the_hash_of_its_description_and_documented() {
        let text = command_canonical_description();
        assert_eq!(fnv1a64(text.as_bytes()), COMMAND_FINGERPRINT);
        assert_ne!(COMMAND_FINGERPRINT, LAYOUT_FINGERPRINT);
        let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/protocol.md")).expect("docs/protocol.md");
        let want = format!("COMMAND_FINGERPRINT = {COMMAND_FINGERPRINT:#018x}");
        assert!(doc.contains(&want), "docs/protocol.md must contain `{want}`");
        assert!(doc.contains(&text), "docs/protocol.md: the command structs' canonical description differs:\n{text}");
        for l in &COMMAND_LAYOUTS[1..] {
            let line = format!("`{}` — size {}, align {}", l.type_name, l.size, l.align);
            assert!(doc.contains(&line), "docs/protocol.md must contain `{line}`");
            for f in l.fields {
                let row = format!("| {} | `{}` | {} | {} |", f.offset, f.name, f.ty, f.size);
                assert!(doc.contains(&row), "docs/protocol.md, {}: missing row `{row}`", l.type_name);
            }
        }
        // SAFETY: type_name() has no preconditions.
        unsafe {
            assert_eq!(CommandRequest::type_name(), COMMAND_REQUEST_LAYOUT.type_name);
            assert_eq!(CommandReply::type_name(), COMMAND_REPLY_LAYOUT.type_name);
        }
    }

    #[test]
    fn requests_are_checked_field_by_field() {
        let ok = CommandRequest::new(CommandKind::Setpoint, 1, 0).with_arg(0, 20.0).with_arg(1, 5.0);
        assert_eq!(ok.check(), Ok(CommandKind::Setpoint));
        assert_eq!(ok.arg(1), Some(5.0));
        let field = |r: CommandRequest| r.check().unwrap_err().field;
        assert_eq!(field(CommandRequest { command: 99, ..ok }), "command");
        let mut h = ok;
        h.header.fingerprint = LAYOUT_FINGERPRINT;
        assert_eq!(field(h), "header.fingerprint");
        let mut h = ok;
        h.header.magic = 1;
        assert_eq!(field(h), "header.magic");
        let mut h = ok;
        h.header.kind = KIND_COMMAND_REPLY;
        assert_eq!(field(h), "header.kind");
        // setpoint without R; an argument tune does not take; a non-finite or a stray slot
        assert_eq!(field(CommandRequest::new(CommandKind::Setpoint, 1, 0)), "present");
        assert_eq!(field(CommandRequest::new(CommandKind::Hold, 1, 0).with_arg(0, 1.0)), "present");
        assert_eq!(field(CommandRequest::new(CommandKind::Tune, 1, 0).with_arg(0, f64::NAN)), "args");
        let mut stray = CommandRequest::new(CommandKind::Tune, 1, 0).with_arg(0, 10.0);
        stray.args[3] = 1.0;
        assert_eq!(field(stray), "args");
        assert_eq!(CommandRequest::new(CommandKind::Tune, 1, 0).with_arg(4, 3.0).check(), Ok(CommandKind::Tune));
    }

    #[test]
    fn message_buffer_truncates_at_char_boundaries() {
        let mut m = MessageBuf::default();
        for _ in 0..70 {
            let _ = write!(m, "é");
        }
        assert_eq!(m.len, 128);
        assert!(decode_name(&m.bytes).is_some());
        let mut r = CommandReply::new(1, 2, 3);
        r.message = m.bytes;
        assert_eq!(r.message_text().chars().count(), 64);
        assert_eq!(r.check(), Ok(()));
    }
}
