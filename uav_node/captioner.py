"""Captioners: what a UAV tells the command model about its situation.

The command model was trained on captions of `uav_node.language.mission_state.MissionState` rendered by
`uav_node.language.captions`, and its labels are `uav_node.language.expert`'s decisions on those states.  So
the onboard captioner's job is to build the same MissionState from what the vehicle observes,
and to render it the way the training captions were rendered.  Anything the captioner gets
wrong or leaves out the model cannot recover, so the default captioner is deterministic
arithmetic on telemetry, the map and the mission plan.

`Captioner` is the plug-in point.  A vision-language model captioner would take the same
`Observation` (plus its camera frames, from its own feed) and return one caption; it must state
at least the facts the mapping below lists whenever they are not nominal (the expert's
docstring: a caption that leaves a factor out means it is nominal), in wording close to the
training families, and fit the command model's context (`uav_node.language.captions.TOKEN_LIMIT`
tokens for caption plus command).

Mapping Observation -> MissionState (`TelemetryCaptioner.state`):

- uav_id, swarm_size: copied.  position: NED rounded to 0.1 m (the caption grid), x and y
  clipped to the 100 m block (a drift past the edge is context, not a decision input); a landed
  vehicle, or one whose plan phase is on_ground, is on the ground (z = 0); an airborne one is
  at least MIN_AIRBORNE_ALTITUDE_M up.  home: the launch point's (x, y), same rounding (not
  clipped: a returning reroute copies it).  ground_speed_ms: horizontal speed from the velocity.
- phase: the plan's phase; a landed vehicle is on_ground whatever the plan says; at_home
  farther than AT_HOME_TOLERANCE_M from home is still returning.
- waypoint, cruise_speed_ms, mission_altitude_m, ceiling_m, survey_dwell_s: the mission plan's
  (values the expert copies into a command are never clipped: out of range raises).
- formation: the plan's; formation_intact: every member whose position is known (this one and
  `others`) is within max(FORMATION_TOLERANCE_M, FORMATION_TOLERANCE_FRACTION * spacing) of its
  slot, the slots laid out (uav_node.world.geometry) around the leader's position (UAV 0; when it is
  unknown, around the reference this UAV's own slot implies).
- obstacle: what the forward rangefinder ("front") hit, with what the map or the mover
  tracker says it is (`RangeHit`): a building with its map height (rounded up to 0.1 m, so a
  climb never undershoots), a ground vehicle or a crossing aircraft; an unidentified hit is
  reported as a crossing aircraft (the kind with the widest detour clearance; a climb needs a
  known height).  clear_side: the side whose rays (front_left + left vs front_right + right)
  see farther; a tie goes right (ICAO Annex 2, 3.2.2.2: head-on traffic turns right).
  moving_obstacles: the tracker's count of movers off the path.
- nfz: the zone the planned path (here to the waypoint; to home at the mission altitude when
  returning or done), flown with the guard's leg profile, enters first, judged exactly as the
  guard judges a MoveTo (`guard.zone_crossed`), with the waypoint (home) as the target; when the
  plan flies a formation, the formation's path: every member's slot offset added to the path
  of this member's reference point (its position less its offset), as the guard reroutes a
  formation (`guard.formation_zone_crossed`), so the members agree to reroute together (a
  member out of formation: its own path to its slot around the target); otherwise the nearest
  zone within NFZ_NEARBY_M of the path, off the path; otherwise none.
  With a task in the plan (`MissionPlan.task`, a pending tasking event; not going home) the
  UAV's next path is to the task's point, which the guard plans around the zones itself: no
  zone is on the path then (else the
  reroute to the waypoint, rule 7, and the inspection, rule 9, would take turns for ever on a
  UAV whose task lies beyond a zone).
- event: the first pending tasking event (detection, operator inspect / monitor), else the
  first operator note.
- visibility_pct, battery_pct, link_pct: copied.  wind_speed_ms / wind_dir_deg: the mean wind's
  horizontal speed and the direction it blows *from* (the wind vector is where the air goes, as
  in scenario.WindSpec), whole degrees.  gust_ms: copied.
- time_of_day, temperature_c, building_count, gps_satellites, traffic: context the expert never
  reads, copied (clipped to the state's ranges).

Rendering: the dataset's renderer with the "report" family (terse telemetry-report clauses,
the closest to the seed paper's caption style) without typos, curriculum level 1 (at most one
distractor clause), and a fixed seed per call, so one observation always gives one caption.
"""

