"""Counterfactual twins: a mission state moved across one of the expert's thresholds, then relabelled.

Why: most of the command model's errors are comparisons of one caption number with a threshold
(ground speed against the visibility band's limit, link against LOST_LINK_PCT, battery against its two
thresholds, roof + CLIMB_MARGIN_M against the ceiling).  In the generator's output the two sides of a
comparison come from different scenarios, with different phases and neighbours, so a model can learn a
shortcut instead ("returning in low visibility -> Reduce speed", which is right ten times out of eleven
there).  A twin keeps everything but the one reading, so the reading is the only thing that explains
the other command: a minimal pair, as in counterfactual data augmentation.

Moved readings use the generator's own sampling rules and bounds (`scenarios.dataset.sampler`): percent readings on
the caption grid up to their threshold, speeds and heights THRESHOLD_GAP clear of theirs.  A twin is
kept only when it is a valid state and the expert's rule for it differs from the source's (for
COMMAND_FLIPS, its command).  Two flips move the other number of a comparison: the ceiling a roof is
compared with, and the visibility band whose limit names the Reduce speed command's speed.  Three leave the
generator's grid on purpose: speed_edge (a speed above its band's limit goes to the limit itself or to a near
standstill, the two slow-side speeds the generator does not draw), roof_digits (a 1x m roof becomes a 1x0..1x9 m
one, or back, past the generator's tallest roof if need be) and the percent digits flips (a 2x % visibility becomes
2.x %, under MIN_FOG_VISIBILITY_PCT).
"""

from __future__ import annotations

import random
from collections.abc import Callable

from scenarios.dataset.sampler import (
    CEILINGS,
    MAX_FAST_SPEED_MS,
    MAX_ROOF_OVER_LIMIT_M,
    MIN_BUILDING_M,
    NEAR_THRESHOLD_BAND,
    THRESHOLD_GAP,
    grid,
    low_visibility_reading,
    reading_above,
    reading_below,
)
from uav_node.language import expert
from uav_node.language.mission_state import MissionState, ObstacleKind, Phase

_GROUNDED = (Phase.ON_GROUND, Phase.AT_HOME)


def _ground_speed(rng: random.Random, d: dict) -> bool:
    """Low visibility: a speed above the band's limit goes under it, and the other way round."""
    limit = expert.visibility_speed_limit(d["visibility_pct"])
    if limit is None or Phase(d["phase"]) in _GROUNDED:
        return False
    if d["ground_speed_ms"] > limit:
        d["ground_speed_ms"] = float(rng.randint(1, int(limit)))
        d["cruise_speed_ms"] = min(d["cruise_speed_ms"], float(rng.randint(1, int(limit))))
    else:
        d["ground_speed_ms"] = grid(rng, limit + THRESHOLD_GAP, MAX_FAST_SPEED_MS)
    return True


# speed_edge: the share of twins slowed to exactly the band's limit; the others go to a near standstill, at most
# STANDSTILL_MS.  Why these two: they are what a UAV reports after it obeyed "Reduce speed" (it flies at the
# limit) or while it waits (right of way, hovering), and the generator draws neither on the slow side: its
# under-limit speeds are whole 1..limit m/s behind a min() (mission_state._visibility), so the limit itself is
# rare, and transit and return speeds are at least 0.5 m/s.  Stages 20 and 21 answered Reduce speed to every
# returning caption at 0, 0.1, 0.5 and 4 m/s under a 4 m/s limit (scripts/model/probe_return.py).
SPEED_EDGE_AT_LIMIT_SHARE = 0.5
STANDSTILL_MS = 1.0


def _speed_edge(rng: random.Random, d: dict) -> bool:
    """Too fast in low visibility: slowed to the band's limit exactly, or to nearly a standstill."""
    limit = expert.visibility_speed_limit(d["visibility_pct"])
    if limit is None or Phase(d["phase"]) in _GROUNDED or d["ground_speed_ms"] <= limit:
        return False
    d["ground_speed_ms"] = limit if rng.random() < SPEED_EDGE_AT_LIMIT_SHARE else grid(rng, 0.0, STANDSTILL_MS)
    d["cruise_speed_ms"] = min(d["cruise_speed_ms"], limit)
    return True


def _visibility(rng: random.Random, d: dict) -> bool:
    """Visibility across LOW_VISIBILITY_PCT, or across the boundary of its speed band."""
    bands = expert.VISIBILITY_SPEED_LIMITS
    vis = d["visibility_pct"]
    if vis >= expert.LOW_VISIBILITY_PCT:
        d["visibility_pct"] = low_visibility_reading(rng, rng.randrange(len(bands)))
        return True
    if rng.random() < 0.5:
        d["visibility_pct"] = reading_above(rng, expert.LOW_VISIBILITY_PCT,
                                            expert.LOW_VISIBILITY_PCT + NEAR_THRESHOLD_BAND)
        return True
    band = next(i for i, (upper, _) in enumerate(bands) if vis < upper)
    other = band + (1 if band == 0 or (band < len(bands) - 1 and rng.random() < 0.5) else -1)
    d["visibility_pct"] = low_visibility_reading(rng, other)
    return True


