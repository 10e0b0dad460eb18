"""The swarm command language: typed commands, their one canonical text, and a strict parser.

This module is the single source of truth for what the command model may say and what
the UAV will fly.  The model writes text; the UAV parses it back into a typed command,
and anything that is not exactly a canonical sentence is refused (``CommandParseError``)
before it gets near the safety guard or the autopilot.

Split of work between the model and the onboard layer (documented in docs/commands.md):
the model decides *what* to do and copies the numbers it was given (targets, altitudes,
speeds, spacings, zone names); the onboard layer does the geometry (formation slot of
each UAV, detour and reroute waypoints around an obstacle or zone it knows from its map,
orbit trajectory).  So every command here is executable by a vehicle that knows its own
state, the map and its swarm, and no command asks the model to compute coordinates.

Coordinates are local NED metres relative to the map origin (x north, y east, z down, so
an altitude of 25 m is z = -25), as in the seed's example "Move to position (10, 10, -25)
at 5 m/s, maintain formation spacing".  Numbers are written with at most one decimal
(0.1 m resolution, finer than the 0.5 m coordinate tolerance the evaluation uses).
"""

from __future__ import annotations

import re
from enum import Enum
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

# Bounds a command may carry at all (the safety guard applies the mission's tighter limits).
COORD_LIMIT_M = 500.0  # |x|, |y|: five times the seed's 100 x 100 m city, room for any scenario
MAX_ALTITUDE_M = 120.0  # common regulatory ceiling for small UAVs (EU open category / FAA part 107)
MAX_SPEED_MS = 20.0  # above a small quadrotor's useful cruise speed
MAX_HOLD_S = 600.0
SPACING_RANGE_M = (1.0, 50.0)
RADIUS_RANGE_M = (2.0, 100.0)
CLEARANCE_RANGE_M = (1.0, 50.0)
DECIMALS = 1  # canonical number resolution; see the module docstring

Coord = Annotated[float, Field(ge=-COORD_LIMIT_M, le=COORD_LIMIT_M)]
Down = Annotated[float, Field(ge=-MAX_ALTITUDE_M, le=0.0)]
Altitude = Annotated[float, Field(gt=0.0, le=MAX_ALTITUDE_M)]
Speed = Annotated[float, Field(gt=0.0, le=MAX_SPEED_MS)]


class Formation(str, Enum):
    LINE = "line"
    V = "V"
    WEDGE = "wedge"
    GRID = "grid"
    CIRCLE = "circle"


class Side(str, Enum):
    LEFT = "left"
    RIGHT = "right"


