"""The safety guard: the only way from a command text to the autopilot.

Whatever text comes back from the parties (a correct command, a wrong one, garbage), the
vehicle flies only what this guard approves.  `SafetyGuard.check` takes the text (or the
typed command, or the parse error), the vehicle's state and what it knows of the world, and
returns either

- a `Plan`: an action for the autopilot (goto the waypoints, take off, land, return to launch,
  hold, orbit, set the speed limit) with the NED waypoints and speeds it computed with
  `uav_node.world.geometry` (formation slots, detour, reroute, orbit) and checked; or
- a `Refusal` with a `Reason`: the vehicle holds position, and `GuardStats` counts the reason.

What is checked (docs/commands.md: the model decides, the vehicle does the geometry and the
safety): the text parses (anything else is UNPARSABLE and never flown); the flight state fits
(no goto on the ground, no take-off in the air); the battery covers the command (below the
return reserve only return, land, hold, slow down and obstacle avoidance are flown); the
speed is within the mission's limit; and the whole path, sampled every SAMPLE_STEP_M (not just
its end point), stays inside the geofence, between the altitude floor and ceiling, out of the
no-fly zones (2-D polygon or box plus altitude band, with a margin), out of the buildings
(boxes, with a margin) and at least MIN_SEPARATION_M from the other UAVs' last known positions.

A path that starts in violation (wind pushed the vehicle over the fence, into a zone's margin
or too close to a neighbour) is not refused for that: it may go no deeper than where it
starts, and must end clear, so the vehicle can always be commanded out of trouble.  Past the
altitude floor or ceiling a vehicle may also end where it is in altitude: one flying low (under
the floor beside a ground vehicle, say) may move level, e.g. detour, but may not be sent to
another altitude outside the limits.

Formation moves (SetFormation, MoveTo ... maintain formation spacing) are checked against the
other members' *slots*, not their current positions: the members move together, so the
separation that matters is between the slots (the spacing must be at least MIN_SEPARATION_M).
The guard does no time-parameterised deconfliction: two vehicles sent to the same point by
independent plain MoveTo commands are each approved against the other's current position.

The vehicle computes the way, the model names the point: a plain path (MoveTo, Inspect, Reroute,
return) that passes another UAV's position too close (or legally but within PEER_PLAN_MARGIN_M)
has its level part planned round the UAVs there instead of being refused, as SetFormation's path
always is (a target on top of another UAV is still refused); Inspect and SetFormation go round
no-fly zones.  A Reroute with a formation in force is flown by the formation as one body: each
member flies the reference point's path round the zones (translated by minus every member's
slot offset) plus its own offset, to its slot around the target (`formation_zone_crossed` is the
same judgement for the caption).  In flight the node keeps the right of way
(`uav_node.executor.YIELD_RADIUS_M`).
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from uav_node.language import commands as c
from uav_node.language.expert import LOW_BATTERY_PCT
from uav_node.language.mission_state import MIN_AIRBORNE_ALTITUDE_M
from uav_node.world import geometry as geo
from uav_node.world.scenario import Building, NoFlyZone, Scenario

MIN_SEPARATION_M = 2.0  # ~3 X2 airframes (0.62 m across the rotor tips, Menagerie's x2.xml) + position error
GEOFENCE_MARGIN_M = 1.0  # the fence sits this far inside the map edge: ~1 m horizontal GNSS/EKF error
DEFAULT_FLOOR_M = 5.0  # above people, cars and buses (~3.5 m) with margin; a landing's final descent is exempt
DEFAULT_MAX_SPEED_MS = 12.0  # PX4 MPC_XY_VEL_MAX, the simulator autopilot's horizontal speed limit
DEFAULT_CRUISE_SPEED_MS = 5.0  # PX4 MPC_XY_CRUISE: speed of plans whose command names none (orbit, inspect, ...)
DEFAULT_RTL_ALTITUDE_M = 30.0  # PX4 RTL_RETURN_ALT, as scenario.MissionSpec.rtl_altitude defaults
NFZ_CHECK_MARGIN_M = 2.5  # horizontal keep-out around a zone: the CEP of a consumer GNSS (u-blox M8/M9)
NFZ_VERTICAL_MARGIN_M = 2.0  # keep-out above / below a zone's altitude band: barometric altitude error
NFZ_PLAN_MARGIN_M = 5.0  # reroutes plan this far out, twice the check margin, so they always pass the check
PEER_PLAN_MARGIN_M = 4.0  # paths around another UAV keep twice MIN_SEPARATION_M, as NFZ_PLAN_MARGIN_M does
BUILDING_MARGIN_M = 1.0  # around and above a building box: airframe half-span (0.31 m) + position error
BUILDING_PLAN_MARGIN_M = 2.0  # paths round a building plan twice the check margin out, as NFZ_PLAN_MARGIN_M does
SAMPLE_STEP_M = 0.5  # path sample spacing; the keep-out margins hold to within half of it
DEPTH_TOL_M = 0.05  # numerical slack on every limit, below the commands' 0.1 m resolution
MIN_TRACK_SPEED_MS = 0.5  # below this the velocity does not say where the vehicle is going: use its yaw
RETURN_RESERVE_PCT = LOW_BATTERY_PCT  # the expert's return-to-home threshold (uav_node/language/expert.py)

Vec3 = tuple[float, float, float]


class Reason(str, Enum):
    """Why a command was refused (the vehicle then holds position)."""

    UNPARSABLE = "unparsable"  # not a canonical command of the command language
    WRONG_FLIGHT_STATE = "wrong_flight_state"  # a flight command on the ground, or a take-off in the air
    LOW_BATTERY = "low_battery"  # below the return reserve: only return, land, hold, slow down, avoid
    TOO_FAST = "too_fast"  # a speed above the mission's limit
    NO_FORMATION = "no_formation"  # a formation move with no formation plan, or the leader's position unknown
    NO_OBSTACLE = "no_obstacle"  # a detour with no obstacle known ahead
    UNKNOWN_ZONE = "unknown_zone"  # a reroute around a zone the map does not have
    OUTSIDE_GEOFENCE = "outside_geofence"
    ABOVE_CEILING = "above_ceiling"
    BELOW_FLOOR = "below_floor"
    IN_NO_FLY_ZONE = "in_no_fly_zone"  # the target is in a zone (or its margin)
    PATH_CROSSES_NFZ = "path_crosses_nfz"  # the path to an allowed target enters a zone
    INTO_BUILDING = "into_building"
    TOO_CLOSE_TO_UAV = "too_close_to_uav"
    UNSAFE_LANDING = "unsafe_landing"  # a landing on a ground vehicle's road (the node then sends the UAV home)


class Action(str, Enum):
    """What the autopilot is asked to do with an approved plan."""

    GOTO = "goto"  # fly the waypoints in order
    TAKEOFF = "takeoff"  # climb vertically to the one waypoint
    LAND = "land"  # descend where it is
    RTL = "rtl"  # fly the waypoints home, then land
    HOLD = "hold"  # hover for hold_s
    ORBIT = "orbit"  # fly to the circle, then circle (orbit) until told otherwise
    SET_SPEED = "set_speed"  # lower the current leg's speed limit to speed_ms


class AirborneMixin:
    """altitude and airborne from an NED `position` and a `landed` flag (shared by the guard's
    VehicleState and the mission layer's VehicleSnapshot)."""

    position: tuple[float, float, float]
    landed: bool

    @property
    def altitude_m(self) -> float:
        return -self.position[2]

    @property
    def airborne(self) -> bool:
        return not self.landed and self.altitude_m >= MIN_AIRBORNE_ALTITUDE_M


@dataclass(frozen=True)
class VehicleState(AirborneMixin):
    """This UAV as its telemetry gives it (scenarios.sim.swarm_sim.DroneState carries the same facts)."""

    index: int  # member index in the swarm; 0 is the formation leader
    position: Vec3  # NED, m
    velocity: Vec3 = (0.0, 0.0, 0.0)  # NED, m/s
    battery_pct: float = 100.0
    home: Vec3 = (0.0, 0.0, 0.0)  # NED launch point
    yaw_deg: float = 0.0  # heading, clockwise from north: the direction of travel when hovering
    landed: bool = False

    @classmethod
    def from_drone_state(cls, s: object) -> VehicleState:
        """From a `scenarios.sim.swarm_sim.DroneState` (duck-typed: no MuJoCo import here)."""
        return cls(index=s.index, position=tuple(s.position), velocity=tuple(s.velocity), battery_pct=s.battery_pct,
                   home=tuple(s.home), yaw_deg=math.degrees(s.euler[2]) % 360.0, landed=bool(s.landed))


    @property
    def track_deg(self) -> float:
        """Direction of travel: the velocity's when moving, else the yaw."""
        vx, vy = self.velocity[0], self.velocity[1]
        if math.hypot(vx, vy) >= MIN_TRACK_SPEED_MS:
            return math.degrees(math.atan2(vy, vx)) % 360.0
        return self.yaw_deg


@dataclass(frozen=True)
class MissionLimits:
    """The mission's envelope: geofence box, altitude floor and ceiling, speeds."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    ceiling_m: float = c.MAX_ALTITUDE_M
    floor_m: float = DEFAULT_FLOOR_M
    max_speed_ms: float = DEFAULT_MAX_SPEED_MS
    cruise_speed_ms: float = DEFAULT_CRUISE_SPEED_MS
    rtl_altitude_m: float = DEFAULT_RTL_ALTITUDE_M

    @classmethod
    def from_scenario(cls, scenario: Scenario, *, margin: float = GEOFENCE_MARGIN_M,
                      ceiling_m: float = c.MAX_ALTITUDE_M, floor_m: float = DEFAULT_FLOOR_M,
                      max_speed_ms: float = DEFAULT_MAX_SPEED_MS) -> MissionLimits:
        """Geofence = the map inset by `margin`; speeds and return altitude from the scenario's mission."""
        m = scenario.map
        return cls(margin, m.size_x - margin, margin, m.size_y - margin, ceiling_m=ceiling_m, floor_m=floor_m,
                   max_speed_ms=max_speed_ms, cruise_speed_ms=scenario.mission.cruise_speed,
                   rtl_altitude_m=scenario.mission.rtl_altitude)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return self.x_min, self.x_max, self.y_min, self.y_max

    @property
    def plan_speed_ms(self) -> float:
        return min(self.cruise_speed_ms, self.max_speed_ms)


@dataclass(frozen=True)
class ObstacleEstimate:
    """The obstacle ahead as a circle: from the map (a building) or the rangefinders (range + assumed size)."""

    x: float
    y: float
    radius_m: float

    @classmethod
    def from_building(cls, b: Building) -> ObstacleEstimate:
        """The circle circumscribing the building's footprint."""
        return cls(b.x, b.y, math.hypot(b.size_x, b.size_y) / 2)

    @classmethod
    def from_range(cls, position: Sequence[float], heading_deg: float, distance_m: float,
                   radius_m: float) -> ObstacleEstimate:
        """An object of `radius_m` whose near side a forward ray hit at `distance_m`."""
        fwd, _ = geo.heading_vectors(heading_deg)
        centre = np.asarray(position, dtype=float)[:2] + (distance_m + radius_m) * fwd
        return cls(float(centre[0]), float(centre[1]), radius_m)


@dataclass(frozen=True)
class GuardContext:
    """Everything the guard knows when it judges a command."""

    vehicle: VehicleState
    limits: MissionLimits
    zones: Sequence[NoFlyZone] = ()
    buildings: Sequence[Building] = ()
    others: Mapping[int, Vec3] = field(default_factory=dict)  # other UAVs' last known NED positions, by index
    swarm_size: int = 1
    formation: geo.FormationLayout | None = None  # the formation in force (the last SetFormation or the plan)
    obstacle: ObstacleEstimate | None = None  # the obstacle ahead, for a detour
    lanes: Sequence[TrafficLane] = ()  # where ground vehicles drive (the map's roads): no landing there

    @classmethod
    def from_scenario(cls, scenario: Scenario, vehicle: VehicleState, others: Mapping[int, Vec3] | None = None,
                      *, formation: geo.FormationLayout | None = None, obstacle: ObstacleEstimate | None = None,
                      limits: MissionLimits | None = None) -> GuardContext:
        """The map's zones and buildings, the scenario's limits and swarm; the formation defaults to the plan's."""
        if formation is None and scenario.mission.formation is not None:
            formation = geo.FormationLayout.of(scenario.mission.formation)
        return cls(vehicle, limits or MissionLimits.from_scenario(scenario), tuple(scenario.no_fly_zones),
                   tuple(scenario.buildings), dict(others or {}), scenario.swarm.size, formation, obstacle,
                   traffic_lanes(scenario))


@dataclass(frozen=True)
class TrafficLane:
    """A ground vehicle's path on the map, and how far from it the ground is not a landing spot."""

    name: str
    points: tuple[tuple[float, float], ...]  # (x, y) polyline, closed for a looping path
    clearance_m: float

    def distance(self, x: float, y: float) -> float:
        p = np.array([x, y])
        best = math.inf
        for a, b in zip(self.points, self.points[1:], strict=False):
            a_, ab = np.asarray(a), np.asarray(b) - np.asarray(a)
            t = 0.0 if not ab.any() else float(np.clip((p - a_) @ ab / (ab @ ab), 0.0, 1.0))
            best = min(best, float(np.linalg.norm(p - (a_ + t * ab))))
        return best


def traffic_lanes(scenario: Scenario) -> tuple[TrafficLane, ...]:
    """The scenario's ground traffic (moving obstacles that come down to a landed UAV's height) as lanes whose
    clearance is the vehicle's half-length plus the pads' clearance (scenario.PAD_CLEARANCE_M): the same rule
    the scenario applies to the home pads, so a UAV lands only where nothing drives over it."""
    from uav_node.world.scenario import PAD_CLEARANCE_M, PAD_LOW_M

    lanes = []
    for o in scenario.dynamic_obstacles:
        length, width, height = o.box_size
        if min(-p[2] for p in o.path) - height / 2 > PAD_LOW_M:
            continue
        pts = [(float(p[0]), float(p[1])) for p in o.path] + ([(float(o.path[0][0]), float(o.path[0][1]))]
                                                              if o.loop else [])
        lanes.append(TrafficLane(o.name, tuple(pts), max(length, width) / 2 + PAD_CLEARANCE_M))
    return tuple(lanes)


@dataclass(frozen=True)
class Waypoint:
    x: float
    y: float
    z: float
    speed_ms: float | None  # horizontal speed limit to it; None: the autopilot's own for the mode


@dataclass(frozen=True)
class OrbitSpec:
    x: float
    y: float
    radius_m: float
    altitude_m: float
    speed_ms: float  # > 0: clockwise seen from above, the autopilot's convention


@dataclass(frozen=True)
class Plan:
    """An approved command: what to fly."""

    command: c._Command
    action: Action
    waypoints: tuple[Waypoint, ...]
    speed_ms: float | None = None
    hold_s: float | None = None
    orbit: OrbitSpec | None = None
    resume_leg: bool = False  # climb, detour, slow down: carry on with the mission leg afterwards
    # Flown by the formation as one body (a reroute in formation: every member the same path plus its slot
    # offset): the node flies it as a trajectory in time (uav_node.tracking), so the members keep their slots.
    formation_body: bool = False
    # A leg every member of the formation flies the same way (a Move ... maintain formation spacing, a formation
    # reroute), each from and to its own slot: the planned distance from this member's slot to each other
    # member's, (uav, metres).  The node's right of way stops for such a member only well inside it
    # (uav_node.executor.FORMATION_YIELD_FRACTION).
    formation_gaps: tuple[tuple[int, float], ...] = ()
    approved: bool = True

    def points(self) -> np.ndarray:
        return np.array([[w.x, w.y, w.z] for w in self.waypoints]).reshape(-1, 3)


@dataclass(frozen=True)
class Refusal:
    """A refused command: hold position."""

    reason: Reason
    detail: str
    command: c._Command | None = None
    approved: bool = False


Verdict = Plan | Refusal


@dataclass
class GuardStats:
    """Approvals and refusals per reason, over a guard's lifetime."""

    approved: int = 0
    refused: Counter = field(default_factory=Counter)

    def record(self, verdict: Verdict) -> None:
        if isinstance(verdict, Plan):
            self.approved += 1
        else:
            self.refused[verdict.reason] += 1

    @property
    def total(self) -> int:
        return self.approved + sum(self.refused.values())

    def as_dict(self) -> dict[str, int]:
        return {"approved": self.approved, **{r.value: self.refused[r] for r in Reason if self.refused[r]}}


class SafetyGuard:
    """Judges commands and counts the verdicts."""

    def __init__(self) -> None:
        self.stats = GuardStats()

    def check(self, command: str | c._Command | Exception, ctx: GuardContext) -> Verdict:
        verdict = evaluate(command, ctx)
        self.stats.record(verdict)
        return verdict


# ----------------------------------------------------------------------------------------------
# Judging
# ----------------------------------------------------------------------------------------------

_GROUND_OK = (c.TakeOff, c.Land, c.Hold)  # all a landed vehicle may do
_LOW_BATTERY_REFUSED = (c.TakeOff, c.MoveTo, c.SetFormation, c.Orbit, c.Inspect, c.Reroute)


class _Refused(Exception):  # noqa: N818 (internal control flow, never escapes evaluate)
    def __init__(self, reason: Reason, detail: str, at_end: bool = False) -> None:
        super().__init__(detail)
        self.reason, self.detail, self.at_end = reason, detail, at_end


def evaluate(command: str | c._Command | Exception, ctx: GuardContext) -> Verdict:
    """The verdict on one command (text, typed command or parse error); see the module docstring."""
    if isinstance(command, str):
        try:
            command = c.parse(command)
        except c.CommandParseError as exc:
            return Refusal(Reason.UNPARSABLE, str(exc))
    if isinstance(command, Exception):
        return Refusal(Reason.UNPARSABLE, str(command) or type(command).__name__)
    if not isinstance(command, c.COMMAND_TYPES):
        return Refusal(Reason.UNPARSABLE, f"not a command: {type(command).__name__}")
    try:
        return _plan(command, ctx)
    except _Refused as r:
        return Refusal(r.reason, r.detail, command)


def _plan(cmd: c._Command, ctx: GuardContext) -> Plan:
    v, lim = ctx.vehicle, ctx.limits
    if not v.airborne and not isinstance(cmd, _GROUND_OK):
        raise _Refused(Reason.WRONG_FLIGHT_STATE, f"{type(cmd).__name__} while on the ground")
    if v.airborne and isinstance(cmd, c.TakeOff):
        raise _Refused(Reason.WRONG_FLIGHT_STATE, "take-off while airborne")
    if v.battery_pct < RETURN_RESERVE_PCT and isinstance(cmd, _LOW_BATTERY_REFUSED):
        raise _Refused(Reason.LOW_BATTERY, f"battery {v.battery_pct:g}% is below the {RETURN_RESERVE_PCT:g}% "
                                           f"return reserve")
    speed = getattr(cmd, "speed_ms", None)
    if speed is not None and speed > lim.max_speed_ms + 1e-9:
        raise _Refused(Reason.TOO_FAST, f"{speed:g} m/s is above the {lim.max_speed_ms:g} m/s limit")
    pos = np.asarray(v.position, dtype=float)
    cruise = lim.plan_speed_ms

    if isinstance(cmd, c.Land):
        for lane in ctx.lanes:
            d = lane.distance(pos[0], pos[1])
            if d < lane.clearance_m:
                raise _Refused(Reason.UNSAFE_LANDING, f"the ground below is {lane.name}'s road ({d:.1f} m from it, "
                                                      f"{lane.clearance_m:g} m needed): land at home instead")
        return Plan(cmd, Action.LAND, (Waypoint(pos[0], pos[1], 0.0, None),))
    if isinstance(cmd, c.Hold):
        return Plan(cmd, Action.HOLD, (Waypoint(*pos, None),), hold_s=cmd.duration_s)
    if isinstance(cmd, c.ReduceSpeed):
        return Plan(cmd, Action.SET_SPEED, (), speed_ms=cmd.speed_ms, resume_leg=True)
    if isinstance(cmd, c.TakeOff):
        target = np.array([pos[0], pos[1], -cmd.altitude_m])
        _check(ctx, np.vstack([pos, target]))
        return Plan(cmd, Action.TAKEOFF, _wps([target], None))
    if isinstance(cmd, c.Climb):
        target = np.array([pos[0], pos[1], -cmd.altitude_m])
        _check(ctx, np.vstack([pos, target]))
        return Plan(cmd, Action.GOTO, _wps([target], cruise), speed_ms=cruise, resume_leg=True)
    if isinstance(cmd, c.MoveTo):
        return _move(cmd, ctx, pos)
    if isinstance(cmd, c.SetFormation):
        return _formation(cmd, ctx, pos)
    if isinstance(cmd, c.Inspect):
        target = np.array([cmd.x, cmd.y, -cmd.altitude_m])
        _check(ctx, target[None, :])  # the point itself first: a refusal names it, not the path
        path = _leg_clear_of_peers(ctx, pos, target, zones=True)  # the model names the point, the UAV the way
        return Plan(cmd, Action.GOTO, _wps(path, cruise), speed_ms=cruise)
    if isinstance(cmd, c.Orbit):
        return _orbit(cmd, ctx, pos, cruise)
    if isinstance(cmd, c.Detour):
        return _detour(cmd, ctx, pos, cruise)
    if isinstance(cmd, c.Reroute):
        return _reroute(cmd, ctx, pos)
    if isinstance(cmd, c.ReturnToHome):
        return _home(cmd, ctx, pos, cruise)
    raise AssertionError(f"unhandled command {type(cmd).__name__}")  # COMMAND_TYPES are all handled above


def _wps(points, speed: float | None) -> tuple[Waypoint, ...]:
    return tuple(Waypoint(float(p[0]), float(p[1]), float(p[2]), speed) for p in points)


def _swarm_size(ctx: GuardContext) -> int:
    return max(ctx.swarm_size, ctx.vehicle.index + 1, *(k + 1 for k in ctx.others))


def _formation_targets(ctx: GuardContext, layout: geo.FormationLayout, reference: np.ndarray) -> dict[int, np.ndarray]:
    n = _swarm_size(ctx)
    return {k: geo.formation_target(reference, layout, n, k) for k in range(n)}


def _slot_gaps(ctx: GuardContext, slots: Mapping[int, np.ndarray]) -> tuple[tuple[int, float], ...]:
    """(uav, distance from this member's slot to that member's) for every other member (Plan.formation_gaps)."""
    me = slots[ctx.vehicle.index]
    return tuple((k, round(float(np.linalg.norm(q - me)), 3)) for k, q in sorted(slots.items())
                 if k != ctx.vehicle.index)


def _move(cmd: c.MoveTo, ctx: GuardContext, pos: np.ndarray) -> Plan:
    point = np.array([cmd.x, cmd.y, cmd.z])
    if not cmd.keep_formation:
        path = _leg_clear_of_peers(ctx, pos, point)
        return Plan(cmd, Action.GOTO, _wps(path, cmd.speed_ms), speed_ms=cmd.speed_ms)
    if ctx.formation is None:
        raise _Refused(Reason.NO_FORMATION, "maintain formation spacing, but no formation is in force")
    targets = _formation_targets(ctx, ctx.formation, point)
    target = targets[ctx.vehicle.index]
    path = geo.leg(pos, target)
    _check(ctx, np.vstack([pos, path]), slot_targets=targets)
    return Plan(cmd, Action.GOTO, _wps(path, cmd.speed_ms), speed_ms=cmd.speed_ms,
                formation_gaps=_slot_gaps(ctx, targets))


def _formation(cmd: c.SetFormation, ctx: GuardContext, pos: np.ndarray) -> Plan:
    if cmd.spacing_m < MIN_SEPARATION_M:
        raise _Refused(Reason.TOO_CLOSE_TO_UAV, f"spacing {cmd.spacing_m:g} m is below the {MIN_SEPARATION_M:g} m "
                                                f"minimum separation")
    me = ctx.vehicle.index
    leader = pos if me == 0 else ctx.others.get(0)
    if leader is None:
        raise _Refused(Reason.NO_FORMATION, "the leader's (UAV 0) position is unknown")
    layout = geo.FormationLayout.of(cmd)
    targets = _formation_targets(ctx, layout, np.asarray(leader, dtype=float))
    target = targets[me]
    _check(ctx, target[None, :], separation=False)  # the slot itself first: a refusal names it, not the path
    # To the slot round any no-fly zone and any other UAV in the way (the slot is the UAV's geometry): a member
    # coming back from a task would otherwise fly at its leader, holding between it and its slot.
    path = _around(ctx, pos, target, peers=True)
    speed = ctx.limits.plan_speed_ms
    _check(ctx, np.vstack([pos, path]), slot_targets=targets)
    return Plan(cmd, Action.GOTO, _wps(path, speed), speed_ms=speed)


def _orbit(cmd: c.Orbit, ctx: GuardContext, pos: np.ndarray, speed: float) -> Plan:
    ring = geo.orbit_waypoints((cmd.x, cmd.y), cmd.radius_m, start=pos)
    z = -cmd.altitude_m
    entry = np.array([ring[0][0], ring[0][1], z])
    approach = geo.leg(pos, entry)
    circle = np.column_stack([ring, np.full(len(ring), z)])
    # The autopilot flies the true circle: check it densely, not just the waypoint polygon.
    n_dense = max(geo.ORBIT_POINTS, math.ceil(2 * math.pi * cmd.radius_m / SAMPLE_STEP_M))
    dense = geo.orbit_waypoints((cmd.x, cmd.y), cmd.radius_m, n=n_dense, start=pos)
    dense3 = np.column_stack([dense, np.full(len(dense), z)])
    _check(ctx, np.vstack([pos, approach, circle[1:], circle[:1]]), extra=np.vstack([dense3, entry]))
    wps = _wps(np.vstack([approach, circle[1:]]), speed)
    return Plan(cmd, Action.ORBIT, wps, speed_ms=speed,
                orbit=OrbitSpec(cmd.x, cmd.y, cmd.radius_m, cmd.altitude_m, speed))


def _detour(cmd: c.Detour, ctx: GuardContext, pos: np.ndarray, speed: float) -> Plan:
    obs = ctx.obstacle
    if obs is None:
        raise _Refused(Reason.NO_OBSTACLE, "detour, but no obstacle is known ahead")
    pts2 = geo.detour_waypoints(pos, ctx.vehicle.track_deg, (obs.x, obs.y), obs.radius_m, cmd.side, cmd.clearance_m)
    path = np.column_stack([pts2, np.full(len(pts2), pos[2])])
    _check(ctx, np.vstack([pos, path]))
    return Plan(cmd, Action.GOTO, _wps(path, speed), speed_ms=speed, resume_leg=True)


def _box_polygon(b: Building) -> np.ndarray:
    hx, hy = b.size_x / 2, b.size_y / 2
    return np.array([(b.x - hx, b.y - hy), (b.x + hx, b.y - hy), (b.x + hx, b.y + hy), (b.x - hx, b.y + hy)])


def _zone_polygon(z: NoFlyZone) -> np.ndarray:
    return np.asarray(z.vertices(), dtype=float)


def _zones_between(ctx: GuardContext, alt_a: float, alt_b: float) -> list[NoFlyZone]:
    """Zones whose altitude band (with the vertical margin) overlaps the altitudes a leg flies through."""
    lo, hi = min(alt_a, alt_b), max(alt_a, alt_b)
    return [z for z in ctx.zones
            if z.min_altitude - NFZ_VERTICAL_MARGIN_M < hi and lo < z.max_altitude + NFZ_VERTICAL_MARGIN_M]


def _peers_at(ctx: GuardContext, altitude_m: float) -> list[np.ndarray]:
    """The other UAVs a level leg at `altitude_m` could pass too close to (within PEER_PLAN_MARGIN_M in altitude)."""
    return [np.asarray(p, dtype=float) for k, p in sorted(ctx.others.items())
            if k != ctx.vehicle.index and abs(-float(p[2]) - altitude_m) < PEER_PLAN_MARGIN_M]


def _around(ctx: GuardContext, pos: np.ndarray, goal: np.ndarray, *, zones: bool = True,
            peers: bool = False) -> np.ndarray:
    """3-D waypoints (leg altitude profile) from pos to goal around every no-fly zone in the way (`zones`) and
    around the other UAVs' positions at the leg's level (`peers`, PEER_PLAN_MARGIN_M out)."""
    high = max(-pos[2], -goal[2])
    polys = [_zone_polygon(z) for z in _zones_between(ctx, high, high)] if zones else []
    points = [p[:2] for p in _peers_at(ctx, high)] if peers else []
    # Buildings that reach the leg's level (with their margin) are gone round too: the model names the point.
    boxes = [_box_polygon(b) for b in ctx.buildings if b.height + BUILDING_MARGIN_M > high - DEPTH_TOL_M]
    pts2 = geo.reroute_waypoints(pos, goal, polys, NFZ_PLAN_MARGIN_M, bounds=ctx.limits.bounds, points=points,
                                 point_margin=PEER_PLAN_MARGIN_M, boxes=boxes, box_margin=BUILDING_PLAN_MARGIN_M)
    if pts2 is None:
        raise _Refused(Reason.PATH_CROSSES_NFZ, "no path around the no-fly zones to the target")
    return geo.lift_path(pos, pts2, goal[2])


def _leg_clear_of_peers(ctx: GuardContext, pos: np.ndarray, goal: np.ndarray, *, zones: bool = False) -> np.ndarray:
    """The checked path from pos to goal: the direct leg (around the zones with `zones`); when only another UAV's
    position is in its way (its end is clear), the level part planned around the UAVs instead, then checked again.

    A UAV holding on another's straight path no longer blocks it (the two would otherwise wait for each other
    for ever when both hold: each refused for the other's position)."""
    path = _around(ctx, pos, goal) if zones else geo.leg(pos, goal)
    try:
        _check(ctx, np.vstack([pos, path]))
    except _Refused as r:
        if r.reason is not Reason.TOO_CLOSE_TO_UAV or r.at_end:
            raise
        path = _around(ctx, pos, goal, zones=zones, peers=True)
        _check(ctx, np.vstack([pos, path]))
        return path
    if _closest_peer_m(ctx, np.vstack([pos, path])) < PEER_PLAN_MARGIN_M - SAMPLE_STEP_M:
        # Legal but close: a UAV passed within a few metres would make this one stop for it on the way (the
        # node's right of way); go round it when that way is clear too.
        with contextlib.suppress(_Refused):
            around = _around(ctx, pos, goal, zones=zones, peers=True)
            _check(ctx, np.vstack([pos, around]))
            return around
    return path


def _closest_peer_m(ctx: GuardContext, path: np.ndarray) -> float:
    """How close a path's level part comes to another UAV at its level (inf: none there)."""
    pts = geo.sample_polyline(path, SAMPLE_STEP_M)
    high = float(-pts[:, 2].min())
    peers = _peers_at(ctx, high)
    if not peers:
        return math.inf
    level = pts[np.abs(-pts[:, 2] - high) < DEPTH_TOL_M]
    if len(level) < 2:
        return math.inf
    return float(min(np.linalg.norm(level[:, :2] - q[:2], axis=1)[1:].min() for q in peers))


def _reroute(cmd: c.Reroute, ctx: GuardContext, pos: np.ndarray) -> Plan:
    """Around the zone to the target; in formation (a formation in force), to this member's slot around the target,
    as for a Move ... maintain formation spacing: the target is the formation's reference point (the waypoint)."""
    if not any(z.name == cmd.zone for z in ctx.zones):
        raise _Refused(Reason.UNKNOWN_ZONE, f"{cmd.zone} is not on the map")
    target = np.array([cmd.x, cmd.y, cmd.z])
    speed = ctx.limits.plan_speed_ms
    if ctx.formation is None or _swarm_size(ctx) < 2:
        _check(ctx, target[None, :])  # the target first: a refusal names it, not the path
        path = _leg_clear_of_peers(ctx, pos, target, zones=True)
        return Plan(cmd, Action.GOTO, _wps(path, speed), speed_ms=speed)
    slots = _formation_targets(ctx, ctx.formation, target)
    mine = slots[ctx.vehicle.index]
    _check(ctx, mine[None, :], separation=False)
    path = _formation_around(ctx, pos, target)
    _check(ctx, np.vstack([pos, path]), slot_targets=slots)
    return Plan(cmd, Action.GOTO, _wps(path, speed), speed_ms=speed, formation_body=True,
                formation_gaps=_slot_gaps(ctx, slots))


def formation_offsets(layout: geo.FormationLayout, n: int) -> np.ndarray:
    """(n, 2) slot offsets from the reference point (the leader)."""
    return geo.formation_slots(layout, n)


def _formation_around(ctx: GuardContext, pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The formation's way round the zones, as a rigid body: the reference point (this member's position less its
    slot offset) is planned round every zone translated by minus each member's offset (so every member, at the
    reference plus its offset, keeps NFZ_PLAN_MARGIN_M), and this member flies that path plus its offset.  All
    members plan the same reference path from the same (formed) reference point: the formation holds, and no two
    members' paths cross."""
    n = _swarm_size(ctx)
    offsets = formation_offsets(ctx.formation, n)
    mine = offsets[ctx.vehicle.index]
    ref = np.array([pos[0] - mine[0], pos[1] - mine[1], pos[2]])
    high = max(-pos[2], -target[2])
    zones = [_zone_polygon(z) for z in _zones_between(ctx, high, high)]
    lim = ctx.limits
    bounds = (lim.x_min - offsets[:, 0].min(), lim.x_max - offsets[:, 0].max(),
              lim.y_min - offsets[:, 1].min(), lim.y_max - offsets[:, 1].max())
    pts2 = geo.reroute_waypoints(ref, target, [z - off for z in zones for off in offsets], NFZ_PLAN_MARGIN_M,
                                 bounds=bounds)
    if pts2 is None:
        raise _Refused(Reason.PATH_CROSSES_NFZ, "no way round the no-fly zones for the formation")
    return geo.lift_path(pos, pts2 + mine, target[2])


