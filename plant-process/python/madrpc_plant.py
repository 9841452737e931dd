#!/usr/bin/env python3
"""An external MADRPC plant in Python ("bring your own plant").

Serves one scenario's plant over iceoryx2 (PyPI `iceoryx2==0.10.0`) to a MADRPC controller
process, speaking the protocol of docs/protocol.md exactly like the Rust `plant-process`:

    python madrpc_plant.py --scenario gf|dcmotor|gr|PATH.toml [--loop NAME]
                           [--mode lockstep|realtime] [--ts-wall DUR] [--wait spin|event]
                           [--watchdog-misses N] [--safe-input U] [--session ID]
                           [--give-up DUR] [--start-timeout DUR] [--spin-margin DUR]
                           [--report FILE]

Exit codes (as plant-process): 0 completed or stopped by SIGINT/SIGTERM (after publishing
END_OF_RUN | INTERRUPTED), 1 set-up error, 2 usage, 3 incompatible controller, 4 no controller
within the start time-out or gave up waiting for an actuation.

The linear benchmark plants (`gf`, `dc_motor`, `gr`) are simulated with an exact zero-order hold
of the same state-space realisations as `plant-process/src/plants/models.rs`; the parameters,
limits, sample time, duration, `u_ss` and events come from the scenario TOML files in
`plant-process/scenarios/` (read with `tomllib`), so they never drift from the Rust side.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import dataclasses
import json
import math
import os
import re
import signal
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import madrpc_wire as w  # noqa: E402  (checks the ABI at import)

SCENARIO_DIR = HERE.parent / "scenarios"
PROG = "madrpc_plant.py"

EXIT_OK, EXIT_SETUP, EXIT_USAGE, EXIT_INCOMPATIBLE, EXIT_NO_CONTROLLER = 0, 1, 2, 3, 4

CLAMP_TOLERANCE = 1e-9
STOP_CHECK_NS = 100_000_000  # longest blocking wait between checks of the termination flag
HANDSHAKE_POLL_S = 0.001
UNBOUNDED_SAMPLES = (1 << 64) - 1  # PlantHello.n_samples of an open-ended run (docs/protocol.md §6a)
RTT_WINDOW = 1_000_000  # round trips kept for the report of an open-ended run (the latest ones)
ANSWERED_SPAN = 1024  # samples whose answered flag is remembered (duplicate vs stale)
MAX_ORDER = 16


def mono_ns() -> int:
    return time.monotonic_ns()  # CLOCK_MONOTONIC on Linux, same clock as the Rust side


class SetupError(Exception):
    pass


# --- durations ----------------------------------------------------------------------------------

_DUR = re.compile(r"^\s*([0-9]+(?:\.[0-9]*)?|\.[0-9]+)\s*(ns|us|µs|ms|s|min)\s*$")
_SCALE = {"ns": 1e-9, "us": 1e-6, "µs": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0}


def parse_duration_ns(s: str) -> int:
    """`1ms`, `100us`, `0.05s`, `2s`, `500ns`, `1.5min` -> ns (> 0), like plant-process."""
    m = _DUR.match(s)
    if not m:
        raise argparse.ArgumentTypeError(f"duration {s!r} needs a number and a unit (ns, us, ms, s, min), e.g. `1ms`")
    ns = round(float(m.group(1)) * _SCALE[m.group(2)] * 1e9)
    if ns <= 0:
        raise argparse.ArgumentTypeError(f"duration {s!r} must be > 0")
    return ns


def parse_session(s: str) -> int:
    try:
        v = int(s[2:], 16) if s.lower().startswith("0x") else int(s, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"session id {s!r}: not a decimal or 0x-hex u64") from None
    if v == 0:
        raise argparse.ArgumentTypeError("session id must not be 0")
    if not 0 < v < 1 << 64:
        raise argparse.ArgumentTypeError(f"session id {s!r} is not a u64")
    return v


def parse_loop_name(s: str) -> str:
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}", s):
        raise argparse.ArgumentTypeError(
            f"invalid loop name {s!r}: 1-64 characters of [A-Za-z0-9_-], starting with a letter or digit"
        )
    return s


def random_session() -> int:
    while True:
        v = int.from_bytes(os.urandom(8), "little")
        if v:
            return v


# --- small dense linear algebra (lists of lists) ------------------------------------------------


def mat_mul(a, b):
    n, m, p = len(a), len(b), len(b[0])
    return [[math.fsum(a[i][k] * b[k][j] for k in range(m)) for j in range(p)] for i in range(n)]


def expm(m):
    """Matrix exponential by scaling and squaring of a Taylor series (converged to round-off)."""
    n = len(m)
    norm1 = max(sum(abs(m[i][j]) for i in range(n)) for j in range(n))
    if not math.isfinite(norm1) or norm1 > 1e6:
        raise SetupError(f"||[A B; 0 0] Ts||_1 = {norm1:e}: sample time far too long for the model's time constants")
    s = max(0, math.ceil(math.log2(norm1 / 0.25))) if norm1 > 0.25 else 0
    scale = 2.0**-s
    x = [[v * scale for v in row] for row in m]
    result = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
    term = [row[:] for row in result]
    for k in range(1, 40):
        term = mat_mul(term, x)
        term = [[v / k for v in row] for row in term]
        result = [[result[i][j] + term[i][j] for j in range(n)] for i in range(n)]
        if max(abs(v) for row in term for v in row) < 1e-18:
            break
    for _ in range(s):
        result = mat_mul(result, result)
    return result


def solve(a, b):
    """Solve a x = b by Gaussian elimination with partial pivoting; None if (numerically) singular."""
    n = len(a)
    m = [a[i][:] + [b[i]] for i in range(n)]
    scale = max(abs(v) for row in a for v in row) or 1.0
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(m[r][c]))
        if abs(m[p][c]) <= 1e-12 * scale:
            return None
        m[c], m[p] = m[p], m[c]
        for r in range(c + 1, n):
            f = m[r][c] / m[c][c]
            for j in range(c, n + 1):
                m[r][j] -= f * m[c][j]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        x[r] = (m[r][n] - sum(m[r][j] * x[j] for j in range(r + 1, n))) / m[r][r]
    return x


# --- plant models (the realisations of plant-process/src/plants/models.rs) ----------------------

RULES = {
    "finite": ("must be finite", lambda v: True),
    "positive": ("must be finite and > 0", lambda v: v > 0.0),
    "nonzero": ("must be finite and != 0", lambda v: v != 0.0),
}


def dc_motor_ss(p):
    k, t = p["k"], p["t"]
    a = [[0.0, 1.0], [0.0, -1.0 / t]]
    return a, [0.0, k / t], [1.0, 0.0]


def gf_ss(p):
    k, bb = p["k"], p["b"]
    taus = [1.0, bb, bb * bb, bb * bb * bb]
    a = [[0.0] * 4 for _ in range(4)]
    for i, tau in enumerate(taus):
        a[i][i] = -1.0 / tau
        if i > 0:
            a[i][i - 1] = 1.0 / tau
    b = [k / taus[0], 0.0, 0.0, 0.0]
    return a, b, [0.0, 0.0, 0.0, 1.0]


def gr_ss(p, order):
    bz, t = p["b"], p["t"]
    n = order
    a = [[0.0] * n for _ in range(n)]
    for i in range(n):
        a[i][i] = -1.0 / t
        if i > 0:
            a[i][i - 1] = 1.0 / t
    b = [0.0] * n
    b[0] = 1.0 / t
    c = [0.0] * n
    c[n - 1] = 1.0 + bz / t
    c[n - 2] = -bz / t
    return a, b, c


# model name -> (parameter rules in order, realisation)
MODELS = {
    "dc_motor": ({"k": "nonzero", "t": "positive"}, lambda p, _o: dc_motor_ss(p)),
    "gf": ({"k": "nonzero", "b": "positive"}, lambda p, _o: gf_ss(p)),
    "gr": ({"b": "finite", "t": "positive"}, gr_ss),
}


class LinearPlant:
    """`x' = A x + B (u + d)`, `y = C x`, sampled with an exact ZOH: exp([[A, B], [0, 0]] Ts)."""

    def __init__(self, model: str, params: dict, order: int, ts: float, u_ss: float):
        self.model = model
        self.rules, self.realise = MODELS[model]
        self.params = dict(params)
        self.order = order
        self.ts = ts
        for name, v in self.params.items():
            self._check_param(name, v)
        self.a, self.b, self.c = self.realise(self.params, order)
        self.ad, self.bd = self._zoh(self.a, self.b)
        self.x = self._steady_state(u_ss)
        self.disturbance = 0.0

    def _check_param(self, name, v):
        rule, holds = RULES[self.rules[name]]
        if not (isinstance(v, float) and math.isfinite(v) and holds(v)):
            raise SetupError(f"plant `{self.model}`: parameter `{name}` = {v} is invalid: {rule}")

    def _zoh(self, a, b):
        n = len(a)
        m = [[0.0] * (n + 1) for _ in range(n + 1)]
        for i in range(n):
            for j in range(n):
                m[i][j] = a[i][j] * self.ts
            m[i][n] = b[i] * self.ts
        e = expm(m)
        if not all(math.isfinite(v) for row in e for v in row):
            raise SetupError(f"plant `{self.model}`: matrix exponential is not finite")
        return [row[:n] for row in e[:n]], [e[i][n] for i in range(n)]

    def _steady_state(self, u):
        n = len(self.a)
        x = solve(self.a, [-bi * u for bi in self.b])
        if x is None:  # integrating plant: only u = 0 has an equilibrium (the zero state)
            if u == 0.0:
                return [0.0] * n
            raise SetupError(
                f"plant `{self.model}` has no steady state under u_ss = {u}: the plant is integrating "
                "(A is singular): it has no steady state under a non-zero constant input; use u_ss = 0"
            )
        return x

    def output(self) -> float:
        return math.fsum(ci * xi for ci, xi in zip(self.c, self.x))

    def advance(self, u: float) -> None:
        ue = u + self.disturbance
        ad, bd, x = self.ad, self.bd, self.x
        self.x = [sum(r[j] * x[j] for j in range(len(x))) + bd_i * ue for r, bd_i in zip(ad, bd)]

    def apply(self, ev: dict) -> None:
        kind = ev["kind"]
        if kind == "input_disturbance":
            v = float(ev["value"])
            if not math.isfinite(v):
                raise SetupError(f"plant `{self.model}`: parameter `input_disturbance` = {v} is invalid: must be finite")
            self.disturbance = v
            return
        name = ev["param"]
        if name not in self.rules:
            raise SetupError(f"plant `{self.model}` has no parameter `{name}` (known: {', '.join(self.rules)})")
        v = float(ev["value"]) if kind == "set_param" else self.params[name] * float(ev["factor"])
        self._check_param(name, v)
        params = dict(self.params, **{name: v})
        a, b, c = self.realise(params, self.order)
        self.ad, self.bd = self._zoh(a, b)  # re-discretise, keep the continuous state
        self.a, self.b, self.c, self.params = a, b, c, params


# --- scenario -----------------------------------------------------------------------------------


@dataclass
class RunSpec:
    name: str
    model: str
    ts: float
    duration: float
    time_unit: str
    u_ss: float
    n_samples: int
    u_min: float
    u_max: float
    du_min: float
    du_max: float
    events: list  # [(k, event dict)], sorted by k (stable)
    plant: LinearPlant


def scenario_path(arg: str) -> Path:
    p = Path(arg)
    if arg.endswith(".toml") or os.sep in arg or p.is_file():
        return p
    return SCENARIO_DIR / f"{arg}.toml"


def load_scenario(arg: str) -> RunSpec:
    path = scenario_path(arg)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        known = sorted(q.stem for q in SCENARIO_DIR.glob("*.toml"))
        raise SetupError(f"unknown scenario {arg!r} (no file {path}; built-in: {', '.join(known)})") from None
    except tomllib.TOMLDecodeError as e:
        raise SetupError(f"scenario {path}: {e}") from None
    origin = str(path)

    def num(table, key, default=None):
        v = table.get(key, default)
        if v is None:
            raise SetupError(f"scenario {origin}: missing `{key}`")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SetupError(f"scenario {origin}: `{key}` must be a number")
        return float(v)

    name = doc.get("name") or path.stem
    ts = num(doc, "ts")
    duration = num(doc, "duration")
    u_ss = num(doc, "u_ss", 0.0)
    if not (math.isfinite(ts) and ts > 0):
        raise SetupError(f"scenario {origin}: `ts` = {ts} must be finite and > 0")
    if not (math.isfinite(duration) and duration > 0):
        raise SetupError(f"scenario {origin}: `duration` = {duration} must be finite and > 0")
    plant_t = doc.get("plant", {})
    model = plant_t.get("model")
    if model not in MODELS:
        raise SetupError(
            f"scenario {origin}: plant model {model!r} is not supported by the Python plant (supported: {', '.join(MODELS)})"
        )
    rules = MODELS[model][0]
    params = {p: num(plant_t, p) for p in rules}
    order = int(plant_t.get("order", 3)) if model == "gr" else 0
    if model == "gr" and not 2 <= order <= MAX_ORDER:
        raise SetupError(f"scenario {origin}: G_R order {order} must be within 2..={MAX_ORDER}")
    lim = doc.get("limits", {})
    u_min = num(lim, "u_min", -math.inf)
    u_max = num(lim, "u_max", math.inf)
    du_min = num(lim, "du_min", -math.inf)
    du_max = num(lim, "du_max", math.inf)
    if not u_min < u_max:
        raise SetupError(f"scenario {origin}: u_min = {u_min} must be < u_max = {u_max}")
    if du_min > 0 or du_max < 0:
        raise SetupError(f"scenario {origin}: need du_min <= 0 <= du_max, got du_min = {du_min}, du_max = {du_max}")
    if not (math.isfinite(u_ss) and u_min <= u_ss <= u_max):
        raise SetupError(f"scenario {origin}: u_ss = {u_ss} must be finite and within [{u_min}, {u_max}]")
    n_samples = round(duration / ts) + 1
    events = []
    for e in doc.get("events", []):
        t = num(e, "t")
        if not 0.0 <= t <= duration:
            raise SetupError(f"scenario {origin}: event at t = {t} lies outside the run [0, {duration}]")
        if e.get("kind") not in ("input_disturbance", "set_param", "scale_param"):
            raise SetupError(f"scenario {origin}: unknown event kind {e.get('kind')!r}")
        events.append((round(t / ts), e))
    events.sort(key=lambda kv: kv[0])
    try:
        plant = LinearPlant(model, params, order, ts, u_ss)
        # every event must apply (scenario validation, as the Rust loader does)
        probe = LinearPlant(model, params, order, ts, u_ss)
        for _, e in events:
            probe.apply(e)
    except SetupError as e:
        raise SetupError(f"scenario `{name}`: {e}") from None
    return RunSpec(name, model, ts, duration, doc.get("time_unit", "s"), u_ss, n_samples, u_min, u_max, du_min, du_max, events, plant)


# --- actuator: clamp, hold, watchdog (plant-process/src/server/actuator.rs) ----------------------


@dataclass
class Actuator:
    u_min: float
    u_max: float
    du_min: float
    du_max: float
    u_prev: float
    safe_input: float
    watchdog_misses: int
    consecutive_misses: int = 0
    watchdog_active: bool = False
    stats: dict = field(
        default_factory=lambda: {
            "clamps": 0,
            "max_clamp": 0.0,
            "misses": 0,
            "max_consecutive_misses": 0,
            "watchdog_activations": 0,
            "watchdog_samples": 0,
            "first_watchdog_sample": None,
            "watchdog_recoveries": 0,
        }
    )

    def __post_init__(self):
        self.safe_input = min(max(self.safe_input, self.u_min), self.u_max)

    def clamp(self, u: float) -> float:
        lo = max(self.u_min, self.u_prev + self.du_min)
        hi = min(self.u_max, self.u_prev + self.du_max)
        return min(max(u, lo), hi)

    def on_actuation(self, u_cmd: float):
        if self.watchdog_active:
            self.watchdog_active = False
            self.stats["watchdog_recoveries"] += 1
        self.consecutive_misses = 0
        u = self.clamp(u_cmd)
        flags = 0
        d = abs(u - u_cmd)
        if d > CLAMP_TOLERANCE:
            self.stats["clamps"] += 1
            flags |= w.CLAMPED
        self.stats["max_clamp"] = max(self.stats["max_clamp"], d)
        self.u_prev = u
        return u, w.SOURCE_CONTROLLER, flags

    def on_miss(self, k: int):
        st = self.stats
        st["misses"] += 1
        self.consecutive_misses += 1
        st["max_consecutive_misses"] = max(st["max_consecutive_misses"], self.consecutive_misses)
        flags = w.DEADLINE_MISS
        if self.watchdog_misses > 0 and self.consecutive_misses >= self.watchdog_misses:
            if not self.watchdog_active:
                self.watchdog_active = True
                st["watchdog_activations"] += 1
                if st["first_watchdog_sample"] is None:
                    st["first_watchdog_sample"] = k
                eprint(f"WATCHDOG engaged at sample {k}: ramping to the safe input {self.safe_input}")
            st["watchdog_samples"] += 1
            self.u_prev = self.clamp(self.safe_input)
            return self.u_prev, w.SOURCE_WATCHDOG, flags | w.WATCHDOG_ACTIVE
        return self.u_prev, w.SOURCE_HELD, flags


# --- signals ------------------------------------------------------------------------------------

_stop_signal: int | None = None


def _on_signal(signum, _frame):
    global _stop_signal
    if _stop_signal is None:
        _stop_signal = signum


def eprint(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr, flush=True)


def minimise_timer_slack() -> None:
    """prctl(PR_SET_TIMERSLACK, 1): precise sleeps (as the Rust plant)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, ctypes.c_ulong(1), 0, 0, 0)
    except (OSError, AttributeError):
        pass


