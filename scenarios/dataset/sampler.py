"""A seeded curriculum sampler of mission states (uav_node.language.mission_state), for the dataset generator.

`sample_state(rng, level)` builds a state for a chosen *scenario* (the rule of the expert
that should decide it) on a nominal base, then, for curriculum levels 2 and 3, adds
competing factors that do not change the decision (sub-threshold values of higher-priority
rules, triggers of lower-priority rules), checked against the expert itself.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from uav_node.language.commands import Formation, Side, fmt
from uav_node.language.expert import RULE_RANK
from uav_node.language.mission_state import (
    AIRBORNE_PHASES,
    CITY_SIZE_M,
    SWARM_SIZE_RANGE,
    EventKind,
    MissionState,
    ObstacleKind,
    Phase,
)

LEVELS = (1, 2, 3)
# Sampled distances, heights and speeds keep this distance from every threshold of the expert: the
# dataset teaches the rule, not a coin flip on the boundary digit (the expert itself is defined on every
# value).  Percent readings are the exception (`reading_below`): they are sampled up to the threshold.
THRESHOLD_GAP = 2.0
MIN_BUILDING_M = 12  # the lowest building ahead: taller than street furniture, so worth a climb or a detour
MAX_ROOF_OVER_LIMIT_M = 60  # the tallest building ahead, above the highest roof a climb may clear
MAX_FAST_SPEED_MS = 12.0  # the fastest ground speed of a state "too fast for its visibility" (rule 8)
MIN_FOG_VISIBILITY_PCT = 3.0  # the lowest visibility sampled: fog, not a blind camera
DECIMAL_SHARE = 0.2  # share of coordinates / speeds drawn with one decimal instead of whole metres
READING_DECIMAL_SHARE = 0.3  # share of percent readings (battery, link, visibility) with one decimal, as onboard
# Nominal battery / link draws: this share lies just above the threshold (the competing-value band), at every
# level, so that "Return to home" vs the phase's own command is learnt across the whole range the demo crosses.
NEAR_NOMINAL_SHARE = 0.25
DETECTIONS = ("movement", "a person", "a vehicle", "a heat signature", "smoke", "an open window", "a parked van")
PLACES = ("rooftop", "parking lot", "intersection", "courtyard", "loading dock", "bus stop", "entrance",
          "antenna mast", "plaza", "alley", "warehouse door", "water tower", "crane", "footbridge")
INSPECT_VERBS = ("inspect the {place} at {pt}", "take a closer look at the {place} at {pt}",
                 "check the {place} at {pt}", "examine the {place} at {pt}", "investigate {pt}, the {place}",
                 "get eyes on the {place} at {pt}", "photograph the {place} at {pt}",
                 "verify what is at {pt} near the {place}")
MONITOR_VERBS = ("monitor the {place} at {pt}", "circle the {place} at {pt}", "orbit {pt} over the {place}",
                 "keep watch over the {place} at {pt}", "watch the {place} at {pt} from above",
                 "circle around {pt} and keep it in view")
RADIUS_TAILS = (" with a {r} m radius", " at radius {r} m", ", radius {r} m", " keeping {r} m out")
NOTES = ("good work so far, keep it up", "weather briefing moved to the afternoon", "ground team is on standby",
         "charging pad at base is ready", "the press is out today, fly tidy", "logging is on for this sortie",
         "stand by for further tasking", "the sector is quiet today", "thanks, telemetry looks good")


def grid(rng: random.Random, lo: float, hi: float, decimals_share: float = DECIMAL_SHARE) -> float:
    """A value on the caption's number grid: whole numbers, or one decimal with `decimals_share`."""
    if rng.random() < decimals_share:
        return round(rng.uniform(lo, hi), 1) + 0.0
    return float(rng.randint(int(lo), int(hi)))


def reading_below(rng: random.Random, threshold: float, lo: float) -> float:
    """A percent reading in [lo, threshold), on the caption grid: triggers a `value < threshold` rule.

    Percent readings (battery, link, visibility) are sampled right up to their thresholds, unlike
    distances and heights (THRESHOLD_GAP): a real UAV's battery runs down through 30 % and the
    onboard captioner states it with one decimal, so the model must see 29.9 and 30 on their sides.
    """
    if rng.random() < READING_DECIMAL_SHARE:
        return rng.randint(round(lo * 10), round(threshold * 10) - 1) / 10 + 0.0
    return float(rng.randint(int(lo), math.ceil(threshold) - 1))