def _home(cmd: c.ReturnToHome, ctx: GuardContext, pos: np.ndarray, speed: float) -> Plan:
    """PX4-style return: climb to the return altitude if below it, fly home around any zone, land."""
    home = np.asarray(ctx.vehicle.home, dtype=float)
    z = min(pos[2], -ctx.limits.rtl_altitude_m)
    above_home = np.array([home[0], home[1], z])
    transit = _leg_clear_of_peers(ctx, pos, above_home, zones=True)  # climbs first when below the return altitude
    descent = np.vstack([above_home, home])
    # The final descent onto the own pad: below the floor and beside the neighbours' pads by design.
    _check(ctx, descent, floor=False, end=False, separation=False)
    return Plan(cmd, Action.RTL, _wps(np.vstack([transit, home[None, :]]), speed), speed_ms=speed)


# ----------------------------------------------------------------------------------------------
# Path checks
# ----------------------------------------------------------------------------------------------

def _fmt(p: np.ndarray) -> str:
    return "(" + ", ".join(c.fmt(float(v)) for v in p) + ")"


def _zone_depth(z: NoFlyZone, pts: np.ndarray, margin: float = NFZ_CHECK_MARGIN_M) -> np.ndarray:
    """How far each point is inside the zone's keep-out volume (> 0 inside; zone + margins)."""
    alt = -pts[:, 2]
    horizontal = margin - geo.polygon_signed_distance(pts[:, :2], _zone_polygon(z))
    vertical = np.minimum(alt - (z.min_altitude - NFZ_VERTICAL_MARGIN_M), z.max_altitude + NFZ_VERTICAL_MARGIN_M - alt)
    return np.minimum(horizontal, vertical)