class _Command(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    @model_validator(mode="before")
    @classmethod
    def _round(cls, data):
        # Canonical resolution before the range checks, so that a typed command and its text
        # are the same thing and a value that rounds out of range is refused.
        if not isinstance(data, dict):
            return data
        return {k: round(float(v), DECIMALS) + 0.0 if isinstance(v, (int, float)) and not isinstance(v, bool) else v
                for k, v in data.items()}


class TakeOff(_Command):
    kind: Literal["takeoff"] = "takeoff"
    altitude_m: Altitude


class MoveTo(_Command):
    kind: Literal["move"] = "move"
    x: Coord
    y: Coord
    z: Down
    speed_ms: Speed
    keep_formation: bool = False


class SetFormation(_Command):
    kind: Literal["formation"] = "formation"
    shape: Formation
    spacing_m: Annotated[float, Field(ge=SPACING_RANGE_M[0], le=SPACING_RANGE_M[1])]
    heading_deg: Annotated[float, Field(ge=0.0, lt=360.0)]


class Hold(_Command):
    kind: Literal["hold"] = "hold"
    duration_s: Annotated[float, Field(gt=0.0, le=MAX_HOLD_S)]


class Orbit(_Command):
    kind: Literal["orbit"] = "orbit"
    x: Coord
    y: Coord
    radius_m: Annotated[float, Field(ge=RADIUS_RANGE_M[0], le=RADIUS_RANGE_M[1])]
    altitude_m: Altitude


class Inspect(_Command):
    kind: Literal["inspect"] = "inspect"
    x: Coord
    y: Coord
    altitude_m: Altitude


class Climb(_Command):
    """Climb over an obstacle ahead, then carry on."""

    kind: Literal["climb"] = "climb"
    altitude_m: Altitude


class Detour(_Command):
    """Pass the obstacle ahead on one side; the onboard layer computes the waypoints."""

    kind: Literal["detour"] = "detour"
    side: Side
    clearance_m: Annotated[float, Field(ge=CLEARANCE_RANGE_M[0], le=CLEARANCE_RANGE_M[1])]


class Reroute(_Command):
    """Reach a target around a named no-fly zone; the onboard layer plans around the zone."""

    kind: Literal["reroute"] = "reroute"
    zone: Annotated[str, Field(pattern=r"^NFZ-[1-9][0-9]?$")]
    x: Coord
    y: Coord
    z: Down


class ReduceSpeed(_Command):
    kind: Literal["slow"] = "slow"
    speed_ms: Speed


class ReturnToHome(_Command):
    kind: Literal["rth"] = "rth"


class Land(_Command):
    kind: Literal["land"] = "land"


Command = Annotated[
    Union[TakeOff, MoveTo, SetFormation, Hold, Orbit, Inspect, Climb, Detour, Reroute, ReduceSpeed,  # noqa: UP007
          ReturnToHome, Land],
    Field(discriminator="kind"),
]
COMMAND_ADAPTER: TypeAdapter = TypeAdapter(Command)
COMMAND_TYPES = (TakeOff, MoveTo, SetFormation, Hold, Orbit, Inspect, Climb, Detour, Reroute, ReduceSpeed,
                 ReturnToHome, Land)


class CommandParseError(ValueError):
    """The text is not a canonical command; it must not be flown."""


def fmt(v: float) -> str:
    """The canonical text of a number: at most one decimal, no trailing '.0', no '-0'."""
    r = round(float(v), DECIMALS) + 0.0
    text = f"{r:.{DECIMALS}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


_NUM = r"(-?(?:0|[1-9][0-9]{0,2})(?:\.[0-9])?)"  # what fmt writes, at most 3 integer digits
_FORMATIONS = "|".join(re.escape(f.value) for f in Formation)

# One (pattern, builder, renderer) per command type: the renderer writes the canonical text and the
# pattern accepts exactly that text, so parse and render are inverse by construction.
_GRAMMAR: dict[type, tuple[str, object]] = {
    TakeOff: (rf"Take off to {_NUM} m altitude",
              lambda m: {"altitude_m": m[0]}),
    MoveTo: (rf"Move to position \({_NUM}, {_NUM}, {_NUM}\) at {_NUM} m/s(, maintain formation spacing)?",
             lambda m: {"x": m[0], "y": m[1], "z": m[2], "speed_ms": m[3], "keep_formation": m[4] is not None}),
    SetFormation: (rf"Form a ({_FORMATIONS}) formation with {_NUM} m spacing, heading {_NUM} degrees",
                   lambda m: {"shape": m[0], "spacing_m": m[1], "heading_deg": m[2]}),
    Hold: (rf"Hold position for {_NUM} s", lambda m: {"duration_s": m[0]}),
    Orbit: (rf"Orbit point \({_NUM}, {_NUM}\) at radius {_NUM} m, altitude {_NUM} m",
            lambda m: {"x": m[0], "y": m[1], "radius_m": m[2], "altitude_m": m[3]}),
    Inspect: (rf"Inspect point \({_NUM}, {_NUM}\) from {_NUM} m altitude",
              lambda m: {"x": m[0], "y": m[1], "altitude_m": m[2]}),
    Climb: (rf"Climb to {_NUM} m altitude to clear obstacle", lambda m: {"altitude_m": m[0]}),
    Detour: (rf"Detour (left|right) around obstacle with {_NUM} m clearance",
             lambda m: {"side": m[0], "clearance_m": m[1]}),
    Reroute: (rf"Reroute around no-fly zone (NFZ-[1-9][0-9]?) to \({_NUM}, {_NUM}, {_NUM}\)",
              lambda m: {"zone": m[0], "x": m[1], "y": m[2], "z": m[3]}),
    ReduceSpeed: (rf"Reduce speed to {_NUM} m/s due to low visibility", lambda m: {"speed_ms": m[0]}),
    ReturnToHome: (r"Return to home", lambda m: {}),
    Land: (r"Land", lambda m: {}),
}
_COMPILED = [(cls, re.compile(pattern + r"\Z"), build) for cls, (pattern, build) in _GRAMMAR.items()]
MAX_COMMAND_CHARS = 160  # longer than any canonical command (the longest, a Reroute, is ~75)


def render(cmd: _Command) -> str:
    """The one canonical text of a command."""
    if isinstance(cmd, TakeOff):
        return f"Take off to {fmt(cmd.altitude_m)} m altitude"
    if isinstance(cmd, MoveTo):
        tail = ", maintain formation spacing" if cmd.keep_formation else ""
        return f"Move to position ({fmt(cmd.x)}, {fmt(cmd.y)}, {fmt(cmd.z)}) at {fmt(cmd.speed_ms)} m/s{tail}"
    if isinstance(cmd, SetFormation):
        return (f"Form a {cmd.shape.value} formation with {fmt(cmd.spacing_m)} m spacing, "
                f"heading {fmt(cmd.heading_deg)} degrees")
    if isinstance(cmd, Hold):
        return f"Hold position for {fmt(cmd.duration_s)} s"
    if isinstance(cmd, Orbit):
        return (f"Orbit point ({fmt(cmd.x)}, {fmt(cmd.y)}) at radius {fmt(cmd.radius_m)} m, "
                f"altitude {fmt(cmd.altitude_m)} m")
    if isinstance(cmd, Inspect):
        return f"Inspect point ({fmt(cmd.x)}, {fmt(cmd.y)}) from {fmt(cmd.altitude_m)} m altitude"
    if isinstance(cmd, Climb):
        return f"Climb to {fmt(cmd.altitude_m)} m altitude to clear obstacle"
    if isinstance(cmd, Detour):
        return f"Detour {cmd.side.value} around obstacle with {fmt(cmd.clearance_m)} m clearance"
    if isinstance(cmd, Reroute):
        return f"Reroute around no-fly zone {cmd.zone} to ({fmt(cmd.x)}, {fmt(cmd.y)}, {fmt(cmd.z)})"
    if isinstance(cmd, ReduceSpeed):
        return f"Reduce speed to {fmt(cmd.speed_ms)} m/s due to low visibility"
    if isinstance(cmd, ReturnToHome):
        return "Return to home"
    if isinstance(cmd, Land):
        return "Land"
    raise TypeError(f"not a command: {type(cmd).__name__}")


def parse(text: str) -> _Command:
    """The typed command of a canonical text; anything else raises CommandParseError.

    No normalisation: stray spaces, other number formats, other wording or trailing text are
    refused, because the model was trained to write exactly the canonical form and a deviation
    means it is not doing what it was trained to do.
    """
    if not isinstance(text, str):
        raise CommandParseError("a command must be text")
    if len(text) > MAX_COMMAND_CHARS:
        raise CommandParseError(f"command text longer than {MAX_COMMAND_CHARS} characters")
    for cls, rx, build in _COMPILED:
        m = rx.match(text)
        if m is None:
            continue
        fields = build(m.groups())
        try:
            cmd = cls(**fields)
        except ValidationError as exc:
            problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
            raise CommandParseError(f"{cls.__name__} out of range: {problems}") from None
        if render(cmd) != text:  # e.g. '-0' or '10.0' that the number pattern let through
            raise CommandParseError("numbers are not in canonical form")
        return cmd
    raise CommandParseError("not a command of the swarm command language")


def to_json(cmd: _Command) -> dict:
    """The structured form stored beside the text in the dataset."""
    return cmd.model_dump(mode="json")


def from_json(data: dict) -> _Command:
    return COMMAND_ADAPTER.validate_python(data)