# --- transport ----------------------------------------------------------------------------------

DATA_QOS = dict(history=0, buffer=8, publishers=1)
HELLO_QOS = dict(history=1, buffer=2, publishers=1)
# the controller's services take two publishers: the controller in charge and one taking over
ACTUATION_QOS = dict(DATA_QOS, publishers=2)
CONTROLLER_HELLO_QOS = dict(HELLO_QOS, publishers=2)
LOCKSTEP_HELLO_CHECK_NS = 10_000_000  # lockstep: how often a waiting plant looks for a new controller
DEFAULT_SILENCE = 5  # consecutive misses after which a silent controller may be replaced (watchdog off)


def _pid_of(p) -> int:
    """iceoryx2's `UniqueNodeId.pid(service_type)` as an int (a plain int or an object with `value`)."""
    if isinstance(p, int):
        return p
    v = getattr(p, "value", p)
    return int(v() if callable(v) else v)


def pid_alive(pid: int) -> bool:
    """Whether process `pid` runs (exists and is not a zombie)."""
    if pid <= 0:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


class Seat:
    """Who controls the plant (docs/protocol.md section 5): state requests are answered with a
    re-sent PlantHello carrying the current state; a ControllerHello of the session from a new
    node is accepted when the controller in charge is gone (dead, or silent for `silence`
    samples) or the newcomer asks to take over (TAKE_OVER); every decision is announced."""

    def __init__(self, ports, hello, node, pid, name):
        self.ports, self.hello, self.node, self.pid, self.name = ports, hello, node, pid, name
        self.handshakes, self.refused, self.take_overs, self.state_requests = 1, 0, 0, 0

    def announce(self, why, k, y, u_applied):
        h = self.hello
        h.header.seq += 1
        h.header.stamp_ns = mono_ns()
        h.k, h.y, h.u_applied = k, y, u_applied
        h.controller_pid = max(self.pid, 0)
        h.announce = why
        self.ports.send_hello(h)

    def look(self, k, y, u_applied, misses, silence):
        answered_request = False
        for _ in range(4):  # bounded work per look
            got = self.ports.try_controller_hello()
            if got is None:
                break
            h, origin = got
            try:
                w.check_controller_hello(h)
            except w.ProtocolError:
                continue
            if h.header.session == 0:  # a state request
                if not answered_request:
                    answered_request = True
                    self.state_requests += 1
                    self.announce(w.ANNOUNCE_STATE, k, y, u_applied)
                continue
            if h.header.session != self.hello.header.session or origin[0] == self.node:
                continue
            name = w.decode_name(h.controller) or "<invalid utf-8>"
            alive = pid_alive(self.pid)
            silent = silence > 0 and misses >= silence
            if h.flags & w.TAKE_OVER or not alive or silent:
                if alive and not silent:
                    self.take_overs += 1
                self.node, self.pid, self.name = origin[0], origin[1], name
                self.handshakes += 1
                eprint(f"controller `{name}` (pid {origin[1]}) said hello at sample {k}: it controls the plant from now on")
                self.announce(w.ANNOUNCE_ACCEPTED, k, y, u_applied)
            else:
                self.refused += 1
                eprint(
                    f"REFUSED the hand-shake of controller `{name}` (pid {origin[1]}) at sample {k}: "
                    f"controller pid {self.pid} is alive and in control (a new controller must pass --take-over)"
                )
                self.announce(w.ANNOUNCE_REFUSED, k, y, u_applied)