from __future__ import annotations

import dataclasses
import math
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from uav_node.guard import formation_zone_crossed, zone_crossed
from uav_node.language import captions
from uav_node.language.commands import MAX_ALTITUDE_M, Side
from uav_node.language.mission_state import (
    AT_HOME_TOLERANCE_M,
    CITY_SIZE_M,
    MIN_AIRBORNE_ALTITUDE_M,
    Event,
    EventKind,
    FormationPlan,
    MissionState,
    ObstacleKind,
    Phase,
)
from uav_node.language.mission_state import NoFlyZone as ZoneFact
from uav_node.language.mission_state import Obstacle as ObstacleFact
from uav_node.world import geometry as geo
from uav_node.world.scenario import Building, NoFlyZone
from uav_node.world.scenario import Event as ScenarioEvent

FORMATION_TOLERANCE_M = 2.0  # the guard's MIN_SEPARATION_M: farther off its slot a member may be in another's
FORMATION_TOLERANCE_FRACTION = 0.25  # of the spacing: wide formations may drift proportionally more
NFZ_NEARBY_M = 30.0  # a zone this close to the path is worth a mention: the expert's obstacle reaction distance
HIT_MATCH_M = 0.5  # a ray hit this close to a building box belongs to it (the rays' resolution on a wall)
MOVER_MATCH_M = 3.0  # a ray hit this close to a tracked mover belongs to it: half a car's length plus track error
MAX_OBSTACLE_DISTANCE_M = 200.0  # mission_state.MAX_DISTANCE_M: farther obstacles are not reported at all
CAPTION_FAMILY = dataclasses.replace(captions.REPORT, typos=False)
CAPTION_LEVEL = 1  # fewest distractor clauses (0 or 1)
CAPTION_SEED = 0  # fixed: the same observation always gives the same caption
RESOLUTION = 1  # decimals of every number in a caption (uav_node.language.commands.DECIMALS)
# Rangefinder names as scenarios.sim.rangefinder.RAY_NAMES has them, with their yaw offset from the nose
# (clockwise, degrees); not imported, so the captioner does not pull in MuJoCo.
RAY_YAW_DEG = {"front": 0.0, "front_right": 45.0, "right": 90.0, "back_right": 135.0, "back": 180.0,
               "back_left": 225.0, "left": 270.0, "front_left": 315.0}
AHEAD_RAY = "front"
SIDE_RAYS = {Side.LEFT: ("front_left", "left"), Side.RIGHT: ("front_right", "right")}

Vec3 = tuple[float, float, float]


class ObservationError(ValueError):
    """The observation cannot be stated as a MissionState the command model knows."""


@dataclass(frozen=True)
class RangeHit:
    """What one rangefinder ray hit: its distance and, from the map or the mover tracker, what it is."""

    distance_m: float
    kind: ObstacleKind | None = None  # None: nothing on the map or in the tracker matches the hit
    height_m: float | None = None  # buildings: the map's height


@dataclass(frozen=True)
class MissionPlan:
    """The mission layer's plan for this UAV now."""

    phase: Phase
    waypoint: Vec3  # NED: the current leg's target (the survey point while surveying)
    cruise_speed_ms: float
    mission_altitude_m: float
    ceiling_m: float
    survey_dwell_s: float
    formation: geo.FormationLayout | None = None
    # The point of the pending task this UAV flies to next (None: none); the guard plans that way round the zones,
    # so no zone is on the planned path while it is set (see the module docstring, nfz).
    task: tuple[float, float] | None = None


@dataclass(frozen=True)
class Observation:
    """Everything one UAV knows when it asks for a command."""

    uav_id: int
    swarm_size: int
    position: Vec3  # NED, m
    velocity: Vec3  # NED, m/s
    battery_pct: float
    link_pct: float  # link quality to the parties
    home: Sequence[float]  # launch point, (x, y) or NED (x, y, z)
    plan: MissionPlan
    landed: bool = False
    obstacles: Mapping[str, RangeHit] = field(default_factory=dict)  # ray name -> hit; absent: nothing in range
    movers_tracked: int = 0  # tracked moving objects off the path
    no_fly_zones: Sequence[NoFlyZone] = ()  # the map's zones
    events: Sequence[Event] = ()  # pending, oldest first
    others: Mapping[int, Sequence[float]] = field(default_factory=dict)  # other UAVs' last known NED positions
    visibility_pct: float = 100.0
    wind_ned: Vec3 = (0.0, 0.0, 0.0)  # mean wind velocity (where the air goes), m/s
    gust_ms: float | None = None
    time_of_day: str = "12:00"
    temperature_c: float = 20.0
    building_count: int = 0
    gps_satellites: int = 12
    traffic: str = "light"


