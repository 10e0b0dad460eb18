"""A formation's multi-waypoint leg flown as a trajectory in time, not waypoint by waypoint.

Why: a formation reroute is one path (the reference point's way round the zones) that every
member flies plus its own slot offset (`uav_node.guard`).  Flown as waypoints one after the other,
each member slows at every vertex (the autopilot's position controller brakes onto a setpoint)
and moves on when its own executor notices it passed: the members drift apart along the path by
however late each one's sequencing ran.  In a secure urban-4 demo, with the nodes sharing two
cores with the MPC parties, the four members of a formation reroute drifted up to 5.4 m from
their slots, 2.4 % of the formation samples and 90 % of the run's spacing variance.

Here the reference advances along the path at the plan's speed in the vehicle's own clock, so a
member's progress is a function of the time since its start, whatever its sequencing rate; the
members start within a batch of each other (one MPC batch answers them all), so they stay in
their slots.  The position setpoint streamed to the autopilot leads the reference by the
distance the position controller needs to fly at the plan's speed (PX4 offboard trajectory
streaming), and a member behind its reference (a stop to give way, a gust) catches up a little
faster than the plan's speed without being sent far ahead along the path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

POSITION_GAIN_PER_S = 0.95
"""The autopilot's horizontal position gain (PX4 MPC_XY_P default, and scenarios.sim.autopilot.Gains.pos_xy):
it flies towards a position setpoint at gain x distance, so a setpoint `speed / gain` ahead keeps it at
`speed`."""
DEFAULT_SPEED_MS = 5.0  # a plan without a speed: the autopilot's cruise speed (PX4 MPC_XY_CRUISE)
ACCELERATION_MS2 = 2.0
"""The reference starts from rest at this acceleration up to the plan's speed, below the autopilot's
horizontal limit (PX4 MPC_ACC_HOR 3 m/s^2, scenarios.sim.autopilot.Limits.max_acc_xy): a reference that starts at
full speed leaves every member ~4 m behind it, and a member ticked rarely catches up slower than the others."""
CATCH_UP = 1.25
"""The speed limit streamed with the setpoint, as a multiple of the plan's speed: a member that fell
behind its reference closes the gap at up to a quarter of the plan's speed."""
MAX_AHEAD_M = 1.5
"""The reference is used at most this far (along the path) ahead of the vehicle's own progress: after a
long stop the setpoint stays near the path ahead of the vehicle instead of a far point across a corner.
With the lead at 5 m/s and a 10 Hz executor the setpoint is ~7 m along the path ahead of the vehicle; that
chord cuts a corner rounded at 5 m (the reroute's plan margin, `guard.NFZ_PLAN_MARGIN_M`) by ~1.5 m, inside
the 2.5 m between the plan margin and the check margin."""
PROGRESS_WINDOW_M = (2.0, 15.0)
"""The vehicle's own progress is looked for this far behind and ahead of its last one (a tick at 10 Hz moves
it well under a metre): a path that passes near itself again cannot make the progress jump along it."""
MAX_TICK_GAP_S = 0.5
"""The longest expected time to the next advance the lead allows for (a node's executor runs at 10 Hz; one
stalled for seconds must not get a setpoint far along the path when it resumes)."""
LEVEL_TOLERANCE_M = 0.5
"""Only a level path is tracked (the autopilot's vertical speed limits are not the plan's horizontal speed);
a leg with a climb or a descent is flown waypoint by waypoint."""


def trackable(start: Sequence[float], waypoints: Sequence[Sequence[float]]) -> bool:
    """True when the path from `start` through `waypoints` is level and has more than one leg."""
    pts = np.asarray(waypoints, dtype=float).reshape(-1, 3)
    return len(pts) > 1 and bool(np.all(np.abs(pts[:, 2] - float(start[2])) <= LEVEL_TOLERANCE_M))