class Ports:
    """The plant side of a loop (docs/protocol.md section 4), with iceoryx2's Python bindings."""

    def __init__(self, iox2, loop: str, wait: str):
        self.iox2 = iox2
        prefix = f"madrpc/{loop}"
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(f"madrpc-plant-{loop}"))
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        # stale resources of dead (SIGKILLed) nodes first, so a restart works
        self.node.blocking_cleanup_dead_nodes(iox2.Duration.from_secs(2))
        # subscribers before publishers (a controller that has seen the hello can rely on its
        # actuations being received)
        act_svc = self._pubsub(f"{prefix}/actuation", w.Actuation, ACTUATION_QOS)
        self.actuation = act_svc.subscriber_builder().buffer_size(ACTUATION_QOS["buffer"]).create()
        ch_svc = self._pubsub(f"{prefix}/controller_hello", w.ControllerHello, CONTROLLER_HELLO_QOS)
        self.controller_hello = ch_svc.subscriber_builder().buffer_size(CONTROLLER_HELLO_QOS["buffer"]).create()
        m_svc = self._pubsub(f"{prefix}/measurement", w.Measurement, DATA_QOS)
        self.measurement = self._publisher(m_svc, f"{prefix}/measurement")
        h_svc = self._pubsub(f"{prefix}/hello", w.PlantHello, HELLO_QOS)
        self.hello = self._publisher(h_svc, f"{prefix}/hello")
        self.measurement_event = self._event(f"{prefix}/measurement_event")
        self.notifier = self.measurement_event.notifier_builder().create()
        self.actuation_event = self._event(f"{prefix}/actuation_event")
        self.listener = None
        self.waitset = None
        if wait == "event":
            self.listener = self.actuation_event.listener_builder().create()
            # Listener.timed_wait rounds its time-out up to the kernel tick (several ms late);
            # a WaitSet (epoll) times out to the ms, so the per-sample wait uses a WaitSet.
            self.waitset = iox2.WaitSetBuilder.new().signal_handling_mode(iox2.SignalHandlingMode.Disabled).create(iox2.ServiceType.Ipc)
            self._guard = self.waitset.attach_notification(self.listener)
        self._services = (act_svc, ch_svc, m_svc, h_svc)
        self._buf = w.Actuation()
        self._hbuf = w.ControllerHello()

    def _pubsub(self, name, t, qos):
        iox2 = self.iox2
        last = None
        for _ in range(20):  # retried briefly while the peer is creating it
            try:
                return (
                    self.node.service_builder(iox2.ServiceName.new(name))
                    .publish_subscribe(t)
                    .max_publishers(qos["publishers"])
                    .max_subscribers(4)
                    .max_nodes(8)
                    .history_size(qos["history"])
                    .subscriber_max_buffer_size(qos["buffer"])
                    .subscriber_max_borrowed_samples(2)
                    .enable_safe_overflow(True)
                    .open_or_create()
                )
            except Exception as e:  # iceoryx2 raises PublishSubscribeOpenOrCreateError
                last = e
                time.sleep(0.01)
        raise SetupError(
            f"iceoryx2: cannot open or create publish-subscribe service `{name}`: {last!r} "
            "(incompatible types or QoS mean the peer was built from another shared-types)"
        )

    def _publisher(self, svc, name):
        try:
            return svc.publisher_builder().create()
        except Exception as e:
            raise SetupError(
                f"iceoryx2: cannot create publisher on `{name}`: {e!r} (only one publisher per service: "
                "is another process already serving this loop? choose another --loop)"
            ) from None

    def _event(self, name):
        iox2 = self.iox2
        last = None
        for _ in range(20):
            try:
                return (
                    self.node.service_builder(iox2.ServiceName.new(name))
                    .event()
                    .max_notifiers(4)
                    .max_listeners(4)
                    .max_nodes(8)
                    .event_id_max_value(15)
                    .open_or_create()
                )
            except Exception as e:
                last = e
                time.sleep(0.01)
        raise SetupError(f"iceoryx2: cannot open or create event service `{name}`: {last!r}")

    def send_measurement(self, m: w.Measurement) -> None:
        self.measurement.send_copy(m)
        self.notifier.notify()

    def send_hello(self, h: w.PlantHello) -> None:
        self.hello.send_copy(h)
        self.notifier.notify()

    def try_actuation(self):
        """The oldest buffered actuation (a copy; the chunk is released at once) and the
        publishing node's (id, pid) from iceoryx2's sample header, or None."""
        s = self.actuation.receive()
        if s is None:
            return None
        a = w.Actuation()
        ctypes.memmove(ctypes.addressof(a), s.payload_ptr, ctypes.sizeof(w.Actuation))
        node = s.header.node_id
        origin = (node.value, _pid_of(node.pid(self.iox2.ServiceType.Ipc)))
        s.delete()
        return a, origin

    def try_controller_hello(self):
        """The oldest buffered ControllerHello and its publishing node's (id, pid), or None."""
        s = self.controller_hello.receive()
        if s is None:
            return None
        h = w.ControllerHello()
        ctypes.memmove(ctypes.addressof(h), s.payload_ptr, ctypes.sizeof(w.ControllerHello))
        node = s.header.node_id
        origin = (node.value, _pid_of(node.pid(self.iox2.ServiceType.Ipc)))
        s.delete()
        return h, origin

    def drain_notifications(self) -> None:
        if self.listener is not None:
            self.listener.try_wait()

    def block(self, until_ns: int) -> None:
        """Event strategy: block until a notification or (about) `until_ns`; never later than it
        (the WaitSet's time-out has ms resolution, so it is rounded down; the rest is slept)."""
        rem = until_ns - mono_ns()
        if rem <= 0:
            return
        ms = rem // 1_000_000 - 1  # epoll rounds up to the next ms
        if ms >= 1:
            self.waitset.wait_and_process_with_timeout(self.iox2.Duration.from_millis(ms))
        else:
            time.sleep(min(rem, 50_000) * 1e-9)  # the last ms: short sleeps, polling in between


