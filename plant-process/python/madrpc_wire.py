"""MADRPC wire protocol, ABI v1, as ctypes structures (see docs/protocol.md).

The structs below are byte-for-byte the `#[repr(C)]` structs of `shared-types/src/wire.rs`. At
import time this module checks every size, alignment and offset against the tables of the
protocol document and checks that the FNV-1a 64 hash of the canonical layout text (section 2)
equals ``LAYOUT_FINGERPRINT``; a mismatch raises ``AssertionError`` before any port is opened.

Each struct carries its iceoryx2 type name as a static ``type_name()`` method (iceoryx2's Python
bindings call it), equal to the Rust ``#[type_name]``, so iceoryx2's own type check (name, size,
alignment) accepts the Rust peer.

Only the standard library is used.
"""

from __future__ import annotations

import ctypes
import math
import sys

# --- 1. constants -------------------------------------------------------------------------------

PROTOCOL_MAGIC = 0x5052444D  # b"MDRP" in memory order, as a native little-endian u32
PROTOCOL_VERSION = 1
LAYOUT_FINGERPRINT = 0xF1F2C5468A2F7427

NAME_LEN = 32
SCENARIO_NAME_LEN = 64

# Message kinds (Header.kind).
KIND_PLANT_HELLO = 1
KIND_CONTROLLER_HELLO = 2
KIND_MEASUREMENT = 3
KIND_ACTUATION = 4

# PlantHello.mode
MODE_LOCKSTEP = 0
MODE_REALTIME = 1

# Measurement.u_applied_source
SOURCE_INITIAL = 0
SOURCE_CONTROLLER = 1
SOURCE_HELD = 2
SOURCE_WATCHDOG = 3

# Measurement.flags
DEADLINE_MISS = 1 << 0
WATCHDOG_ACTIVE = 1 << 1
CLAMPED = 1 << 2
END_OF_RUN = 1 << 3
INTERRUPTED = 1 << 4
EVENT_APPLIED = 1 << 5
PLANT_LATE = 1 << 6
MEASUREMENT_FLAGS_ALL = (1 << 7) - 1

# Actuation.flags
MEASUREMENT_REJECTED = 1 << 0
CONTROLLER_STOPPING = 1 << 1
ACTUATION_FLAGS_ALL = (1 << 2) - 1

# ControllerHello.wait
WAIT_SPIN = 0
WAIT_EVENT = 1

# ControllerHello.flags
TAKE_OVER = 1 << 0
CONTROLLER_HELLO_FLAGS_ALL = (1 << 1) - 1

# PlantHello.announce: why the hello was sent (docs/protocol.md section 5)
ANNOUNCE_START = 0
ANNOUNCE_STATE = 1
ANNOUNCE_ACCEPTED = 2
ANNOUNCE_REFUSED = 3

STEP_PATH_NAMES = (
    "optimal",
    "slack_fallback",
    "warm_point",
    "hold",
    "law",
    "rejected_sample",
    "plant_lost",
)

if sys.byteorder != "little":  # pragma: no cover - the protocol is native-endian; Rust peers on
    # x86_64/aarch64 Linux are little-endian. Nothing in this module depends on it except the
    # documented magic value.
    raise ImportError("madrpc_wire: only little-endian hosts are supported")

# --- 3. structs ---------------------------------------------------------------------------------