def reading_above(rng: random.Random, threshold: float, hi: float) -> float:
    """A percent reading in [threshold, hi], on the caption grid: does not trigger `value < threshold`."""
    if rng.random() < READING_DECIMAL_SHARE:
        return rng.randint(round(threshold * 10), round(hi * 10)) / 10 + 0.0
    return float(rng.randint(math.ceil(threshold), int(hi)))


def below(rng: random.Random, threshold: float, lo: float) -> float:
    """A whole number in [lo, threshold - gap]: clearly triggering a `value < threshold` rule."""
    return float(rng.randint(int(lo), int(threshold - THRESHOLD_GAP)))


def above(rng: random.Random, threshold: float, hi: float) -> float:
    """A whole number in [threshold + gap, hi]: clearly not triggering a `value < threshold` rule."""
    return float(rng.randint(int(threshold + THRESHOLD_GAP), int(hi)))


def city_point(rng: random.Random) -> tuple[float, float]:
    return grid(rng, 0, CITY_SIZE_M), grid(rng, 0, CITY_SIZE_M)


def operator_text(rng: random.Random, kind: EventKind, x: float, y: float, radius: float | None) -> str:
    """The operator's message for a tasking event: its verb alone tells inspect from monitor."""
    pt = f"({fmt(x)}, {fmt(y)})"
    place = rng.choice(PLACES)
    if kind is EventKind.OPERATOR_INSPECT:
        text = rng.choice(INSPECT_VERBS).format(place=place, pt=pt)
    else:
        text = rng.choice(MONITOR_VERBS).format(place=place, pt=pt)
        if radius is not None:
            text += rng.choice(RADIUS_TAILS).format(r=fmt(radius))
    return text[0].upper() + text[1:] if rng.random() < 0.5 else text


MISSION_ALTITUDES = (20, 25, 30, 35, 40, 45, 50, 60)  # typical urban survey layers; other values drawn too
CEILINGS = (60, 80, 100, 120)  # mission ceilings; 120 m is the regulatory maximum
MAX_CRUISE_ALTITUDE_M = 80.0  # waypoints and cruise levels stay below this (rooftop work, not high transit)
MAX_NFZ_INDEX = 30  # zone names NFZ-1 .. NFZ-30 (the command language allows up to NFZ-99)
MAX_NEAR_OBSTACLE_M = 150.0  # farthest "far" obstacle the sampler reports
NEAR_THRESHOLD_BAND = 15.0  # "competing" nominal values lie within this of a threshold (e.g. battery 32..45)
# Perturbations per curriculum level: (competing nominal values, lower-priority triggers), as (min, max).
LEVEL_PERTURBATIONS = {1: ((0, 0), (0, 0)), 2: ((1, 2), (0, 1)), 3: ((1, 3), (1, 2))}


def _point3(x: float, y: float, z: float) -> dict:
    return {"x": x, "y": y, "z": z}


def _plan(rng: random.Random) -> dict:
    spacing = grid(rng, 2, 20, decimals_share=0.3)
    heading = float(rng.randrange(0, 360, 5)) if rng.random() < 0.7 else float(rng.randrange(0, 360))
    return {"shape": rng.choice(list(Formation)).value, "spacing_m": spacing, "heading_deg": heading}


def _place(rng: random.Random, d: dict, phase: Phase) -> None:
    """Position and ground speed that fit the phase."""
    d["phase"] = phase.value
    home, malt, ceiling = d["home"], d["mission_altitude_m"], d["ceiling_m"]
    cruise_alt = malt if rng.random() < 0.6 else float(rng.randint(10, int(min(ceiling, MAX_CRUISE_ALTITUDE_M)) - 5))
    x, y = city_point(rng)
    speed = 0.0
    if phase is Phase.ON_GROUND:
        if rng.random() < 0.6:
            x, y = home["x"], home["y"]
        alt = 0.0
    elif phase is Phase.AT_HOME:
        x, y, alt = home["x"], home["y"], float(rng.randint(3, 15))
        speed = grid(rng, 0, 1.5)
    elif phase is Phase.SURVEY:
        wp = d["waypoint"]
        if rng.random() < 0.7:
            x, y, cruise_alt = wp["x"], wp["y"], -wp["z"]
        alt, speed = cruise_alt, grid(rng, 0, 1.5)
    elif phase in (Phase.TRANSIT, Phase.RETURNING):
        alt, speed = cruise_alt, max(0.5, round(d["cruise_speed_ms"] + rng.uniform(-1.0, 1.0), 1))
    else:
        alt, speed = cruise_alt, grid(rng, 0, 3)
    d["position"] = _point3(x, y, -alt + 0.0)
    d["ground_speed_ms"] = speed


