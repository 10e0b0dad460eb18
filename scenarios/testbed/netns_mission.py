"""A short secure mission across the compose topology in network namespaces (scenarios.testbed.netns, mission=True).

`fly_until_commands_flown` watches what the real processes write while `ComposeNetns` runs the compose
services swarm-sim, uav-0 .. uav-(n-1) and the three parties each in its own namespace: each node's per-cycle
records (uav-N.jsonl, uav_node/node.py) and the simulator's trace (trace.jsonl, scenarios/sim/trace.py).  It
returns once every node has had a command generated under MPC (source "secure", with the parties' request
id), parsed, approved by the guard and sent over MAVLink without a failure, and the simulated vehicle has
then moved at least `progress_m` toward that plan's first waypoint (the trace's ground truth, not the
node's telemetry).  The test (tests/system/test_netns_mission.py) checks those results against the MPC-aware
plaintext model; privswarm bench mission times one mission cycle per profile with it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from scenarios.testbed.supervisor import read_new_lines

POLL_S = 0.5
MIN_PROGRESS_M = 5.0
"""How far toward its plan's first waypoint the vehicle must have flown after approval (a take-off from the pad
to 25 m: a fifth of the climb; the simulator's hover noise is centimetres)."""


@dataclass
class FlownCommand:
    """One UAV's first flown secure command: the node's record of the cycle and what the vehicle did next."""

    uav: int
    record: dict  # the node's cycle record (caption, command, request_id, plan_waypoints, timings_ms, ...)
    start_m: float  # distance from the position it was judged at to the plan's first waypoint
    closest_m: float | None = None  # the vehicle's closest approach to that waypoint after approval (trace)
    closest_at: float | None = None  # simulated time of that sample

    @property
    def progress_m(self) -> float:
        return 0.0 if self.closest_m is None else self.start_m - self.closest_m


@dataclass
class MissionWatch:
    """What the watcher read: every node record so far and the trace samples, per UAV."""

    records: dict[int, list[dict]] = field(default_factory=dict)
    samples: list[dict] = field(default_factory=list)
    flown: dict[int, FlownCommand] = field(default_factory=dict)
    wall_s: float = 0.0


def first_flown(records: list[dict]) -> dict | None:
    """The first cycle whose secure command was approved and sent over MAVLink without a failure."""
    for r in records:
        if (r.get("type") == "cycle" and r.get("source") == "secure" and r.get("request_id")
                and r.get("decision") == "approved" and r.get("plan_waypoints") and r.get("mavlink_failed") is None):
            return r
    return None


def _judged_position(rec: dict) -> list[float]:
    return (rec.get("judged_at") or {}).get("position") or rec["position"]


def fly_until_commands_flown(h, timeout_s: float, progress_m: float = MIN_PROGRESS_M) -> MissionWatch:
    """Poll the nodes' records and the trace until every started UAV has flown a secure command (see the module
    docstring); RuntimeError naming the process if one dies, TimeoutError with what was seen if time runs out."""
    uavs = [s.index for s in h.uav_services]
    watch = MissionWatch(records={u: [] for u in uavs})
    offsets = {u: 0 for u in uavs}
    trace_offset = 0
    started = time.monotonic()
    while True:
        for u in uavs:
            recs, offsets[u] = read_new_lines(h.uav_records(u), offsets[u])
            watch.records[u] += recs
            if u not in watch.flown:
                rec = first_flown(watch.records[u])
                if rec is not None:
                    wp = rec["plan_waypoints"][0]
                    watch.flown[u] = FlownCommand(u, rec, math.dist(_judged_position(rec), wp))
        lines, trace_offset = read_new_lines(h.trace_path, trace_offset)
        new = [s for s in lines if s.get("type") == "sample"]
        watch.samples += new
        for f in watch.flown.values():
            wp = f.record["plan_waypoints"][0]
            for s in new:
                if s["t"] >= f.record["t_vehicle"] and f.uav < len(s["pos"]):
                    d = math.dist(s["pos"][f.uav], wp)
                    if f.closest_m is None or d < f.closest_m:
                        f.closest_m, f.closest_at = d, s["t"]
        watch.wall_s = time.monotonic() - started
        if len(watch.flown) == len(uavs) and all(f.progress_m >= progress_m for f in watch.flown.values()):
            return watch
        dead = h.dead_processes()
        if dead:
            raise RuntimeError(f"{'; '.join(dead)} during the mission\n{h.log_tails()}")
        if watch.wall_s > timeout_s:
            seen = {u: [(r.get("cycle"), r.get("decision"), r.get("command"), r.get("error"))
                        for r in watch.records[u] if r.get("type") == "cycle"] for u in uavs}
            raise TimeoutError(f"no flown secure command from every UAV in {timeout_s:.0f} s: cycles {seen}, "
                               f"progress {({u: round(f.progress_m, 2) for u, f in watch.flown.items()})}\n"
                               f"{h.log_tails()}")
        time.sleep(POLL_S)


def read_all(h, watch: MissionWatch) -> MissionWatch:
    """Re-read every record and trace sample from the start (after the processes stopped)."""
    from scenarios.demo.metrics import read_jsonl

    watch.records = {u: read_jsonl(h.uav_records(u)) for u in watch.records}
    watch.samples = [s for s in read_jsonl(Path(h.trace_path)) if s.get("type") == "sample"]
    return watch