def _battery(rng: random.Random, d: dict) -> bool:
    """Battery across CRITICAL_BATTERY_PCT or LOW_BATTERY_PCT, whichever side it is on."""
    crit, low = expert.CRITICAL_BATTERY_PCT, expert.LOW_BATTERY_PCT
    bat = d["battery_pct"]
    if bat < crit:
        d["battery_pct"] = reading_above(rng, crit, low - 0.1)
    elif bat < low:
        d["battery_pct"] = (reading_below(rng, crit, 2.0) if rng.random() < 0.5
                            else reading_above(rng, low, low + NEAR_THRESHOLD_BAND))
    else:
        d["battery_pct"] = reading_above(rng, crit, low - 0.1)
    return True


def _link(rng: random.Random, d: dict) -> bool:
    """Link quality across LOST_LINK_PCT."""
    lost = expert.LOST_LINK_PCT
    if d["link_pct"] < lost:
        d["link_pct"] = reading_above(rng, lost, lost + NEAR_THRESHOLD_BAND)
    else:
        d["link_pct"] = reading_below(rng, lost, 1.0)
    return True


def _building_ahead(d: dict) -> dict | None:
    """The state's obstacle when it is a building (the roof flips' only source), else None."""
    obs = d.get("obstacle")
    return obs if obs is not None and obs["kind"] == ObstacleKind.BUILDING.value else None


def _roof(rng: random.Random, d: dict) -> bool:
    """A building ahead: a roof a climb clears (height + CLIMB_MARGIN_M <= ceiling) becomes one it does not."""
    obs = _building_ahead(d)
    if obs is None:
        return False
    limit = d["ceiling_m"] - expert.CLIMB_MARGIN_M
    if obs["height_m"] <= limit:
        height = float(rng.randint(int(limit + THRESHOLD_GAP), int(limit) + MAX_ROOF_OVER_LIMIT_M))
    elif limit - THRESHOLD_GAP >= MIN_BUILDING_M:
        height = float(rng.randint(MIN_BUILDING_M, int(limit - THRESHOLD_GAP)))
    else:
        return False
    d["obstacle"] = {**obs, "height_m": height}
    return True


# A roof of 1x m and one of 1x0..1x9 m differ by one trailing digit in the caption (stage 24 said Detour to 12..19 m
# roofs, stage 22 Climb to 148 m ones): the only three-digit roofs the generator draws start with a 1.
PREFIX_DIGIT = 1


