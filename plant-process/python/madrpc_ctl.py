#!/usr/bin/env python3
"""Live commands to a running MADRPC loop from Python (docs/protocol.md section 11).

The same requests as ``madrpc ctl``, over the request-response service ``madrpc/<loop>/command``
with the ``iceoryx2`` PyPI package; the reply is printed as JSON. Exit codes as ``madrpc ctl``:
0 accepted, 1 error, 2 usage, 4 no controller (or no reply in time), 6 refused.

    python madrpc_ctl.py --loop demo status
    python madrpc_ctl.py --loop demo setpoint 20 --ramp 5
    python madrpc_ctl.py --loop demo tune wo=12 p=30 c=5
    python madrpc_ctl.py --loop demo limits u_max=20 du_max=2
    python madrpc_ctl.py --loop demo hold | resume | stop

The structs are checked at import time against the canonical layout text of the document (its
FNV-1a 64 hash must equal ``COMMAND_FINGERPRINT``), like ``madrpc_wire.py`` does for the samples.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import sys
import time

import madrpc_wire as w

COMMAND_FINGERPRINT = 0xCF9730A25C0DB2F6
KIND_COMMAND_REQUEST = 5
KIND_COMMAND_REPLY = 6
NOT_APPLIED = (1 << 64) - 1

COMMANDS = {"status": 1, "setpoint": 2, "limits": 3, "tune": 4, "hold": 5, "resume": 6, "stop": 7}
ARG_NAMES = {
    "setpoint": ("r", "ramp"),
    "limits": ("u_min", "u_max", "du_min", "du_max"),
    "tune": ("wo", "gamma", "lambda", "p", "c"),
}
REFUSAL_CODES = ("none", "malformed", "forbidden", "busy", "unsupported", "overload")

EXIT_ACCEPTED, EXIT_ERROR, EXIT_USAGE, EXIT_NO_CONTROLLER, EXIT_REFUSED = 0, 1, 2, 4, 6


class CommandRequest(ctypes.Structure):
    """`madrpc::CommandRequest::v1`, 96 bytes."""

    _fields_ = [
        ("header", w.Header),
        ("command", ctypes.c_uint32),
        ("present", ctypes.c_uint32),
        ("args", ctypes.c_double * 6),
    ]

    @staticmethod
    def type_name() -> str:
        return "madrpc::CommandRequest::v1"


class CommandReply(ctypes.Structure):
    """`madrpc::CommandReply::v1`, 360 bytes."""

    _fields_ = [
        ("header", w.Header),
        ("status", ctypes.c_uint32),
        ("code", ctypes.c_uint32),
        ("applied_k", ctypes.c_uint64),
        ("k", ctypes.c_uint64),
        ("y", ctypes.c_double),
        ("r", ctypes.c_double),
        ("u", ctypes.c_double),
        ("state", ctypes.c_uint32),
        ("_reserved0", ctypes.c_uint32),
        ("paths", ctypes.c_uint64 * 7),
        ("latency_ns", ctypes.c_uint64 * 4),
        ("faults", ctypes.c_uint64 * 6),
        ("message", ctypes.c_uint8 * 128),
    ]

    @staticmethod
    def type_name() -> str:
        return "madrpc::CommandReply::v1"


# docs/protocol.md section 11, verbatim.
COMMAND_CANONICAL_LAYOUT = """\
struct madrpc::Header::v1 size=40 align=8
  magic: u32 @0 +4
  version: u16 @4 +2
  kind: u16 @6 +2
  fingerprint: u64 @8 +8
  session: u64 @16 +8
  seq: u64 @24 +8
  stamp_ns: u64 @32 +8
struct madrpc::CommandRequest::v1 size=96 align=8
  header: Header @0 +40
  command: u32 @40 +4
  present: u32 @44 +4
  args: [f64; 6] @48 +48
struct madrpc::CommandReply::v1 size=360 align=8
  header: Header @0 +40
  status: u32 @40 +4
  code: u32 @44 +4
  applied_k: u64 @48 +8
  k: u64 @56 +8
  y: f64 @64 +8
  r: f64 @72 +8
  u: f64 @80 +8
  state: u32 @88 +4
  _reserved0: u32 @92 +4
  paths: [u64; 7] @96 +56
  latency_ns: [u64; 4] @152 +32
  faults: [u64; 6] @184 +48
  message: [u8; 128] @232 +128
