"""Flying the guard's approved plans over MAVLink: the node starts a plan, a 10 Hz thread sequences it.

Take-off (arming first); a plan's waypoints as offboard position setpoints one after the other (formation slots,
detour and reroute waypoints come from the guard's Plan; a formation's reroute is flown as a trajectory in time,
`uav_node.tracking`); orbit (approach leg, then DO_ORBIT); hold; return (the autopilot's RTL when the guard's
return path is the direct one, else the guard's waypoints and a landing over the pad); land.  On a leg the UAV
gives way to the others (YIELD_RADIUS_M), since the guard judged the plan once, against where they were then.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uav_node import tracking
from uav_node.guard import MIN_SEPARATION_M, Action
from uav_node.links.mavlink_client import MavlinkTimeout, MavResult

log = logging.getLogger("privswarm.uav")

ARRIVE_TOLERANCE_M = 1.0  # the end of a plan is reached within this (3-D); half the captioner's formation tolerance
PASS_TOLERANCE_M = 1.5  # an intermediate waypoint is passed within this (the simulator's WAYPOINT_REACHED_M)
TAKEOFF_DONE_M = 0.5  # uav_node.mission.TAKEOFF_TOLERANCE_M
EXECUTOR_HZ = 10.0  # waypoint sequencing rate: the LOCAL_POSITION_NED rate
# Right of way in flight (the guard judges a plan once, against where the others are then; formation members fly
# their own paths, not synchronised): a UAV flying a leg stops while another is ahead of it (within YIELD_CONE_DEG
# of its way) closer than YIELD_RADIUS_M, and carries on once it is clear.  Head-on (the other coming towards it
# faster than YIELD_HEAD_ON_MS), only the higher index stops; so does a higher index converging on a lower one
# within YIELD_RADIUS_M from any side.  Four-node urban-4 runs had a follower overtake its leader in a formation
# reroute (the leader started late) and two followers cross to their slots while forming up: both collided.
YIELD_RADIUS_M = 5.0  # 2.5 x the guard's MIN_SEPARATION_M: from 5 m/s an X2 stops in ~2 m, plus a 4 Hz beacon's age
YIELD_CONE_DEG = 45.0  # narrower than the 53 degrees at which a path round a UAV (guard.PEER_PLAN_MARGIN_M) sees it
YIELD_HEAD_ON_MS = 0.3  # slower than this the other is hovering, not coming
# A formation member on the same leg (guard.Plan.formation_gaps: every member flies it the same way, slot to
# slot) is stopped for only inside FORMATION_YIELD_FRACTION of the two slots' planned distance, unless it closes
# faster than FORMATION_CLOSING_MS: a grid at 5 m spacing hovers with its rows 4.6-5.0 m apart (a secure urban-8
# demo), inside YIELD_RADIUS_M, so at each leg's start every rear member stopped for the one ahead and the grid
# broke by up to 16 m.  From 1 m/s an X2 stops in ~0.2 m, plus a beacon's age at 4 Hz: 3.5 m of a 5 m gap leaves
# 1 m above the guard's MIN_SEPARATION_M.
FORMATION_YIELD_FRACTION = 0.7
FORMATION_CLOSING_MS = 1.0  # closing faster, the member is not keeping its slot (say it started late): full radius
YIELD_TIMEOUT_S = 10.0  # stopped this long for the same UAV: the plan fails and the next cycle judges anew
YIELD_LOG_MAX = 500  # stops kept for the end record (when, where, for whom, until when): a mission has tens


@dataclass
class Execution:
    """An approved plan being flown."""

    cycle: int
    text: str
    plan: Any  # guard.Plan
    started_at: float
    stage: str = "start"
    index: int = 0  # the waypoint flown to
    last_leg: int = 0  # index of the last waypoint flown as a setpoint (RTL over waypoints: before the pad)
    finish: str = "arrive"  # what ends the legs: "arrive", "land" (then wait for touchdown), "orbit"
    complete: bool = False
    failed: str | None = None
    completed_at: float | None = None
    orbit_started: float | None = None
    reported: bool = False
    results: list[str] = field(default_factory=list)
    yielding_to: int | None = None  # stopped on a leg for this UAV (see YIELD_RADIUS_M)
    yield_since: float | None = None
    track: tracking.PathTrack | None = None  # a formation body's leg, flown in time


def _r(v: float, n: int = 3) -> float:
    return round(float(v), n)


def _dist(a, b) -> float:
    return math.dist(tuple(a)[:3], tuple(b)[:3])


def _xy_close(a, b, tol: float = 0.5) -> bool:
    return math.hypot(a[0] - b[0], a[1] - b[1]) <= tol


class Executor:
    """Flies approved plans over MAVLink; a thread sequences the waypoints and notices completion."""

    def __init__(self, client, clock: Callable[[], float], snapshot: Callable[[], Any],
                 peers: Callable[[], dict] | None = None, index: int = 0) -> None:
        self.client, self.clock, self.snapshot = client, clock, snapshot
        self.peers, self.index = peers, index  # the swarm's beacons (uav_node.links.swarm_link) and this UAV's index
        self.yields = 0
        self.yield_log: deque[dict] = deque(maxlen=YIELD_LOG_MAX)  # each stop to give way, for the end record
        self.active: Execution | None = None
        self.speed_cap: float | None = None  # from an approved ReduceSpeed: caps every later leg
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors = 0
        # A plan that completed while the cycle waited for its command, replaced (by a hold on a refusal, or a new
        # plan) before take_completed() told the mission: kept for the next take_completed().  Lost, a take-off
        # completed that way left the mission on the ground, refusing the re-stated take-off in the air for ever.
        self._finished: Execution | None = None

    def start_thread(self) -> None:
        self._thread = threading.Thread(target=self._run, name="executor", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)

    # -- MAVLink calls, with their results recorded
    def _call(self, ex: Execution, what: str, fn: Callable[[], Any]) -> bool:
        try:
            result = fn()
        except MavlinkTimeout:
            ex.results.append(f"{what}:TIMEOUT")
            ex.failed = f"{what}: no COMMAND_ACK"
            return False
        except ValueError as exc:
            ex.results.append(f"{what}:ERROR")
            ex.failed = f"{what}: {exc}"
            return False
        ex.results.append(f"{what}:{result.name}")
        if result != MavResult.ACCEPTED:
            ex.failed = f"{what}: {result.name}"
            return False
        return True

    def _speed(self, speed: float | None) -> float | None:
        if self.speed_cap is None:
            return speed
        return self.speed_cap if speed is None else min(speed, self.speed_cap)

    def _goto(self, ex: Execution, k: int) -> bool:
        w = ex.plan.waypoints[k]
        ex.index = k
        return self._call(ex, f"goto[{k}]", lambda: self.client.goto(w.x, w.y, w.z, speed=self._speed(w.speed_ms)))

    def continuing(self, text: str) -> Execution | None:
        with self._lock:
            ex = self.active
            if ex is not None and ex.text == text and not ex.complete and ex.failed is None:
                return ex
            return None

    def hold(self, airborne: bool, cycle: int) -> list[str]:
        """A refusal (or no command): stop whatever is flown and hold, if airborne."""
        with self._lock:
            self._replace(None)
            if not airborne:
                return []
            ex = Execution(cycle, "", None, self.clock())
            self._call(ex, "hold", self.client.hold)
            return ex.results

    def execute(self, plan, text: str, cycle: int, v) -> Execution:
        """Start flying an approved plan (the first MAVLink commands are sent here, synchronously)."""
        with self._lock:
            now = self.clock()
            ex = Execution(cycle, text, plan, now)
            a = plan.action
            wps = plan.waypoints
            if a is Action.SET_SPEED:
                self.speed_cap = plan.speed_ms
                ex.stage, ex.complete, ex.completed_at = "done", True, now
                cur = self.active
                if (cur is not None and cur.plan is not None and cur.stage == "legs" and not cur.complete
                        and cur.failed is None):
                    if cur.track is None:  # a tracked leg takes the cap at its next tick
                        w = cur.plan.waypoints[cur.index]  # re-send the leg being flown, at the capped speed
                        self._call(ex, f"goto[{cur.index}]",
                                   lambda: self.client.goto(w.x, w.y, w.z, speed=self._speed(w.speed_ms)))
                    ex.reported = True  # the leg carries on as the active execution
                    return ex
                self._replace(ex)
                return ex
            self._replace(ex)
            if a is Action.TAKEOFF:
                if not v.armed and not self._call(ex, "arm", self.client.arm):
                    return ex
                self._call(ex, "takeoff", lambda: self.client.takeoff(-wps[0].z))
                ex.stage = "takeoff"
            elif a is Action.GOTO:
                ex.stage, ex.last_leg = "legs", len(wps) - 1
                points = [(w.x, w.y, w.z) for w in wps]
                if plan.formation_body and tracking.trackable(v.position, points):
                    ex.track = tracking.PathTrack.start(v.position, points, v.t)
                    self._track(ex, v, engage=True)
                else:
                    self._goto(ex, 0)
            elif a is Action.ORBIT:
                o = plan.orbit
                entry = next((k for k, w in enumerate(wps) if abs(math.hypot(w.x - o.x, w.y - o.y) - o.radius_m) < 0.05
                              and abs(w.z + o.altitude_m) < 0.05), 0)
                ex.stage, ex.last_leg, ex.finish = "legs", entry, "orbit"
                self._goto(ex, 0)
            elif a is Action.RTL:
                home = wps[-1]
                start = v.position
                direct = all(_xy_close((w.x, w.y), start) or _xy_close((w.x, w.y), (home.x, home.y)) for w in wps)
                if direct:  # the autopilot's RTL flies exactly this: climb to the return altitude, home, land
                    self._call(ex, "rtl", self.client.rtl)
                    ex.stage = "landing"
                else:
                    ex.stage, ex.last_leg, ex.finish = "legs", len(wps) - 2, "land"
                    self._goto(ex, 0)
            elif a is Action.LAND:
                self._call(ex, "land", self.client.land)
                ex.stage = "landing"
            elif a is Action.HOLD:
                if not v.landed:
                    self._call(ex, "hold", self.client.hold)
                ex.stage = "hold"
            else:
                ex.failed = f"unknown action {a}"
            return ex

    def _replace(self, ex: Execution | None) -> None:
        cur = self.active
        if cur is not None and cur.complete and not cur.reported and cur.plan is not None:
            self._finished = cur
        self.active = ex

    def take_completed(self) -> Execution | None:
        """The active execution if it has completed and the mission was not told yet (or one replaced since)."""
        with self._lock:
            ex = self.active
            if ex is not None and ex.complete and not ex.reported:
                ex.reported = True
                return ex
            ex, self._finished = self._finished, None
            if ex is not None:
                ex.reported = True
            return ex

    def _blocker(self, ex: Execution, v) -> int | None:
        """The UAV this one must stop for on its current leg (see YIELD_RADIUS_M), or None."""
        if self.peers is None:
            return None
        w = ex.plan.waypoints[ex.index]
        p = np.asarray(v.position, dtype=float)
        target = np.array([w.x, w.y, w.z])
        d = target - p
        to_go = float(np.linalg.norm(d))
        if to_go < PASS_TOLERANCE_M:
            return self._occupant(target, to_go, ex.yielding_to)
        way = d / to_go
        gaps = dict(ex.plan.formation_gaps)
        for k, peer in sorted(self.peers().items()):
            rel = np.asarray(peer.position, dtype=float) - p
            dist = float(np.linalg.norm(rel))
            if k == self.index or dist > YIELD_RADIUS_M or dist < 1e-6:
                continue
            closing = -float(rel @ (np.asarray(peer.velocity, dtype=float) - np.asarray(v.velocity, dtype=float)))
            if k in gaps and closing / dist <= FORMATION_CLOSING_MS and dist > FORMATION_YIELD_FRACTION * gaps[k]:
                continue  # a formation member keeping its slot on the same leg
            if k < self.index and closing / dist > YIELD_HEAD_ON_MS:
                return k  # converging on a UAV with the right of way (from any side): stop, let it pass
            if float(rel @ way) / dist < math.cos(math.radians(YIELD_CONE_DEG)):
                continue  # behind or beside
            towards = float(np.asarray(peer.velocity, dtype=float) @ (-rel / dist))
            if towards > YIELD_HEAD_ON_MS and self.index < k:
                continue  # head-on: the higher index stops
            return k
        return None

    def _occupant(self, target: np.ndarray, own_distance: float, stopped_for: int | None) -> int | None:
        """Within PASS_TOLERANCE_M of its waypoint, the one UAV to stop for: another on the waypoint itself, nearer
        to it than MIN_SEPARATION_M and than this UAV is (the one already stopped for, while it is nearer than
        MIN_SEPARATION_M, so that drifting while stopped does not resume).  In a secure urban-8 demo a member's grid
        slot was 1.1 m from where a neighbour hovered after its take-off; inside the tolerance the member flew on
        into the slot and hovered 0.9-1.3 m from it for 60 s."""
        for k, peer in sorted(self.peers().items()):
            gap = float(np.linalg.norm(np.asarray(peer.position, dtype=float) - target))
            if k != self.index and gap < MIN_SEPARATION_M and (gap < own_distance or k == stopped_for):
                return k
        return None

    def _give_way(self, ex: Execution, v) -> bool:
        """Stop for a UAV ahead, or resume the leg once clear; True while stopped."""
        k = self._blocker(ex, v)
        if k is not None:
            if ex.yielding_to != k:
                if ex.yielding_to is None:
                    self.yields += 1
                    self._call(ex, f"yield[{k}]", self.client.hold)
                    self.yield_log.append({"t": _r(v.t, 2), "for": k, "cycle": ex.cycle, "waypoint": ex.index,
                                           "position": [_r(q, 2) for q in v.position], "resumed_t": None})
                ex.yielding_to, ex.yield_since = k, v.t
            elif v.t - ex.yield_since >= YIELD_TIMEOUT_S:
                ex.failed = f"stopped {YIELD_TIMEOUT_S:g} s for UAV {k} ahead"
            return True
        if ex.yielding_to is not None:
            if self.yield_log:
                self.yield_log[-1]["resumed_t"] = _r(v.t, 2)
            ex.yielding_to = ex.yield_since = None
            if ex.track is not None:  # clear: carry on with the leg (a tracked one from its reference)
                self._track(ex, v, engage=True)
            else:
                self._goto(ex, ex.index)
        return False

    def _track(self, ex: Execution, v, engage: bool = False) -> bool:
        """Fly a formation body's leg in time (uav_node.tracking): move the reference on, stream the setpoint
        leading it (`goto` to engage OFFBOARD first, or again after a stop); True once the end is reached."""
        w = ex.plan.waypoints[-1]
        speed = self._speed(w.speed_ms if w.speed_ms is not None else ex.plan.speed_ms)
        speed = speed if speed is not None else tracking.DEFAULT_SPEED_MS
        tr = ex.track
        tr.advance(v.t, speed)
        point, ahead, at_end = tr.setpoint(v.position)
        ex.index = ahead
        x, y, z = (float(q) for q in point)
        limit = speed * tracking.CATCH_UP
        if engage or not self.client.move_setpoint(x, y, z, speed=limit):
            if not self._call(ex, f"goto[{ahead}]", lambda: self.client.goto(x, y, z, speed=limit)):
                return False
        return at_end and _dist(v.position, (w.x, w.y, w.z)) <= ARRIVE_TOLERANCE_M

    # -- the sequencing thread
    def tick(self) -> None:
        with self._lock:
            ex = self.active
            if ex is None or ex.complete or ex.failed is not None or ex.plan is None:
                return
            v = self.snapshot()
            if v is None:
                return
            now = v.t
            p = v.position
            wps = ex.plan.waypoints

            def done() -> None:
                ex.complete, ex.completed_at, ex.stage = True, now, "done"

            if ex.stage == "takeoff":
                if not v.landed and abs(v.altitude_m + wps[0].z) <= TAKEOFF_DONE_M:
                    done()
            elif ex.stage == "legs":
                if self._give_way(ex, v):
                    return
                if ex.track is not None:
                    if self._track(ex, v):
                        done()
                    return
                w = wps[ex.index]
                last = ex.index >= ex.last_leg
                if _dist(p, (w.x, w.y, w.z)) <= (ARRIVE_TOLERANCE_M if last else PASS_TOLERANCE_M):
                    if not last:
                        self._goto(ex, ex.index + 1)
                    elif ex.finish == "arrive":
                        done()
                    elif ex.finish == "land":
                        self._call(ex, "land", self.client.land)
                        ex.stage = "landing"
                    elif ex.finish == "orbit":
                        o = ex.plan.orbit
                        if self._call(ex, "orbit", lambda: self.client.orbit(o.x, o.y, o.radius_m, o.speed_ms,
                                                                             o.altitude_m)):
                            ex.stage, ex.orbit_started = "orbiting", now
            elif ex.stage == "orbiting":
                o = ex.plan.orbit
                if now - ex.orbit_started >= 2 * math.pi * o.radius_m / max(abs(o.speed_ms), 0.1):
                    done()  # one revolution: the point has been watched from every side; the orbit goes on
            elif ex.stage == "landing":
                if v.landed:
                    done()
            elif ex.stage == "hold":
                if now - ex.started_at >= (ex.plan.hold_s or 0.0):
                    done()

    def _run(self) -> None:
        while not self._stop.wait(1.0 / EXECUTOR_HZ):
            try:
                self.tick()
            except Exception:  # noqa: BLE001 (the sequencer must survive a bad frame or a closed link)
                self.errors += 1
                log.exception("executor tick failed")