def _roof_digits(rng: random.Random, d: dict) -> bool:
    """A building ahead: a 1x m roof a climb clears becomes a 1x0..1x9 m one it does not, or back (a digit fewer).

    It may leave the generator's MAX_ROOF_OVER_LIMIT_M on purpose (a 13 m roof under a 60 m ceiling becomes a
    130..139 m one): what the pair shows is the trailing digit, not the distance to the limit.
    """
    obs = _building_ahead(d)
    if obs is None or obs["height_m"] != int(obs["height_m"]):
        return False
    height, limit = int(obs["height_m"]), d["ceiling_m"] - expert.CLIMB_MARGIN_M
    if 10 * PREFIX_DIGIT <= height < 10 * (PREFIX_DIGIT + 1) and height <= limit:
        options = [10 * height + k for k in range(10) if 10 * height + k >= limit + THRESHOLD_GAP]
    elif 100 * PREFIX_DIGIT <= height < 100 * (PREFIX_DIGIT + 1) and height > limit:
        options = [height // 10] if MIN_BUILDING_M <= height // 10 <= limit - THRESHOLD_GAP else []
    else:
        return False
    if not options:
        return False
    d["obstacle"] = {**obs, "height_m": float(rng.choice(options))}
    return True


def _roof_near(rng: random.Random, d: dict) -> bool:
    """A building ahead: its roof moved just across the climb limit, within NEAR_THRESHOLD_BAND of it.

    Why: the roof flip draws the other side over the generator's whole range, and stage 24's errors sat near the
    limit (Detour to 92..107 m roofs under a 120 m ceiling, a climb limit of 110 m).
    """
    obs = _building_ahead(d)
    if obs is None:
        return False
    limit = d["ceiling_m"] - expert.CLIMB_MARGIN_M
    if obs["height_m"] <= limit:
        low, high = limit + THRESHOLD_GAP, limit + NEAR_THRESHOLD_BAND
    else:
        low, high = max(MIN_BUILDING_M, limit - NEAR_THRESHOLD_BAND), limit - THRESHOLD_GAP
    if low > high:
        return False
    d["obstacle"] = {**obs, "height_m": float(rng.randint(int(low), int(high)))}
    return True


def _ceiling(rng: random.Random, d: dict) -> bool:
    """A building ahead: the same roof under another of the generator's ceilings, on the other side of the climb.

    Why: roof twins alone let a model learn "a tall roof -> Detour" without reading the ceiling (stage 13 said
    Detour to 15 of 29 climbs under a 120 m ceiling over 70..100 m roofs).  Here only the ceiling explains it.
    The new ceiling keeps the generator's bounds (THRESHOLD_GAP from the climb, at most MAX_ROOF_OVER_LIMIT_M
    over it) and stays above the mission altitude, the waypoint and the UAV.
    """
    obs = _building_ahead(d)
    if obs is None:
        return False
    height, margin = obs["height_m"], expert.CLIMB_MARGIN_M
    climbs = height + margin <= d["ceiling_m"]
    floor = max(d["mission_altitude_m"], -d["waypoint"]["z"], -d["position"]["z"])

    def other_side(ceiling: float) -> bool:
        limit = ceiling - margin
        if climbs:
            return limit + THRESHOLD_GAP <= height <= limit + MAX_ROOF_OVER_LIMIT_M
        return height <= limit - THRESHOLD_GAP

    options = [float(c) for c in CEILINGS if c >= floor and other_side(float(c))]
    if not options:
        return False
    d["ceiling_m"] = rng.choice(options)
    return True


def _speed_band(rng: random.Random, d: dict) -> bool:
    """Too fast in low visibility: visibility moved to another band, so Reduce speed names another speed.

    The rule usually stays "slow"; only the commanded speed changes (see COMMAND_FLIPS).  Why: stage 13 copied
    the visibility figure into the speed ("visibility 4 %" -> "Reduce speed to 4 m/s") instead of its band's.
    """
    bands = expert.VISIBILITY_SPEED_LIMITS
    limit = expert.visibility_speed_limit(d["visibility_pct"])
    if Phase(d["phase"]) in _GROUNDED or limit is None or d["ground_speed_ms"] <= limit:
        return False
    band = next(i for i, (upper, _) in enumerate(bands) if d["visibility_pct"] < upper)
    others = [i for i in range(len(bands)) if i != band and bands[i][1] < d["ground_speed_ms"]]
    if not others:
        return False
    d["visibility_pct"] = low_visibility_reading(rng, rng.choice(others))
    return True


# A percent reading of one whole digit and one of two whole digits starting with it ("4 %" and "40..49 %") differ
# by one trailing digit token in the caption.  30 of stage 28's 127 test errors sit at such a one-digit reading, as if
# it had read a two-digit one: 15 Reduce speed to 3 or 4 m/s at 3..4 % visibility (band limit 2 m/s), 9 no return at
# a 1..9 % link, 6 no landing at a 2..6 % battery.  A digits twin inserts or drops the second whole digit and keeps
# the tenths, so the pair differs only there.
PERCENT_DIGIT_FIELDS = {"visibility_digits": "visibility_pct", "link_digits": "link_pct",
                        "battery_digits": "battery_pct"}


def _percent_digits(field: str) -> Callable[[random.Random, dict], bool]:
    def flip(rng: random.Random, d: dict) -> bool:
        value = d[field]
        whole, tenths = int(value), round((value - int(value)) * 10)
        if 1 <= whole <= 9:
            whole = 10 * whole + rng.randrange(10)
        elif 10 <= whole <= 99:
            whole //= 10
        else:
            return False
        d[field] = whole + tenths / 10 + 0.0
        return True

    flip.__doc__ = f"{field}: a one-digit reading gets a second whole digit (4 -> 40..49), or a two-digit one loses it."
    return flip


# The thresholded readings a twin may move, by name.
FLIPS: dict[str, Callable[[random.Random, dict], bool]] = {
    "ground_speed": _ground_speed, "visibility": _visibility, "battery": _battery, "link": _link, "roof": _roof,
    "ceiling": _ceiling, "speed_band": _speed_band, "speed_edge": _speed_edge, "roof_digits": _roof_digits,
    "roof_near": _roof_near, **{name: _percent_digits(field) for name, field in PERCENT_DIGIT_FIELDS.items()},
}
# Flips kept when, and only when, the expert's command changes, under the same rule or not (a twin of any other flip
# must change the rule).  A digits twin of a Reduce speed row may keep the rule and change only the speed (3 % ->
# 30..34 %: 2 -> 3 m/s), and one that changes the rule but not the command (Land on the ground for a lost link ->
# Land for a critical battery) shows nothing about the digits.
COMMAND_FLIPS = frozenset({"speed_band", *PERCENT_DIGIT_FIELDS})


def twin(state: MissionState, flip: str, rng: random.Random) -> MissionState | None:
    """`state` with the reading `flip` (a FLIPS key) moved across its threshold, or None.

    None when the reading has no threshold to cross in this state, the moved state is not valid, or the
    expert still applies the same rule to it (the reading did not matter there; for COMMAND_FLIPS, when it
    gives the same command).
    """
    d = state.model_dump(mode="json")
    if not FLIPS[flip](rng, d):
        return None
    try:
        moved = MissionState.model_validate(d)
    except ValueError:
        return None
    before, after = expert.decide(state), expert.decide(moved)
    if flip in COMMAND_FLIPS:
        return moved if after.command != before.command else None
    return moved if after.rule != before.rule else None