# --- the server loop (plant-process/src/server/run.rs) -------------------------------------------


@dataclass
class Rejections:
    stale: int = 0
    duplicate: int = 0
    future: int = 0
    wrong_session: int = 0
    bad_magic: int = 0
    bad_version: int = 0
    bad_fingerprint: int = 0
    wrong_kind: int = 0
    invalid: int = 0
    # published by a node other than the controller whose hello opened the session
    foreign: int = 0
    first_foreign_pid: int | None = None
    first_error: str | None = None

    def count(self, e: w.ProtocolError) -> None:
        if e.kind in ("bad_magic", "bad_version", "bad_fingerprint", "wrong_kind", "wrong_session"):
            setattr(self, e.kind, getattr(self, e.kind) + 1)
        else:
            self.invalid += 1
        if self.first_error is None:
            self.first_error = str(e)


def percentiles_us(values_ns):
    if not values_ns:
        return {}
    v = sorted(values_ns)

    def q(p):
        return v[min(len(v) - 1, max(0, math.ceil(p * len(v)) - 1))] / 1e3

    return {
        "count": len(v),
        "min_us": v[0] / 1e3,
        "p50_us": q(0.5),
        "p90_us": q(0.9),
        "p99_us": q(0.99),
        "p999_us": q(0.999),
        "max_us": v[-1] / 1e3,
        "mean_us": sum(v) / len(v) / 1e3,
    }