# (lowest nominal value, start of the plainly nominal range): battery and link draw NEAR_NOMINAL_SHARE of
# their nominal values between the two (at or above the expert's threshold), the rest up to 100 %.
NOMINAL_BATTERY_PCT = (30.0, 45.0)  # expert.LOW_BATTERY_PCT, + NEAR_THRESHOLD_BAND
NOMINAL_LINK_PCT = (20.0, 50.0)  # expert.LOST_LINK_PCT
NOMINAL_VISIBILITY_PCT = (50.0, 60.0)  # expert.LOW_VISIBILITY_PCT


def _nominal_reading(rng: random.Random, bounds: tuple[float, float]) -> float:
    lowest, plain = bounds
    if rng.random() < NEAR_NOMINAL_SHARE:
        return reading_above(rng, lowest, plain)
    return reading_above(rng, plain, 100.0)


def _base(rng: random.Random, phase: Phase) -> dict:
    """A nominal state: nothing in it triggers a rule above the phase's own."""
    swarm = rng.randint(*SWARM_SIZE_RANGE)
    ceiling = float(rng.choice(CEILINGS))
    malt = float(rng.choice(MISSION_ALTITUDES)) if rng.random() < 0.7 else float(rng.randint(15, 60))
    wz = -malt if rng.random() < 0.7 else -float(rng.randint(15, int(min(ceiling, MAX_CRUISE_ALTITUDE_M)) - 5))
    hx, hy = float(rng.randint(0, 100)), float(rng.randint(0, 100))
    wind = grid(rng, 0, 12)
    d = {
        "uav_id": rng.randrange(swarm), "swarm_size": swarm, "home": {"x": hx, "y": hy},
        "mission_altitude_m": malt, "ceiling_m": ceiling,
        "waypoint": _point3(*city_point(rng), wz + 0.0), "cruise_speed_ms": grid(rng, 3, 12),
        "survey_dwell_s": float(rng.randrange(10, 185, 5)) if rng.random() < 0.8 else float(rng.randint(10, 180)),
        "formation": _plan(rng) if rng.random() < 0.7 else None, "formation_intact": True,
        "obstacle": None, "nfz": None, "moving_obstacles": rng.randint(0, 4),
        "wind_speed_ms": wind, "wind_dir_deg": float(rng.randrange(0, 360, 10)),
        "gust_ms": None if rng.random() < 0.6 else wind + float(rng.randint(2, 8)),
        "visibility_pct": _nominal_reading(rng, NOMINAL_VISIBILITY_PCT),
        "battery_pct": _nominal_reading(rng, NOMINAL_BATTERY_PCT), "link_pct": _nominal_reading(rng, NOMINAL_LINK_PCT),
        "event": None,
        "time_of_day": f"{rng.randint(0, 23):02d}:{rng.randint(0, 59):02d}",
        "temperature_c": grid(rng, -5, 38, decimals_share=0.1), "building_count": rng.randint(20, 800),
        "gps_satellites": rng.randint(6, 24), "traffic": rng.choice(("light", "moderate", "heavy")),
    }
    if phase is Phase.FORMATION_CHANGE and d["formation"] is None:
        d["formation"] = _plan(rng)
    _place(rng, d, phase)
    return d


# --- triggers and competing values: each mutates a state dict -------------------------------------

def _set(**values):
    def apply(rng: random.Random, d: dict) -> None:
        d.update({k: v(rng) if callable(v) else v for k, v in values.items()})
    return apply


def _ex():
    from uav_node.language import expert

    return expert


def _critical(rng):
    return reading_below(rng, _ex().CRITICAL_BATTERY_PCT, 2)


def _low_battery(rng):
    ex = _ex()
    return reading_above(rng, ex.CRITICAL_BATTERY_PCT, ex.LOW_BATTERY_PCT - 0.1)