def _building_depth(b: Building, pts: np.ndarray) -> np.ndarray:
    horizontal = BUILDING_MARGIN_M - geo.box_signed_distance(pts[:, :2], (b.x, b.y), (b.size_x / 2, b.size_y / 2))
    vertical = b.height + BUILDING_MARGIN_M + pts[:, 2]
    return np.minimum(horizontal, vertical)


def formation_zone_crossed(zones: Sequence[NoFlyZone], reference_path: np.ndarray, layout: geo.FormationLayout,
                           n: int) -> NoFlyZone | None:
    """The zone a formation's path enters first: the reference path (k, 3) flown by every member at its slot offset
    (what `_formation_around` plans round), judged as `zone_crossed` judges each member's path."""
    hits = []
    for off in formation_offsets(layout, n):
        path = np.asarray(reference_path, dtype=float) + np.array([off[0], off[1], 0.0])
        pts = geo.sample_polyline(path, SAMPLE_STEP_M)
        for z in zones:
            inside = _zone_depth(z, pts) > DEPTH_TOL_M
            if inside.any():
                hits.append((int(np.argmax(inside)), z.name, z))
    return min(hits, key=lambda h: (h[0], h[1]))[2] if hits else None


def zone_crossed(zones: Sequence[NoFlyZone], path: np.ndarray) -> NoFlyZone | None:
    """The zone whose keep-out volume (zone + the guard's margins) a path (k, 3), start first, enters first.

    Shared with the captioner, so a caption says "no-fly zone on the path" when the guard would
    refuse a plain MoveTo along that path for it (the guard alone lets a vehicle already inside
    the margin leave, which this still calls crossing).
    """
    pts = geo.sample_polyline(np.asarray(path, dtype=float), SAMPLE_STEP_M)
    hits = []
    for z in zones:
        inside = _zone_depth(z, pts) > DEPTH_TOL_M
        if inside.any():
            hits.append((int(np.argmax(inside)), z.name, z))
    return min(hits, key=lambda h: (h[0], h[1]))[2] if hits else None


