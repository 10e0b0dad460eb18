"""Onboard geometry: formation slots, detours, reroutes around no-fly zones, orbits."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from uav_node.language.commands import Formation, Side
from uav_node.world import geometry as geo

SHAPES = list(Formation)


def _rot(h_deg: float) -> np.ndarray:
    h = math.radians(h_deg)
    return np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]])


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("n", range(2, 9))
def test_formation_spacing_heading_and_leader(shape, n):
    for spacing, heading in ((5.0, 0.0), (2.5, 90.0), (12.3, 217.0), (1.0, 359.9)):
        layout = geo.FormationLayout(shape, spacing, heading)
        slots = geo.formation_slots(layout, n)
        assert slots.shape == (n, 2)
        np.testing.assert_allclose(slots[0], 0.0, atol=1e-12)  # the leader is at the reference point
        gaps = [np.linalg.norm(slots[i] - slots[j]) for i, j in itertools.combinations(range(n), 2)]
        assert min(gaps) >= spacing * 0.99
        assert min(gaps) == pytest.approx(spacing)  # neighbours are exactly one spacing apart, not more
        # The heading rotates the heading-0 layout, and nobody is ahead of the leader.
        base = geo.formation_slots(geo.FormationLayout(shape, spacing, 0.0), n)
        np.testing.assert_allclose(slots, base @ _rot(heading).T, atol=1e-9)
        fwd, _ = geo.heading_vectors(heading)
        assert np.all(slots @ fwd <= 1e-9)
        if shape is Formation.LINE:
            np.testing.assert_allclose(slots @ fwd, 0.0, atol=1e-9)  # abreast


def test_heading_vectors_are_ned():
    fwd, right = geo.heading_vectors(90.0)  # east
    np.testing.assert_allclose(fwd, [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(right, [-1.0, 0.0], atol=1e-12)  # right of east is south


def test_documented_layouts():
    s = 4.0
    line = geo.formation_slots(geo.FormationLayout(Formation.LINE, s, 0.0), 5)
    np.testing.assert_allclose(line, [[0, 0], [0, 4], [0, -4], [0, 8], [0, -8]], atol=1e-12)
    grid = geo.formation_slots(geo.FormationLayout(Formation.GRID, s, 0.0), 5)
    np.testing.assert_allclose(grid, [[0, 0], [0, 4], [0, 8], [-4, 0], [-4, 4]], atol=1e-12)
    v = geo.formation_slots(geo.FormationLayout(Formation.V, s, 0.0), 3)
    h = s * math.sqrt(0.5)
    np.testing.assert_allclose(v, [[0, 0], [-h, h], [-h, -h]], atol=1e-12)
    circle = geo.formation_slots(geo.FormationLayout(Formation.CIRCLE, s, 0.0), 4)
    r = s / (2 * math.sin(math.pi / 4))
    np.testing.assert_allclose(np.linalg.norm(circle - [-r, 0.0], axis=1), r)  # centre behind the leader


def test_formation_target_is_reference_plus_rotated_slot():
    layout = geo.FormationLayout(Formation.V, 5.0, 90.0)
    t = geo.formation_target((10.0, 10.0, -25.0), layout, 4, 1)
    off = geo.slot_offset(Formation.V, 4, 1, 5.0, 90.0)
    np.testing.assert_allclose(t, [10.0 + off[0], 10.0 + off[1], -25.0])
    np.testing.assert_allclose(geo.formation_target((10.0, 10.0, -25.0), layout, 4, 0), [10.0, 10.0, -25.0])
    with pytest.raises(ValueError):
        geo.slot_offset(Formation.V, 4, 4, 5.0, 0.0)


def _track_frame(p, heading, o, side):
    fwd, right = geo.heading_vectors(heading)
    s = right if side is Side.RIGHT else -right
    return lambda q: np.array([(np.asarray(q) - o) @ fwd, (np.asarray(q) - o) @ s])


@settings(max_examples=300, deadline=None)
@given(px=st.floats(-50, 50), py=st.floats(-50, 50), heading=st.floats(0, 359.9), ahead=st.floats(0, 60),
       lateral=st.floats(-15, 15), radius=st.floats(0, 10), clearance=st.floats(1, 20),
       side=st.sampled_from(list(Side)))
def test_detour_keeps_the_clearance_and_rejoins_the_track(px, py, heading, ahead, lateral, radius, clearance, side):
    p = np.array([px, py])
    fwd, right = geo.heading_vectors(heading)
    o = p + ahead * fwd + lateral * right
    keep = radius + clearance
    assume(np.linalg.norm(p - o) >= keep + 1e-6)
    wps = geo.detour_waypoints(p, heading, o, radius, side, clearance)
    path = np.vstack([p, wps])
    for a, b in zip(path[:-1], path[1:], strict=True):
        assert geo.point_segment_distance(o, a, b) >= keep - 1e-6
    frame = _track_frame(p, heading, o, side)
    end = frame(path[-1])
    start = frame(p)
    assert end[1] == pytest.approx(start[1], abs=1e-6)  # back on the original track line
    assert end[0] >= keep - 1e-6  # beyond the obstacle
    if start[0] < -keep and abs(start[1]) < keep:  # approaching an obstacle on the track: pass it on `side`
        local = np.array([frame(q) for q in path])
        k = int(np.argmax(local[:, 0] >= 0.0))
        a, b = local[k - 1], local[k]
        lat = a[1] + (b[1] - a[1]) * (0.0 - a[0]) / (b[0] - a[0])
        assert lat >= keep - 1e-6


def test_detour_from_inside_the_clearance_backs_off_first():
    p = np.array([0.0, 0.0])
    o = np.array([4.0, 0.0])
    wps = geo.detour_waypoints(p, 0.0, o, 1.0, Side.LEFT, 10.0)
    assert np.linalg.norm(wps[0] - o) >= 11.0 - 1e-9  # straight away from the obstacle, onto the keep-out circle
    np.testing.assert_allclose((wps[0] - o) / np.linalg.norm(wps[0] - o), [-1.0, 0.0], atol=1e-12)
    for a, b in zip(wps[:-1], wps[1:], strict=True):
        assert geo.point_segment_distance(o, a, b) >= 11.0 - 1e-6
    assert any(w[1] < -10.0 for w in wps)  # left of a northbound track is west


def _dense(path2: np.ndarray) -> np.ndarray:
    return geo.sample_polyline(np.asarray(path2, dtype=float), 0.05)


def _random_polygon(rng: np.random.Generator, concave: bool) -> np.ndarray:
    k = int(rng.integers(3, 9))
    angles = np.sort(rng.uniform(0, 2 * np.pi, k))
    radii = rng.uniform(5, 20, k) if concave else np.full(k, rng.uniform(5, 20))
    centre = rng.uniform(30, 70, 2)
    return centre + np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)


@pytest.mark.parametrize("seed", range(6))
def test_reroute_never_enters_the_inflated_zone_and_ends_at_the_target(seed):
    rng = np.random.default_rng(seed)
    margin = 5.0
    done = 0
    while done < 25:
        zones = [_random_polygon(rng, concave=bool(rng.integers(2))) for _ in range(int(rng.integers(1, 4)))]
        start, goal = rng.uniform(-20, 120, 2), rng.uniform(-20, 120, 2)
        clear = [min(geo.polygon_signed_distance(q[None], z)[0] for z in zones) > margin + 0.1 for q in (start, goal)]
        if not all(clear):
            continue
        path = geo.reroute_waypoints(start, goal, zones, margin)
        if path is None:  # overlapping zones may wall a point in; that is allowed, entering is not
            continue
        np.testing.assert_allclose(path[-1], goal)
        dense = _dense(np.vstack([start, path]))
        for z in zones:
            assert geo.polygon_signed_distance(dense, z).min() >= margin - 1e-6
        done += 1


def test_reroute_is_a_straight_line_when_the_zone_is_not_in_the_way():
    square = np.array([[40.0, 40.0], [60.0, 40.0], [60.0, 60.0], [40.0, 60.0]])
    np.testing.assert_allclose(geo.reroute_waypoints([0, 10], [100, 10], [square], 5.0), [[100, 10]])
    path = geo.reroute_waypoints([0, 50], [100, 50], [square], 5.0)
    assert len(path) > 1
    # Shortest way round a square: along one side at the margin, a little more than the straight 100 m.
    length = np.linalg.norm(np.diff(np.vstack([[0, 50], path]), axis=0), axis=1).sum()
    assert 100.0 < length < 100.0 + 2 * (math.hypot(40, 15) - 40) + 1.0


def test_reroute_goal_inside_a_zone_is_unreachable():
    square = np.array([[40.0, 40.0], [60.0, 40.0], [60.0, 60.0], [40.0, 60.0]])
    assert geo.reroute_waypoints([0, 50], [50, 50], [square], 5.0) is None


def test_reroute_keeps_inside_bounds():
    square = np.array([[40.0, 0.0], [60.0, 0.0], [60.0, 60.0], [40.0, 60.0]])  # touches the south edge
    path = geo.reroute_waypoints([10, 30], [90, 30], [square], 5.0, bounds=(0, 100, 0, 100))
    assert path is not None
    assert path[:, 1].min() >= 0.0  # the way south of the zone is outside the bounds: it goes round the north
    assert path[:, 1].max() > 60.0


@pytest.mark.parametrize("n", [4, 16, 33])
def test_orbit_waypoints(n):
    pts = geo.orbit_waypoints((40.0, 62.0), 15.0, n=n, start=(40.0, 100.0))
    assert pts.shape == (n, 2)
    np.testing.assert_allclose(np.linalg.norm(pts - [40.0, 62.0], axis=1), 15.0)
    np.testing.assert_allclose(pts[0], [40.0, 77.0])  # the point nearest the start (east of the centre)
    bearings = np.unwrap(np.arctan2(pts[:, 1] - 62.0, pts[:, 0] - 40.0))
    assert np.all(np.diff(bearings) > 0)  # clockwise seen from above: bearing increases


def test_leg_climbs_first_and_descends_last():
    np.testing.assert_allclose(geo.leg((0, 0, -10), (10, 0, -30)), [[0, 0, -30], [10, 0, -30]])
    np.testing.assert_allclose(geo.leg((0, 0, -30), (10, 0, -10)), [[10, 0, -30], [10, 0, -10]])
    np.testing.assert_allclose(geo.leg((0, 0, -30), (10, 0, -30)), [[10, 0, -30]])
    np.testing.assert_allclose(geo.leg((0, 0, -30), (0, 0, -10)), [[0, 0, -10]])


def test_polygon_distances():
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    d = geo.polygon_signed_distance(np.array([[5.0, 5.0], [13.0, 14.0], [5.0, -2.0]]), square)
    np.testing.assert_allclose(d, [-5.0, 5.0, 2.0])
    b = geo.box_signed_distance(np.array([[5.0, 5.0], [13.0, 14.0], [5.0, -2.0]]), (5.0, 5.0), (5.0, 5.0))
    np.testing.assert_allclose(b, [-5.0, 5.0, 2.0])
    hull = geo.convex_hull(np.array([[0, 0], [10, 0], [5, 2], [10, 10], [0, 10]]))
    assert len(hull) == 4
    inflated = geo.inflate_convex(hull, 3.0)
    near = geo.sample_polyline(np.vstack([inflated, inflated[:1]]), 0.1)
    assert geo.polygon_signed_distance(near, hull).min() >= 3.0 - 1e-9  # contains the rounded offset
    assert geo.polygon_signed_distance(near, hull).max() <= 3.0 / math.cos(math.radians(15)) + 1e-9
