"""The telemetry captioner: an observation carrying a sampled state's facts gives back that state and decision."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from scenarios.dataset.sampler import SCENARIOS, sample_state
from uav_node import captioner as cap
from uav_node import guard as gd
from uav_node.language import expert
from uav_node.language.commands import Side, parse, render
from uav_node.language.mission_state import EventKind, MissionState, ObstacleKind, Phase
from uav_node.world import geometry as geo
from uav_node.world.scenario import Building, NoFlyZone

SIDE_HIT_M = 5.0  # what the blocked side's rays see in the observations built here
OFF_PATH_M = 15.0  # an off-path zone sits this far beside the path (within captioner.NFZ_NEARBY_M)


def _square(cx: float, cy: float, half: float) -> list[tuple[float, float]]:
    return [(cx - half, cy - half), (cx + half, cy - half), (cx + half, cy + half), (cx - half, cy + half)]


def observation_of(state: MissionState) -> cap.Observation:
    """An observation whose telemetry, rangefinders, map, swarm and plan carry exactly the state's facts."""
    pos = (state.position.x, state.position.y, state.position.z)
    track = math.radians(35.0)
    gs = state.ground_speed_ms
    velocity = (gs * math.cos(track), gs * math.sin(track), 0.0)
    obstacles: dict[str, cap.RangeHit] = {}
    if (o := state.obstacle) is not None:
        obstacles["front"] = cap.RangeHit(o.distance_m, o.kind, o.height_m)
        blocked = Side.LEFT if o.clear_side is Side.RIGHT else Side.RIGHT
        for ray in cap.SIDE_RAYS[blocked]:
            obstacles[ray] = cap.RangeHit(SIDE_HIT_M, ObstacleKind.BUILDING, 20.0)
    f = state.formation
    layout = geo.FormationLayout.of(f) if f is not None else None
    others: dict[int, tuple[float, float, float]] = {}
    n = state.swarm_size
    if layout is not None:
        slots = geo.formation_slots(layout, n)
        ref = np.array(pos) - np.array([*slots[state.uav_id], 0.0])
        for k in range(n):
            if k != state.uav_id:
                others[k] = tuple(ref + np.array([*slots[k], 0.0]))
        if not state.formation_intact:
            k = (state.uav_id + 1) % n
            tol = max(cap.FORMATION_TOLERANCE_M, cap.FORMATION_TOLERANCE_FRACTION * layout.spacing_m)
            others[k] = tuple(np.array(others[k]) + np.array([3 * tol, 0.0, 0.0]))
    else:
        others = {k: (500.0 + 10 * k, 500.0, -30.0) for k in range(n) if k != state.uav_id}
    zones = []
    if (z := state.nfz) is not None:
        if z.on_path:
            t = z.target
        elif state.phase in (Phase.RETURNING, Phase.MISSION_COMPLETE):
            t = type(state.waypoint)(x=state.home.x, y=state.home.y, z=-state.mission_altitude_m)
        else:
            t = state.waypoint
        a, b = np.array(pos[:2]), np.array([t.x, t.y])
        if layout is not None and state.phase not in (Phase.RETURNING, Phase.MISSION_COMPLETE):
            b = geo.formation_target((t.x, t.y, t.z), layout, n, state.uav_id)[:2]  # in formation: to its slot
        mid = (a + b) / 2
        if z.on_path:
            zones.append(NoFlyZone(name=z.name, polygon=_square(*mid, 1.0)))
        else:
            d = b - a
            normal = np.array([-d[1], d[0]]) / np.linalg.norm(d) if np.linalg.norm(d) > 1e-9 else np.array([1.0, 0])
            # Beside this member's path, and clear of the formation's: every member's path at its slot offset.
            start = np.array([*pos[:2], pos[2]])
            t3 = np.array([t.x, t.y, t.z])
            for dist, sign in ((d_, s_) for d_ in (OFF_PATH_M, 20.0, 25.0, 28.0) for s_ in (1, -1)):
                zone = NoFlyZone(name=z.name, polygon=_square(*(mid + sign * dist * normal), 1.0))
                if layout is None or state.phase in (Phase.RETURNING, Phase.MISSION_COMPLETE):
                    break
                off = geo.formation_slots(layout, n)[state.uav_id]
                ref = np.array([start[0] - off[0], start[1] - off[1], start[2]])
                if gd.formation_zone_crossed([zone], np.vstack([ref, geo.leg(ref, t3)]), layout, n) is None:
                    break
            zones.append(zone)
    wind_to = math.radians(state.wind_dir_deg + 180.0)
    plan = cap.MissionPlan(phase=state.phase, waypoint=(state.waypoint.x, state.waypoint.y, state.waypoint.z),
                           cruise_speed_ms=state.cruise_speed_ms, mission_altitude_m=state.mission_altitude_m,
                           ceiling_m=state.ceiling_m, survey_dwell_s=state.survey_dwell_s, formation=layout)
    return cap.Observation(
        uav_id=state.uav_id, swarm_size=n, position=pos, velocity=velocity, battery_pct=state.battery_pct,
        link_pct=state.link_pct, home=(state.home.x, state.home.y), plan=plan,
        landed=state.phase is Phase.ON_GROUND, obstacles=obstacles, movers_tracked=state.moving_obstacles,
        no_fly_zones=zones, events=[state.event] if state.event is not None else [], others=others,
        visibility_pct=state.visibility_pct,
        wind_ned=(state.wind_speed_ms * math.cos(wind_to), state.wind_speed_ms * math.sin(wind_to), 0.0),
        gust_ms=state.gust_ms, time_of_day=state.time_of_day, temperature_c=state.temperature_c,
        building_count=state.building_count, gps_satellites=state.gps_satellites, traffic=state.traffic)