def _check(ctx: GuardContext, path: np.ndarray, *, extra: np.ndarray | None = None, floor: bool = True,
           end: bool = True, separation: bool = True, slot_targets: Mapping[int, np.ndarray] | None = None) -> None:
    """Raise _Refused for the first limit the path breaks: end point first, then the path (see module doc)."""
    lim = ctx.limits
    pts = geo.sample_polyline(path, SAMPLE_STEP_M)
    if extra is not None:
        pts = np.vstack([pts[:-1], extra, pts[-1:]])
    target = pts[-1]
    alt = -pts[:, 2]
    # (end reason, path reason, what, depth per sample: > 0 breaks the limit by that many metres)
    limits = [
        (Reason.OUTSIDE_GEOFENCE, Reason.OUTSIDE_GEOFENCE, "the geofence",
         np.max([lim.x_min - pts[:, 0], pts[:, 0] - lim.x_max, lim.y_min - pts[:, 1], pts[:, 1] - lim.y_max], axis=0)),
        (Reason.ABOVE_CEILING, Reason.ABOVE_CEILING, f"the {lim.ceiling_m:g} m ceiling", alt - lim.ceiling_m),
    ]
    if floor:
        limits.append((Reason.BELOW_FLOOR, Reason.BELOW_FLOOR, f"the {lim.floor_m:g} m floor", lim.floor_m - alt))
    limits += [(Reason.IN_NO_FLY_ZONE, Reason.PATH_CROSSES_NFZ, f"{z.name} (+{NFZ_CHECK_MARGIN_M:g} m margin)",
                _zone_depth(z, pts)) for z in ctx.zones]
    limits += [(Reason.INTO_BUILDING, Reason.INTO_BUILDING,
                f"{b.name or f'the building at ({b.x:g}, {b.y:g})'} (+{BUILDING_MARGIN_M:g} m margin)",
                _building_depth(b, pts)) for b in ctx.buildings]
    others = {k: np.asarray(p, dtype=float) for k, p in ctx.others.items() if k != ctx.vehicle.index}
    if separation and slot_targets is None:
        limits += [(Reason.TOO_CLOSE_TO_UAV, Reason.TOO_CLOSE_TO_UAV,
                    f"the {MIN_SEPARATION_M:g} m separation from UAV {k}",
                    MIN_SEPARATION_M - np.linalg.norm(pts - p, axis=1)) for k, p in sorted(others.items())]
    if end:
        for reason, _, what, depth in limits:
            # Past an altitude limit a vehicle may still fly level (e.g. detour low beside a ground vehicle).
            level = abs(pts[-1, 2] - pts[0, 2]) <= DEPTH_TOL_M
            allowed = max(0.0, depth[0]) if level and reason in (Reason.ABOVE_CEILING, Reason.BELOW_FLOOR) else 0.0
            if depth[-1] > allowed + DEPTH_TOL_M:
                raise _Refused(reason, f"target {_fmt(target)} breaks {what} by {depth[-1]:.1f} m", at_end=True)
        if separation and slot_targets is not None:
            me = slot_targets[ctx.vehicle.index]
            for k in sorted(others):
                gap = float(np.linalg.norm(me - slot_targets[k])) if k in slot_targets else math.inf
                if gap < MIN_SEPARATION_M - DEPTH_TOL_M:
                    raise _Refused(Reason.TOO_CLOSE_TO_UAV, f"slot {_fmt(me)} is {gap:.1f} m from UAV {k}'s slot",
                                   at_end=True)
    for _, reason, what, depth in limits:
        worst = int(np.argmax(depth))
        if depth[worst] > max(0.0, depth[0]) + DEPTH_TOL_M:
            raise _Refused(reason, f"path breaks {what} by {depth[worst]:.1f} m at {_fmt(pts[worst])}")