@runtime_checkable
class Captioner(Protocol):
    """Anything that turns an observation into one caption for the command model."""

    def caption(self, observation: Observation) -> str:
        ...


class TelemetryCaptioner:
    """The default captioner: a MissionState from telemetry, map and plan, rendered like the training captions."""

    def __init__(self, family: captions.Family = CAPTION_FAMILY, level: int = CAPTION_LEVEL,
                 seed: int = CAPTION_SEED) -> None:
        self.family, self.level, self.seed = family, level, seed

    def state(self, obs: Observation) -> MissionState:
        return observation_state(obs)

    def render(self, obs: Observation) -> captions.Caption:
        return captions.render_caption(self.state(obs), self.family, random.Random(self.seed), self.level)

    def caption(self, observation: Observation) -> str:
        return self.render(observation).text


# ----------------------------------------------------------------------------------------------
# Observation -> MissionState
# ----------------------------------------------------------------------------------------------

def _r(v: float) -> float:
    return round(float(v), RESOLUTION) + 0.0


def _city(v: float) -> float:
    return min(CITY_SIZE_M, max(0.0, _r(v)))


def _point3(p: Sequence[float], what: str) -> dict:
    x, y, z = (_r(v) for v in p[:3])
    if not (0.0 <= x <= CITY_SIZE_M and 0.0 <= y <= CITY_SIZE_M and -MAX_ALTITUDE_M <= z <= 0.0):
        raise ObservationError(f"{what} ({x:g}, {y:g}, {z:g}) is outside the {CITY_SIZE_M:g} m block the "
                               f"command model knows")
    return {"x": x, "y": y, "z": z}


def _phase(obs: Observation, pos: dict, home: dict) -> Phase:
    phase = Phase(obs.plan.phase)
    if obs.landed:
        return Phase.ON_GROUND
    if phase is Phase.AT_HOME and max(abs(pos["x"] - home["x"]), abs(pos["y"] - home["y"])) > AT_HOME_TOLERANCE_M:
        return Phase.RETURNING
    return phase


def formation_intact(obs: Observation, layout: geo.FormationLayout) -> bool:
    """Every known member within tolerance of its slot around the leader (see the module docstring)."""
    n = obs.swarm_size
    known = {k: np.asarray(p, dtype=float)[:3] for k, p in obs.others.items() if 0 <= k < n and k != obs.uav_id}
    known[obs.uav_id] = np.asarray(obs.position, dtype=float)
    slots = geo.formation_slots(layout, n)
    if 0 in known:
        ref = known[0]
    else:
        me = known[obs.uav_id]
        ref = np.array([me[0] - slots[obs.uav_id][0], me[1] - slots[obs.uav_id][1], me[2]])
    tol = max(FORMATION_TOLERANCE_M, FORMATION_TOLERANCE_FRACTION * layout.spacing_m)
    for k, p in known.items():
        slot = np.array([ref[0] + slots[k][0], ref[1] + slots[k][1], ref[2]])
        if float(np.linalg.norm(p - slot)) > tol:
            return False
    return True


def _obstacle(obs: Observation) -> dict | None:
    hit = obs.obstacles.get(AHEAD_RAY)
    if hit is None or not math.isfinite(hit.distance_m) or hit.distance_m > MAX_OBSTACLE_DISTANCE_M:
        return None

    def side_room(side: Side) -> float:
        return min((obs.obstacles[r].distance_m for r in SIDE_RAYS[side] if r in obs.obstacles), default=math.inf)

    side = Side.LEFT if side_room(Side.LEFT) > side_room(Side.RIGHT) else Side.RIGHT
    kind = hit.kind
    if kind is None or (kind is ObstacleKind.BUILDING and hit.height_m is None):
        kind = ObstacleKind.CROSSING_AIRCRAFT  # unidentified: the widest detour clearance
    out = {"kind": kind.value, "distance_m": max(_r(hit.distance_m), 10.0 ** -RESOLUTION), "clear_side": side.value}
    if kind is ObstacleKind.BUILDING:
        out["height_m"] = math.ceil(hit.height_m * 10 ** RESOLUTION - 1e-6) / 10 ** RESOLUTION
    return out