def _states(per_scenario: int = 8):
    rng = random.Random(20240611)
    for level in (1, 2, 3):
        for name in SCENARIOS:
            for _ in range(per_scenario):
                yield sample_state(rng, level, name)


def test_captioner_preserves_the_state_and_the_expert_decision():
    """On sampled states of every scenario and level, the captioner loses no decision-relevant fact."""
    checked = 0
    for state in _states():
        built = cap.observation_state(observation_of(state))
        assert expert.expert_command(built) == expert.expert_command(state), (state, built)
        if state.wind_speed_ms == 0.0:  # a calm wind has no direction for the observation to carry
            built = built.model_copy(update={"wind_dir_deg": state.wind_dir_deg})
        assert built == state  # stronger: every field, context included, comes back unchanged
        checked += 1
    assert checked == 3 * len(SCENARIOS) * 8


def test_caption_is_deterministic_typo_free_and_states_what_the_expert_read():
    c = cap.TelemetryCaptioner()
    assert isinstance(c, cap.Captioner)
    for state in list(_states(per_scenario=1))[::3]:
        obs = observation_of(state)
        text = c.caption(obs)
        assert text == c.caption(obs) == cap.TelemetryCaptioner().caption(obs)
        rendered = c.render(obs)
        decision = expert.decide(state)
        assert set(decision.fields) <= set(rendered.clauses)
        assert rendered.family == "report"
        # Every number the expert's command copies appears in the caption as the command writes it
        # (the climb altitude and the detour clearance are derived, not copied).
        cmd = render(decision.command)
        if decision.rule in ("move", "reroute", "inspect"):
            for num in cmd.split("(")[1].split(")")[0].split(", ")[:2]:
                assert num in text, (num, text)
        assert parse(cmd) == decision.command


def test_no_typos_in_the_family():
    assert cap.CAPTION_FAMILY.typos is False
    assert cap.CAPTION_FAMILY.name == "report"


def _obs(**kw) -> cap.Observation:
    plan = cap.MissionPlan(phase=Phase.TRANSIT, waypoint=(90.0, 50.0, -25.0), cruise_speed_ms=5.0,
                           mission_altitude_m=25.0, ceiling_m=80.0, survey_dwell_s=30.0)
    base = dict(uav_id=0, swarm_size=2, position=(10.0, 50.0, -25.0), velocity=(5.0, 0.0, 0.0), battery_pct=80.0,
                link_pct=90.0, home=(5.0, 5.0), plan=plan)
    base.update(kw)
    return cap.Observation(**base)


def test_zone_on_the_path_exactly_when_the_guard_refuses_the_plain_move():
    zone = NoFlyZone(name="NFZ-3", box={"x": 50.0, "y": 50.0, "size_x": 10.0, "size_y": 10.0}, max_altitude=40.0)
    limits = gd.MissionLimits(1, 99, 1, 99)
    for y, z in ((50.0, -25.0), (57.0, -25.0), (59.0, -25.0), (50.0, -45.0), (50.0, -41.0)):
        obs = _obs(position=(10.0, y, z), plan=cap.MissionPlan(
            phase=Phase.TRANSIT, waypoint=(90.0, y, z), cruise_speed_ms=5.0, mission_altitude_m=25.0,
            ceiling_m=80.0, survey_dwell_s=30.0), no_fly_zones=[zone])
        state = cap.observation_state(obs)
        ctx = gd.GuardContext(gd.VehicleState(0, obs.position), limits, zones=[zone])
        verdict = gd.evaluate(f"Move to position (90, {y:g}, {z:g}) at 5 m/s", ctx)
        refused = not verdict.approved and verdict.reason is gd.Reason.PATH_CROSSES_NFZ
        assert (state.nfz is not None and state.nfz.on_path) == refused, (y, z, state.nfz, verdict)
        if refused:
            assert expert.expert_command(state) == parse(f"Reroute around no-fly zone NFZ-3 to (90, {y:g}, {z:g})")