class ControllerRefused(Exception):
    pass


class NoController(Exception):
    pass


def serve(spec: RunSpec, args, iox2) -> dict:
    plant = spec.plant
    safe = spec.u_ss if args.safe_input is None else args.safe_input
    if not math.isfinite(safe):
        raise SetupError(f"safe input {safe} must be finite")
    act = Actuator(spec.u_min, spec.u_max, spec.du_min, spec.du_max, spec.u_ss, safe, args.watchdog_misses)
    realtime = args.mode == "realtime"
    if realtime:
        if args.ts_wall is not None:
            ts_wall_ns = args.ts_wall
        elif spec.time_unit in ("s", "min"):
            ts_wall_ns = round(spec.ts * (60.0 if spec.time_unit == "min" else 1.0) * 1e9)
        else:
            raise SetupError("realtime mode needs --ts-wall (unknown time unit)")
        if ts_wall_ns < 1_000:
            raise SetupError(f"--ts-wall {ts_wall_ns} ns is below 1 us")
    else:
        ts_wall_ns = 0
    session = args.session or random_session()
    spin = args.wait == "spin"

    ports = Ports(iox2, args.loop, args.wait)

    # 1. hello
    y0 = plant.output()
    hello = w.PlantHello()
    w.make_header(hello.header, w.KIND_PLANT_HELLO, session, 0, mono_ns())
    hello.ts = spec.ts
    hello.ts_wall_ns = ts_wall_ns
    hello.n_samples = spec.n_samples
    hello.u_min, hello.u_max, hello.du_min, hello.du_max = spec.u_min, spec.u_max, spec.du_min, spec.du_max
    hello.u_ss = spec.u_ss
    hello.y0 = y0
    hello.safe_input = act.safe_input
    hello.mode = w.MODE_REALTIME if realtime else w.MODE_LOCKSTEP
    hello.watchdog_misses = args.watchdog_misses
    w.set_name(hello.model, spec.model)
    w.set_name(hello.scenario, spec.name)
    hello.k, hello.y, hello.u_applied = 0, y0, spec.u_ss
    hello.controller_pid, hello.announce = 0, w.ANNOUNCE_START
    try:
        w.check_plant_hello(hello)
    except w.ProtocolError as e:
        raise SetupError(f"own hello invalid: {e}") from None
    ports.send_hello(hello)

    # 2. hand-shake: wait for the ControllerHello of this session
    ignored = 0
    start_deadline = mono_ns() + args.start_timeout
    controller = None
    controller_node = None
    while controller is None:
        while (got := ports.try_controller_hello()) is not None:
            h, origin = got
            try:
                w.check_controller_hello(h)
            except w.ProtocolError as e:
                raise ControllerRefused(str(e)) from None
            if h.header.session == 0:
                continue  # a state request: the hello (history) answers it
            if h.header.session != session:
                ignored += 1
                continue
            controller = h
            controller_node = origin
            break
        if controller is not None:
            break
        if _stop_signal is not None:
            return {"stop": f"signal {_stop_signal}", "published": 0, "session": session}
        if mono_ns() >= start_deadline:
            raise NoController(
                f"no controller said hello within {args.start_timeout / 1e9:g} s ({ignored} hello(s) of other sessions ignored)"
            )
        ports.hello.update_connections()  # deliver the hello's history to late subscribers
        time.sleep(HANDSHAKE_POLL_S)
    controller_name = w.decode_name(controller.controller) or "<invalid utf-8>"
    eprint(f"controller `{controller_name}` (pid {controller.pid}) connected")
    seat = Seat(ports, hello, controller_node[0], controller_node[1], controller_name)
    silence = args.watchdog_misses if args.watchdog_misses > 0 else DEFAULT_SILENCE
    # the run is under way: the hello's history names the controller in charge from now on
    seat.announce(w.ANNOUNCE_ACCEPTED, 0, y0, spec.u_ss)
    state = (0, y0, spec.u_ss, 0)

    # 3. the loop
    rej = Rejections()
    # answered flags of the last ANSWERED_SPAN samples only (an open-ended run keeps nothing per
    # sample; an answer to an older sample counts as stale), docs/protocol.md §6a
    answered = [False] * ANSWERED_SPAN
    # an open-ended run keeps the round trips of its last RTT_WINDOW samples only (bounded memory)
    rtt = collections.deque(maxlen=RTT_WINDOW if spec.n_samples == UNBOUNDED_SAMPLES else None)
    plant_late = 0
    accepted = 0
    next_event = 0
    prev_source = w.SOURCE_INITIAL
    prev_flags = 0
    stop = "completed"
    margin_ns = args.spin_margin
    t0 = mono_ns() + max(ts_wall_ns, 1_000_000) if realtime else 0
    published = 0
    y_last = y0
    m = w.Measurement()
    events = spec.events

    def accept(a, k, origin):
        # only the node whose hello opened the session may actuate (docs/protocol.md §10); a
        # successor's hello may have arrived since the last look (section 5)
        if origin[0] != seat.node:
            seat.look(*state, silence)
        if origin[0] != seat.node:
            rej.foreign += 1
            if rej.first_foreign_pid is None:
                rej.first_foreign_pid = origin[1]
            return False
        try:
            w.check_actuation(a)
        except w.ProtocolError as e:
            rej.count(e)
            return False
        if a.header.session != session:
            rej.wrong_session += 1
            if rej.first_error is None:
                try:
                    w.check_session(a.header, w.KIND_ACTUATION, session)
                except w.ProtocolError as e:
                    rej.first_error = str(e)
            return False
        s = a.answers_seq
        if s == k:
            return True
        if s > k:
            rej.future += 1
        elif k - s < ANSWERED_SPAN and answered[s % ANSWERED_SPAN]:
            rej.duplicate += 1
        else:
            rej.stale += 1
        return False

    def receive_until(k, until_ns, spin_only):
        """Wait for the actuation answering k until `until_ns`; (actuation, recv_ns) or None."""
        while True:
            if not spin_only:
                ports.drain_notifications()
            while (got := ports.try_actuation()) is not None:
                a, origin = got
                recv = mono_ns()
                if accept(a, k, origin):
                    return a, recv
            now = mono_ns()
            if now >= until_ns:
                return None
            if not spin_only:
                ports.block(until_ns)

    def wait_until(t_ns):
        """Sleep until `t_ns - margin`, spin the rest; False if a signal arrived."""
        while True:
            if _stop_signal is not None:
                return False
            now = mono_ns()
            if now >= t_ns:
                return True
            rem = t_ns - now
            if not spin and rem > margin_ns:
                time.sleep(min(rem - margin_ns, STOP_CHECK_NS) * 1e-9)

    for k in range(spec.n_samples):
        answered[k % ANSWERED_SPAN] = False  # the slot's previous owner is ANSWERED_SPAN samples old
        flags = prev_flags
        while next_event < len(events) and events[next_event][0] == k:
            plant.apply(events[next_event][1])
            flags |= w.EVENT_APPLIED
            next_event += 1
        t_k = t0 + k * ts_wall_ns
        if realtime and not wait_until(t_k):
            stop = f"signal {_stop_signal}"
            break
        y = plant.output()
        y_last = y
        deadline = t_k + ts_wall_ns if realtime else 0
        t_pub = mono_ns()
        if realtime and t_pub - t_k > ts_wall_ns // 4:
            plant_late += 1
            flags |= w.PLANT_LATE
        w.make_header(m.header, w.KIND_MEASUREMENT, session, k, t_pub)
        m.y = y
        m.u_applied = act.u_prev
        m.deadline_ns = deadline
        m.u_applied_source = prev_source
        m.flags = flags
        ports.send_measurement(m)
        published = k + 1

        # state requests and new controllers (docs/protocol.md section 5)
        state = (k, y, act.u_prev, act.consecutive_misses)
        seat.look(*state, silence)

        answer = None
        if not realtime:
            give_up_at = t_pub + args.give_up
            while answer is None:
                chunk = min(give_up_at, mono_ns() + LOCKSTEP_HELLO_CHECK_NS)
                answer = receive_until(k, chunk, spin)
                if answer is None:
                    # a successor may be knocking: in lockstep only a dead controller or a
                    # take-over request hands the seat on
                    seat.look(k, y, act.u_prev, 0, 0)
                    if _stop_signal is not None:
                        stop = f"signal {_stop_signal}"
                        break
                    if mono_ns() >= give_up_at:
                        stop = f"gave up at sample {k}"
                        break
            if answer is None:
                break
        else:
            coarse_until = deadline - min(margin_ns, deadline) if not spin else deadline
            while answer is None and mono_ns() < coarse_until:
                answer = receive_until(k, min(coarse_until, mono_ns() + STOP_CHECK_NS), spin)
                if answer is None and _stop_signal is not None:
                    stop = f"signal {_stop_signal}"
                    break
            if stop != "completed":
                break
            if answer is None:
                answer = receive_until(k, deadline, True)  # last stretch: spin for precision
            if answer is not None and not wait_until(deadline):
                stop = f"signal {_stop_signal}"
                break

        if answer is not None:
            a, recv_ns = answer
            accepted += 1
            answered[k % ANSWERED_SPAN] = True
            rtt.append(max(recv_ns - t_pub, 1))
            u, prev_source, prev_flags = act.on_actuation(a.u)
        else:
            u, prev_source, prev_flags = act.on_miss(k)
        plant.advance(u)

    # 4. end of run
    completed = stop == "completed"
    end = w.Measurement()
    w.make_header(end.header, w.KIND_MEASUREMENT, session, published, mono_ns())
    end.y = plant.output() if completed else y_last
    end.u_applied = act.u_prev
    end.deadline_ns = 0
    end.u_applied_source = prev_source
    end.flags = (prev_flags & ~w.EVENT_APPLIED) | w.END_OF_RUN | (0 if completed else w.INTERRUPTED)
    ports.send_measurement(end)

    return {
        "scenario": spec.name,
        "model": spec.model,
        "implementation": "python",
        "loop": args.loop,
        "session": session,
        "mode": args.mode,
        "wait": args.wait,
        "ts": spec.ts,
        "ts_wall_ns": ts_wall_ns,
        "n_samples": spec.n_samples,
        "samples_published": published,
        "completed": completed,
        "stop": stop,
        "controller": seat.name,
        "controller_handshakes": seat.handshakes,
        "refused_handshakes": seat.refused,
        "take_overs": seat.take_overs,
        "state_requests": seat.state_requests,
        "actuations": {"accepted": accepted},
        "rejected": {k: v for k, v in vars(rej).items()},
        "actuator": act.stats,
        "plant_late": plant_late,
        "round_trip": percentiles_us(rtt),
        "_gave_up": stop.startswith("gave up"),
    }


