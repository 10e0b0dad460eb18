"""Simulation scenarios as data: a city block, its obstacles, weather, links, the swarm and its mission.

A scenario is a YAML (or JSON) file validated by pydantic, so a typo or an impossible value
is refused at load time with the path of the bad field (``buildings[2].height``), not found
minutes into a run.  The simulator (`scenarios.sim.swarm_sim`), the MJCF generator
(`scenarios.sim.mjcf`) and later the MAVLink and mission layers all read the same `Scenario`.

Coordinates are local NED metres from the map origin (x north, y east, z down), as in the
command language (`uav_node.language.commands`); the map spans [0, size_x] x [0, size_y].  Sizes,
heights and altitude bands are positive metres (an altitude of 25 m is z = -25).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from enum import Enum
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from uav_node.language.commands import MAX_ALTITUDE_M, MAX_SPEED_MS, RADIUS_RANGE_M, SPACING_RANGE_M, Formation

DEFAULT_MAP_SIZE_M = 100.0  # the seed paper's 100 x 100 m urban block
MAX_MAP_SIZE_M = 1000.0  # a sanity bound: the command language's coordinates stop at 500 m
MAX_SWARM_SIZE = 64  # well past the 16-drone benchmark; the MJCF world stays small
MAX_BUILDING_HEIGHT_M = 300.0
NFZ_NAME_PATTERN = r"^NFZ-[1-9][0-9]?$"  # NFZ-1 .. NFZ-99, the names uav_node.language.commands.Reroute accepts
MIN_HOME_SPACING_M = 1.0  # an X2 airframe is 0.62 m across its rotor tips (Menagerie's x2.xml): keep pads apart
# A moving obstacle that comes this low must keep its footprint this far from every home pad: the X2's half-span
# (0.31 m) plus ~1 m of position error, so nothing drives over a UAV on its pad (taking off or landing).
PAD_LOW_M = 3.0  # "this low": below a UAV's height a few seconds into its climb from the pad
PAD_CLEARANCE_M = 1.5
PARTIES = (0, 1, 2)  # MPC parties: 0 and 1 the operator stations, 2 the compute server
MISSIONS_DIR = "missions"  # uav_node/world/missions/, package data (pyproject [tool.setuptools.package-data])

Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
Percent = Annotated[float, Field(ge=0.0, le=100.0)]
Altitude = Annotated[float, Field(ge=0.0, le=MAX_ALTITUDE_M)]
Speed = Annotated[float, Field(gt=0.0, le=MAX_SPEED_MS)]
Point2 = tuple[float, float]
Point3 = tuple[float, float, float]  # NED: z <= 0 above the ground


class ScenarioError(ValueError):
    """A scenario that does not load or validate; the message names the file and the bad field."""


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class MapSpec(_Model):
    size_x: Positive = DEFAULT_MAP_SIZE_M  # north extent, m
    size_y: Positive = DEFAULT_MAP_SIZE_M  # east extent, m

    @model_validator(mode="after")
    def _bounded(self) -> MapSpec:
        if max(self.size_x, self.size_y) > MAX_MAP_SIZE_M:
            raise ValueError(f"map sides are at most {MAX_MAP_SIZE_M:g} m")
        return self

    def contains(self, x: float, y: float) -> bool:
        return 0.0 <= x <= self.size_x and 0.0 <= y <= self.size_y


class Building(_Model):
    """An axis-aligned box standing on the ground: centre (x, y), footprint size_x by size_y, height."""

    name: str | None = None
    x: float
    y: float
    size_x: Positive
    size_y: Positive
    height: Annotated[float, Field(gt=0.0, le=MAX_BUILDING_HEIGHT_M)]

    def contains_xy(self, x: float, y: float, margin: float = 0.0) -> bool:
        return abs(x - self.x) <= self.size_x / 2 + margin and abs(y - self.y) <= self.size_y / 2 + margin


class Box2(_Model):
    x: float
    y: float
    size_x: Positive
    size_y: Positive


class NoFlyZone(_Model):
    """A named zone, a polygon or a box, closed to flight between two altitudes."""

    name: Annotated[str, Field(pattern=NFZ_NAME_PATTERN)]
    polygon: Annotated[list[Point2], Field(min_length=3)] | None = None
    box: Box2 | None = None
    min_altitude: Altitude = 0.0
    max_altitude: Altitude = MAX_ALTITUDE_M

    @model_validator(mode="after")
    def _one_shape(self) -> NoFlyZone:
        if (self.polygon is None) == (self.box is None):
            raise ValueError("a no-fly zone has exactly one of polygon or box")
        if self.min_altitude >= self.max_altitude:
            raise ValueError("min_altitude must be below max_altitude")
        return self

    def vertices(self) -> list[Point2]:
        if self.polygon is not None:
            return list(self.polygon)
        b = self.box
        assert b is not None
        hx, hy = b.size_x / 2, b.size_y / 2
        return [(b.x - hx, b.y - hy), (b.x + hx, b.y - hy), (b.x + hx, b.y + hy), (b.x - hx, b.y + hy)]

    def contains(self, point: Point3) -> bool:
        """Inside the footprint (even-odd rule) and within the altitude band."""
        x, y, z = point
        if not self.min_altitude <= -z <= self.max_altitude:
            return False
        inside = False
        v = self.vertices()
        for (x1, y1), (x2, y2) in zip(v, v[1:] + v[:1], strict=True):
            if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
                inside = not inside
        return inside


class ObstacleKind(str, Enum):
    GROUND_VEHICLE = "ground_vehicle"
    CROSSING_AIRCRAFT = "crossing_aircraft"


# Default bounding boxes (m): a passenger car (~4.5 x 1.8 x 1.5 m) and a small crossing aircraft
# (another multirotor or a light helicopter's rotor disc scaled down: 2 x 2 x 0.6 m).
DEFAULT_OBSTACLE_SIZE_M: dict[ObstacleKind, tuple[float, float, float]] = {
    ObstacleKind.GROUND_VEHICLE: (4.5, 1.8, 1.5),
    ObstacleKind.CROSSING_AIRCRAFT: (2.0, 2.0, 0.6),
}


class DynamicObstacle(_Model):
    """A moving obstacle following its waypoints at constant speed; with `loop` it returns to the first."""

    name: str
    kind: ObstacleKind
    path: Annotated[list[Point3], Field(min_length=2)]
    speed: Speed
    loop: bool = True
    size: tuple[Positive, Positive, Positive] | None = None  # length (along track), width, height; m

    @property
    def box_size(self) -> tuple[float, float, float]:
        return self.size if self.size is not None else DEFAULT_OBSTACLE_SIZE_M[self.kind]

    @model_validator(mode="after")
    def _path_ok(self) -> DynamicObstacle:
        for k, (a, b) in enumerate(zip(self.path, self.path[1:], strict=False)):
            if a == b:
                raise ValueError(f"path points {k} and {k + 1} coincide")
        if any(p[2] > 0 for p in self.path):
            raise ValueError("path points are NED: z <= 0 (above the ground)")
        return self


class GustSpec(_Model):
    """A first-order Gauss-Markov gust per axis (the Dryden model's low-order form), seeded by the sim's seed."""

    sigma: NonNegative = 0.0  # standard deviation of the horizontal gust speed, m/s
    sigma_vertical: NonNegative = 0.0  # standard deviation of the vertical gust speed, m/s
    tau_s: Positive = 2.0  # correlation time, s


class WindSpec(_Model):
    mean: Point3 = (0.0, 0.0, 0.0)  # mean wind velocity, NED m/s (the direction the air moves to)
    gusts: GustSpec = GustSpec()


class LinkSpec(_Model):
    latency_ms: NonNegative = 20.0
    jitter_ms: NonNegative = 0.0
    loss_pct: Percent = 0.0


class LinksSpec(_Model):
    """Latency and loss between each UAV and each MPC party; the most specific entry wins."""

    default: LinkSpec = LinkSpec()
    parties: dict[Literal[0, 1, 2], LinkSpec] = {}
    uavs: dict[int, dict[Literal[0, 1, 2], LinkSpec]] = {}

    def between(self, uav: int, party: int) -> LinkSpec:
        if party not in PARTIES:
            raise ValueError(f"no party {party}; parties are {PARTIES}")
        per_uav = self.uavs.get(uav, {})
        if party in per_uav:
            return per_uav[party]
        return self.parties.get(party, self.default)


class SwarmSpec(_Model):
    size: Annotated[int, Field(ge=1, le=MAX_SWARM_SIZE)]
    homes: list[Point2]  # take-off pads, on the ground
    home_yaw_deg: float = 0.0  # initial heading of every UAV, degrees clockwise from north
    battery_pct: list[Percent] | None = None  # each UAV's state of charge at start (default: all full)

    @model_validator(mode="after")
    def _one_home_each(self) -> SwarmSpec:
        if len(self.homes) != self.size:
            raise ValueError(f"swarm of size {self.size} needs {self.size} homes, got {len(self.homes)}")
        if self.battery_pct is not None and len(self.battery_pct) != self.size:
            raise ValueError(f"swarm of size {self.size} needs {self.size} battery_pct values, "
                             f"got {len(self.battery_pct)}")
        return self


class FormationSpec(_Model):
    shape: Formation
    spacing: Annotated[float, Field(ge=SPACING_RANGE_M[0], le=SPACING_RANGE_M[1])]
    heading_deg: Annotated[float, Field(ge=0.0, lt=360.0)] = 0.0


class EventKind(str, Enum):
    # The same kinds as the mission captions use.
    DETECTION = "detection"
    OPERATOR_INSPECT = "operator_inspect"
    OPERATOR_MONITOR = "operator_monitor"
    OPERATOR_NOTE = "operator_note"


class Event(_Model):
    """Something that happens at a time: e.g. movement detected at (x, y) at t = 30 s."""

    t_s: NonNegative
    kind: EventKind
    location: Point2 | None = None
    what: str | None = None  # detections: what was detected
    text: str | None = None  # operator events: the message
    radius: Annotated[float, Field(ge=RADIUS_RANGE_M[0], le=RADIUS_RANGE_M[1])] | None = None

    @model_validator(mode="after")
    def _consistent(self) -> Event:
        if (self.kind is EventKind.DETECTION) != (self.what is not None):
            raise ValueError("a detection says what was detected, and only a detection does")
        if (self.kind is not EventKind.DETECTION) != (self.text is not None):
            raise ValueError("operator events carry the operator's text, detections do not")
        if (self.kind is not EventKind.OPERATOR_NOTE) != (self.location is not None):
            raise ValueError("a tasking event has a location, a note does not")
        return self


class FormationChange(FormationSpec):
    """The swarm re-forms into this formation once every member has completed waypoint `after_waypoint`."""

    after_waypoint: Annotated[int, Field(ge=0)]


class MissionSpec(_Model):
    altitude: Annotated[float, Field(gt=0.0, le=MAX_ALTITUDE_M)] = 25.0  # cruise altitude, m
    cruise_speed: Speed = 5.0  # m/s
    rtl_altitude: Annotated[float, Field(gt=0.0, le=MAX_ALTITUDE_M)] = 30.0  # return-to-launch altitude, m
    waypoints: list[Point3] = []
    survey_area: Box2 | None = None
    formation: FormationSpec | None = None
    # A formation change is a mission step, not a timed event: the swarm moves on from a step together
    # (uav_node.mission), so every member must re-form at the same point of the mission.
    formation_changes: list[FormationChange] = []
    events: list[Event] = []

    @model_validator(mode="after")
    def _changes_ok(self) -> MissionSpec:
        if self.formation_changes and self.formation is None:
            raise ValueError("formation_changes need a mission formation to change from")
        after = [f.after_waypoint for f in self.formation_changes]
        for k, a in enumerate(after):
            if a >= len(self.waypoints) - 1:
                raise ValueError(f"formation_changes[{k}]: after_waypoint {a} must be before the last waypoint "
                                 f"(index {len(self.waypoints) - 1})")
        if len(set(after)) != len(after):
            raise ValueError("formation_changes: one change per waypoint at most")
        return self


class Scenario(_Model):
    name: str
    description: str = ""
    map: MapSpec = MapSpec()
    buildings: list[Building] = []
    no_fly_zones: list[NoFlyZone] = []
    dynamic_obstacles: list[DynamicObstacle] = []
    wind: WindSpec = WindSpec()
    visibility_pct: Percent = 100.0
    links: LinksSpec = LinksSpec()
    swarm: SwarmSpec
    mission: MissionSpec = MissionSpec()

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        for k, b in enumerate(self.buildings):
            if not (self.map.contains(b.x - b.size_x / 2, b.y - b.size_y / 2)
                    and self.map.contains(b.x + b.size_x / 2, b.y + b.size_y / 2)):
                raise ValueError(f"buildings[{k}] extends outside the {self.map.size_x:g} x {self.map.size_y:g} m map")
        for k, (x, y) in enumerate(self.swarm.homes):
            if not self.map.contains(x, y):
                raise ValueError(f"swarm.homes[{k}] ({x:g}, {y:g}) is outside the map")
            for j, b in enumerate(self.buildings):
                if b.contains_xy(x, y, margin=0.5):
                    raise ValueError(f"swarm.homes[{k}] ({x:g}, {y:g}) is inside buildings[{j}]")
        for k, a in enumerate(self.swarm.homes):
            for j in range(k):
                b = self.swarm.homes[j]
                if (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 < MIN_HOME_SPACING_M**2:
                    raise ValueError(f"swarm.homes[{k}] is closer than {MIN_HOME_SPACING_M:g} m to swarm.homes[{j}]")
        names = [z.name for z in self.no_fly_zones]
        if len(set(names)) != len(names):
            raise ValueError("no_fly_zones: names must be unique")
        obstacle_names = [o.name for o in self.dynamic_obstacles]
        if len(set(obstacle_names)) != len(obstacle_names):
            raise ValueError("dynamic_obstacles: names must be unique")
        for k, o in enumerate(self.dynamic_obstacles):
            length, width, height = o.box_size
            if min(-p[2] for p in o.path) - height / 2 > PAD_LOW_M:
                continue
            pts = list(o.path) + ([o.path[0]] if o.loop else [])
            for j, (hx, hy) in enumerate(self.swarm.homes):
                d = min(_segment_distance((hx, hy), a[:2], b[:2]) for a, b in zip(pts, pts[1:], strict=False))
                if d < max(length, width) / 2 + PAD_CLEARANCE_M:
                    raise ValueError(f"dynamic_obstacles[{k}] ({o.name}) passes {d:.1f} m from swarm.homes[{j}]: "
                                     f"it would run over the UAV on its pad")
        for k in self.links.uavs:
            if not 0 <= k < self.swarm.size:
                raise ValueError(f"links.uavs: no UAV {k} in a swarm of {self.swarm.size}")
        return self

    def no_fly_zones_at(self, point: Point3) -> list[str]:
        """Names of the no-fly zones containing a NED point."""
        return [z.name for z in self.no_fly_zones if z.contains(point)]


def _segment_distance(p: Point2, a: Sequence[float], b: Sequence[float]) -> float:
    ax, ay, bx, by = float(a[0]), float(a[1]), float(b[0]), float(b[1])
    dx, dy = bx - ax, by - ay
    t = 0.0 if dx == dy == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / (dx * dx + dy * dy)))
    return math.hypot(p[0] - ax - t * dx, p[1] - ay - t * dy)


def _format_errors(exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        loc = ""
        for part in err["loc"]:
            loc += f"[{part}]" if isinstance(part, int) else (f".{part}" if loc else str(part))
        lines.append(f"{loc or '<top level>'}: {err['msg']}")
    return "; ".join(lines)


def parse_scenario(data: object, source: str = "<data>") -> Scenario:
    """Validate already-parsed data; errors name the source and the bad field."""
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"scenario {source}: {_format_errors(exc)}") from None


def available_scenarios() -> list[str]:
    """Names of the scenarios shipped in uav_node/world/missions/."""
    root = resources.files("uav_node.world") / MISSIONS_DIR
    return sorted(p.name.rsplit(".", 1)[0] for p in root.iterdir() if p.name.endswith((".yaml", ".yml", ".json")))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name (``urban-4``) or any YAML/JSON file by path."""
    path = Path(name_or_path)
    if path.suffix.lower() in (".yaml", ".yml", ".json") or path.exists():
        if not path.is_file():
            raise ScenarioError(f"scenario file {path} does not exist")
        text, source, suffix = path.read_text(encoding="utf-8"), str(path), path.suffix.lower()
    else:
        resource = resources.files("uav_node.world") / MISSIONS_DIR / f"{name_or_path}.yaml"
        if not resource.is_file():
            raise ScenarioError(f"no scenario named {name_or_path!r}; shipped: {', '.join(available_scenarios())}")
        text, source, suffix = resource.read_text(encoding="utf-8"), f"{name_or_path} ({resource.name})", ".yaml"
    try:
        data = json.loads(text) if suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ScenarioError(f"scenario {source}: not valid {suffix.lstrip('.').upper()}: {exc}") from None
    return parse_scenario(data, source)