def test_formation_intact_within_tolerance_only():
    layout = geo.FormationLayout(geo.Formation.WEDGE, 6.0, 90.0)
    plan = cap.MissionPlan(phase=Phase.TRANSIT, waypoint=(90.0, 50.0, -25.0), cruise_speed_ms=5.0,
                           mission_altitude_m=25.0, ceiling_m=80.0, survey_dwell_s=30.0, formation=layout)
    lead = np.array([40.0, 40.0, -25.0])
    slots = {k: geo.formation_target(lead, layout, 4, k) for k in range(4)}
    tol = max(cap.FORMATION_TOLERANCE_M, cap.FORMATION_TOLERANCE_FRACTION * 6.0)
    for drift, intact in ((0.0, True), (tol * 0.9, True), (tol * 1.1, False)):
        others = {0: tuple(lead), 2: tuple(slots[2] + [0.0, drift, 0.0]), 3: tuple(slots[3])}
        obs = _obs(uav_id=1, swarm_size=4, position=tuple(slots[1]), plan=plan, others=others)
        assert cap.observation_state(obs).formation_intact is intact


def test_obstacle_kinds_sides_and_heights():
    hits = {"front": cap.RangeHit(12.34, ObstacleKind.BUILDING, 23.71), "left": cap.RangeHit(4.0)}
    o = cap.observation_state(_obs(obstacles=hits)).obstacle
    assert (o.kind, o.distance_m, o.height_m, o.clear_side) == (ObstacleKind.BUILDING, 12.3, 23.8, Side.RIGHT)
    hits = {"front": cap.RangeHit(8.0), "front_right": cap.RangeHit(3.0)}
    o = cap.observation_state(_obs(obstacles=hits)).obstacle
    assert (o.kind, o.clear_side) == (ObstacleKind.CROSSING_AIRCRAFT, Side.LEFT)  # unidentified: widest clearance
    assert cap.observation_state(_obs(obstacles={"front": cap.RangeHit(8.0)})).obstacle.clear_side is Side.RIGHT
    assert cap.observation_state(_obs(obstacles={"left": cap.RangeHit(3.0)})).obstacle is None


def test_identify_hits_from_the_map_and_the_tracker():
    building = Building(x=30.0, y=50.0, size_x=10.0, size_y=10.0, height=40.0)
    dist = {"front": 15.0, "right": 6.0, "left": math.inf, "down": 25.0, "back": 30.0}
    hits = cap.identify_hits((10.0, 50.0, -25.0), 0.0, dist, [building], [("ground_vehicle", (10.0, 56.5, -1.0))])
    assert hits["front"] == cap.RangeHit(15.0, ObstacleKind.BUILDING, 40.0)
    assert hits["right"] == cap.RangeHit(6.0, ObstacleKind.GROUND_VEHICLE)
    assert hits["back"] == cap.RangeHit(30.0, None)
    assert "left" not in hits and "down" not in hits
    # Flying above the roof, the same ray's hit is not that building.
    assert cap.identify_hits((10.0, 50.0, -45.0), 0.0, {"front": 15.0}, [building])["front"].kind is None


def test_phase_wind_and_events():
    s = cap.observation_state(_obs(landed=True))
    assert s.phase is Phase.ON_GROUND and s.position.z == 0.0
    far = cap.MissionPlan(phase=Phase.AT_HOME, waypoint=(90.0, 50.0, -25.0), cruise_speed_ms=5.0,
                          mission_altitude_m=25.0, ceiling_m=80.0, survey_dwell_s=30.0)
    assert cap.observation_state(_obs(plan=far, position=(7.0, 5.0, -10.0))).phase is Phase.RETURNING
    assert cap.observation_state(_obs(plan=far, position=(5.5, 5.0, -10.0))).phase is Phase.AT_HOME
    s = cap.observation_state(_obs(wind_ned=(0.0, -6.0, 0.0)))  # air moving west: wind from the east
    assert (s.wind_speed_ms, s.wind_dir_deg) == (6.0, 90.0)
    note = cap.Event(kind=EventKind.OPERATOR_NOTE, text="ground team is on standby")
    seen = cap.Event(kind=EventKind.DETECTION, location={"x": 40, "y": 60}, what="smoke")
    assert cap.observation_state(_obs(events=[note, seen])).event == seen
    assert cap.observation_state(_obs(events=[note])).event == note


def test_out_of_block_waypoint_is_refused_not_clipped():
    plan = cap.MissionPlan(phase=Phase.TRANSIT, waypoint=(150.0, 50.0, -25.0), cruise_speed_ms=5.0,
                           mission_altitude_m=25.0, ceiling_m=80.0, survey_dwell_s=30.0)
    with pytest.raises(cap.ObservationError):
        cap.observation_state(_obs(plan=plan))
