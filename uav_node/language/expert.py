"""The rule-based expert: the one command a UAV should be given in a MissionState.

The dataset's labels are this policy's commands, so it is written to be learnable from the
caption alone: every rule reads only facts a caption states, and every number it puts in a
command is either copied from the caption (waypoints, speeds, spacings, headings, dwell
times, zone names, event locations, radii, the mission altitude) or a fixed function of one
caption value that is trivial to compute (a whole-metre building height + 10 m; a
visibility band -> a speed from VISIBILITY_SPEED_LIMITS), or a documented constant.

A caption that does not mention a factor means that factor is nominal: battery and link
fine, no obstacle or no-fly zone on the path, good visibility, no tasking event, no
formation (the members fly independently).  `decide` reports the fields its decision used
(`Decision.fields`), and the captioner always states those.

Priority order (the first rule that applies decides):

 1. Critical battery: battery < 15 % -> Land (on the spot; on the ground: stay down).
 2. At home (phase at_home, hovering over the home pad) -> Land.
 3. On the ground: battery < 30 % or link quality < 20 % -> Land (stand down: not
    enough for a sortie, or no link to fly it on); otherwise -> Take off to the mission
    altitude (obstacles and zones ahead are dealt with once airborne).
 4. Low battery: battery < 30 % -> Return to home.
 5. Lost link: link quality < 20 % -> Return to home (standard lost-link procedure).
 6. Obstacle ahead closer than 30 m:
    a building with height + 10 m <= the altitude ceiling -> Climb to height + 10 m;
    otherwise (a taller building, a ground vehicle, a crossing aircraft) -> Detour to the
    clear side with the clearance of its type (building 10 m, ground vehicle 5 m,
    crossing aircraft 20 m).
 7. No-fly zone on the planned path -> Reroute around it (by name) to the target beyond it.
 8. Low visibility: visibility < 50 % and ground speed above the limit of its visibility
    band (< 20 %: 2 m/s, < 35 %: 3 m/s, < 50 %: 4 m/s) -> Reduce speed to that limit.
 9. Tasking event: a sensor detection, or an operator request to inspect / check / examine
    a point -> Inspect the point from 15 m; an operator request to monitor / circle /
    orbit / keep watch over a point -> Orbit it at the requested radius (default 15 m),
    25 m altitude.  Operator notes without a tasking are ignored.
10. Formation: the swarm flies a formation and it is broken, or the phase is
    formation_change -> Form the desired formation (shape, spacing, heading).
11. Survey at the waypoint -> Hold position for the planned dwell time.
12. Transit -> Move to the waypoint at the cruise speed, maintaining formation spacing
    when the swarm flies in formation (its size is always > 1).
13. Returning, or mission complete -> Return to home.
"""

from __future__ import annotations

from dataclasses import dataclass

from uav_node.language import commands as c
from uav_node.language.mission_state import EventKind, MissionState, ObstacleKind, Phase

CRITICAL_BATTERY_PCT = 15.0  # below this the reserve may not cover a return flight: land where you are
LOW_BATTERY_PCT = 30.0  # return reserve for the farthest point of a 100 x 100 m block plus a landing margin
LOST_LINK_PCT = 20.0  # below this telemetry and tasking drop out; fly the standard lost-link return
OBSTACLE_REACT_M = 30.0  # 3 s of warning at a 10 m/s cruise: react to anything closer
CLIMB_MARGIN_M = 10.0  # vertical clearance over a roof: GNSS/baro altitude error plus rooftop clutter
# Lateral clearance by obstacle type: a building does not move (same margin as the climb), a ground
# vehicle stays on the street, a crossing aircraft can change course and has its own wake.
DETOUR_CLEARANCE_M = {
    ObstacleKind.BUILDING: 10.0,
    ObstacleKind.GROUND_VEHICLE: 5.0,
    ObstacleKind.CROSSING_AIRCRAFT: 20.0,
}
LOW_VISIBILITY_PCT = 50.0  # below this the camera-based obstacle detection range shrinks markedly
# (upper bound of the visibility band in %, speed limit in m/s): stop within the shortened sensing range.
VISIBILITY_SPEED_LIMITS = ((20.0, 2.0), (35.0, 3.0), (LOW_VISIBILITY_PCT, 4.0))
INSPECT_ALTITUDE_M = 15.0  # close enough for the camera to resolve a person, above street furniture and trees
ORBIT_ALTITUDE_M = 25.0  # monitoring wants a wide field of view, still below the usual 30 m+ mission layer
DEFAULT_ORBIT_RADIUS_M = 15.0  # keeps a street-width target in the camera's view from ORBIT_ALTITUDE_M

TASKING_EVENTS = (EventKind.DETECTION, EventKind.OPERATOR_INSPECT, EventKind.OPERATOR_MONITOR)


@dataclass(frozen=True)
class Decision:
    """The expert's command, the rule that chose it and the caption fields that rule read."""

    command: c._Command
    rule: str
    fields: frozenset[str]


