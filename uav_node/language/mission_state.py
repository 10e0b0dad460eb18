"""One UAV's situation in the urban scenario family: what a caption is written from and the expert decides on.

The state is the ground truth a caption is written from and the expert decides on.  It is
deliberately richer than any one decision needs: most fields are context (or pure noise such
as the time of day) that a command model has to learn to ignore.

Geometry: a 100 x 100 m city block, local NED metres (x north, y east, z down), so a UAV at
25 m altitude has z = -25.  Every coordinate the expert may copy into a command (waypoint,
event location, a rerouted target) is sampled on the caption's number grid (whole metres, or
one decimal), so the caption can state it exactly as the command will render it.

The seeded curriculum sampler of such states is the dataset generator's (scenarios.dataset.sampler).
"""

from __future__ import annotations

from enum import Enum
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

from uav_node.language.commands import MAX_ALTITUDE_M, Formation, Side

CITY_SIZE_M = 100.0  # the seed's 100 x 100 m urban block
SWARM_SIZE_RANGE = (2, 8)  # swarm sizes the dataset samples
MAX_SWARM_SIZE = 64  # scenario.MAX_SWARM_SIZE: a state of a bigger scenario's swarm (urban-16) is still valid
MAX_DISTANCE_M = 200.0  # sensing range for obstacles ahead; farther ones are not reported at all
AT_HOME_TOLERANCE_M = 1.0  # how close to home counts as "at home" (GNSS-grade precision)
MIN_AIRBORNE_ALTITUDE_M = 1.0  # below this a UAV is on the ground, whatever its phase says
NFZ_NAME_PATTERN = r"^NFZ-[1-9][0-9]?$"  # the same names uav_node.language.commands.Reroute accepts

CityCoord = Annotated[float, Field(ge=0.0, le=CITY_SIZE_M)]
Down = Annotated[float, Field(ge=-MAX_ALTITUDE_M, le=0.0)]
Percent = Annotated[float, Field(ge=0.0, le=100.0)]
Bearing = Annotated[float, Field(ge=0.0, lt=360.0)]


class Phase(str, Enum):
    ON_GROUND = "on_ground"
    TRANSIT = "transit"
    SURVEY = "survey"
    FORMATION_CHANGE = "formation_change"
    RETURNING = "returning"
    MISSION_COMPLETE = "mission_complete"
    AT_HOME = "at_home"


AIRBORNE_PHASES = tuple(p for p in Phase if p is not Phase.ON_GROUND)


class ObstacleKind(str, Enum):
    BUILDING = "building"
    GROUND_VEHICLE = "ground_vehicle"
    CROSSING_AIRCRAFT = "crossing_aircraft"


class EventKind(str, Enum):
    DETECTION = "detection"  # an onboard sensor detection at a location: inspect it
    OPERATOR_INSPECT = "operator_inspect"  # operator text asking for a close look at a point
    OPERATOR_MONITOR = "operator_monitor"  # operator text asking to monitor / circle a point
    OPERATOR_NOTE = "operator_note"  # operator text with no tasking: context only


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Point2(_Model):
    x: CityCoord
    y: CityCoord


class Point3(_Model):
    x: CityCoord
    y: CityCoord
    z: Down


class FormationPlan(_Model):
    shape: Formation
    spacing_m: Annotated[float, Field(ge=1.0, le=50.0)]
    heading_deg: Bearing


class Obstacle(_Model):
    """The nearest obstacle on the flight path ahead (a building, or a moving vehicle / aircraft)."""

    kind: ObstacleKind
    distance_m: Annotated[float, Field(gt=0.0, le=MAX_DISTANCE_M)]
    height_m: Annotated[float, Field(gt=0.0, le=300.0)] | None = None  # buildings only
    clear_side: Side

    @model_validator(mode="after")
    def _height_iff_building(self) -> Obstacle:
        if (self.kind is ObstacleKind.BUILDING) != (self.height_m is not None):
            raise ValueError("a building obstacle has a height, and only a building has one")
        return self


class NoFlyZone(_Model):
    """A named no-fly zone near the planned path; `target` is where the path goes beyond it."""

    name: Annotated[str, Field(pattern=NFZ_NAME_PATTERN)]
    on_path: bool
    target: Point3 | None = None

    @model_validator(mode="after")
    def _target_if_on_path(self) -> NoFlyZone:
        if self.on_path and self.target is None:
            raise ValueError("a no-fly zone on the path needs the target beyond it")
        return self