GOING_HOME = (Phase.RETURNING, Phase.MISSION_COMPLETE)  # phases whose planned path goes home, out of formation


def planned_target(obs: Observation, phase: Phase, home: dict) -> dict:
    """Where the planned path goes: home at the mission altitude when returning or done, else the waypoint."""
    if phase in GOING_HOME:
        return {"x": home["x"], "y": home["y"], "z": _r(-obs.plan.mission_altitude_m)}
    return _point3(obs.plan.waypoint, "the waypoint")


def in_formation(obs: Observation, phase: Phase) -> bool:
    return obs.plan.formation is not None and obs.swarm_size > 1 and phase not in GOING_HOME


def path_goal(obs: Observation, phase: Phase, target: dict) -> np.ndarray:
    """Where this UAV's planned path ends: the target, or in formation (not going home) its slot around the target."""
    goal = np.array([target["x"], target["y"], target["z"]])
    if in_formation(obs, phase):
        goal = geo.formation_target(goal, obs.plan.formation, obs.swarm_size, obs.uav_id)
    return goal


def _zone_on_path(obs: Observation, phase: Phase, start: np.ndarray, target: dict, intact: bool
                  ) -> NoFlyZone | None:
    """The zone the planned path enters first.  In an intact formation: the formation's path (this member's reference
    point, its position less its slot offset, to the target, flown by every member at its offset), so all members
    agree to reroute together, as the guard reroutes a formation (`guard.formation_zone_crossed`); a member out of
    formation re-forms on its own: its own path to its slot."""
    goal = np.array([target["x"], target["y"], target["z"]])
    if not in_formation(obs, phase) or not intact:
        own = path_goal(obs, phase, target)
        return zone_crossed(obs.no_fly_zones, np.vstack([start, geo.leg(start, own)]))
    f, n = obs.plan.formation, obs.swarm_size
    off = geo.formation_slots(f, n)[obs.uav_id]
    ref = np.array([start[0] - off[0], start[1] - off[1], start[2]])
    return formation_zone_crossed(obs.no_fly_zones, np.vstack([ref, geo.leg(ref, goal)]), f, n)


def _nfz(obs: Observation, pos: dict, target: dict, phase: Phase, intact: bool = True) -> dict | None:
    if not obs.no_fly_zones:
        return None
    start = np.array([pos["x"], pos["y"], pos["z"]])
    goal = path_goal(obs, phase, target)
    path = np.vstack([start, geo.leg(start, goal)])
    tasked = phase not in GOING_HOME and obs.plan.task is not None
    crossed = None if tasked else _zone_on_path(obs, phase, start, target, intact)
    if crossed is not None:
        return {"name": crossed.name, "on_path": True, "target": target}
    pts = geo.sample_polyline(path, 1.0)[:, :2]
    near = sorted((float(geo.polygon_signed_distance(pts, np.asarray(z.vertices(), dtype=float)).min()), z.name)
                  for z in obs.no_fly_zones)
    d, name = near[0]
    return {"name": name, "on_path": False, "target": None} if d <= NFZ_NEARBY_M else None


def _event(obs: Observation) -> Event | None:
    tasking = [e for e in obs.events if e.kind is not EventKind.OPERATOR_NOTE]
    notes = [e for e in obs.events if e.kind is EventKind.OPERATOR_NOTE]
    return (tasking or notes or [None])[0]


def _wind(obs: Observation) -> tuple[float, float]:
    wn, we = float(obs.wind_ned[0]), float(obs.wind_ned[1])
    speed = _r(math.hypot(wn, we))
    frm = float(round(math.degrees(math.atan2(-we, -wn))) % 360) if speed > 0 else 0.0
    return min(speed, 30.0), frm