def summary(r: dict) -> str:
    rt = r.get("round_trip") or {}
    rej = r["rejected"]
    bad = {k: v for k, v in rej.items() if k != "first_error" and v}
    st = r["actuator"]
    parts = [
        f"{r['samples_published']} / {'unbounded' if r['n_samples'] == UNBOUNDED_SAMPLES else r['n_samples']} samples, {'completed' if r['completed'] else 'stopped: ' + r['stop']}",
        f"{r['actuations']['accepted']} actuations accepted",
        f"{st['clamps']} clamped, {st['misses']} missed",
    ]
    if st["watchdog_activations"]:
        parts.append(f"WATCHDOG engaged {st['watchdog_activations']} time(s), first at sample {st['first_watchdog_sample']}")
    if bad:
        parts.append("rejected: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in bad.items()))
    if rt:
        parts.append(f"round trip p50 {rt['p50_us']:.1f} us, p99 {rt['p99_us']:.1f} us, max {rt['max_us']:.1f} us")
    return "; ".join(parts)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="MADRPC external plant in Python (iceoryx2 0.10; docs/protocol.md).")
    p.add_argument("--scenario", required=True, help="built-in scenario name (gf, dcmotor, gr, ...) or path to a scenario TOML")
    p.add_argument("--loop", default="default", type=parse_loop_name, help="loop name: services madrpc/<loop>/... (default: default)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--ts-wall", type=parse_duration_ns, default=None, help="realtime: wall-clock sample period (default: Ts in real time)")
    p.add_argument("--wait", choices=("spin", "event"), default="event", help="how to wait for actuations (default: event)")
    p.add_argument("--watchdog-misses", type=int, default=5, help="consecutive misses that engage the watchdog; 0 = never (default 5)")
    p.add_argument("--safe-input", type=float, default=None, help="watchdog target (default: the scenario's u_ss)")
    p.add_argument("--session", type=parse_session, default=None, help="session id, decimal or 0x hex (default: random)")
    p.add_argument("--give-up", type=parse_duration_ns, default=parse_duration_ns("10s"), help="lockstep: give up waiting for one actuation (default 10s)")
    p.add_argument("--start-timeout", type=parse_duration_ns, default=parse_duration_ns("60s"), help="wait for the controller hello (default 60s)")
    p.add_argument("--spin-margin", type=parse_duration_ns, default=parse_duration_ns("200us"), help="realtime, event: spin this long before each deadline (default 200us)")
    p.add_argument("--duration", choices=("unbounded",), default=None, help="unbounded: an open-ended run (n_samples = UNBOUNDED_SAMPLES in the hello), served until SIGINT/SIGTERM (default: the scenario's duration)")
    p.add_argument("--report", type=Path, default=None, help="write a JSON summary (with round-trip percentiles) here")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)  # usage errors: exit code 2
    if not 0 <= args.watchdog_misses < 1 << 32:
        eprint("--watchdog-misses must be a u32")
        return EXIT_USAGE
    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    minimise_timer_slack()
    try:
        import iceoryx2 as iox2
    except ImportError as e:
        eprint(f"cannot import iceoryx2 ({e}); run plant-process/python/setup_venv.sh and use its python")
        return EXIT_SETUP
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    try:
        spec = load_scenario(args.scenario)
        if args.duration == "unbounded":
            spec = dataclasses.replace(spec, n_samples=UNBOUNDED_SAMPLES)
        eprint(
            f"serving scenario `{spec.name}` ({spec.model}) on loop `{args.loop}`, {args.mode} / {args.wait}; waiting for a controller"
        )
        report = serve(spec, args, iox2)
    except SetupError as e:
        eprint(str(e))
        return EXIT_SETUP
    except ControllerRefused as e:
        eprint(f"refusing the controller: {e}")
        return EXIT_INCOMPATIBLE
    except NoController as e:
        eprint(str(e))
        return EXIT_NO_CONTROLLER
    if "n_samples" not in report:
        eprint(f"stopped by {report['stop']} before a controller connected")
        return EXIT_OK
    eprint(summary(report))
    if report["stop"].startswith("signal"):
        eprint(f"stopped by {report['stop']}: END_OF_RUN | INTERRUPTED published")
    gave_up = report.pop("_gave_up")
    if args.report is not None:
        try:
            args.report.write_text(json.dumps(report, indent=2) + "\n")
        except OSError as e:
            eprint(f"cannot write report {args.report}: {e}")
            return EXIT_SETUP
    if gave_up:
        eprint(f"gave up: no valid actuation within {args.give_up / 1e9:g} s")
        return EXIT_NO_CONTROLLER
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