def _lost_link(rng):
    return reading_below(rng, _ex().LOST_LINK_PCT, 1)


def _near(threshold: float):
    return lambda rng: reading_above(rng, threshold, threshold + NEAR_THRESHOLD_BAND)


def _fly_below(rng: random.Random, d: dict, top: float) -> None:
    """Put the UAV below `top` (an obstacle ahead is in its flight level)."""
    alt = float(rng.randint(max(3, int(top) // 3), max(3, int(top) - 2)))
    d["position"] = {**d["position"], "z": -alt + 0.0}


def _obstacle(kind: ObstacleKind, climbable: bool | None = None, near: bool = True):
    def apply(rng: random.Random, d: dict) -> None:
        ex = _ex()
        dist = grid(rng, 3, ex.OBSTACLE_REACT_M - THRESHOLD_GAP) if near else \
            grid(rng, ex.OBSTACLE_REACT_M + THRESHOLD_GAP, MAX_NEAR_OBSTACLE_M)
        obs = {"kind": kind.value, "distance_m": dist, "clear_side": rng.choice(list(Side)).value}
        ceiling = d["ceiling_m"]
        if kind is ObstacleKind.BUILDING:
            limit = ceiling - ex.CLIMB_MARGIN_M  # highest roof a climb may clear
            cl = climbable if climbable is not None else rng.random() < 0.5
            h = rng.randint(MIN_BUILDING_M, int(limit - THRESHOLD_GAP)) if cl else \
                rng.randint(int(limit + THRESHOLD_GAP), int(limit) + MAX_ROOF_OVER_LIMIT_M)
            obs["height_m"] = float(h)
            if near:
                _fly_below(rng, d, min(h, ceiling))
        elif kind is ObstacleKind.GROUND_VEHICLE and near:
            _fly_below(rng, d, 14)
        d["obstacle"] = obs
    return apply


def _nfz(on_path: bool):
    def apply(rng: random.Random, d: dict) -> None:
        zone = {"name": f"NFZ-{rng.randint(1, MAX_NFZ_INDEX)}", "on_path": on_path, "target": None}
        if on_path:
            if d["phase"] in (Phase.RETURNING.value, Phase.MISSION_COMPLETE.value):
                zone["target"] = _point3(d["home"]["x"], d["home"]["y"], -d["mission_altitude_m"] + 0.0)
            else:
                zone["target"] = dict(d["waypoint"])
        d["nfz"] = zone
    return apply


def _visibility(fast: bool):
    def apply(rng: random.Random, d: dict) -> None:
        bands = _ex().VISIBILITY_SPEED_LIMITS
        band = rng.randrange(len(bands))
        limit = bands[band][1]
        d["visibility_pct"] = low_visibility_reading(rng, band)
        if fast:
            d["ground_speed_ms"] = grid(rng, limit + THRESHOLD_GAP, MAX_FAST_SPEED_MS)
        else:
            d["ground_speed_ms"] = min(d["ground_speed_ms"], float(rng.randint(1, int(limit))))
            d["cruise_speed_ms"] = min(d["cruise_speed_ms"], float(rng.randint(1, int(limit))))
    return apply


def low_visibility_reading(rng: random.Random, band: int) -> float:
    """A visibility reading inside speed band `band` (an index into expert.VISIBILITY_SPEED_LIMITS)."""
    bands = _ex().VISIBILITY_SPEED_LIMITS
    lo = bands[band - 1][0] if band else MIN_FOG_VISIBILITY_PCT
    return reading_below(rng, bands[band][0], lo)


def _event(kind: EventKind):
    def apply(rng: random.Random, d: dict) -> None:
        if kind is EventKind.OPERATOR_NOTE:
            d["event"] = {"kind": kind.value, "text": rng.choice(NOTES)}
            return
        x, y = city_point(rng)
        ev: dict = {"kind": kind.value, "location": {"x": x, "y": y}}
        if kind is EventKind.DETECTION:
            ev["what"] = rng.choice(DETECTIONS)
        else:
            radius = None
            if kind is EventKind.OPERATOR_MONITOR and rng.random() < 0.5:
                radius = float(rng.randint(5, 40))
                ev["radius_m"] = radius
            ev["text"] = operator_text(rng, kind, x, y, radius)
        d["event"] = ev
    return apply


def _break_formation(rng: random.Random, d: dict) -> None:
    if d["formation"] is None:
        d["formation"] = _plan(rng)
    d["formation_intact"] = False


def _ensure_formation(rng: random.Random, d: dict) -> None:
    if d["formation"] is None:
        d["formation"] = _plan(rng)


def _nothing(rng: random.Random, d: dict) -> None:
    return None


_FLYING = (Phase.TRANSIT, Phase.SURVEY, Phase.FORMATION_CHANGE, Phase.RETURNING, Phase.MISSION_COMPLETE)
_MOVING = (Phase.TRANSIT, Phase.RETURNING, Phase.MISSION_COMPLETE)


@dataclass(frozen=True)
class _Scenario:
    """A way to reach one rule of the expert: phases it happens in, fields it owns, how to set it up."""

    weight: float
    rule: str
    phases: Sequence[Phase]
    owns: set[str]  # fields competing factors must leave alone (they carry the deciding trigger)
    apply: Callable[[random.Random, dict], None]


# Weights: each command type totals 1.0 (the Land, Return to home, Detour, Inspect and Form weights
# are split over their sub-scenarios), so the command types come out balanced.
SCENARIOS: dict[str, _Scenario] = {
    "land_critical": _Scenario(0.5, "critical_battery", AIRBORNE_PHASES, {"battery"}, _set(battery_pct=_critical)),
    "land_home": _Scenario(0.35, "at_home", [Phase.AT_HOME], set(), _nothing),
    "stand_down": _Scenario(0.15, "stand_down", [Phase.ON_GROUND], {"battery", "link"},
                            lambda rng, d: d.update({"battery_pct": _low_battery(rng)} if rng.random() < 0.6
                                                    else {"link_pct": _lost_link(rng)})),
    "takeoff": _Scenario(1.0, "takeoff", [Phase.ON_GROUND], set(), _nothing),
    "rth_battery": _Scenario(0.3, "low_battery", _FLYING, {"battery"}, _set(battery_pct=_low_battery)),
    "rth_link": _Scenario(0.25, "lost_link", _FLYING, {"link"}, _set(link_pct=_lost_link)),
    "rth_phase": _Scenario(0.45, "mission_end", [Phase.RETURNING, Phase.MISSION_COMPLETE], set(), _nothing),
    "climb": _Scenario(1.0, "climb", _MOVING, {"obstacle", "position"}, _obstacle(ObstacleKind.BUILDING, True)),
    "detour_building": _Scenario(0.3, "detour", _MOVING, {"obstacle", "position"},
                                 _obstacle(ObstacleKind.BUILDING, False)),
    "detour_vehicle": _Scenario(0.35, "detour", _MOVING, {"obstacle", "position"},
                                _obstacle(ObstacleKind.GROUND_VEHICLE)),
    "detour_aircraft": _Scenario(0.35, "detour", _MOVING, {"obstacle", "position"},
                                 _obstacle(ObstacleKind.CROSSING_AIRCRAFT)),
    "reroute": _Scenario(1.0, "reroute", [Phase.TRANSIT] * 3 + list(_MOVING[1:]), {"nfz"}, _nfz(True)),
    "slow": _Scenario(1.0, "slow", [Phase.TRANSIT, Phase.RETURNING], {"visibility", "ground_speed"},
                      _visibility(fast=True)),
    "inspect_detection": _Scenario(0.5, "inspect", _FLYING, {"event"}, _event(EventKind.DETECTION)),
    "inspect_operator": _Scenario(0.5, "inspect", _FLYING, {"event"}, _event(EventKind.OPERATOR_INSPECT)),
    "orbit": _Scenario(1.0, "orbit", _FLYING, {"event"}, _event(EventKind.OPERATOR_MONITOR)),
    "form_broken": _Scenario(0.5, "formation", [Phase.TRANSIT, Phase.SURVEY], {"formation"}, _break_formation),
    "form_change": _Scenario(0.5, "formation", [Phase.FORMATION_CHANGE], {"formation"}, _ensure_formation),
    "hold": _Scenario(1.0, "hold", [Phase.SURVEY], set(), _nothing),
    "move": _Scenario(1.0, "move", [Phase.TRANSIT], set(), _nothing),
}

# Rank of each rule in the expert's priority list: a lower-priority trigger (higher rank) added to a
# state cannot change its decision, so only those are tried as "competing" triggers.
_AIR = set(AIRBORNE_PHASES) - {Phase.AT_HOME}
# (fields it changes, phases it may happen in, rank of the rule it triggers (0: none), mutation)
_COMPETING = [
    ({"battery"}, set(Phase), 0, lambda rng, d: d.update(battery_pct=_near(_ex().LOW_BATTERY_PCT)(rng))),
    ({"link"}, set(Phase), 0, lambda rng, d: d.update(link_pct=_near(_ex().LOST_LINK_PCT)(rng))),
    ({"obstacle"}, _AIR, 0, lambda rng, d: _obstacle(rng.choice(list(ObstacleKind)), near=False)(rng, d)),
    ({"nfz"}, set(Phase), 0, _nfz(False)),
    ({"visibility", "ground_speed"}, set(Phase), 0, _visibility(fast=False)),
    ({"event"}, set(Phase), 0, _event(EventKind.OPERATOR_NOTE)),
    ({"wind"}, set(Phase), 0, lambda rng, d: d.update(gust_ms=d["wind_speed_ms"] + grid(rng, 6, 15))),
    ({"moving"}, set(Phase), 0, lambda rng, d: d.update(moving_obstacles=rng.randint(3, 12))),
]
_TRIGGERS = [
    ({"battery"}, set(Phase), 1, _set(battery_pct=_critical)),
    ({"battery"}, set(Phase), 4, _set(battery_pct=_low_battery)),
    ({"link"}, set(Phase), 5, _set(link_pct=_lost_link)),
    ({"obstacle", "position"}, _AIR, 6, lambda rng, d: _obstacle(rng.choice(list(ObstacleKind)))(rng, d)),
    ({"nfz"}, set(Phase), 7, _nfz(True)),
    ({"visibility", "ground_speed"}, _AIR, 8, _visibility(fast=True)),
    ({"event"}, set(Phase), 9, _event(EventKind.DETECTION)),
    ({"event"}, set(Phase), 9, _event(EventKind.OPERATOR_INSPECT)),
    ({"event"}, set(Phase), 9, _event(EventKind.OPERATOR_MONITOR)),
    ({"formation"}, set(Phase), 10, _break_formation),
]


def _perturb(rng: random.Random, d: dict, scenario: _Scenario, pool: list, count: int) -> dict:
    """Apply up to `count` mutations from `pool` that leave the deciding rule unchanged."""
    decide = _ex().decide
    phase = Phase(d["phase"])
    rank = RULE_RANK[scenario.rule]
    options = [p for p in pool if not (p[0] & scenario.owns) and phase in p[1] and (p[2] == 0 or p[2] > rank)]
    rng.shuffle(options)
    done = 0
    for _, _, _, mutate in options:
        if done >= count:
            break
        trial = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
        mutate(rng, trial)
        try:
            state = MissionState.model_validate(trial)
        except ValueError:
            continue
        if decide(state).rule == scenario.rule:
            d, done = trial, done + 1
    return d


def sample_state(rng: random.Random, level: int, scenario: str | None = None) -> MissionState:
    """A valid state of curriculum `level` (1..3); `scenario` (a SCENARIOS key) picks the deciding rule.

    Level 1: the deciding factor alone on a nominal state.  Level 2: plus one or two competing
    nominal values near a threshold and maybe one lower-priority trigger.  Level 3: several of both.
    """
    if level not in LEVELS:
        raise ValueError(f"level must be one of {LEVELS}")
    if scenario is None:
        names = list(SCENARIOS)
        scenario = rng.choices(names, weights=[SCENARIOS[n].weight for n in names])[0]
    spec = SCENARIOS[scenario]
    d = _base(rng, rng.choice(spec.phases))
    spec.apply(rng, d)
    (soft_lo, soft_hi), (hard_lo, hard_hi) = LEVEL_PERTURBATIONS[level]
    if soft_hi:
        d = _perturb(rng, d, spec, _COMPETING, rng.randint(soft_lo, soft_hi))
    if hard_hi:
        d = _perturb(rng, d, spec, _TRIGGERS, rng.randint(hard_lo, hard_hi))
    state = MissionState.model_validate(d)
    rule = _ex().decide(state).rule
    if rule != spec.rule:  # a bug in a scenario, not bad luck: scenarios are built to trigger their rule
        raise AssertionError(f"scenario {scenario} produced rule {rule}")
    return state
