"""The simulator's ground-truth trace: what the swarm really did, for the mission metrics.

`swarm-sim run --trace FILE` writes one JSON object per line: a `header` (scenario name, number of
UAVs, trace rate, battery capacity), a `sample` every 1/rate simulated seconds (time; per UAV its
NED position, velocity, mode, armed/landed, the rotor + avionics power and the energy drawn so
far; the moving obstacles' positions; the no-fly zones each UAV is inside), a `collision` line per
new MuJoCo contact (`swarm_sim.CollisionEvent`) as it happens, and an `end` line with the totals.

The UAV nodes never see this file: it is the simulator's truth, which the demo's report compares
with what the nodes planned and believed (`scenarios.demo.metrics`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO

from scenarios.sim.swarm_sim import SwarmSim

DEFAULT_TRACE_HZ = 10.0  # 10 samples/s: the fastest telemetry stream, enough for 5 m/s flight at 0.5 m resolution


def _r(values, n: int = 3) -> list[float]:
    return [round(float(v), n) for v in values]


class TraceWriter:
    """Appends samples of a running `SwarmSim` to a JSONL file; `maybe_write(sim)` after every tick."""

    def __init__(self, path: Path | str, sim: SwarmSim, rate_hz: float = DEFAULT_TRACE_HZ) -> None:
        if rate_hz <= 0:
            raise ValueError("trace rate must be positive")
        self.period_s = 1.0 / rate_hz
        self._next_t = sim.time
        self._collisions_written = 0
        self._file: IO[str] = open(path, "w", encoding="utf-8")  # noqa: SIM115 (closed in close())
        sc = sim.scenario
        self._write({"type": "header", "scenario": sc.name, "n": sim.n, "rate_hz": rate_hz,
                     "capacity_j": float(sim.batteries.capacity_j),
                     "obstacles": [o.name for o in sc.dynamic_obstacles]})

    def _write(self, record: dict) -> None:
        self._file.write(json.dumps(record, separators=(",", ":")) + "\n")

    def _collisions(self, sim: SwarmSim) -> None:
        for event in sim.collision_log[self._collisions_written:]:
            self._write({"type": "collision", "t": round(event.time_s, 3), "uav": event.uav, "other": event.other,
                         "speed": round(event.speed, 3)})
        self._collisions_written = len(sim.collision_log)

    def maybe_write(self, sim: SwarmSim) -> None:
        self._collisions(sim)
        if sim.time + 1e-9 < self._next_t:
            return
        self._next_t += self.period_s
        if self._next_t <= sim.time:  # fell behind (slow ticks): resume the grid from now
            self._next_t = sim.time + self.period_s
        states = sim.states()
        used = sim.batteries.drawn_j
        self._write({
            "type": "sample", "t": round(sim.time, 3),
            "pos": [_r(s.position) for s in states], "vel": [_r(s.velocity) for s in states],
            "mode": [s.mode for s in states], "armed": [s.armed for s in states], "landed": [s.landed for s in states],
            "power_w": _r((s.power_w for s in states), 2), "energy_j": _r(used, 2),
            "nfz": [list(s.no_fly_zones) for s in states],
            "obstacles": [_r(f.at(sim.time)[0], 2) for f in sim.obstacles],
        })
        self._file.flush()

    def close(self, sim: SwarmSim) -> None:
        if self._file.closed:
            return
        self._collisions(sim)
        used = sim.batteries.drawn_j
        self._write({"type": "end", "t": round(sim.time, 3), "collisions": int(sim.collisions.sum()),
                     "energy_j": _r(used, 2)})
        self._file.close()
