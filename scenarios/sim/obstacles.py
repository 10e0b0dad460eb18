"""Where each dynamic obstacle is at a given time: constant speed along its waypoints.

Kept apart from the simulator so the same motion can be queried without MuJoCo (e.g. by a
mission layer predicting where a crossing aircraft will be).  Plain Python floats: a handful
of obstacles, evaluated every control tick, is cheaper without numpy's per-call overhead.
"""

from __future__ import annotations

import math
from bisect import bisect_right

from uav_node.world.scenario import DynamicObstacle


class PathFollower:
    """Position and heading along a polyline; a looping path closes back to its first point."""

    def __init__(self, obstacle: DynamicObstacle) -> None:
        pts = [tuple(float(c) for c in p) for p in obstacle.path]
        if obstacle.loop:
            pts.append(pts[0])
        self.points = pts
        self.seg_len = [math.dist(a, b) for a, b in zip(pts, pts[1:], strict=False)]
        self.cum = [0.0]
        for length in self.seg_len:
            self.cum.append(self.cum[-1] + length)
        self.total = self.cum[-1]
        self.heading = [math.atan2(b[1] - a[1], b[0] - a[0]) for a, b in zip(pts, pts[1:], strict=False)]
        self.speed = obstacle.speed
        self.loop = obstacle.loop

    def at(self, t: float) -> tuple[tuple[float, float, float], float]:
        """(NED position, heading in radians from north) at time t."""
        s = self.speed * t
        s = s % self.total if self.loop else min(s, self.total)
        k = min(max(bisect_right(self.cum, s) - 1, 0), len(self.seg_len) - 1)
        frac = (s - self.cum[k]) / self.seg_len[k]
        a, b = self.points[k], self.points[k + 1]
        return (a[0] + frac * (b[0] - a[0]), a[1] + frac * (b[1] - a[1]), a[2] + frac * (b[2] - a[2])), self.heading[k]