class Event(_Model):
    kind: EventKind
    location: Point2 | None = None
    what: str | None = None  # detections: what was detected ("movement", "a person", ...)
    text: str | None = None  # operator events: the operator's message, verbatim
    radius_m: Annotated[float, Field(ge=2.0, le=100.0)] | None = None  # monitor requests that name a radius

    @model_validator(mode="after")
    def _consistent(self) -> Event:
        operator = self.kind is not EventKind.DETECTION
        if operator != (self.text is not None):
            raise ValueError("operator events carry the operator's text, detections do not")
        if (self.kind is EventKind.DETECTION) != (self.what is not None):
            raise ValueError("a detection says what was detected")
        if (self.kind is not EventKind.OPERATOR_NOTE) != (self.location is not None):
            raise ValueError("a tasking event has a location, a note does not")
        if self.radius_m is not None and self.kind is not EventKind.OPERATOR_MONITOR:
            raise ValueError("only a monitor request has a radius")
        return self


class MissionState(_Model):
    """One UAV's situation: what the captioner may describe and the expert decides on."""

    uav_id: Annotated[int, Field(ge=0)]
    swarm_size: Annotated[int, Field(ge=SWARM_SIZE_RANGE[0], le=MAX_SWARM_SIZE)]
    position: Point3
    home: Point2
    phase: Phase
    mission_altitude_m: Annotated[float, Field(gt=0.0, le=MAX_ALTITUDE_M)]
    ceiling_m: Annotated[float, Field(gt=0.0, le=MAX_ALTITUDE_M)]  # the mission's altitude ceiling
    waypoint: Point3
    cruise_speed_ms: Annotated[float, Field(gt=0.0, le=20.0)]
    ground_speed_ms: Annotated[float, Field(ge=0.0, le=25.0)]
    survey_dwell_s: Annotated[float, Field(gt=0.0, le=600.0)]
    formation: FormationPlan | None  # None: the swarm members fly independently
    formation_intact: bool = True
    obstacle: Obstacle | None = None
    nfz: NoFlyZone | None = None
    moving_obstacles: Annotated[int, Field(ge=0, le=50)] = 0  # tracked movers off the path: context
    wind_speed_ms: Annotated[float, Field(ge=0.0, le=30.0)]
    wind_dir_deg: Bearing
    gust_ms: Annotated[float, Field(ge=0.0, le=40.0)] | None = None
    visibility_pct: Percent
    battery_pct: Percent
    link_pct: Percent
    event: Event | None = None
    # Irrelevant context: present in captions as distractors, never read by the expert.
    time_of_day: Annotated[str, Field(pattern=r"^([01][0-9]|2[0-3]):[0-5][0-9]$")]
    temperature_c: Annotated[float, Field(ge=-30.0, le=50.0)]
    building_count: Annotated[int, Field(ge=0, le=2000)]
    gps_satellites: Annotated[int, Field(ge=0, le=40)]
    traffic: Annotated[str, Field(pattern=r"^(light|moderate|heavy)$")]

    @property
    def altitude_m(self) -> float:
        return -self.position.z + 0.0

    @model_validator(mode="after")
    def _consistent(self) -> MissionState:
        if self.uav_id >= self.swarm_size:
            raise ValueError("uav_id must be below swarm_size")
        on_ground = self.phase is Phase.ON_GROUND
        if on_ground and self.position.z != 0.0:
            raise ValueError("a UAV on the ground is at altitude 0")
        if not on_ground and self.altitude_m < MIN_AIRBORNE_ALTITUDE_M:
            raise ValueError(f"an airborne phase needs at least {MIN_AIRBORNE_ALTITUDE_M} m altitude")
        if self.phase is Phase.AT_HOME and max(abs(self.position.x - self.home.x),
                                               abs(self.position.y - self.home.y)) > AT_HOME_TOLERANCE_M:
            raise ValueError("at_home needs the position to be home")
        if self.mission_altitude_m > self.ceiling_m:
            raise ValueError("the mission altitude is above the ceiling")
        if self.phase is Phase.FORMATION_CHANGE and self.formation is None:
            raise ValueError("a formation change needs the desired formation")
        if self.formation is None and not self.formation_intact:
            raise ValueError("a swarm without a formation cannot have a broken one")
        return self
