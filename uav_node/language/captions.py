"""Captions: the text a UAV's captioner writes about its MissionState, in several style families.

A caption is a set of *clauses*, one per field it mentions, in random order.  Which fields
are mentioned follows one rule, so that the expert's command is always a function of the
caption: every field the expert's decision read (`expert.Decision.fields`) is mentioned,
every notable field (a competing factor: an obstacle, a zone, a low reading, an event) is
mentioned, and a level-dependent number of other fields are added as distractors while the
caption and its command fit the command model's context (TOKEN_LIMIT).  A field left out is
nominal (see the expert's docstring), so leaving it out never changes the command.

Numbers the command copies are written as `uav_node.language.commands.fmt` renders them, sometimes
with a trailing ".0"; light typos never touch a token with a digit (numbers, zone names) or a
protected word (formation shapes, sides, tasking verbs).

Style families are independent sets of templates and lexicons.  TRAIN_FAMILIES write the
train/val/test splits; HELDOUT_FAMILY (a terse upper-case telegraphic sensor log) is reserved
for the out-of-distribution robustness set and is never used for training data.

Template syntax: "{name}" is a value, "[a|b|c]" picks one alternative ("[a|]": optional).
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass

from uav_node.language import expert
from uav_node.language.commands import fmt, render
from uav_node.language.expert import RULE_RANK
from uav_node.language.mission_state import EventKind, MissionState, Phase

DOT_ZERO_SHARE = 0.15  # share of whole numbers written "30.0" instead of "30"
TYPO_CAPTION_SHARE = 0.3  # share of captions with typos; each such caption gets 1..MAX_TYPOS
MAX_TYPOS = 2
NOTABLE_MARGIN_PCT = 15.0  # battery / link within this of their threshold are competing factors: always said
# Distractor clauses added per curriculum level, as (min, max).
OPTIONAL_COUNTS = {1: (0, 1), 2: (2, 4), 3: (4, 7)}
# Words typos never touch: a misspelt shape, side or tasking verb would change what the caption says.
PROTECTED_WORDS = frozenset({"left", "right", "line", "wedge", "grid", "circle", "inspect", "check", "examine",
                             "investigate", "photograph", "verify", "monitor", "orbit", "watch", "closer"})

# The command model's context (command_model.train.N_POSITIONS): caption, separator, command and
# end-of-text must fit, or the trainer drops the sample.  TOKEN_MARGIN covers the separator and the
# end-of-text, the estimate's error on commands (<= 3) and typos (a misspelt word splits in pieces).
# token_factor per family was measured with command_model's tokenizer trained on the train split:
# ~1.08 on average for the training families (1.1 keeps all within the limit); ~1.87 for the held-out
# log, whose upper-case abbreviations that tokenizer never saw (it falls back to short pieces), so
# that family uses 2.2 (over 99 % within the limit).
TOKEN_LIMIT = 128
TOKEN_MARGIN = 10
REQUIRED_REROLLS = 4  # template re-draws for the required clauses before accepting a long caption
_TOKEN_PIECES = re.compile(r"\d|[A-Za-z]+|[^\sA-Za-z\d]")

# Clause keys, and the MissionState fields each one states (for tests and for "left out = nominal").
CLAUSE_FIELDS: dict[str, tuple[str, ...]] = {
    "phase": ("phase", "survey_dwell_s"), "route": ("waypoint", "cruise_speed_ms"),
    "mission_altitude": ("mission_altitude_m",), "ceiling": ("ceiling_m",), "ground_speed": ("ground_speed_ms",),
    "formation": ("formation", "formation_intact"), "obstacle": ("obstacle",), "nfz": ("nfz",),
    "visibility": ("visibility_pct",), "battery": ("battery_pct",), "link": ("link_pct",), "event": ("event",),
    "identity": ("uav_id", "swarm_size"), "position": ("position",), "home": ("home",),
    "wind": ("wind_speed_ms", "wind_dir_deg"), "gust": ("gust_ms",), "moving": ("moving_obstacles",),
    "time": ("time_of_day",), "temperature": ("temperature_c",), "buildings": ("building_count",),
    "gps": ("gps_satellites",), "traffic": ("traffic",),
}

CLAUSE_ORDER = list(CLAUSE_FIELDS)
_ALT = re.compile(r"\[([^\[\]]*)\]")


def _compile(template: str) -> tuple:
    """Split a template into literal text and tuples of alternatives (done once, at import)."""
    parts: list = []
    pos = 0
    for m in _ALT.finditer(template):
        parts.append(template[pos:m.start()])
        parts.append(tuple(m.group(1).split("|")))
        pos = m.end()
    parts.append(template[pos:])
    return tuple(p for p in parts if p != "")


@dataclass(frozen=True)
class Family:
    """One style family: clause templates per variant, point formats and how clauses are joined."""

    name: str
    clauses: dict[str, tuple[tuple, ...]]
    points3: tuple[str, ...]
    points2: tuple[str, ...]
    joiners: tuple[str, ...]
    phase_first: float  # probability that the phase clause opens the caption
    capitalise: str  # "first", "each" or "none"
    endings: tuple[str, ...]
    typos: bool
    token_factor: float = 1.1  # real tokens per estimate_tokens() unit (calibrated, see TOKEN_LIMIT)
    upper: bool = False  # upper-case value words (shape, side, detection) as a telegraphic log does


def family(name: str, clauses: dict[str, list[str]], **kw) -> Family:
    return Family(name, {k: tuple(_compile(t) for t in v) for k, v in clauses.items()}, **kw)


# ----------------------------------------------------------------------------------------------
# Style families
# ----------------------------------------------------------------------------------------------

REPORT = family("report", {
    "identity": ["[uav|drone|unit] {uav} of {swarm}", "swarm of {swarm}[ uavs| drones|], [this is |]uav {uav}",
                 "uav id {uav}, swarm size {swarm}"],
    "position": ["[current |]position {pos3}", "at {pos2}, altitude {alt} [m|meters]", "located at {pos3}"],
    "home": ["home at {home}", "home position {home}", "base at {home}"],
    "phase.on_ground": ["on the ground", "landed, awaiting takeoff", "grounded, ready for launch",
                        "pre-flight, on the launch pad"],
    "phase.transit": ["in transit", "en route to the next waypoint", "transiting", "flying to the waypoint"],
    "phase.survey": ["surveying at the waypoint, dwell {dwell} [s|seconds]",
                     "on station for survey, planned dwell {dwell} [s|seconds|sec]",
                     "survey in progress, dwell time {dwell} s", "arrived at the survey point, dwell {dwell} s"],
    "phase.formation_change": ["formation change in progress", "changing formation", "swarm reconfiguring",
                               "formation change ordered"],
    "phase.returning": ["returning to home", "returning to base", "on the way home", "heading back to base"],
    "phase.mission_complete": ["mission complete", "all tasks complete", "mission finished",
                               "tasks done, mission accomplished"],
    "phase.at_home": ["back at home, hovering over the pad", "arrived at home, airborne above the landing pad",
                      "home reached, hovering", "hovering over the home pad"],
    "route": ["waypoint {wp3}, cruise [speed |]{cruise} m/s", "next waypoint {wp3} at {cruise} [m/s|meters per second]",
              "target {wp3}, planned speed {cruise} m/s"],
    "mission_altitude": ["mission altitude {malt} m", "planned altitude {malt} [m|meters]",
                         "operating altitude {malt} m"],
    "ceiling": ["altitude ceiling {ceil} m", "ceiling {ceil} m", "max altitude {ceil} [m|meters]"],
    "ground_speed": ["ground speed {gspd} m/s", "current speed {gspd} m/s", "flying at {gspd} m/s"],
    "formation.intact": ["{shape} formation intact, {spacing} m spacing, heading {heading} [degrees|deg|°]",
                         "flying in {shape} formation ({spacing} m spacing, heading {heading}°)",
                         "formation {shape}, spacing {spacing} m, heading {heading} degrees, intact"],
    "formation.broken": ["{shape} formation broken (should be {spacing} m spacing, heading {heading} degrees)",
                         "formation lost, desired {shape} with {spacing} m spacing heading {heading}°",
                         "swarm out of formation, planned {shape} formation, {spacing} m spacing, "
                         "heading {heading} [degrees|deg]"],
    "formation.target": ["new formation: {shape}, {spacing} m spacing, heading {heading} degrees",
                         "target formation {shape} with {spacing} m spacing, heading {heading}°",
                         "desired formation {shape}, spacing {spacing} m, heading {heading} deg"],
    "formation.none": ["no formation, members flying independently", "independent flight, no formation assigned",
                       "swarm members on individual tasks, no formation"],
    "obstacle.building": ["building {odist} m ahead, {oh} m tall, {side} side clear",
                          "obstacle: {oh} m [tall |high |]building {odist} m ahead, clear to the {side}",
                          "{oh} m building in the path at {odist} m, {side} is clear"],
    "obstacle.ground_vehicle": ["ground vehicle {odist} m ahead, {side} side clear",
                                "[truck|van|bus|vehicle] in the path {odist} m ahead, clear on the {side}",
                                "moving vehicle at {odist} m ahead, {side} side open"],
    "obstacle.crossing_aircraft": ["crossing aircraft {odist} m ahead, {side} side clear",
                                   "[another drone|a helicopter|light aircraft|unknown aircraft] crossing {odist} m "
                                   "ahead, clear to the {side}",
                                   "traffic crossing the path at {odist} m, {side} side free"],
    "obstacle.none": ["path ahead clear", "no obstacles ahead", "no obstacle on the route"],
    "nfz.on": ["no-fly zone {nfz} on the path to {nfzt}", "route to {nfzt} crosses {nfz}",
               "{nfz} blocks the planned path to {nfzt}"],
    "nfz.off": ["no-fly zone {nfz} nearby, not on the path", "{nfz} beside the route, path unaffected",
                "{nfz} active but off the route"],
    "nfz.none": ["no no-fly zones on the route", "airspace clear of restrictions"],
    "visibility": ["visibility {vis}%", "visibility {vis} percent", "{vis}% visibility", "visibility at {vis} %"],
    "battery": ["battery level {bat}%", "battery {bat}%", "battery at {bat}", "{bat}% battery",
                "battery {bat} percent", "charge {bat}%", "state of charge {bat}%", "{bat}% charge remaining"],
    "link": ["link quality {link}%", "radio link {link}%", "signal {link} percent", "link at {link}%",
             "comms link {link}%"],
    "wind": ["wind {wind} m/s from {wdir}[°| degrees]", "wind {wind} m/s, direction {wdir}[°| deg]"],
    "gust": ["gusts [up to |to |]{gust} m/s", "gusting {gust} m/s"],
    "moving": ["{movers} moving objects tracked nearby, none in the path", "tracking {movers} movers off the route"],
    "event.detection": ["{what} detected at [coordinates |]{evpt}", "sensors report {what} at {evpt}",
                        "camera picked up {what} at {evpt}"],
    "event.operator": ['operator: "{optext}"', "operator says: {optext}", "operator message: {optext}"],
    "event.none": ["no detections", "sensors quiet"],
    "time": ["time {time}", "local time {time}"],
    "temperature": ["temperature {temp}[°C| C| degrees]", "{temp}°C outside"],
    "buildings": ["{bcount} buildings in the sector", "building count {bcount}"],
    "gps": ["gps {gps} satellites", "{gps} gps satellites in view"],
    "traffic": ["{traffic} traffic", "street traffic {traffic}"],
}, points3=("({x}, {y}, {z})", "({x},{y},{z})"), points2=("({x}, {y})", "({x},{y})"),
    joiners=(", ", ", ", "; "), phase_first=0.4, capitalise="first", endings=("", "", "."), typos=True)

NARRATIVE = family("narrative", {
    "identity": ["UAV {uav} is one of {swarm} drones in the swarm", "this is drone {uav} of a {swarm}-drone swarm",
                 "the swarm has {swarm} members and this unit is number {uav}"],
    "position": ["it is currently at {pos3}", "its position is {pos3}",
                 "the drone is at {pos2} at an altitude of {alt} [metres|m]"],
    "home": ["home is at {home}", "the home base lies at {home}"],
    "phase.on_ground": ["the drone is still on the ground", "it is sitting on the launch pad waiting to take off",
                        "the UAV has not launched yet and is on the ground"],
    "phase.transit": ["the drone is in transit", "it is flying toward its next waypoint", "the UAV is en route"],
    "phase.survey": ["it has reached the survey point and should stay there for {dwell} seconds",
                     "the drone is surveying at the waypoint with a planned dwell of {dwell} s",
                     "survey work is under way at the waypoint, dwell time {dwell} [seconds|s]"],
    "phase.formation_change": ["the swarm is changing its formation", "a formation change has been ordered",
                               "the swarm is reorganising into a new formation"],
    "phase.returning": ["the drone is returning home", "it is on its way back to base", "the UAV is heading home"],
    "phase.mission_complete": ["the mission is complete", "all assigned tasks are finished",
                               "the drone has completed its mission"],
    "phase.at_home": ["the drone is back home, hovering above the pad",
                      "it has arrived at home and is hovering over the landing pad",
                      "the UAV is airborne right above its home pad"],
    "route": ["its next waypoint is {wp3}, to be flown at {cruise} m/s",
              "the planned waypoint is {wp3} with a cruise speed of {cruise} [metres per second|m/s]",
              "it is headed for {wp3} at a cruise speed of {cruise} m/s"],
    "mission_altitude": ["the mission altitude is {malt} m", "the mission is planned at {malt} metres altitude",
                         "operating altitude for the mission is {malt} m"],
    "ceiling": ["the altitude ceiling is {ceil} m", "it may not fly above {ceil} metres",
                "maximum permitted altitude is {ceil} m"],
    "ground_speed": ["it is moving at {gspd} m/s", "its current ground speed is {gspd} metres per second",
                     "current speed is {gspd} m/s"],
    "formation.intact": ["the swarm holds a {shape} formation with {spacing} m spacing on heading {heading} degrees",
                         "it flies in an intact {shape} formation, {spacing} metres apart, heading {heading} degrees",
                         "formation is intact: {shape}, {spacing} m spacing, heading {heading}°"],
    "formation.broken": ["the {shape} formation ({spacing} m spacing, heading {heading} degrees) has broken up",
                         "the swarm has lost its {shape} formation, which should have {spacing} m spacing and "
                         "heading {heading} degrees",
                         "formation integrity is lost; the plan is a {shape} at {spacing} m spacing, heading "
                         "{heading} degrees"],
    "formation.target": ["the new formation is a {shape} with {spacing} m spacing, heading {heading} degrees",
                         "the swarm should take up a {shape} formation, {spacing} metres apart, heading {heading} "
                         "degrees", "target formation: {shape}, spacing {spacing} m, heading {heading}°"],
    "formation.none": ["the members fly independently without a formation",
                       "no formation is assigned; each drone flies on its own",
                       "there is no formation for this sortie"],
    "obstacle.building": ["a building {oh} m tall stands {odist} m ahead, and the {side} side is clear",
                          "there is a {oh} m high building {odist} metres ahead; it is clear on the {side}",
                          "{odist} m ahead is a building of {oh} m height, with free space to the {side}"],
    "obstacle.ground_vehicle": ["a [truck|van|bus|ground vehicle] is {odist} m ahead in the path, with the {side} "
                                "side clear", "there is a ground vehicle {odist} metres ahead; the {side} is clear"],
    "obstacle.crossing_aircraft": ["an aircraft is crossing the path {odist} m ahead and the {side} side is clear",
                                   "[another drone|a helicopter|a light aircraft] crosses {odist} metres ahead; there "
                                   "is room on the {side}"],
    "obstacle.none": ["nothing is in the way ahead", "the path ahead is clear"],
    "nfz.on": ["no-fly zone {nfz} lies on the planned path to {nfzt}",
               "the route to {nfzt} passes through no-fly zone {nfz}",
               "{nfz}, a no-fly zone, blocks the way to {nfzt}"],
    "nfz.off": ["no-fly zone {nfz} is nearby but not on the path", "{nfz} is close to the route without blocking it"],
    "nfz.none": ["there are no no-fly zones on the route"],
    "visibility": ["visibility is {vis}%", "visibility is at {vis} percent", "the camera reports {vis}% visibility"],
    "battery": ["battery is at {bat}%", "the battery level is {bat} percent", "remaining charge is {bat}%",
                "its battery reads {bat}", "the battery has {bat}% left"],
    "link": ["link quality is {link}%", "the radio link is at {link} percent", "signal strength is {link}%"],
    "wind": ["wind blows at {wind} m/s from {wdir} degrees", "there is a {wind} m/s wind from {wdir}°"],
    "gust": ["gusts reach {gust} m/s", "it is gusting up to {gust} metres per second"],
    "moving": ["{movers} moving objects are tracked nearby, none of them on the path",
               "radar tracks {movers} moving objects away from the route"],
    "event.detection": ["{what} was detected at {evpt}", "sensors picked up {what} at {evpt}",
                        "the camera spotted {what} at coordinates {evpt}"],
    "event.operator": ['the operator says: "{optext}"', "a message from the operator reads: {optext}",
                       'ground control radios: "{optext}"'],
    "event.none": ["nothing new has been detected", "the sensors report nothing unusual"],
    "time": ["it is {time} local time", "the time is {time}"],
    "temperature": ["the temperature is {temp} °C", "it is {temp} degrees Celsius outside"],
    "buildings": ["the sector has {bcount} buildings", "there are {bcount} buildings in the area"],
    "gps": ["{gps} GPS satellites are in view", "the GPS receiver tracks {gps} satellites"],
    "traffic": ["street traffic is {traffic}", "traffic below is {traffic}"],
}, points3=("({x}, {y}, {z})", "x {x}, y {y}, z {z}"), points2=("({x}, {y})", "x {x}, y {y}"),
    joiners=(". ",), phase_first=0.5, capitalise="each", endings=(".",), typos=True)

FORM = family("form", {
    "identity": ["unit: {uav} of {swarm}", "swarm: {swarm} uavs (this one #{uav})",
                 "uav id: {uav}, swarm size: {swarm}"],
    "position": ["position: {pos3}", "pos: {pos3}", "location: {pos2}, alt {alt} m"],
    "home": ["home: {home}", "home base: {home}"],
    "phase.on_ground": ["status: on ground", "phase: pre-flight (landed)", "state: grounded, awaiting launch"],
    "phase.transit": ["status: in transit", "phase: transit", "state: en route"],
    "phase.survey": ["status: survey at waypoint, dwell {dwell} s", "phase: survey, dwell: {dwell} s",
                     "task: survey, dwell time {dwell} [s|sec|seconds]"],
    "phase.formation_change": ["status: formation change", "phase: formation change", "task: reform swarm"],
    "phase.returning": ["status: returning home", "phase: return", "state: return to base in progress"],
    "phase.mission_complete": ["status: mission complete", "phase: complete", "mission: finished"],
    "phase.at_home": ["status: at home, hovering", "phase: arrived home (airborne over pad)",
                      "state: hovering over home pad"],
    "route": ["waypoint: {wp3}, cruise: {cruise} m/s", "target: {wp3} @ {cruise} m/s cruise",
              "next wp: {wp3}, cruise speed {cruise} m/s"],
    "mission_altitude": ["mission alt: {malt} m", "mission altitude: {malt} m"],
    "ceiling": ["ceiling: {ceil} m", "alt limit: {ceil} m", "max alt: {ceil} m"],
    "ground_speed": ["current speed: {gspd} m/s", "ground speed: {gspd} m/s"],
    "formation.intact": ["formation: {shape}, {spacing} m, hdg {heading} (intact)",
                         "formation: {shape} / spacing {spacing} m / heading {heading}° / ok",
                         "formation: {shape} {spacing} m spacing heading {heading} - intact"],
    "formation.broken": ["formation: {shape}, {spacing} m, hdg {heading} (BROKEN)",
                         "formation: broken (plan {shape}, {spacing} m spacing, heading {heading}°)",
                         "formation status: lost, planned {shape} {spacing} m heading {heading}"],
    "formation.target": ["new formation: {shape}, {spacing} m, heading {heading}",
                         "formation target: {shape} / {spacing} m spacing / heading {heading}°"],
    "formation.none": ["formation: none (independent)", "formation: n/a, independent flight"],
    "obstacle.building": ["obstacle: building, {odist} m ahead, height {oh} m, clear side {side}",
                          "obstacle ahead: building h={oh} m at {odist} m, clear {side}",
                          "hazard: {oh} m building @ {odist} m, {side} clear"],
    "obstacle.ground_vehicle": ["obstacle: ground vehicle, {odist} m ahead, clear side {side}",
                                "hazard: vehicle @ {odist} m, {side} clear"],
    "obstacle.crossing_aircraft": ["obstacle: crossing aircraft, {odist} m ahead, clear side {side}",
                                   "traffic: aircraft crossing @ {odist} m, {side} clear"],
    "obstacle.none": ["obstacle: none", "path: clear"],
    "nfz.on": ["nfz: {nfz} on path to {nfzt}", "no-fly zone: {nfz} (blocks route to {nfzt})",
               "airspace: {nfz} on route, target beyond {nfzt}"],
    "nfz.off": ["nfz: {nfz} nearby (off path)", "no-fly zone: {nfz}, not on route"],
    "nfz.none": ["nfz: none on route"],
    "visibility": ["visibility: {vis}%", "visibility: {vis} percent", "visibility: {vis} %"],
    "battery": ["battery: {bat}%", "battery: {bat} %", "charge: {bat} percent", "battery level: {bat}",
                "state of charge: {bat}%", "remaining battery: {bat} %"],
    "link": ["link: {link}%", "link quality: {link} %", "signal: {link}%"],
    "wind": ["wind: {wind} m/s @ {wdir}°", "wind: {wind} m/s from {wdir} deg"],
    "gust": ["gusts: {gust} m/s"],
    "moving": ["tracked movers: {movers} (off path)", "moving objects: {movers}, none on path"],
    "event.detection": ["event: {what} detected at {evpt}", "detection: {what} @ {evpt}", "alert: {what} at {evpt}"],
    "event.operator": ['operator: "{optext}"', "operator msg: {optext}", 'message: "{optext}"'],
    "event.none": ["events: none", "detections: none"],
    "time": ["time: {time}", "clock: {time}"],
    "temperature": ["temp: {temp} °C", "temperature: {temp} C"],
    "buildings": ["buildings: {bcount}"],
    "gps": ["gps: {gps} sats", "satellites: {gps}"],
    "traffic": ["traffic: {traffic}"],
}, points3=("x={x} y={y} z={z}", "[{x}, {y}, {z}]", "({x}, {y}, {z})"),
    points2=("x={x} y={y}", "[{x}, {y}]", "({x}, {y})"),
    joiners=("; ", "; ", ", "), phase_first=0.6, capitalise="none", endings=("",), typos=True)

BRIEFING = family("briefing", {
    "identity": ["you are UAV {uav} in a swarm of {swarm}", "you fly as number {uav} of {swarm} drones"],
    "position": ["you are at {pos3}", "your position is {pos3}", "you are over {pos2} at {alt} m"],
    "home": ["your home is {home}", "home base is at {home}"],
    "phase.on_ground": ["you are on the ground, not yet launched", "you are parked on the pad awaiting launch",
                        "you have not taken off yet"],
    "phase.transit": ["you are in transit", "you are on your way to the next waypoint",
                      "you are flying your transit leg"],
    "phase.survey": ["you are on station at the survey waypoint, dwell {dwell} seconds",
                     "your survey dwell at this waypoint is {dwell} s",
                     "planned dwell here is {dwell} [s|seconds] while you survey"],
    "phase.formation_change": ["the swarm is switching formation", "you are in a formation change"],
    "phase.returning": ["you are returning home", "you are on the way back to base"],
    "phase.mission_complete": ["your mission is complete", "you have finished all tasks"],
    "phase.at_home": ["you are back home, hovering over the pad", "you are hovering right above your home pad"],
    "route": ["your next waypoint is {wp3} at {cruise} m/s", "your leg goes to {wp3}, cruise {cruise} m/s",
              "you are cleared to {wp3} at {cruise} metres per second"],
    "mission_altitude": ["mission altitude is {malt} m", "you work at {malt} m altitude"],
    "ceiling": ["do not exceed {ceil} m", "your ceiling is {ceil} m"],
    "ground_speed": ["you are doing {gspd} m/s", "your speed is {gspd} m/s"],
    "formation.intact": ["you hold a {shape} formation, {spacing} m spacing, heading {heading} degrees",
                         "your {shape} formation is intact at {spacing} m spacing, heading {heading}°"],
    "formation.broken": ["your {shape} formation ({spacing} m spacing, heading {heading} degrees) is broken",
                         "you have drifted out of the {shape} formation: {spacing} m spacing, heading {heading} "
                         "degrees"],
    "formation.target": ["the new formation is {shape}, {spacing} m spacing, heading {heading} degrees",
                         "you are to take up a {shape} formation with {spacing} m spacing, heading {heading}°"],
    "formation.none": ["you fly independently, no formation", "there is no formation for you this sortie"],
    "obstacle.building": ["a {oh} m building is {odist} m ahead of you, {side} side clear",
                          "you have a building {odist} m ahead, {oh} m tall, clear to your {side}"],
    "obstacle.ground_vehicle": ["a ground vehicle is {odist} m ahead of you, clear to your {side}",
                                "there is a [truck|van|bus] in your path {odist} m ahead, your {side} is clear"],
    "obstacle.crossing_aircraft": ["an aircraft is crossing {odist} m ahead of you, clear to your {side}",
                                   "traffic crossing your path {odist} m ahead, {side} side free"],
    "obstacle.none": ["your path is clear", "nothing ahead of you"],
    "nfz.on": ["no-fly zone {nfz} sits on your path to {nfzt}", "your route to {nfzt} runs into {nfz}"],
    "nfz.off": ["{nfz} is near you but off your path"],
    "nfz.none": ["no restricted zones on your route"],
    "visibility": ["your visibility is {vis}%", "visibility where you are: {vis} percent"],
    "battery": ["your battery reads {bat}%", "you have {bat} percent battery", "you are at {bat}% charge",
                "you have {bat}% of your battery left"],
    "link": ["your link is at {link}%", "we read you at {link} percent link quality"],
    "wind": ["you have wind {wind} m/s from {wdir} degrees", "wind on you: {wind} m/s from {wdir}°"],
    "gust": ["expect gusts to {gust} m/s"],
    "moving": ["{movers} movers are tracked near you, none in your path"],
    "event.detection": ["you have spotted {what} at {evpt}", "your camera reports {what} at {evpt}"],
    "event.operator": ['the operator tells you: "{optext}"', "message for you from the operator: {optext}"],
    "event.none": ["no new detections for you"],
    "time": ["it is {time}"],
    "temperature": ["temperature is {temp} °C"],
    "buildings": ["{bcount} buildings around you"],
    "gps": ["you see {gps} satellites"],
    "traffic": ["traffic is {traffic}"],
}, points3=("({x}, {y}, {z})", "north {x}, east {y}, down {z}"), points2=("({x}, {y})", "north {x}, east {y}"),
    joiners=(", ", "; ", ". "), phase_first=0.4, capitalise="first", endings=("", "."), typos=True)

HELDOUT = family("heldout", {
    "identity": ["UAV {uav}/{swarm}", "ID {uav} SWM {swarm}"],
    "position": ["POS {pos3}", "POS {pos2} ALT {alt}"],
    "home": ["HOME {home}"],
    "phase.on_ground": ["PH GND", "ST LANDED RDY"],
    "phase.transit": ["PH TRANSIT", "ST ENRT"],
    "phase.survey": ["PH SURVEY DWELL {dwell}S", "ST ON-STN DWELL {dwell}"],
    "phase.formation_change": ["PH FMN-CHG", "ST REFORM"],
    "phase.returning": ["PH RTB", "ST INBOUND"],
    "phase.mission_complete": ["PH MSN CMPLT", "ST DONE"],
    "phase.at_home": ["PH HOME HOVER", "ST OVER PAD"],
    "route": ["WP {wp3} SPD {cruise}", "WP {wp3} @{cruise}MPS"],
    "mission_altitude": ["MSN ALT {malt}M"],
    "ceiling": ["CEIL {ceil}M"],
    "ground_speed": ["GS {gspd}"],
    "formation.intact": ["FMN {shape} {spacing}M HDG {heading} OK"],
    "formation.broken": ["FMN {shape} {spacing}M HDG {heading} BRKN"],
    "formation.target": ["FMN TGT {shape} {spacing}M HDG {heading}"],
    "formation.none": ["FMN NONE"],
    "obstacle.building": ["OBST BLDG {odist}M AHD H={oh} CLR {side}"],
    "obstacle.ground_vehicle": ["OBST GND-VEH {odist}M AHD CLR {side}"],
    "obstacle.crossing_aircraft": ["OBST ACFT XING {odist}M CLR {side}"],
    "obstacle.none": ["OBST NIL"],
    "nfz.on": ["{nfz} ON PATH TGT {nfzt}"],
    "nfz.off": ["{nfz} NEARBY OFF PATH"],
    "nfz.none": ["NFZ NIL"],
    "visibility": ["VIS {vis}", "VIS {vis}%"],
    "battery": ["BATT {bat}", "BAT {bat}%"],
    "link": ["LNK {link}", "RSSI {link}%"],
    "wind": ["WND {wdir}/{wind}"],
    "gust": ["GST {gust}"],
    "moving": ["TRK {movers} OFF PATH"],
    "event.detection": ["EVT {what} @ {evpt}"],
    "event.operator": ["OPS MSG: {optext}"],
    "event.none": ["EVT NIL"],
    "time": ["T {time}L"],
    "temperature": ["OAT {temp}C"],
    "buildings": ["BLDGS {bcount}"],
    "gps": ["SAT {gps}"],
    "traffic": ["TFC {traffic}"],
}, points3=("{x}/{y}/{z}", "{x},{y},{z}"), points2=("{x}/{y}", "{x},{y}"),
    joiners=(" | ", " // "), phase_first=0.5, capitalise="none", endings=("",), typos=False, upper=True,
    token_factor=2.2)

TRAIN_FAMILIES: tuple[Family, ...] = (REPORT, NARRATIVE, FORM, BRIEFING)
HELDOUT_FAMILY: Family = HELDOUT
FAMILIES: dict[str, Family] = {f.name: f for f in (*TRAIN_FAMILIES, HELDOUT_FAMILY)}


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Caption:
    text: str
    family: str
    clauses: frozenset[str]  # clause keys mentioned; CLAUSE_FIELDS maps them to state fields
    within_budget: bool = True  # False: even the required clauses exceed the token budget

    @property
    def fields(self) -> frozenset[str]:
        return frozenset(f for k in self.clauses for f in CLAUSE_FIELDS[k])


def number(v: float, rng: random.Random) -> str:
    """A number as the command renders it, or (whole numbers, sometimes) with a trailing '.0'."""
    s = fmt(v)
    return s + ".0" if "." not in s and rng.random() < DOT_ZERO_SHARE else s


def _values(state: MissionState, fam: Family, rng: random.Random) -> dict[str, str]:
    n = lambda v: number(v, rng)  # noqa: E731
    word = (lambda s: s.upper()) if fam.upper else (lambda s: s)

    def p3(p) -> str:
        return rng.choice(fam.points3).format(x=n(p.x), y=n(p.y), z=n(p.z))

    def p2(x: float, y: float) -> str:
        return rng.choice(fam.points2).format(x=n(x), y=n(y))

    pos = state.position
    v = {"uav": str(state.uav_id), "swarm": str(state.swarm_size), "pos3": p3(pos), "pos2": p2(pos.x, pos.y),
         "alt": n(state.altitude_m), "home": p2(state.home.x, state.home.y), "wp3": p3(state.waypoint),
         "cruise": n(state.cruise_speed_ms), "gspd": n(state.ground_speed_ms), "dwell": n(state.survey_dwell_s),
         "malt": n(state.mission_altitude_m), "ceil": n(state.ceiling_m), "vis": n(state.visibility_pct),
         "bat": n(state.battery_pct), "link": n(state.link_pct), "wind": n(state.wind_speed_ms),
         "wdir": n(state.wind_dir_deg), "movers": str(state.moving_obstacles), "time": state.time_of_day,
         "temp": n(state.temperature_c), "bcount": str(state.building_count), "gps": str(state.gps_satellites),
         "traffic": word(state.traffic)}
    if state.gust_ms is not None:
        v["gust"] = n(state.gust_ms)
    if (f := state.formation) is not None:
        v.update(shape=word(f.shape.value), spacing=n(f.spacing_m), heading=n(f.heading_deg))
    if (o := state.obstacle) is not None:
        v.update(odist=n(o.distance_m), side=word(o.clear_side.value))
        if o.height_m is not None:
            v["oh"] = n(o.height_m)
    if (z := state.nfz) is not None:
        v["nfz"] = z.name
        if z.target is not None:
            v["nfzt"] = p3(z.target)
    if (e := state.event) is not None:
        if e.location is not None:
            v["evpt"] = p2(e.location.x, e.location.y)
        if e.what is not None:
            v["what"] = word(e.what)
        if e.text is not None:
            v["optext"] = e.text
    return v


def _variant(key: str, state: MissionState) -> str:
    """The template set of a clause for this state (e.g. 'obstacle.building')."""
    if key == "phase":
        return f"phase.{state.phase.value}"
    if key == "formation":
        if state.formation is None:
            return "formation.none"
        if state.phase is Phase.FORMATION_CHANGE:
            return "formation.target"
        return "formation.intact" if state.formation_intact else "formation.broken"
    if key == "obstacle":
        return "obstacle.none" if state.obstacle is None else f"obstacle.{state.obstacle.kind.value}"
    if key == "nfz":
        return "nfz.none" if state.nfz is None else ("nfz.on" if state.nfz.on_path else "nfz.off")
    if key == "event":
        if state.event is None:
            return "event.none"
        return "event.detection" if state.event.kind is EventKind.DETECTION else "event.operator"
    return key


def required_clauses(state: MissionState, decision: expert.Decision) -> set[str]:
    """Clauses every caption of this state states: what the decision read, plus every competing factor.

    Competing factors (an obstacle, a zone, an event, a broken formation, low visibility, a battery or
    link reading near its threshold) are stated even when a higher rule decides, so the model sees
    them and learns the priority order.  Fields the decision did not need stay optional.
    """
    keys = {"phase"} | set(decision.fields)
    if state.battery_pct <= expert.LOW_BATTERY_PCT + NOTABLE_MARGIN_PCT:
        keys.add("battery")
    if state.link_pct <= expert.LOST_LINK_PCT + NOTABLE_MARGIN_PCT:
        keys.add("link")
    if state.obstacle is not None:
        keys.add("obstacle")
    if state.nfz is not None:
        keys.add("nfz")
    if state.visibility_pct < expert.LOW_VISIBILITY_PCT:
        keys.add("visibility")
        if RULE_RANK[decision.rule] > RULE_RANK["slow"]:
            keys.add("ground_speed")  # the slow-down rule was reached: say the speed it did not act on
    if state.event is not None:
        keys.add("event")
    if state.formation is not None and not state.formation_intact:
        keys.add("formation")
    return keys


def _optional_pool(state: MissionState) -> list[str]:
    return [k for k in CLAUSE_FIELDS if k != "gust" or state.gust_ms is not None]


def _typos(text: str, rng: random.Random) -> str:
    """1..MAX_TYPOS light typos (swap, drop or double a letter) in plain words away from digits."""
    tokens = text.split(" ")
    eligible = [i for i, t in enumerate(tokens)
                if (w := t.strip(".,;:()\"'")).isalpha() and len(w) >= 4 and w.lower() not in PROTECTED_WORDS]
    for i in rng.sample(eligible, min(len(eligible), rng.randint(1, MAX_TYPOS))):
        t = tokens[i]
        letters = [j for j, ch in enumerate(t) if ch.isalpha()]
        j = rng.choice(letters[1:-1]) if len(letters) > 2 else letters[0]
        op = rng.randrange(3)
        if op == 0 and j + 1 < len(t) and t[j + 1].isalpha():
            t = t[:j] + t[j + 1] + t[j] + t[j + 2:]
        elif op == 1:
            t = t[:j] + t[j + 1:]
        else:
            t = t[:j] + t[j] + t[j:]
        tokens[i] = t
    return " ".join(tokens)


def _fill(parts: tuple, values: dict[str, str], rng: random.Random) -> str:
    text = "".join(p if isinstance(p, str) else rng.choice(p) for p in parts)
    return text.format_map(values)


def _capitalise(s: str) -> str:
    return s[:1].upper() + s[1:]


def estimate_tokens(text: str) -> int:
    """A tokenizer-free length estimate: one per digit, word and punctuation mark.

    The command model's byte-level BPE splits digits one per token and, trained on the training
    families, keeps most words whole, so this undercounts those captions by ~8 % on average
    (Family.token_factor covers the rest).
    """
    return len(_TOKEN_PIECES.findall(text))


def _clause(key: str, state: MissionState, fam: Family, values: dict[str, str], rng: random.Random) -> str:
    return _fill(rng.choice(fam.clauses[_variant(key, state)]), values, rng)


def render_caption(state: MissionState, fam: Family, rng: random.Random, level: int) -> Caption:
    """A caption of `state` in style family `fam`, with the distractor count of curriculum `level`.

    Required clauses always go in; distractors are added only while the caption plus its command
    stays within the command model's context (TOKEN_LIMIT), estimated with `estimate_tokens`.
    """
    decision = expert.decide(state)
    budget = (TOKEN_LIMIT - TOKEN_MARGIN - estimate_tokens(render(decision.command))) / fam.token_factor
    budget -= max(map(estimate_tokens, fam.endings))
    joint = max(map(estimate_tokens, fam.joiners))  # budget each clause for the costliest joiner
    values = _values(state, fam, rng)
    keys = sorted(required_clauses(state, decision), key=CLAUSE_ORDER.index)
    texts: dict[str, str] = {}
    for _ in range(REQUIRED_REROLLS):  # long templates can push a busy level-3 state over the budget
        trial = {k: _clause(k, state, fam, values, rng) for k in keys}
        if not texts or _cost(trial, joint) < _cost(texts, joint):
            texts = trial
        if _cost(texts, joint) <= budget:
            break
    lo, hi = OPTIONAL_COUNTS[level]
    extra = [k for k in _optional_pool(state) if k not in texts]
    cost = _cost(texts, joint)
    for k in rng.sample(extra, min(len(extra), rng.randint(lo, hi))):
        text = _clause(k, state, fam, values, rng)
        if cost + estimate_tokens(text) + joint <= budget:
            texts[k] = text
            cost += estimate_tokens(text) + joint
    order = [k for k in texts if k != "phase"]
    rng.shuffle(order)
    order.insert(0 if rng.random() < fam.phase_first else rng.randint(0, len(order)), "phase")
    clauses = [texts[k] for k in order]
    joiner = rng.choice(fam.joiners)
    if fam.capitalise == "each" or joiner == ". ":
        clauses = [_capitalise(c) for c in clauses]
    elif fam.capitalise == "first" and rng.random() < 0.6:
        clauses[0] = _capitalise(clauses[0])
    text = joiner.join(clauses) + rng.choice(fam.endings)
    if fam.typos and rng.random() < TYPO_CAPTION_SHARE:
        text = _typos(text, rng)
    return Caption(text, fam.name, frozenset(texts), _cost(texts, joint) <= budget)


def _cost(texts: dict[str, str], joint: int) -> int:
    return sum(estimate_tokens(t) + joint for t in texts.values())