"""


def _self_check() -> None:
    assert w.fnv1a64(COMMAND_CANONICAL_LAYOUT.encode()) == COMMAND_FINGERPRINT, "command layout text and fingerprint differ"
    assert ctypes.sizeof(CommandRequest) == 96 and ctypes.alignment(CommandRequest) == 8
    assert ctypes.sizeof(CommandReply) == 360 and ctypes.alignment(CommandReply) == 8
    for name, off in [("args", 48), ("applied_k", 48), ("state", 88), ("paths", 96), ("faults", 184), ("message", 232)]:
        s = CommandRequest if name == "args" else CommandReply
        assert getattr(s, name).offset == off, f"{s.type_name()}.{name}"


_self_check()


def build_request(command: str, values: dict[str, float]) -> CommandRequest:
    req = CommandRequest()
    req.header.magic = w.PROTOCOL_MAGIC
    req.header.version = w.PROTOCOL_VERSION
    req.header.kind = KIND_COMMAND_REQUEST
    req.header.fingerprint = COMMAND_FINGERPRINT
    req.header.session = 0  # any run of the loop
    req.header.seq = os.getpid()
    req.header.stamp_ns = time.monotonic_ns()
    req.command = COMMANDS[command]
    for i, name in enumerate(ARG_NAMES.get(command, ())):
        if name in values:
            req.args[i] = values[name]
            req.present |= 1 << i
    return req


def reply_json(loop: str, command: str, r: CommandReply) -> dict:
    num = lambda v: None if math.isnan(v) else v  # noqa: E731
    k_or_none = lambda k: None if k == NOT_APPLIED else k  # noqa: E731
    msg = bytes(r.message).split(b"\0", 1)[0].decode("utf-8", "replace")
    j = {
        "loop": loop,
        "command": command,
        "status": "accepted" if r.status == 0 else "refused",
        "code": REFUSAL_CODES[r.code] if r.code < len(REFUSAL_CODES) else "unknown",
        "message": msg,
        "applied_k": k_or_none(r.applied_k),
        "session": hex(r.header.session),
        "k": k_or_none(r.k),
        "y": num(r.y),
        "r": num(r.r),
        "u": num(r.u),
    }
    if r.status == 0:
        j["paths"] = dict(zip(w.STEP_PATH_NAMES, list(r.paths)))
        j["latency_ns"] = dict(zip(("p50", "p99", "p999", "max"), list(r.latency_ns)))
        j["faults"] = dict(
            zip(("received", "handled", "rejected", "lost_samples", "timeouts", "commands_refused"), list(r.faults))
        )
        j["state"] = {"held": bool(r.state & 1), "ramping": bool(r.state & 2), "rebuilding": bool(r.state & 4),
                      "stopping": bool(r.state & 8), "setpoint_overridden": bool(r.state & 16)}
    return j


def send(loop: str, req: CommandRequest, timeout_s: float) -> CommandReply | None:
    """One request on madrpc/<loop>/command; the reply, or None when none came in time."""
    import iceoryx2 as iox2

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(f"madrpc-ctl-py-{loop}-{os.getpid()}"))
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )
    # the controller creates the service (with its QoS); a client only opens it
    service = node.service_builder(iox2.ServiceName.new(f"madrpc/{loop}/command")).request_response(CommandRequest, CommandReply).open()
    client = service.client_builder().create()
    pending = client.send_copy(req)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        resp = pending.receive()
        if resp is not None:
            r = CommandReply()
            ctypes.memmove(ctypes.addressof(r), resp.payload_ptr, ctypes.sizeof(CommandReply))
            resp.delete()
            return r
        time.sleep(0.001)
    return None


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loop", default="default")
    ap.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the reply")
    ap.add_argument("command", choices=sorted(COMMANDS))
    ap.add_argument("args", nargs="*", help="setpoint: R; limits/tune: KEY=VALUE ...")
    ap.add_argument("--ramp", type=float)
    a = ap.parse_args(argv)
    values: dict[str, float] = {}
    try:
        if a.command == "setpoint":
            if len(a.args) != 1:
                ap.error("setpoint takes one value R")
            values["r"] = float(a.args[0])
            if a.ramp is not None:
                values["ramp"] = a.ramp
        elif a.command in ("limits", "tune"):
            for kv in a.args:
                key, _, value = kv.partition("=")
                if key not in ARG_NAMES[a.command] or not value:
                    ap.error(f"{kv!r}: expected KEY=VALUE with KEY one of {', '.join(ARG_NAMES[a.command])}")
                values[key] = float(value)
        elif a.args:
            ap.error(f"{a.command} takes no arguments")
    except ValueError as e:
        ap.error(str(e))
    try:
        r = send(a.loop, build_request(a.command, values), a.timeout)
    except Exception as e:  # iceoryx2 raises when the service does not exist
        print(f"error: loop {a.loop!r}: {e} (no controller runs this loop?)", file=sys.stderr)
        return EXIT_NO_CONTROLLER
    if r is None:
        print(f"error: no reply from the controller of loop {a.loop!r} within {a.timeout} s", file=sys.stderr)
        return EXIT_NO_CONTROLLER
    if r.header.fingerprint != COMMAND_FINGERPRINT or r.header.kind != KIND_COMMAND_REPLY:
        print("error: the reply is not a CommandReply of this protocol", file=sys.stderr)
        return EXIT_ERROR
    print(json.dumps(reply_json(a.loop, a.command, r), indent=2, sort_keys=True))
    return EXIT_ACCEPTED if r.status == 0 else EXIT_REFUSED


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
