"""Onboard geometry: what the command model leaves to the vehicle (docs/commands.md, "What the UAV computes").

The model names a formation, a side and a clearance, a zone and a target, an orbit centre and
radius; this module turns those into coordinates from what the vehicle knows (its own state,
the map, its swarm).  Pure numpy and deterministic: the same inputs always give the same
waypoints, so a plan can be checked, logged and replayed.

Frames: local NED metres (x north, y east, z down), as in `uav_node.language.commands`.  Headings and
bearings are degrees clockwise from north, so a heading h points along (cos h, sin h) in
(x, y) and its right-hand side is (-sin h, cos h).  2-D functions work on (x, y).

Formation slot layout (member 0 is the leader and sits at the reference point; "behind" is
against the formation heading, "right" is to the right of it; s is the spacing):

- line:   abreast, on the line through the leader perpendicular to the heading, alternating
          right and left: member 1 at s right, 2 at s left, 3 at 2s right, 4 at 2s left, ...
- V:      two arms trailing back from the leader at V_HALF_ANGLE_DEG either side of the
          heading, s apart along each arm: odd members on the right arm, even on the left.
- wedge:  a filled triangle behind the leader on a triangular lattice (every neighbour s
          away): row r (r = 1, 2, ...) holds r + 1 members, s*sqrt(3)/2 behind row r - 1, filled
          centre-out, right before left.
- grid:   ceil(sqrt(n)) columns, s apart; the leader at the front-left corner, members filling
          each row to the right, rows s apart behind it.
- circle: all n members evenly on a circle whose front point is the leader (the circle's centre
          lies behind the leader), adjacent members s apart, numbered clockwise seen from above.

In every shape any two slots are at least s apart, and the layout for heading h is the one for
heading 0 rotated by h.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uav_node.language.commands import Formation, Side

V_HALF_ANGLE_DEG = 45.0  # half-angle of the V: >= 30 deg keeps the two arms' members s apart (2 sin 30 = 1)
DETOUR_STEP_DEG = 22.5  # angular step of the polygon flown around an obstacle: 16 sides, 2 % beyond the circle
INFLATE_STEP_DEG = 15.0  # corners of an inflated zone are rounded by tangents this far apart: <= 0.9 % past the offset
PLAN_SLACK_M = 0.01  # an endpoint this close to an inflated zone is still treated as outside it
ORBIT_POINTS = 16  # default waypoints per orbit: chord sag r * (1 - cos(pi/16)) < 2 % of the radius
EPS = 1e-9

Vec = np.ndarray


@dataclass(frozen=True)
class FormationLayout:
    """A formation plan: shape, spacing and heading (what `SetFormation` says)."""

    shape: Formation
    spacing_m: float
    heading_deg: float

    @classmethod
    def of(cls, plan: object) -> FormationLayout:
        """From a SetFormation command, a mission_state.FormationPlan or a scenario.FormationSpec."""
        spacing = getattr(plan, "spacing_m", None)
        if spacing is None:
            spacing = plan.spacing  # scenario.FormationSpec names it `spacing`
        return cls(Formation(plan.shape), float(spacing), float(plan.heading_deg))


# ----------------------------------------------------------------------------------------------
# Formations
# ----------------------------------------------------------------------------------------------

def heading_vectors(heading_deg: float) -> tuple[Vec, Vec]:
    """Unit vectors (forward, right) in (x north, y east) for a heading clockwise from north."""
    h = math.radians(heading_deg)
    return np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])


def _wedge_slot(k: int) -> tuple[float, float]:
    """(forward, right) in spacings of member k in the wedge's triangular lattice."""
    row = int((math.isqrt(8 * k + 1) - 1) // 2)  # largest r with r (r + 1) / 2 <= k
    first = row * (row + 1) // 2
    laterals = sorted((m - row / 2 for m in range(row + 1)), key=lambda v: (abs(v), -v))
    return -row * math.sqrt(3.0) / 2, laterals[k - first]


def slot_body(shape: Formation, n: int, index: int, spacing: float) -> tuple[float, float]:
    """Member `index`'s (forward, right) offset from the leader in metres, before the heading rotation."""
    if not 0 <= index < n:
        raise ValueError(f"member {index} is not in a swarm of {n}")
    shape = Formation(shape)
    if index == 0:
        return 0.0, 0.0
    rank, sign = (index + 1) // 2, (1.0 if index % 2 else -1.0)
    if shape is Formation.LINE:
        return 0.0, sign * rank * spacing
    if shape is Formation.V:
        a = math.radians(V_HALF_ANGLE_DEG)
        return -rank * spacing * math.cos(a), sign * rank * spacing * math.sin(a)
    if shape is Formation.WEDGE:
        f, r = _wedge_slot(index)
        return f * spacing, r * spacing
    if shape is Formation.GRID:
        cols = math.ceil(math.sqrt(n))
        return -(index // cols) * spacing, (index % cols) * spacing
    if shape is Formation.CIRCLE:
        radius = spacing / (2.0 * math.sin(math.pi / n))  # chord between neighbours = spacing
        a = 2.0 * math.pi * index / n
        return -radius + radius * math.cos(a), radius * math.sin(a)
    raise ValueError(f"unknown formation {shape}")


def slot_offset(shape: Formation, n: int, index: int, spacing: float, heading_deg: float) -> Vec:
    """Member `index`'s (x, y) offset from the reference point (the leader's position)."""
    f, r = slot_body(shape, n, index, spacing)
    fwd, right = heading_vectors(heading_deg)
    return f * fwd + r * right


def formation_slots(layout: FormationLayout, n: int) -> Vec:
    """(n, 2) offsets of every member from the reference point."""
    return np.array([slot_offset(layout.shape, n, k, layout.spacing_m, layout.heading_deg) for k in range(n)])


def formation_target(reference: Sequence[float], layout: FormationLayout, n: int, index: int) -> Vec:
    """Where member `index` goes when the reference (leader) point goes to `reference` (x, y, z)."""
    ref = np.asarray(reference, dtype=float)
    off = slot_offset(layout.shape, n, index, layout.spacing_m, layout.heading_deg)
    return np.array([ref[0] + off[0], ref[1] + off[1], ref[2]])


# ----------------------------------------------------------------------------------------------
# Distances and polygons
# ----------------------------------------------------------------------------------------------

def point_segment_distance(p: Vec, a: Vec, b: Vec) -> float:
    """Euclidean distance from point p to segment ab (any dimension)."""
    p, a, b = (np.asarray(v, dtype=float) for v in (p, a, b))
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom < EPS else min(1.0, max(0.0, float((p - a) @ ab) / denom))
    return float(np.linalg.norm(p - (a + t * ab)))


def points_in_polygon(points: Vec, polygon: Vec) -> np.ndarray:
    """Even-odd inside test of (m, 2) points against a simple polygon (k, 2); boolean (m,)."""
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    v = np.asarray(polygon, dtype=float)
    a, b = v, np.roll(v, -1, axis=0)
    x, y = pts[:, None, 0], pts[:, None, 1]
    crosses = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    dy = np.where(np.abs(b[:, 1] - a[:, 1]) < EPS, EPS, b[:, 1] - a[:, 1])
    x_at = a[None, :, 0] + (y - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / dy[None, :]
    return (np.count_nonzero(crosses & (x < x_at), axis=1) % 2) == 1


def polygon_signed_distance(points: Vec, polygon: Vec) -> np.ndarray:
    """Signed distance of (m, 2) points to a simple polygon's boundary: negative inside."""
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    v = np.asarray(polygon, dtype=float)
    a, b = v, np.roll(v, -1, axis=0)
    ab = b - a
    denom = np.maximum((ab * ab).sum(axis=1), EPS)
    ap = pts[:, None, :] - a[None, :, :]
    t = np.clip((ap * ab[None]).sum(axis=2) / denom[None], 0.0, 1.0)
    d = np.sqrt(((ap - t[..., None] * ab[None]) ** 2).sum(axis=2)).min(axis=1)
    return np.where(points_in_polygon(pts, v), -d, d)


def box_signed_distance(points: Vec, centre: Sequence[float], half: Sequence[float]) -> np.ndarray:
    """Signed distance of (m, 2) points to an axis-aligned rectangle: negative inside."""
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    q = np.abs(pts - np.asarray(centre, dtype=float)) - np.asarray(half, dtype=float)
    outside = np.sqrt((np.maximum(q, 0.0) ** 2).sum(axis=1))
    return outside + np.minimum(q.max(axis=1), 0.0)


def convex_hull(points: Vec) -> Vec:
    """Counter-clockwise (in x, y) convex hull, Andrew's monotone chain; collinear points dropped."""
    pts = sorted({(float(x), float(y)) for x, y in np.asarray(points, dtype=float)})
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= EPS:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= EPS:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def inflate_convex(hull: Vec, margin: float, max_step_deg: float = INFLATE_STEP_DEG) -> Vec:
    """A convex polygon containing every point within `margin` of a CCW convex hull.

    Corners are rounded by tangents to the margin circle at most `max_step_deg` apart, so the
    result hugs the exact (rounded) offset to within (1/cos(step/2) - 1) * margin.
    """
    v = np.asarray(hull, dtype=float)
    if margin <= 0.0:
        return v.copy()
    if len(v) == 1:  # a point: a circumscribed polygon around it
        k = math.ceil(360.0 / max_step_deg)
        step = 2 * math.pi / k
        r = margin / math.cos(step / 2)
        return np.array([v[0] + r * np.array([math.cos((i + 0.5) * step), math.sin((i + 0.5) * step)])
                         for i in range(k)])
    out = []
    n = len(v)
    for i in range(n):
        prev, cur, nxt = v[i - 1], v[i], v[(i + 1) % n]
        e_in, e_out = cur - prev, nxt - cur
        a0 = math.atan2(-e_in[0], e_in[1])  # outward normal (dy, -dx) of the incoming edge
        a1 = math.atan2(-e_out[0], e_out[1])
        turn = (a1 - a0) % (2 * math.pi)
        if n == 2:
            turn = math.pi  # a segment: half-circle caps
        k = max(1, math.ceil(turn / math.radians(max_step_deg) - EPS))
        step = turn / k
        r = margin / math.cos(step / 2)
        for j in range(k):
            a = a0 + (j + 0.5) * step
            out.append(cur + r * np.array([math.cos(a), math.sin(a)]))
    return np.array(out)


def _halfplanes(poly: Vec) -> tuple[Vec, Vec]:
    """Outward unit normals (k, 2) and offsets (k,) of a CCW convex polygon: inside is n.p < c."""
    a, b = poly, np.roll(poly, -1, axis=0)
    e = b - a
    normals = np.stack([e[:, 1], -e[:, 0]], axis=1)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), EPS)
    return normals, (normals * a).sum(axis=1)


def strictly_inside_convex(p: Vec, poly: Vec, eps: float = 1e-7) -> bool:
    normals, c = _halfplanes(poly)
    return bool(np.all(normals @ np.asarray(p, dtype=float) < c - eps))


# ----------------------------------------------------------------------------------------------
# Paths
# ----------------------------------------------------------------------------------------------

def leg(start: Sequence[float], goal: Sequence[float]) -> Vec:
    """Waypoints from start to goal (NED): climb first when the goal is higher, descend last when lower.

    Climbing before and descending after the horizontal part keeps a leg as high as possible for
    as long as possible, the usual obstacle-avoidance profile.  Returns (k, 3), start excluded.
    """
    s, g = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
    if g[2] < s[2] - EPS and np.hypot(*(g[:2] - s[:2])) > EPS:
        return np.array([[s[0], s[1], g[2]], g])
    if g[2] > s[2] + EPS and np.hypot(*(g[:2] - s[:2])) > EPS:
        return np.array([[g[0], g[1], s[2]], g])
    return g[None, :]


def lift_path(start: Sequence[float], points2: Vec, goal_z: float) -> Vec:
    """A 2-D path (k, 2) from start to its last point as 3-D waypoints with the `leg` altitude profile."""
    s = np.asarray(start, dtype=float)
    pts = np.asarray(points2, dtype=float).reshape(-1, 2)
    high = min(s[2], goal_z)  # NED: the higher of the two altitudes
    out = []
    if goal_z < s[2] - EPS:
        out.append([s[0], s[1], goal_z])
    out.extend([p[0], p[1], high] for p in pts)
    if goal_z > high + EPS:
        out.append([pts[-1][0], pts[-1][1], goal_z])
    return np.array(out)


def sample_polyline(points: Vec, step: float) -> Vec:
    """Every vertex of a polyline (k, d) plus points in between at most `step` apart."""
    pts = np.asarray(points, dtype=float)
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
    return np.concatenate(out)


def detour_waypoints(position: Sequence[float], heading_deg: float, obstacle: Sequence[float], radius: float,
                     side: Side, clearance: float, step_deg: float = DETOUR_STEP_DEG) -> Vec:
    """(k, 2) waypoints passing an obstacle on `side`, at least `clearance` from its surface, back on track.

    The obstacle is a circle (centre, radius) in (x, y); the vehicle at `position` travels along
    `heading_deg`.  The path follows a polygon whose edges are tangent to the keep-out circle of
    radius radius + clearance, taking the farthest visible shortcut at each step ("pull the
    string") but only ever turning round the obstacle towards `side`, and ends back on the
    original track line beyond the obstacle.  A vehicle closer than the polygon's vertices
    (within 2 % of the keep-out circle, or inside it) first moves straight away from the
    obstacle, the only way to gain distance.  Every segment keeps the clearance whenever
    `position` itself does.
    """
    p, o = np.asarray(position, dtype=float)[:2], np.asarray(obstacle, dtype=float)[:2]
    fwd, right = heading_vectors(heading_deg)
    s = right if Side(side) is Side.RIGHT else -right
    keep = radius + clearance
    step = math.radians(step_deg)
    rv = keep / math.cos(step / 2)  # polygon vertex radius: edges tangent to the keep-out circle
    rel = p - o
    u = np.array([rel @ fwd, rel @ s])  # (along track, towards the chosen side), obstacle-centred

    def world(q: Vec) -> Vec:
        return o + q[0] * fwd + q[1] * s

    def around(q: Vec) -> Vec:  # direction whose angle is the sweep angle: 0 on the approach, pi/2 abeam on `side`
        return np.array([-q[0], q[1]])

    def ok(a: Vec, b: Vec) -> bool:
        wa, wb = around(a), around(b)
        sweep = math.atan2(wa[0] * wb[1] - wa[1] * wb[0], wa @ wb)
        return sweep >= -1e-9 and point_segment_distance(np.zeros(2), a, b) >= keep - 1e-6

    out: list[Vec] = []
    cur = u
    dist = float(np.linalg.norm(u))
    if dist < rv - 1e-9:
        cur = rv * (u / dist if dist > EPS else np.array([-1.0, 0.0]))
        out.append(cur)
    phi = math.atan2(cur[1], -cur[0])  # the sweep angle of the start
    k0, k_end = math.ceil(phi / step - 1e-9), round(math.pi / step)
    candidates = [rv * np.array([-math.cos(k * step), math.sin(k * step)]) for k in range(k0, k_end + 1)]
    candidates.append(np.array([rv, u[1]]))  # back on the original track line, beyond the obstacle
    i = 0
    while i < len(candidates):
        j = next((j for j in range(len(candidates) - 1, i - 1, -1) if ok(cur, candidates[j])), i)
        cur = candidates[j]
        out.append(cur)
        i = j + 1
    return np.array([world(q) for q in out])


def orbit_waypoints(centre: Sequence[float], radius: float, n: int = ORBIT_POINTS,
                    start: Sequence[float] | None = None, clockwise: bool = True) -> Vec:
    """(n, 2) points on the circle, from the point nearest `start`, clockwise seen from above by default.

    Clockwise seen from above is increasing bearing in NED, the autopilot's positive orbit speed.
    """
    c = np.asarray(centre, dtype=float)[:2]
    a0 = 0.0
    if start is not None:
        d = np.asarray(start, dtype=float)[:2] - c
        if float(np.linalg.norm(d)) > EPS:
            a0 = math.atan2(d[1], d[0])
    sign = 1.0 if clockwise else -1.0
    a = a0 + sign * 2.0 * math.pi * np.arange(n) / n
    return c + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def planning_polygon(polygon: Vec, margin: float, keep_outside: Sequence[Vec] = ()) -> Vec | None:
    """The convex hull of a zone inflated by `margin`, shrunk where needed to leave given points outside.

    The inflated polygon reaches at most margin / cos(INFLATE_STEP_DEG / 2) from the hull, so a
    point at distance d stays outside with margin (d - PLAN_SLACK_M) * cos(INFLATE_STEP_DEG / 2).
    Returns None when a point of `keep_outside` lies in the zone's hull itself (no margin helps).
    """
    hull = convex_hull(polygon)
    m = margin
    for q in keep_outside:
        q = np.asarray(q, dtype=float)[:2]
        if len(hull) >= 3 and strictly_inside_convex(q, hull, eps=0.0):
            return None
        d = float(polygon_signed_distance(q[None], hull)[0]) if len(hull) >= 2 else float(np.linalg.norm(q - hull[0]))
        m = min(m, (d - PLAN_SLACK_M) * math.cos(math.radians(INFLATE_STEP_DEG) / 2))
    m = max(m, 0.0)
    poly = inflate_convex(hull, m)
    while m > 0.0 and any(strictly_inside_convex(np.asarray(q, dtype=float)[:2], poly) for q in keep_outside):
        m = 0.9 * m if m > PLAN_SLACK_M else 0.0  # not expected (see above); a numerical safety net
        poly = inflate_convex(hull, m)
    return poly


class _ConvexSet:
    """Convex CCW polygons' half-planes stacked, so one numpy pass tests a segment against all of them."""

    def __init__(self, polygons: Sequence[Vec], eps: float = 1e-7) -> None:
        planes = [_halfplanes(p) for p in polygons]
        self.n = len(planes)
        if self.n:
            self.normals = np.concatenate([n for n, _ in planes])
            self.offsets = np.concatenate([c for _, c in planes]) - eps
            self.starts = np.cumsum([0] + [len(c) for _, c in planes[:-1]])

    def blocks(self, a: Vec, b: Vec) -> bool:
        """Does segment ab pass through the interior of any polygon (Cyrus-Beck, all at once)?"""
        if not self.n:
            return False
        d = b - a
        num = self.offsets - self.normals @ a  # inside edge i's half-plane where num_i - t den_i > 0
        den = self.normals @ d
        parallel = np.abs(den) < EPS
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        hi = np.where(parallel, np.where(num > 0, np.inf, -np.inf), np.where(den > 0, t, np.inf))
        lo = np.where(parallel, np.where(num > 0, -np.inf, np.inf), np.where(den < 0, t, -np.inf))
        hi = np.minimum(np.minimum.reduceat(hi, self.starts), 1.0)
        lo = np.maximum(np.maximum.reduceat(lo, self.starts), 0.0)
        return bool(np.any(hi - lo > 1e-12))


def shortest_path_around(start: Sequence[float], goal: Sequence[float], polygons: Sequence[Vec],
                         bounds: tuple[float, float, float, float] | None = None) -> Vec | None:
    """Shortest 2-D path from start to goal avoiding the interiors of convex CCW polygons (visibility graph).

    Nodes are start, goal and the polygons' vertices that lie outside every other polygon (and
    inside `bounds` = (x_min, x_max, y_min, y_max) when given); edges join mutually visible
    nodes; Dijkstra finds the path.  A straight line when nothing is in the way.  Returns (k, 2)
    waypoints after start, ending at goal, or None when the goal cannot be reached.
    """
    s, g = np.asarray(start, dtype=float)[:2], np.asarray(goal, dtype=float)[:2]
    polys = [np.asarray(p, dtype=float) for p in polygons if len(p) >= 3]
    obstacles = _ConvexSet(polys)
    if not obstacles.blocks(s, g):
        return g[None, :]
    nodes = [s, g]
    for i, poly in enumerate(polys):
        for v in poly:
            if any(strictly_inside_convex(v, q) for j, q in enumerate(polys) if j != i):
                continue
            if bounds is not None and not (bounds[0] <= v[0] <= bounds[1] and bounds[2] <= v[1] <= bounds[3]):
                continue
            nodes.append(v)
    n = len(nodes)
    dist = [math.inf] * n
    prev = [-1] * n
    dist[0] = 0.0
    heap = [(0.0, 0)]
    done = [False] * n
    while heap:
        d, i = heapq.heappop(heap)
        if done[i]:
            continue
        done[i] = True
        if i == 1:
            break
        for j in range(1, n):
            if done[j]:
                continue
            w = float(np.linalg.norm(nodes[j] - nodes[i]))
            if d + w < dist[j] - 1e-12 and not obstacles.blocks(nodes[i], nodes[j]):
                dist[j], prev[j] = d + w, i
                heapq.heappush(heap, (d + w, j))
    if not done[1]:
        return None
    path = []
    i = 1
    while i != 0:
        path.append(nodes[i])
        i = prev[i]
    return np.array(path[::-1])


def reroute_waypoints(start: Sequence[float], goal: Sequence[float], zones: Sequence[Vec], margin: float,
                      bounds: tuple[float, float, float, float] | None = None, points: Sequence[Vec] = (),
                      point_margin: float = 0.0, boxes: Sequence[Vec] = (), box_margin: float = 0.0) -> Vec | None:
    """(k, 2) waypoints from start to goal around zone polygons inflated by `margin`; None if unreachable.

    Each zone is planned around as its convex hull inflated by `margin` (conservative for a
    concave zone).  Where start or goal lies within the margin of a zone, that zone's margin
    shrinks to leave them outside; a start inside a zone ignores that zone (the path leaves
    it); a goal inside one makes the goal unreachable.  `points` (other vehicles, (x, y)) are
    planned around as discs of radius `point_margin`, and `boxes` (building footprints, polygons) with
    `box_margin`, both shrunk the same way around start and goal.
    """
    s, g = np.asarray(start, dtype=float)[:2], np.asarray(goal, dtype=float)[:2]
    polys = []
    for z in zones:
        z = np.asarray(z, dtype=float)
        if len(convex_hull(z)) >= 3 and strictly_inside_convex(g, convex_hull(z), eps=0.0):
            return None
        poly = planning_polygon(z, margin, keep_outside=(s, g))
        if poly is not None:
            polys.append(poly)
    for q in points:
        poly = planning_polygon(np.asarray(q, dtype=float)[None, :2], point_margin, keep_outside=(s, g))
        if poly is not None and len(poly) >= 3:
            polys.append(poly)
    for b in boxes:
        poly = planning_polygon(np.asarray(b, dtype=float), box_margin, keep_outside=(s, g))
        if poly is not None and len(poly) >= 3:
            polys.append(poly)
    return shortest_path_around(s, g, polys, bounds)
