#!/usr/bin/env python3
"""A plant the MADRPC team has not seen: a non-linear two-tank level system, in Python, over
the sample protocol of docs/protocol.md (served by `madrpc_plant.py`'s protocol code).

    python two_tank_plant.py --scenario plant-process/python/two_tank.toml [--loop NAME]
                             [--mode lockstep|realtime] [--noise STD] [--seed N] [...]

Two tanks in cascade, Torricelli outflow: the pump flow `u` [cm^3/s] fills tank 1, which
drains into tank 2; the measured output is the level of tank 2 [cm] (plus optional white
measurement noise):

    A1 h1' = u - a1 sqrt(2 g h1)
    A2 h2' = a1 sqrt(2 g h1) - a2 sqrt(2 g h2)          y = h2 + noise

The loop file (`[plant] model = "external"`) gives `ts`, `duration`, `u_ss`, the limits and
the events (input disturbances only: a leak of `value` cm^3/s added to the pump flow). The
tank parameters are this process's own (below), unknown to the controller. Every other
option is `madrpc_plant.py`'s.
"""

from __future__ import annotations

import math
import random
import sys
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import madrpc_plant as mp  # noqa: E402

G = 981.0  # cm/s^2
A1, A2 = 15.0, 15.0  # tank cross-sections, cm^2
a1, a2 = 0.214, 0.175  # outlet areas, cm^2
H_MAX = 40.0  # tank height, cm (the level saturates there: overflow)


class TwoTank:
    """The plant behind the protocol: output(), advance(u), apply(event)."""

    def __init__(self, ts: float, u_ss: float, noise: float, seed: int):
        self.ts = ts
        q = max(u_ss, 0.0)
        # Steady state under u_ss: q = a sqrt(2 g h).
        self.h = [min((q / a1) ** 2 / (2 * G), H_MAX), min((q / a2) ** 2 / (2 * G), H_MAX)]
        self.disturbance = 0.0
        self.noise = noise
        self.rng = random.Random(seed)
        self.current_noise = self.rng.gauss(0.0, noise) if noise > 0 else 0.0

    def _f(self, h, q):
        o1 = a1 * math.sqrt(2 * G * max(h[0], 0.0))
        o2 = a2 * math.sqrt(2 * G * max(h[1], 0.0))
        return [(q - o1) / A1, (o1 - o2) / A2]

    def output(self) -> float:
        return self.h[1] + self.current_noise

    def advance(self, u: float) -> None:
        q = max(u + self.disturbance, 0.0)  # the pump cannot suck
        n = 20
        dt = self.ts / n
        h = self.h
        for _ in range(n):  # RK4 with the input held (zero-order hold)
            k1 = self._f(h, q)
            k2 = self._f([h[i] + dt / 2 * k1[i] for i in range(2)], q)
            k3 = self._f([h[i] + dt / 2 * k2[i] for i in range(2)], q)
            k4 = self._f([h[i] + dt * k3[i] for i in range(2)], q)
            h = [min(max(h[i] + dt / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]), 0.0), H_MAX) for i in range(2)]
        self.h = h
        if self.noise > 0:
            self.current_noise = self.rng.gauss(0.0, self.noise)

    def apply(self, ev: dict) -> None:
        if ev["kind"] != "input_disturbance":
            raise mp.SetupError(f"the two-tank plant has no parameter events (got {ev['kind']!r})")
        self.disturbance = float(ev["value"])


NOISE = 0.0
SEED = 1


def load_scenario(arg: str) -> mp.RunSpec:
    path = Path(arg)
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    if doc.get("plant", {}).get("model") != "external":
        raise mp.SetupError(f"{path}: the two-tank plant serves loop files with [plant] model = \"external\"")
    ts = float(doc["ts"])
    duration = float(doc["duration"])
    u_ss = float(doc.get("u_ss", 0.0))
    lim = doc.get("limits", {})
    get = lambda k, d: float(lim.get(k, d))  # noqa: E731
    events = sorted(((round(float(e["t"]) / ts), e) for e in doc.get("events", []) if e.get("kind") != "marker"), key=lambda kv: kv[0])
    return mp.RunSpec(
        doc.get("name", path.stem),
        "two_tank",
        ts,
        duration,
        doc.get("time_unit", "s"),
        u_ss,
        round(duration / ts) + 1,
        get("u_min", -math.inf),
        get("u_max", math.inf),
        get("du_min", -math.inf),
        get("du_max", math.inf),
        events,
        TwoTank(ts, u_ss, NOISE, SEED),
    )


def main() -> int:
    global NOISE, SEED
    argv = list(sys.argv[1:])
    for flag in ("--noise", "--seed"):
        if flag in argv:
            i = argv.index(flag)
            v = argv[i + 1]
            del argv[i : i + 2]
            if flag == "--noise":
                NOISE = float(v)
            else:
                SEED = int(v)
    mp.load_scenario = load_scenario
    mp.PROG = "two_tank_plant.py"
    return mp.main(argv)


if __name__ == "__main__":
    sys.exit(main())
