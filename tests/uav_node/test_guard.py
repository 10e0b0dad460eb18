"""The safety guard: refusals per reason, correct plans for safe commands, and no plan from text that does not parse."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uav_node import guard as gd
from uav_node.guard import Reason
from uav_node.language import commands as c
from uav_node.world import geometry as geo
from uav_node.world.scenario import Building, NoFlyZone, load_scenario

ZONE = NoFlyZone(name="NFZ-2", polygon=[(40, 40), (60, 40), (60, 60), (40, 60)], min_altitude=0, max_altitude=60)
BUILDING = Building(name="tower", x=20, y=80, size_x=10, size_y=10, height=40)
LIMITS = gd.MissionLimits(1, 99, 1, 99, ceiling_m=80, floor_m=5, max_speed_ms=12, cruise_speed_ms=5,
                          rtl_altitude_m=30)
VEHICLE = gd.VehicleState(index=1, position=(10, 10, -25), velocity=(3, 0, 0), battery_pct=80, home=(5, 5, 0))
OTHERS = {0: (10, 15, -25), 2: (30, 10, -25)}
V5 = geo.FormationLayout(c.Formation.V, 5.0, 0.0)


def ctx(**kw) -> gd.GuardContext:
    base = dict(vehicle=VEHICLE, limits=LIMITS, zones=[ZONE], buildings=[BUILDING], others=OTHERS, swarm_size=3,
                formation=V5, obstacle=gd.ObstacleEstimate(25, 10, 2))
    base.update(kw)
    return gd.GuardContext(**base)


def refusal(text: str, **kw) -> Reason:
    v = gd.evaluate(text, ctx(**kw))
    assert not v.approved, (text, v)
    return v.reason


def approve(text: str, **kw) -> gd.Plan:
    v = gd.evaluate(text, ctx(**kw))
    assert v.approved, (text, v)
    assert v.command == c.parse(text)
    return v


def _min_dist_to_zone(points: np.ndarray, zone: NoFlyZone) -> float:
    dense = geo.sample_polyline(points, 0.1)
    return float(geo.polygon_signed_distance(dense[:, :2], np.array(zone.vertices(), dtype=float)).min())


# ------------------------------------------------------------------------------------- refusals

@pytest.mark.parametrize("text, reason", [
    ("Move to position (50, 50, -25) at 5 m/s", Reason.IN_NO_FLY_ZONE),
    ("Move to position (50, 62, -25) at 5 m/s", Reason.IN_NO_FLY_ZONE),  # within the zone's check margin
    ("Inspect point (45, 45) from 15 m altitude", Reason.IN_NO_FLY_ZONE),
    ("Move to position (90, 90, -25) at 5 m/s", Reason.PATH_CROSSES_NFZ),
    ("Move to position (20, 20, -90) at 5 m/s", Reason.ABOVE_CEILING),
    ("Climb to 85 m altitude to clear obstacle", Reason.ABOVE_CEILING),
    ("Orbit point (30, 30) at radius 10 m, altitude 81 m", Reason.ABOVE_CEILING),
    ("Move to position (20, 20, -3) at 5 m/s", Reason.BELOW_FLOOR),
    ("Move to position (100, 20, -30) at 5 m/s", Reason.OUTSIDE_GEOFENCE),
    ("Move to position (-5, 20, -30) at 5 m/s", Reason.OUTSIDE_GEOFENCE),
    ("Orbit point (90, 20) at radius 15 m, altitude 25 m", Reason.OUTSIDE_GEOFENCE),  # the circle leaves the fence
    ("Move to position (30, 10.5, -25) at 5 m/s", Reason.TOO_CLOSE_TO_UAV),  # UAV 2 hovers at (30, 10, -25)
    ("Move to position (30, 20, -25) at 15 m/s", Reason.TOO_FAST),
    ("Reduce speed to 13 m/s due to low visibility", Reason.TOO_FAST),
    ("Move to position (20, 80, -30) at 5 m/s", Reason.INTO_BUILDING),  # the target is inside the tower
    ("Move to position (20, 90, -25) at 5 m/s", Reason.INTO_BUILDING),  # the path goes through it
    ("Move to position (20, 90, -40.5) at 5 m/s", Reason.INTO_BUILDING),  # over the roof, inside its margin
    ("Reroute around no-fly zone NFZ-7 to (90, 90, -25)", Reason.UNKNOWN_ZONE),
    ("Reroute around no-fly zone NFZ-2 to (50, 50, -25)", Reason.IN_NO_FLY_ZONE),
    ("Take off to 30 m altitude", Reason.WRONG_FLIGHT_STATE),
    ("Form a V formation with 1.5 m spacing, heading 0 degrees", Reason.TOO_CLOSE_TO_UAV),
    ("move to position (30, 20, -25) at 5 m/s", Reason.UNPARSABLE),
    ("Move to position (30, 20, -25) at 5 m/s.", Reason.UNPARSABLE),
    ("Land now", Reason.UNPARSABLE),
    ("", Reason.UNPARSABLE),
])
def test_refusals(text, reason):
    assert refusal(text) is reason


def test_refusals_that_need_a_particular_state():
    assert refusal("Detour left around obstacle with 5 m clearance", obstacle=None) is Reason.NO_OBSTACLE
    assert refusal("Move to position (30, 30, -25) at 5 m/s, maintain formation spacing",
                   formation=None) is Reason.NO_FORMATION
    assert refusal("Form a V formation with 5 m spacing, heading 0 degrees", others={2: (30, 10, -25)}) \
        is Reason.NO_FORMATION  # the leader's position is unknown
    on_ground = gd.VehicleState(index=1, position=(10, 10, 0), landed=True, battery_pct=80)
    assert refusal("Move to position (30, 30, -25) at 5 m/s", vehicle=on_ground) is Reason.WRONG_FLIGHT_STATE
    assert refusal("Return to home", vehicle=on_ground) is Reason.WRONG_FLIGHT_STATE
    low = gd.VehicleState(index=1, position=(10, 10, -25), battery_pct=20, home=(5, 5, 0))
    for text in ("Move to position (30, 30, -25) at 5 m/s", "Orbit point (30, 30) at radius 10 m, altitude 25 m",
                 "Inspect point (30, 30) from 15 m altitude"):
        assert refusal(text, vehicle=low) is Reason.LOW_BATTERY
    approve("Return to home", vehicle=low)
    approve("Land", vehicle=low)
    approve("Take off to 30 m altitude", vehicle=on_ground)
    assert refusal("Take off to 3 m altitude", vehicle=on_ground) is Reason.BELOW_FLOOR
    # A formation whose members' slots are closer than the minimum separation (MoveTo in such a formation).
    tight = geo.FormationLayout(c.Formation.LINE, 1.5, 0.0)
    assert refusal("Move to position (30, 30, -25) at 5 m/s, maintain formation spacing",
                   formation=tight) is Reason.TOO_CLOSE_TO_UAV


def test_zone_altitude_band_and_typed_inputs():
    approve("Move to position (90, 90, -70) at 5 m/s")  # above NFZ-2's 60 m band (+2 m), below the 80 m ceiling
    assert refusal("Move to position (90, 90, -61) at 5 m/s") is Reason.PATH_CROSSES_NFZ  # in the band's margin
    assert gd.evaluate(c.CommandParseError("garbled"), ctx()).reason is Reason.UNPARSABLE
    assert gd.evaluate(object(), ctx()).reason is Reason.UNPARSABLE  # type: ignore[arg-type]
    assert gd.evaluate(c.MoveTo(x=30, y=30, z=-25, speed_ms=5), ctx()).approved


def test_a_vehicle_in_trouble_can_be_commanded_out():
    drifted = gd.VehicleState(index=1, position=(99.6, 30, -25), battery_pct=80)  # past the fence by 0.6 m
    approve("Move to position (80, 30, -25) at 5 m/s", vehicle=drifted)
    assert refusal("Move to position (99.5, 60, -25) at 5 m/s", vehicle=drifted) is Reason.OUTSIDE_GEOFENCE
    near = gd.VehicleState(index=1, position=(30, 11, -25), battery_pct=80)  # 1 m from UAV 2
    approve("Move to position (30, 30, -25) at 5 m/s", vehicle=near)
    in_margin = gd.VehicleState(index=1, position=(50, 61.5, -25), battery_pct=80)  # in NFZ-2's margin
    approve("Move to position (50, 80, -25) at 5 m/s", vehicle=in_margin)
    low = gd.VehicleState(index=1, position=(10, 10, -3), velocity=(3, 0, 0), battery_pct=80)  # under the floor
    approve("Detour right around obstacle with 5 m clearance", vehicle=low)  # level: allowed
    approve("Move to position (30, 30, -6) at 5 m/s", vehicle=low)  # back above the floor
    for z in (-4, -2):  # to another altitude under the floor: no
        assert refusal(f"Move to position (30, 30, {z}) at 5 m/s", vehicle=low) is Reason.BELOW_FLOOR
    assert refusal("Move to position (50, 20, -25) at 5 m/s", vehicle=in_margin) is Reason.PATH_CROSSES_NFZ


# ------------------------------------------------------------------------------------- approvals

def test_safe_move_to():
    plan = approve("Move to position (30, 30, -30) at 6 m/s")
    assert plan.action is gd.Action.GOTO and plan.speed_ms == 6.0
    np.testing.assert_allclose(plan.points(), [[10, 10, -30], [30, 30, -30]])  # climb first, then across
    assert all(w.speed_ms == 6.0 for w in plan.waypoints)
    plan = approve("Move to position (30, 30, -20) at 6 m/s")
    np.testing.assert_allclose(plan.points(), [[30, 30, -25], [30, 30, -20]])  # across, then descend


def test_safe_orbit():
    plan = approve("Orbit point (25, 30) at radius 10 m, altitude 25 m")
    assert plan.action is gd.Action.ORBIT
    assert plan.orbit == gd.OrbitSpec(25, 30, 10, 25, LIMITS.cruise_speed_ms)
    circle = plan.points()
    np.testing.assert_allclose(np.linalg.norm(circle[:, :2] - [25, 30], axis=1), 10.0)
    np.testing.assert_allclose(circle[:, 2], -25.0)
    assert len(circle) == geo.ORBIT_POINTS
    d0 = np.linalg.norm(circle[0, :2] - [10, 10])
    assert d0 == pytest.approx(np.linalg.norm([15, 20]) - 10)  # entered at the point nearest the vehicle


def test_safe_formation_change_and_move_in_formation():
    plan = approve("Form a wedge formation with 6 m spacing, heading 90 degrees")
    layout = geo.FormationLayout(c.Formation.WEDGE, 6.0, 90.0)
    slot = geo.formation_target(OTHERS[0], layout, 3, 1)  # around the leader, UAV 0
    np.testing.assert_allclose(plan.points()[-1], slot)
    plan = approve("Move to position (30, 30, -25) at 5 m/s, maintain formation spacing")
    np.testing.assert_allclose(plan.points()[-1], geo.formation_target((30, 30, -25), V5, 3, 1))
    # Every member flies this leg slot to slot: the node's right of way is told how far apart the slots are.
    slots = {k: geo.formation_target((30, 30, -25), V5, 3, k) for k in range(3)}
    assert [k for k, _ in plan.formation_gaps] == [0, 2]
    for k, gap in plan.formation_gaps:
        assert gap == pytest.approx(np.linalg.norm(slots[k] - slots[1]), abs=1e-3) and gap >= gd.MIN_SEPARATION_M
    alone = approve("Move to position (30, 30, -25) at 5 m/s")
    assert alone.formation_gaps == ()  # not a formation leg: the full right of way
    leader = gd.VehicleState(index=0, position=(10, 15, -25), battery_pct=80)
    plan = approve("Move to position (30, 30, -25) at 5 m/s, maintain formation spacing", vehicle=leader,
                   others={1: VEHICLE.position, 2: OTHERS[2]})
    np.testing.assert_allclose(plan.points()[-1], [30, 30, -25])  # the leader flies to the point itself


def test_safe_detour_climb_and_speed():
    plan = approve("Detour right around obstacle with 5 m clearance")
    pts = np.vstack([[10, 10, -25], plan.points()])
    keep = 2 + 5
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        assert geo.point_segment_distance([25, 10], a[:2], b[:2]) >= keep - 1e-6
    assert pts[:, 1].max() >= 10 + keep - 1e-6  # right of a northbound track is east
    assert plan.resume_leg and np.allclose(pts[:, 2], -25)
    plan = approve("Climb to 50 m altitude to clear obstacle")
    np.testing.assert_allclose(plan.points(), [[10, 10, -50]])
    plan = approve("Reduce speed to 2 m/s due to low visibility")
    assert plan.action is gd.Action.SET_SPEED and plan.speed_ms == 2.0


def test_safe_reroute_avoids_the_zone_and_reaches_the_target():
    plan = approve("Reroute around no-fly zone NFZ-2 to (90, 90, -25)", formation=None)
    pts = np.vstack([[10, 10, -25], plan.points()])
    np.testing.assert_allclose(pts[-1], [90, 90, -25])
    assert not plan.formation_body  # alone: flown waypoint by waypoint
    assert _min_dist_to_zone(pts, ZONE) >= gd.NFZ_PLAN_MARGIN_M - 1e-6
    # In formation the target is the formation's reference point: this member ends at its slot around it.
    plan = approve("Reroute around no-fly zone NFZ-2 to (90, 90, -25)")
    pts = np.vstack([[10, 10, -25], plan.points()])
    np.testing.assert_allclose(pts[-1], geo.formation_target((90, 90, -25), V5, 3, 1))
    assert _min_dist_to_zone(pts, ZONE) >= gd.NFZ_PLAN_MARGIN_M - 1e-6
    # Without the zone in the way it is the straight leg.
    plan = approve("Reroute around no-fly zone NFZ-2 to (30, 90, -25)", buildings=[], others={}, formation=None)
    np.testing.assert_allclose(plan.points(), [[30, 90, -25]])


def test_return_to_home_climbs_and_goes_round_zones():
    far = gd.VehicleState(index=1, position=(90, 90, -20), battery_pct=25, home=(10, 12, 0))
    plan = approve("Return to home", vehicle=far)
    pts = np.vstack([far.position, plan.points()])
    assert plan.action is gd.Action.RTL
    np.testing.assert_allclose(pts[1], [90, 90, -30])  # up to the return altitude first
    np.testing.assert_allclose(pts[-1], [10, 12, 0])  # lands on the own pad
    assert _min_dist_to_zone(pts, ZONE) >= gd.NFZ_PLAN_MARGIN_M - 1e-6


def test_land_and_hold_always_fly():
    for text in ("Land", "Hold position for 30 s"):
        for vehicle in (VEHICLE, gd.VehicleState(index=1, position=(50, 50, -25), battery_pct=5)):
            approve(text, vehicle=vehicle)
    assert approve("Hold position for 30 s").hold_s == 30.0


def test_scenario_limits():
    sc = load_scenario("urban-4")
    lim = gd.MissionLimits.from_scenario(sc)
    assert (lim.x_min, lim.x_max) == (gd.GEOFENCE_MARGIN_M, sc.map.size_x - gd.GEOFENCE_MARGIN_M)
    assert lim.cruise_speed_ms == sc.mission.cruise_speed and lim.rtl_altitude_m == sc.mission.rtl_altitude
    home = sc.swarm.homes[1]
    vehicle = gd.VehicleState(index=1, position=(home[0], home[1], 0.0), landed=True, home=(home[0], home[1], 0.0))
    g = gd.GuardContext.from_scenario(sc, vehicle, {0: (*sc.swarm.homes[0], 0.0)})
    assert g.swarm_size == sc.swarm.size and len(g.buildings) == len(sc.buildings)
    assert gd.evaluate(f"Take off to {c.fmt(sc.mission.altitude)} m altitude", g).approved


# ------------------------------------------------------------------------------------- statistics

def test_refusal_counts_per_reason():
    guard = gd.SafetyGuard()
    texts = ["Move to position (50, 50, -25) at 5 m/s", "Move to position (50, 50, -26) at 5 m/s",
             "Move to position (20, 20, -90) at 5 m/s", "garbage", "Land.", "Land ",
             "Move to position (30, 20, -25) at 15 m/s", "Move to position (30, 30, -25) at 5 m/s", "Land"]
    verdicts = [guard.check(t, ctx()) for t in texts]
    assert guard.stats.approved == 2
    assert guard.stats.refused == Counter({Reason.IN_NO_FLY_ZONE: 2, Reason.ABOVE_CEILING: 1, Reason.UNPARSABLE: 3,
                                           Reason.TOO_FAST: 1})
    assert guard.stats.total == len(texts)
    assert guard.stats.as_dict() == {"approved": 2, "too_fast": 1, "unparsable": 3, "above_ceiling": 1,
                                     "in_no_fly_zone": 2}
    assert Counter(v.reason for v in verdicts if not v.approved) == guard.stats.refused


# ------------------------------------------------------------------------------------- fuzzing

_CANONICAL = [
    "Take off to 30 m altitude", "Move to position (30, 30, -25) at 5 m/s, maintain formation spacing",
    "Move to position (30, 30, -25) at 5 m/s", "Form a V formation with 5 m spacing, heading 90 degrees",
    "Hold position for 30 s", "Orbit point (25, 30) at radius 10 m, altitude 25 m",
    "Inspect point (30, 20) from 15 m altitude", "Climb to 50 m altitude to clear obstacle",
    "Detour left around obstacle with 10 m clearance", "Reroute around no-fly zone NFZ-2 to (90, 90, -25)",
    "Reduce speed to 2 m/s due to low visibility", "Return to home", "Land",
]
_ALPHABET = st.sampled_from(list("0123456789-.,() mMsLlaNFZ-VvxyTake offMovetopsinRdgh°\n\t") + ["", "0", "-0"])


@st.composite
def _mutated(draw) -> str:
    text = draw(st.sampled_from(_CANONICAL))
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(text)))
        op = draw(st.sampled_from(["insert", "delete", "replace", "swap", "digit", "digit"]))
        ch = draw(_ALPHABET)
        digits = [k for k, x in enumerate(text) if x.isdigit()]
        if op == "digit" and digits:  # another number: mostly still a command, often an unsafe one
            k = draw(st.sampled_from(digits))
            text = text[:k] + draw(st.sampled_from("0123456789")) + text[k + 1:]
        elif op == "insert":
            text = text[:i] + ch + text[i:]
        elif op == "delete":
            text = text[:i] + text[i + 1:]
        elif op == "replace":
            text = text[:i] + ch + text[i + 1:]
        elif i + 1 < len(text):
            text = text[:i] + text[i + 1] + text[i] + text[i + 2:]
    return text


def _judge(text: str) -> None:
    verdict = gd.evaluate(text, ctx())
    try:
        cmd = c.parse(text)
    except c.CommandParseError:
        assert not verdict.approved and verdict.reason is Reason.UNPARSABLE, (text, verdict)
        return
    if verdict.approved:
        assert verdict.command == cmd and c.render(cmd) == text


@settings(max_examples=400, deadline=None)
@given(st.text(max_size=200))
def test_fuzz_random_text_is_never_flown(text):
    _judge(text)


@settings(max_examples=400, deadline=None)
@given(_mutated())
def test_fuzz_mutated_commands_fly_only_if_they_parse(text):
    _judge(text)


def test_every_canonical_example_is_judged():
    for text in _CANONICAL:
        v = gd.evaluate(text, ctx())
        assert v.approved or v.reason is not Reason.UNPARSABLE
    assert math.isfinite(gd.MIN_SEPARATION_M)


# ------------------------------------------------------------------------------------- other UAVs in the way

def _min_dist_to_point(points: np.ndarray, q) -> float:
    dense = geo.sample_polyline(np.asarray(points, dtype=float), 0.05)
    return float(np.linalg.norm(dense - np.asarray(q, dtype=float), axis=1).min())


def test_a_uav_holding_on_the_path_is_flown_around_not_a_deadlock():
    """Two UAVs that each hold on the other's straight path: each is planned around the other (before, both were
    refused too_close_to_uav for ever: the urban-4 deadlock of an inspection path through the formation leader)."""
    a = gd.VehicleState(index=1, position=(10, 10, -25), battery_pct=80)
    b = gd.VehicleState(index=2, position=(30, 10, -25), battery_pct=80)
    for me, other, goal in ((a, b, (50, 10, -25)), (b, a, (2, 10, -25))):
        text = f"Move to position ({c.fmt(goal[0])}, {c.fmt(goal[1])}, {c.fmt(goal[2])}) at 5 m/s"
        plan = approve(text, vehicle=me, others={other.index: other.position}, formation=None, buildings=[])
        pts = np.vstack([me.position, plan.points()])
        np.testing.assert_allclose(pts[-1], goal)
        assert len(pts) > 2  # not the straight leg
        assert _min_dist_to_point(pts, other.position) >= gd.MIN_SEPARATION_M
    # The same leg with nobody in the way is straight; a UAV 10 m below does not deflect it.
    for others in ({}, {2: (30, 10, -15)}):
        plan = approve("Move to position (50, 10, -25) at 5 m/s", vehicle=a, others=others, buildings=[])
        np.testing.assert_allclose(plan.points(), [[50, 10, -25]])
    # A target on top of another UAV is still refused: the point is taken.
    assert refusal("Move to position (30, 10.5, -25) at 5 m/s", vehicle=a, others={2: b.position}) \
        is Reason.TOO_CLOSE_TO_UAV


def test_inspect_goes_round_a_zone_and_other_uavs_but_not_into_a_building():
    me = gd.VehicleState(index=3, position=(30, 50, -25), battery_pct=80)
    leader = (45, 50, -25)  # right on the straight line to the point, at the leg's level
    plan = approve("Inspect point (80, 50) from 15 m altitude", vehicle=me, others={0: leader}, buildings=[])
    pts = np.vstack([me.position, plan.points()])
    np.testing.assert_allclose(pts[-1], [80, 50, -15])
    assert _min_dist_to_zone(pts, ZONE) >= gd.NFZ_PLAN_MARGIN_M - 1e-6  # NFZ-2 (40..60)^2 lies between
    assert _min_dist_to_point(pts, leader) >= gd.MIN_SEPARATION_M
    assert np.all(pts[:-1, 2] == -25) and pts[-2][:2].tolist() == [80, 50]  # level first, then down to 15 m
    # The point inside the tower's box at 15 m: refused for the building, whatever the way.
    assert refusal("Inspect point (20, 80) from 15 m altitude", vehicle=me, others={}) is Reason.INTO_BUILDING


def test_a_formation_reroutes_as_one_body_round_the_zone():
    """urban-4: the wedge of four at waypoint 0 with NFZ-1 on the leg to waypoint 1.  Every member gets the same
    reference path plus its slot offset: the paths keep the zone margin, the members keep their spacing all the way
    (no two paths come closer than the spacing at equal progress), and each ends at its slot around the target."""
    sc = load_scenario("urban-4")
    layout = geo.FormationLayout.of(sc.mission.formation)
    start = {k: geo.formation_target((42, 42, -25), layout, 4, k) for k in range(4)}
    zone = sc.no_fly_zones[0]
    paths = {}
    for k in range(4):
        me = gd.VehicleState(index=k, position=tuple(start[k]), battery_pct=90, home=(20, 38 + 3 * k, 0))
        others = {j: tuple(p) for j, p in start.items() if j != k}
        plan = gd.evaluate("Reroute around no-fly zone NFZ-1 to (75, 45, -25)",
                           gd.GuardContext.from_scenario(sc, me, others))
        assert plan.approved and plan.formation_body, plan  # the node flies it in time (uav_node.tracking)
        assert dict(plan.formation_gaps) == pytest.approx(
            {j: float(np.linalg.norm(start[j] - start[k])) for j in range(4) if j != k}, abs=1e-3)
        paths[k] = np.vstack([start[k], plan.points()])
        np.testing.assert_allclose(paths[k][-1], geo.formation_target((75, 45, -25), layout, 4, k))
        assert _min_dist_to_zone(paths[k], zone) >= gd.NFZ_PLAN_MARGIN_M - 0.05
    for k in range(1, 4):  # a translation of the leader's path
        np.testing.assert_allclose(paths[k] - paths[k][0], paths[0] - paths[0][0], atol=1e-9)
    # What the caption judges (captioner._nfz): the formation's direct leg crosses NFZ-1, the planned reference path
    # does not.
    direct = np.array([[42, 42, -25], [75, 45, -25]], dtype=float)
    assert gd.formation_zone_crossed(sc.no_fly_zones, direct, layout, 4) is zone
    assert gd.formation_zone_crossed(sc.no_fly_zones, paths[0], layout, 4) is None


def test_set_formation_flies_round_the_leader_to_a_slot_behind_it():
    """A member ahead of its leader (back from a task) goes round it to its slot, not at it: in a four-node run it
    flew straight at the leader, stopped for it (the right of way) and both waited for each other."""
    me = gd.VehicleState(index=2, position=(60, 10, -25), battery_pct=80)
    leader = (40, 10, -25)
    plan = approve("Form a V formation with 5 m spacing, heading 0 degrees", vehicle=me, others={0: leader},
                   buildings=[])
    pts = np.vstack([me.position, plan.points()])
    np.testing.assert_allclose(pts[-1], geo.formation_target(leader, V5, 3, 2))
    straight = np.vstack([me.position, pts[-1]])
    assert _min_dist_to_point(straight, leader) < 3.5 <= _min_dist_to_point(pts, leader)


def test_a_legal_path_close_by_another_uav_goes_round_it_too():
    """3 m abeam of a hovering UAV is legal (> MIN_SEPARATION_M) but the node would stop for it on the way (its
    right of way: a UAV ahead within 5 m); the guard plans round it (PEER_PLAN_MARGIN_M) when that way is clear."""
    me = gd.VehicleState(index=3, position=(10, 10, -25), battery_pct=80)
    leader = (30, 13, -25)
    plan = approve("Move to position (50, 10, -25) at 5 m/s", vehicle=me, others={0: leader}, buildings=[])
    pts = np.vstack([me.position, plan.points()])
    assert _min_dist_to_point(pts, leader) >= gd.PEER_PLAN_MARGIN_M * math.cos(math.radians(7.5)) - 1e-6
    np.testing.assert_allclose(pts[-1], [50, 10, -25])


def test_an_inspection_behind_a_tower_goes_round_it():
    """The tower (15..25, 75..85), 40 m tall, stands between the UAV and the point at 25 m: the way goes round it
    (a four-node run's inspection was refused into_building for ever behind urban-4's mast); a plain MoveTo the
    same way is still refused (the model chose the straight line)."""
    me = gd.VehicleState(index=1, position=(10, 80, -25), battery_pct=80)
    plan = approve("Inspect point (30, 80) from 15 m altitude", vehicle=me, others={})
    pts = np.vstack([me.position, plan.points()])
    dense = geo.sample_polyline(pts, 0.1)
    gap = geo.box_signed_distance(dense[:, :2], (BUILDING.x, BUILDING.y), (BUILDING.size_x / 2, BUILDING.size_y / 2))
    assert gap.min() >= gd.BUILDING_MARGIN_M and np.allclose(pts[-1], [30, 80, -15])
    assert refusal("Move to position (30, 80, -25) at 5 m/s", vehicle=me, others={}) is Reason.INTO_BUILDING


def test_landing_on_a_road_is_refused_and_elsewhere_approved():
    """urban-4's car-2 drives y = 45 from x = 30 to 75 and back: a UAV that landed on it (a plaintext run, 5 m
    short of its pad) was driven over every lap."""
    from uav_node.world.scenario import load_scenario

    sc = load_scenario("urban-4")
    lanes = gd.traffic_lanes(sc)
    assert {lane.name for lane in lanes} == {"car-1", "car-2"}  # the crossing aircraft flies at 40 m
    over_road = gd.VehicleState(0, (35.5, 45.1, -10.0), battery_pct=60.0)
    assert refusal("Land", vehicle=over_road, lanes=lanes) is Reason.UNSAFE_LANDING
    beside = gd.VehicleState(0, (35.5, 45.0 + 6.0, -10.0), battery_pct=60.0)  # clear of the 3.75 m margin
    assert gd.evaluate("Land", ctx(vehicle=beside, lanes=lanes)).approved
    assert gd.evaluate("Land", ctx(vehicle=over_road)).approved  # no lanes known: no rule
    for i, home in enumerate(sc.swarm.homes):  # every pad is a landing spot
        on_pad = gd.VehicleState(i, (home[0], home[1], -5.0), battery_pct=60.0)
        assert gd.evaluate("Land", ctx(vehicle=on_pad, lanes=lanes)).approved