class Header(ctypes.Structure):
    """`madrpc::Header::v1`, 40 bytes: the first bytes of every message."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint16),
        ("kind", ctypes.c_uint16),
        ("fingerprint", ctypes.c_uint64),
        ("session", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "madrpc::Header::v1"


class Measurement(ctypes.Structure):
    """`madrpc::Measurement::v1`, 72 bytes: plant -> controller, one per sample."""

    _fields_ = [
        ("header", Header),
        ("y", ctypes.c_double),
        ("u_applied", ctypes.c_double),
        ("deadline_ns", ctypes.c_uint64),
        ("u_applied_source", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "madrpc::Measurement::v1"


class Actuation(ctypes.Structure):
    """`madrpc::Actuation::v1`, 80 bytes: controller -> plant, one per measurement answered."""

    _fields_ = [
        ("header", Header),
        ("answers_seq", ctypes.c_uint64),
        ("u", ctypes.c_double),
        ("recv_ns", ctypes.c_uint64),
        ("compute_ns", ctypes.c_uint64),
        ("path", ctypes.c_uint8),
        ("_reserved0", ctypes.c_uint8 * 3),
        ("flags", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "madrpc::Actuation::v1"


class PlantHello(ctypes.Structure):
    """`madrpc::PlantHello::v1`, 256 bytes: plant -> controller, at the start of the run and
    re-sent with the plant's state on every announcement (history 1)."""

    _fields_ = [
        ("header", Header),
        ("ts", ctypes.c_double),
        ("ts_wall_ns", ctypes.c_uint64),
        ("n_samples", ctypes.c_uint64),
        ("u_min", ctypes.c_double),
        ("u_max", ctypes.c_double),
        ("du_min", ctypes.c_double),
        ("du_max", ctypes.c_double),
        ("u_ss", ctypes.c_double),
        ("y0", ctypes.c_double),
        ("safe_input", ctypes.c_double),
        ("mode", ctypes.c_uint32),
        ("watchdog_misses", ctypes.c_uint32),
        ("model", ctypes.c_uint8 * NAME_LEN),
        ("scenario", ctypes.c_uint8 * SCENARIO_NAME_LEN),
        ("k", ctypes.c_uint64),
        ("y", ctypes.c_double),
        ("u_applied", ctypes.c_double),
        ("controller_pid", ctypes.c_uint32),
        ("announce", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "madrpc::PlantHello::v1"


class ControllerHello(ctypes.Structure):
    """`madrpc::ControllerHello::v1`, 88 bytes: controller -> plant, a hand-shake (or, with
    session 0, a state request) (history 1)."""

    _fields_ = [
        ("header", Header),
        ("pid", ctypes.c_uint32),
        ("wait", ctypes.c_uint32),
        ("controller", ctypes.c_uint8 * NAME_LEN),
        ("flags", ctypes.c_uint32),
        ("_reserved0", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "madrpc::ControllerHello::v1"


WIRE_STRUCTS = (Header, Measurement, Actuation, PlantHello, ControllerHello)

KIND_STRUCT = {
    KIND_PLANT_HELLO: PlantHello,
    KIND_CONTROLLER_HELLO: ControllerHello,
    KIND_MEASUREMENT: Measurement,
    KIND_ACTUATION: Actuation,
}

# --- 2. layout fingerprint ----------------------------------------------------------------------

# The canonical text of docs/protocol.md section 2, verbatim (every line ends with "\n").
CANONICAL_LAYOUT = """\
struct madrpc::Header::v1 size=40 align=8
  magic: u32 @0 +4
  version: u16 @4 +2
  kind: u16 @6 +2
  fingerprint: u64 @8 +8
  session: u64 @16 +8
  seq: u64 @24 +8
  stamp_ns: u64 @32 +8
struct madrpc::Measurement::v1 size=72 align=8
  header: Header @0 +40
  y: f64 @40 +8
  u_applied: f64 @48 +8
  deadline_ns: u64 @56 +8
  u_applied_source: u32 @64 +4
  flags: u32 @68 +4
struct madrpc::Actuation::v1 size=80 align=8
  header: Header @0 +40
  answers_seq: u64 @40 +8
  u: f64 @48 +8
  recv_ns: u64 @56 +8
  compute_ns: u64 @64 +8
  path: u8 @72 +1
  _reserved0: [u8; 3] @73 +3
  flags: u32 @76 +4
struct madrpc::PlantHello::v1 size=256 align=8
  header: Header @0 +40
  ts: f64 @40 +8
  ts_wall_ns: u64 @48 +8
  n_samples: u64 @56 +8
  u_min: f64 @64 +8
  u_max: f64 @72 +8
  du_min: f64 @80 +8
  du_max: f64 @88 +8
  u_ss: f64 @96 +8
  y0: f64 @104 +8
  safe_input: f64 @112 +8
  mode: u32 @120 +4
  watchdog_misses: u32 @124 +4
  model: [u8; 32] @128 +32
  scenario: [u8; 64] @160 +64
  k: u64 @224 +8
  y: f64 @232 +8
  u_applied: f64 @240 +8
  controller_pid: u32 @248 +4
  announce: u32 @252 +4
struct madrpc::ControllerHello::v1 size=88 align=8
  header: Header @0 +40
  pid: u32 @40 +4
  wait: u32 @44 +4
  controller: [u8; 32] @48 +32
  flags: u32 @80 +4
  _reserved0: u32 @84 +4
"""

FNV_OFFSET_BASIS = 0xCBF29CE484222325
FNV_PRIME = 0x100000001B3


def fnv1a64(data: bytes) -> int:
    """64-bit FNV-1a over bytes."""
    h = FNV_OFFSET_BASIS
    for b in data:
        h ^= b
        h = (h * FNV_PRIME) & 0xFFFFFFFFFFFFFFFF
    return h


_SCALAR_NAMES = {
    ctypes.c_uint8: "u8",
    ctypes.c_uint16: "u16",
    ctypes.c_uint32: "u32",
    ctypes.c_uint64: "u64",
    ctypes.c_double: "f64",
}


def _field_type_name(t: type) -> str:
    if t in _SCALAR_NAMES:
        return _SCALAR_NAMES[t]
    if t is Header:
        return "Header"
    if issubclass(t, ctypes.Array):
        return f"[{_field_type_name(t._type_)}; {t._length_}]"
    raise TypeError(f"no wire name for {t!r}")


def layout_text_of_ctypes() -> str:
    """The canonical layout text generated from the ctypes structs themselves."""
    lines = []
    for s in WIRE_STRUCTS:
        lines.append(f"struct {s.type_name()} size={ctypes.sizeof(s)} align={ctypes.alignment(s)}")
        for name, t in s._fields_:
            f = getattr(s, name)
            lines.append(f"  {name}: {_field_type_name(t)} @{f.offset} +{f.size}")
    return "".join(line + "\n" for line in lines)


def _self_check() -> None:
    # Sizes and alignments (protocol.md section 3).
    want = {Header: 40, Measurement: 72, Actuation: 80, PlantHello: 256, ControllerHello: 88}
    for s, size in want.items():
        assert ctypes.sizeof(s) == size, f"{s.type_name()}: size {ctypes.sizeof(s)} != {size}"
        assert ctypes.alignment(s) == 8, f"{s.type_name()}: alignment {ctypes.alignment(s)} != 8"
    # Offsets of the tables of section 3, spelled out independently of the canonical text.
    offsets = {
        Header: [("magic", 0), ("version", 4), ("kind", 6), ("fingerprint", 8), ("session", 16), ("seq", 24), ("stamp_ns", 32)],
        Measurement: [("header", 0), ("y", 40), ("u_applied", 48), ("deadline_ns", 56), ("u_applied_source", 64), ("flags", 68)],
        Actuation: [
            ("header", 0),
            ("answers_seq", 40),
            ("u", 48),
            ("recv_ns", 56),
            ("compute_ns", 64),
            ("path", 72),
            ("_reserved0", 73),
            ("flags", 76),
        ],
        PlantHello: [
            ("header", 0),
            ("ts", 40),
            ("ts_wall_ns", 48),
            ("n_samples", 56),
            ("u_min", 64),
            ("u_max", 72),
            ("du_min", 80),
            ("du_max", 88),
            ("u_ss", 96),
            ("y0", 104),
            ("safe_input", 112),
            ("mode", 120),
            ("watchdog_misses", 124),
            ("model", 128),
            ("scenario", 160),
            ("k", 224),
            ("y", 232),
            ("u_applied", 240),
            ("controller_pid", 248),
            ("announce", 252),
        ],
        ControllerHello: [("header", 0), ("pid", 40), ("wait", 44), ("controller", 48), ("flags", 80), ("_reserved0", 84)],
    }
    for s, fields in offsets.items():
        assert [n for n, _ in s._fields_] == [n for n, _ in fields], f"{s.type_name()}: field order"
        for name, off in fields:
            got = getattr(s, name).offset
            assert got == off, f"{s.type_name()}.{name}: offset {got} != {off}"
        # no implicit padding: the fields tile the struct
        end = 0
        for name, _ in s._fields_:
            f = getattr(s, name)
            assert f.offset == end, f"{s.type_name()}: implicit padding before {name}"
            end = f.offset + f.size
        assert end == ctypes.sizeof(s), f"{s.type_name()}: trailing padding"
    # The fingerprint: of the document's text, and the ctypes layout reproduces that text.
    fp = fnv1a64(CANONICAL_LAYOUT.encode("utf-8"))
    assert fp == LAYOUT_FINGERPRINT, f"layout fingerprint of the canonical text is {fp:#018x}, expected {LAYOUT_FINGERPRINT:#018x}"
    generated = layout_text_of_ctypes()
    assert generated == CANONICAL_LAYOUT, "ctypes layout differs from the canonical text:\n" + generated
    assert PROTOCOL_MAGIC.to_bytes(4, "little") == b"MDRP"


_self_check()

# --- names --------------------------------------------------------------------------------------


def encode_name(s: str, n: int) -> bytes:
    """UTF-8, NUL-padded to `n` bytes, truncated at a character boundary."""
    b = s.encode("utf-8")
    if len(b) > n:
        end = n
        # back off while the byte at `end` is a UTF-8 continuation byte (not a boundary)
        while end > 0 and (b[end] & 0xC0) == 0x80:
            end -= 1
        b = b[:end]
    return b + b"\0" * (n - len(b))


def set_name(field: ctypes.Array, s: str) -> None:
    """Write `s` into a fixed-size `c_uint8` array field (NUL-padded)."""
    b = encode_name(s, len(field))
    for i, c in enumerate(b):
        field[i] = c


def decode_name(field) -> str | None:
    """Decode a NUL-padded fixed-size name (up to the first NUL); None if not UTF-8."""
    b = bytes(field)
    end = b.find(b"\0")
    if end >= 0:
        b = b[:end]
    try:
        return b.decode("utf-8")
    except UnicodeDecodeError:
        return None


# --- construction -------------------------------------------------------------------------------


def make_header(h: Header, kind: int, session: int, seq: int, stamp_ns: int) -> None:
    h.magic = PROTOCOL_MAGIC
    h.version = PROTOCOL_VERSION
    h.kind = kind
    h.fingerprint = LAYOUT_FINGERPRINT
    h.session = session
    h.seq = seq
    h.stamp_ns = stamp_ns


# --- validation (messages as in shared-types/src/error.rs) ---------------------------------------


class ProtocolError(Exception):
    """A message that must not be used. `kind` is the Rust `ProtocolError::kind_str()`."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind

    @property
    def is_incompatible_peer(self) -> bool:
        return self.kind in ("bad_magic", "bad_version", "bad_fingerprint", "wrong_kind")


def check_header(h: Header, expected_kind: int) -> None:
    """Magic, version, fingerprint, kind (in this order), like `Header::check`."""
    wire = KIND_STRUCT[expected_kind].type_name()
    if h.magic != PROTOCOL_MAGIC:
        raise ProtocolError(
            "bad_magic",
            f'{wire}: bad protocol magic: expected {PROTOCOL_MAGIC:#010x} ("MDRP"), got {h.magic:#010x} (not a MADRPC message)',
        )
    if h.version != PROTOCOL_VERSION:
        raise ProtocolError(
            "bad_version",
            f"{wire}: protocol version mismatch: expected {PROTOCOL_VERSION}, got {h.version} "
            "(rebuild both sides from the same shared-types)",
        )
    if h.fingerprint != LAYOUT_FINGERPRINT:
        raise ProtocolError(
            "bad_fingerprint",
            f"{wire}: layout fingerprint mismatch: expected {LAYOUT_FINGERPRINT:#018x}, got {h.fingerprint:#018x} "
            "(the peer was built from a different wire layout; rebuild both sides from the same shared-types)",
        )
    if h.kind != expected_kind:
        raise ProtocolError("wrong_kind", f"{wire}: wrong message kind in header: expected {expected_kind}, got {h.kind}")


def check_session(h: Header, expected_kind: int, session: int) -> None:
    if h.session != session:
        wire = KIND_STRUCT[expected_kind].type_name()
        raise ProtocolError(
            "wrong_session",
            f"{wire}: session mismatch: expected {session:#018x}, got {h.session:#018x} (a message of another run)",
        )


def _fmt_f64(v: float) -> str:
    # Rust's Display of f64: NaN, inf, -inf
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return repr(v)


def check_actuation(a: Actuation) -> None:
    """Header, finite `u`, `path <= 6`, zero reserved bytes and flag bits (`Actuation::check`).
    Not the session nor `answers_seq`."""
    w = Actuation.type_name()
    check_header(a.header, KIND_ACTUATION)
    if not math.isfinite(a.u):
        raise ProtocolError("non_finite", f"{w}: field `u` must be finite, got {_fmt_f64(a.u)}")
    if a.path >= len(STEP_PATH_NAMES):
        raise ProtocolError("invalid_field", f"{w}: field `path` = {a.path}: StepPath discriminant must be 0..=6")
    if bytes(a._reserved0) != b"\0\0\0":
        raise ProtocolError("invalid_field", f"{w}: field `_reserved0` = 0: reserved bytes must be 0")
    if a.flags & ~ACTUATION_FLAGS_ALL:
        raise ProtocolError("invalid_field", f"{w}: field `flags` = {a.flags}: reserved bits set")


def check_controller_hello(h: ControllerHello) -> None:
    """Header, UTF-8 name, no reserved bits or bytes (`ControllerHello::check`)."""
    check_header(h.header, KIND_CONTROLLER_HELLO)
    w = ControllerHello.type_name()
    if decode_name(h.controller) is None:
        raise ProtocolError("invalid_field", f"{w}: field `controller` = 0: not UTF-8")
    if h.flags & ~CONTROLLER_HELLO_FLAGS_ALL:
        raise ProtocolError("invalid_field", f"{w}: field `flags` = {h.flags}: reserved bits set")
    if h._reserved0 != 0:
        raise ProtocolError("invalid_field", f"{w}: field `_reserved0` = {h._reserved0}: reserved bytes must be 0")


def check_measurement(m: Measurement) -> None:
    """Header, finite `y` and `u_applied`, known source, no reserved flags (`Measurement::check`)."""
    w = Measurement.type_name()
    check_header(m.header, KIND_MEASUREMENT)
    for field in ("y", "u_applied"):
        v = getattr(m, field)
        if not math.isfinite(v):
            raise ProtocolError("non_finite", f"{w}: field `{field}` must be finite, got {_fmt_f64(v)}")
    if m.u_applied_source > SOURCE_WATCHDOG:
        raise ProtocolError("invalid_field", f"{w}: field `u_applied_source` = {m.u_applied_source}: must be 0..=3")
    if m.flags & ~MEASUREMENT_FLAGS_ALL:
        raise ProtocolError("invalid_field", f"{w}: field `flags` = {m.flags}: reserved bits set")


def check_plant_hello(h: PlantHello) -> None:
    """The checks of `PlantHello::check` (a plant validates its own hello before sending it)."""
    w = PlantHello.type_name()
    check_header(h.header, KIND_PLANT_HELLO)
    if not math.isfinite(h.ts):
        raise ProtocolError("non_finite", f"{w}: field `ts` must be finite, got {_fmt_f64(h.ts)}")
    if h.ts <= 0.0:
        raise ProtocolError("invalid_value", f"{w}: field `ts` = {h.ts}: must be > 0")
    for field in ("u_min", "u_max", "du_min", "du_max"):
        if math.isnan(getattr(h, field)):
            raise ProtocolError("non_finite", f"{w}: field `{field}` must be finite, got NaN")
    if h.u_min >= h.u_max:
        raise ProtocolError("invalid_value", f"{w}: field `u_min` = {_fmt_f64(h.u_min)}: must be < u_max")
    if h.du_min > 0.0 or h.du_max < 0.0:
        raise ProtocolError("invalid_value", f"{w}: field `du_min` = {_fmt_f64(h.du_min)}: need du_min <= 0 <= du_max")
    for field in ("u_ss", "y0", "safe_input"):
        v = getattr(h, field)
        if not math.isfinite(v):
            raise ProtocolError("non_finite", f"{w}: field `{field}` must be finite, got {_fmt_f64(v)}")
    if h.mode not in (MODE_LOCKSTEP, MODE_REALTIME):
        raise ProtocolError("invalid_field", f"{w}: field `mode` = {h.mode}: must be 0 (lockstep) or 1 (realtime)")
    if h.mode == MODE_REALTIME and h.ts_wall_ns == 0:
        raise ProtocolError("invalid_field", f"{w}: field `ts_wall_ns` = 0: must be > 0 in realtime mode")
    if decode_name(h.model) is None:
        raise ProtocolError("invalid_field", f"{w}: field `model` = 0: not UTF-8")
    if decode_name(h.scenario) is None:
        raise ProtocolError("invalid_field", f"{w}: field `scenario` = 0: not UTF-8")
    for field in ("y", "u_applied"):
        v = getattr(h, field)
        if not math.isfinite(v):
            raise ProtocolError("non_finite", f"{w}: field `{field}` must be finite, got {_fmt_f64(v)}")
    if h.announce not in (ANNOUNCE_START, ANNOUNCE_STATE, ANNOUNCE_ACCEPTED, ANNOUNCE_REFUSED):
        raise ProtocolError("invalid_field", f"{w}: field `announce` = {h.announce}: must be 0..=3")


if __name__ == "__main__":
    print(f"madrpc_wire: layout OK, fingerprint {fnv1a64(CANONICAL_LAYOUT.encode()):#018x}")
    for s in WIRE_STRUCTS:
        print(f"  {s.type_name()}: size {ctypes.sizeof(s)}, align {ctypes.alignment(s)}")