@dataclass
class PathTrack:
    """The reference's progress along a polyline (start, then the plan's waypoints)."""

    points: np.ndarray  # (k, 3): the start position, then the waypoints
    t_last: float  # the vehicle clock at the last advance
    s_ref: float = 0.0  # the reference's arc length from the start
    s_own: float = 0.0  # the vehicle's own progress (arc length of the path's point nearest to it)
    dt_last: float = 0.0  # the last time between two advances (> 0): the expected time to the next one
    v_ref: float = 0.0  # the reference's speed (from rest, ACCELERATION_MS2, up to the plan's speed)
    cumulative: np.ndarray = field(init=False)  # (k,): arc length at each point

    def __post_init__(self) -> None:
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.cumulative = np.concatenate([[0.0], np.cumsum(seg)])

    @classmethod
    def start(cls, position: Sequence[float], waypoints: Sequence[Sequence[float]], t: float) -> PathTrack:
        pts = np.vstack([np.asarray(position, dtype=float)[None, :3],
                         np.asarray(waypoints, dtype=float).reshape(-1, 3)])
        return cls(pts, t)

    @property
    def length(self) -> float:
        return float(self.cumulative[-1])

    def advance(self, t: float, speed: float) -> None:
        """Move the reference on for the time since the last advance (never back), accelerating from rest at
        ACCELERATION_MS2 up to `speed` (a lower `speed`, a ReduceSpeed cap, takes effect at once)."""
        dt = max(0.0, t - self.t_last)
        self.t_last = max(self.t_last, t)
        if dt > 0:
            self.dt_last = dt
        v0 = min(self.v_ref, speed)
        self.v_ref = min(speed, v0 + ACCELERATION_MS2 * dt)
        self.s_ref = min(self.length, self.s_ref + 0.5 * (v0 + self.v_ref) * dt)

    def point_at(self, s: float) -> tuple[np.ndarray, int]:
        """The point at arc length s (clamped to the path) and the index of the waypoint ahead of it
        (1-based in `points`, so 0-based in the plan's waypoints after subtracting 1)."""
        s = min(max(s, 0.0), self.length)
        k = int(np.searchsorted(self.cumulative, s, side="right"))
        k = min(max(k, 1), len(self.points) - 1)
        a, b = self.points[k - 1], self.points[k]
        span = self.cumulative[k] - self.cumulative[k - 1]
        frac = 0.0 if span <= 0 else (s - self.cumulative[k - 1]) / span
        return a + frac * (b - a), k

    def progress_of(self, position: Sequence[float]) -> float:
        """Arc length of the path's point nearest to `position` among the segments within PROGRESS_WINDOW_M of the
        last progress (the vehicle's own progress, remembered)."""
        p = np.asarray(position, dtype=float)[:3]
        back, ahead = PROGRESS_WINDOW_M
        lo, hi = self.s_own - back, self.s_own + ahead
        near = np.flatnonzero((self.cumulative[1:] >= lo) & (self.cumulative[:-1] <= hi))
        a, b = self.points[near], self.points[near + 1]
        d = b - a
        span2 = np.einsum("ij,ij->i", d, d)
        u = np.clip(np.einsum("ij,ij->i", p - a, d) / np.where(span2 > 0, span2, 1.0), 0.0, 1.0)
        k = int(np.argmin(np.linalg.norm(a + u[:, None] * d - p, axis=1)))
        self.s_own = float(self.cumulative[near[k]] + u[k] * math.sqrt(span2[k]))
        return self.s_own

    def setpoint(self, position: Sequence[float]) -> tuple[np.ndarray, int, bool]:
        """(setpoint, plan waypoint index ahead of it, at the end): the reference, but at most MAX_AHEAD_M ahead
        of the vehicle's own progress, plus the lead: the controller's at the reference's speed, and half the
        distance the reference moves until the next advance (the setpoint stands still in between, and the
        vehicle slows onto it)."""
        lead = self.v_ref * (1.0 / POSITION_GAIN_PER_S + 0.5 * min(self.dt_last, MAX_TICK_GAP_S))
        s = min(self.s_ref, self.progress_of(position) + MAX_AHEAD_M) + lead
        point, k = self.point_at(s)
        return point, k - 1, s >= self.length