def visibility_speed_limit(visibility_pct: float) -> float | None:
    """The speed limit of a visibility band, or None when visibility is not low."""
    for upper, limit in VISIBILITY_SPEED_LIMITS:
        if visibility_pct < upper:
            return limit
    return None


def _obstacle(state: MissionState) -> Decision:
    obs = state.obstacle
    assert obs is not None
    if obs.kind is ObstacleKind.BUILDING and obs.height_m + CLIMB_MARGIN_M <= state.ceiling_m:
        return Decision(c.Climb(altitude_m=obs.height_m + CLIMB_MARGIN_M), "climb", frozenset({"obstacle", "ceiling"}))
    fields = {"obstacle", "ceiling"} if obs.kind is ObstacleKind.BUILDING else {"obstacle"}
    return Decision(c.Detour(side=obs.clear_side, clearance_m=DETOUR_CLEARANCE_M[obs.kind]), "detour",
                    frozenset(fields))


def _event(state: MissionState) -> Decision:
    ev = state.event
    assert ev is not None and ev.location is not None
    x, y = ev.location.x, ev.location.y
    if ev.kind is EventKind.OPERATOR_MONITOR:
        radius = ev.radius_m if ev.radius_m is not None else DEFAULT_ORBIT_RADIUS_M
        return Decision(c.Orbit(x=x, y=y, radius_m=radius, altitude_m=ORBIT_ALTITUDE_M), "orbit",
                        frozenset({"event"}))
    return Decision(c.Inspect(x=x, y=y, altitude_m=INSPECT_ALTITUDE_M), "inspect", frozenset({"event"}))


def decide(state: MissionState) -> Decision:
    """Apply the priority list of the module docstring; the first rule that applies decides."""
    phase = state.phase
    if state.battery_pct < CRITICAL_BATTERY_PCT:
        return Decision(c.Land(), "critical_battery", frozenset({"battery"}))
    if phase is Phase.AT_HOME:
        return Decision(c.Land(), "at_home", frozenset({"phase"}))
    if phase is Phase.ON_GROUND:
        if state.battery_pct < LOW_BATTERY_PCT:
            return Decision(c.Land(), "stand_down", frozenset({"phase", "battery"}))
        if state.link_pct < LOST_LINK_PCT:
            return Decision(c.Land(), "stand_down", frozenset({"phase", "link"}))
        return Decision(c.TakeOff(altitude_m=state.mission_altitude_m), "takeoff",
                        frozenset({"phase", "mission_altitude"}))
    if state.battery_pct < LOW_BATTERY_PCT:
        return Decision(c.ReturnToHome(), "low_battery", frozenset({"battery"}))
    if state.link_pct < LOST_LINK_PCT:
        return Decision(c.ReturnToHome(), "lost_link", frozenset({"link"}))
    if state.obstacle is not None and state.obstacle.distance_m < OBSTACLE_REACT_M:
        return _obstacle(state)
    if state.nfz is not None and state.nfz.on_path:
        t = state.nfz.target
        return Decision(c.Reroute(zone=state.nfz.name, x=t.x, y=t.y, z=t.z), "reroute", frozenset({"nfz"}))
    limit = visibility_speed_limit(state.visibility_pct)
    if limit is not None and state.ground_speed_ms > limit:
        return Decision(c.ReduceSpeed(speed_ms=limit), "slow", frozenset({"visibility", "ground_speed"}))
    if state.event is not None and state.event.kind in TASKING_EVENTS:
        return _event(state)
    f = state.formation
    if f is not None and (not state.formation_intact or phase is Phase.FORMATION_CHANGE):
        return Decision(c.SetFormation(shape=f.shape, spacing_m=f.spacing_m, heading_deg=f.heading_deg),
                        "formation", frozenset({"phase", "formation"}))
    if phase is Phase.SURVEY:
        return Decision(c.Hold(duration_s=state.survey_dwell_s), "hold", frozenset({"phase"}))
    if phase is Phase.TRANSIT:
        w = state.waypoint
        return Decision(c.MoveTo(x=w.x, y=w.y, z=w.z, speed_ms=state.cruise_speed_ms, keep_formation=f is not None),
                        "move", frozenset({"phase", "route", "formation"}))
    return Decision(c.ReturnToHome(), "mission_end", frozenset({"phase"}))


def expert_command(state: MissionState) -> c._Command:
    """The expert's command for a state (see the module docstring for the priority order)."""
    return decide(state).command


# The rules by priority (1 first): the order decide() tries them in; ties are rules that never apply together.
RULE_RANK = {"critical_battery": 1, "at_home": 2, "stand_down": 3, "takeoff": 3, "low_battery": 4, "lost_link": 5,
             "climb": 6, "detour": 6, "reroute": 7, "slow": 8, "inspect": 9, "orbit": 9, "formation": 10,
             "hold": 11, "move": 12, "mission_end": 13}