def observation_state(obs: Observation) -> MissionState:
    """The MissionState of an observation (the mapping in the module docstring)."""
    plan = obs.plan
    home = _point3((obs.home[0], obs.home[1], 0.0), "home")
    del home["z"]
    pos = {"x": _city(obs.position[0]), "y": _city(obs.position[1]),
           "z": min(0.0, max(-MAX_ALTITUDE_M, _r(obs.position[2])))}
    phase = _phase(obs, pos, home)
    if phase is Phase.ON_GROUND:
        pos["z"] = 0.0
    else:
        pos["z"] = min(pos["z"], -MIN_AIRBORNE_ALTITUDE_M)
    formation = None
    intact = True
    if plan.formation is not None:
        f = plan.formation
        formation = FormationPlan(shape=f.shape, spacing_m=_r(f.spacing_m), heading_deg=_r(f.heading_deg) % 360.0)
        intact = formation_intact(obs, f)
    target = planned_target(obs, phase, home)
    wind, wind_dir = _wind(obs)
    obstacle = _obstacle(obs)
    nfz = _nfz(obs, pos, target, phase, intact)
    data = {
        "uav_id": obs.uav_id, "swarm_size": obs.swarm_size, "position": pos, "home": home, "phase": phase.value,
        "mission_altitude_m": _r(plan.mission_altitude_m), "ceiling_m": _r(plan.ceiling_m),
        "waypoint": _point3(plan.waypoint, "the waypoint"), "cruise_speed_ms": _r(plan.cruise_speed_ms),
        "ground_speed_ms": min(25.0, _r(math.hypot(obs.velocity[0], obs.velocity[1]))),
        "survey_dwell_s": _r(plan.survey_dwell_s), "formation": formation, "formation_intact": intact,
        "obstacle": ObstacleFact.model_validate(obstacle) if obstacle else None,
        "nfz": ZoneFact.model_validate(nfz) if nfz else None,
        "moving_obstacles": min(50, max(0, int(obs.movers_tracked))),
        "wind_speed_ms": wind, "wind_dir_deg": wind_dir,
        "gust_ms": None if obs.gust_ms is None else min(40.0, _r(obs.gust_ms)),
        "visibility_pct": _r(obs.visibility_pct), "battery_pct": _r(obs.battery_pct), "link_pct": _r(obs.link_pct),
        "event": _event(obs), "time_of_day": obs.time_of_day,
        "temperature_c": min(50.0, max(-30.0, _r(obs.temperature_c))),
        "building_count": min(2000, max(0, int(obs.building_count))),
        "gps_satellites": min(40, max(0, int(obs.gps_satellites))), "traffic": obs.traffic,
    }
    return MissionState.model_validate(data)


# ----------------------------------------------------------------------------------------------
# Helpers for building an Observation from the simulator and the map
# ----------------------------------------------------------------------------------------------

def identify_hits(position: Sequence[float], yaw_deg: float, distances: Mapping[str, float],
                  buildings: Sequence[Building] = (), movers: Sequence[tuple[str, Sequence[float]]] = ()
                  ) -> dict[str, RangeHit]:
    """Rangefinder distances (scenarios.sim.swarm_sim.DroneState.obstacle_distances) -> identified hits.

    A ray's hit point is matched to a building box of the map (within HIT_MATCH_M, below its
    roof) or else to the nearest tracked mover (kind value, NED position) within MOVER_MATCH_M.
    Rays that see nothing (inf) and the down ray are left out.
    """
    p = np.asarray(position, dtype=float)
    out: dict[str, RangeHit] = {}
    for name, d in distances.items():
        if name not in RAY_YAW_DEG or not math.isfinite(d):
            continue
        fwd, _ = geo.heading_vectors(yaw_deg + RAY_YAW_DEG[name])
        hit = p[:2] + d * fwd
        alt = -p[2]
        building = next((b for b in buildings if b.contains_xy(hit[0], hit[1], margin=HIT_MATCH_M)
                         and alt <= b.height + HIT_MATCH_M), None)
        if building is not None:
            out[name] = RangeHit(float(d), ObstacleKind.BUILDING, float(building.height))
            continue
        near = sorted((float(np.linalg.norm(np.asarray(q, dtype=float)[:2] - hit)), str(k)) for k, q in movers)
        kind = ObstacleKind(near[0][1]) if near and near[0][0] <= MOVER_MATCH_M else None
        out[name] = RangeHit(float(d), kind)
    return out


def event_from_scenario(e: ScenarioEvent) -> Event:
    """A fired scenario event as a pending mission event (numbers on the caption grid)."""
    data: dict = {"kind": e.kind.value, "what": e.what, "text": e.text}
    if e.location is not None:
        data["location"] = {"x": _r(e.location[0]), "y": _r(e.location[1])}
    if e.radius is not None and e.kind.value == EventKind.OPERATOR_MONITOR.value:
        data["radius_m"] = _r(e.radius)
    return Event.model_validate(data)
