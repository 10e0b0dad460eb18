"""Counterfactual twins: one reading moved across its threshold, nothing else changed, relabelled by the expert."""

from __future__ import annotations

import json
import random

import pytest

from scenarios.dataset.counterfactual import COMMAND_FLIPS, FLIPS, PERCENT_DIGIT_FIELDS, STANDSTILL_MS, twin
from scenarios.dataset.generator import write_dataset
from scenarios.dataset.sampler import (
    CEILINGS,
    MAX_ROOF_OVER_LIMIT_M,
    NEAR_THRESHOLD_BAND,
    THRESHOLD_GAP,
    sample_state,
)
from tests.harness.scripts import load_script
from uav_node.language import expert
from uav_node.language.commands import render, to_json
from uav_node.language.mission_state import MissionState, ObstacleKind, Phase

# The MissionState fields each flip may change.
CHANGED_FIELDS = {"ground_speed": {"ground_speed_ms", "cruise_speed_ms"}, "visibility": {"visibility_pct"},
                  "battery": {"battery_pct"}, "link": {"link_pct"}, "roof": {"obstacle"}, "ceiling": {"ceiling_m"},
                  "speed_band": {"visibility_pct"}, "speed_edge": {"ground_speed_ms", "cruise_speed_ms"},
                  "roof_digits": {"obstacle"}, "roof_near": {"obstacle"}, "visibility_digits": {"visibility_pct"},
                  "link_digits": {"link_pct"}, "battery_digits": {"battery_pct"}}
# The reading each flip moves, to check it is moved both up and down across its threshold.
READING = {"ground_speed": lambda s: s.ground_speed_ms, "visibility": lambda s: s.visibility_pct,
           "battery": lambda s: s.battery_pct, "link": lambda s: s.link_pct, "roof": lambda s: s.obstacle.height_m,
           "ceiling": lambda s: s.ceiling_m, "speed_band": lambda s: s.visibility_pct,
           "speed_edge": lambda s: s.ground_speed_ms, "roof_digits": lambda s: s.obstacle.height_m,
           "roof_near": lambda s: s.obstacle.height_m, "visibility_digits": lambda s: s.visibility_pct,
           "link_digits": lambda s: s.link_pct, "battery_digits": lambda s: s.battery_pct}
ONE_WAY_FLIPS = {"speed_edge": False}  # flips that move their reading one way only: up (True) or down (False)
RARE_FLIPS = {"roof_digits": 1800}  # states to draw for flips with few sources (a 1x m or 1xx m roof), not 600


def _states(n: int) -> list[MissionState]:
    rng = random.Random("test-counterfactual")
    return [sample_state(rng, rng.choice((1, 2, 3))) for _ in range(n)]


def _band(value: float, thresholds: tuple[float, ...]) -> int:
    return sum(value >= t for t in thresholds)


def _crossed(flip: str, a: MissionState, b: MissionState) -> bool:
    """Whether the flipped reading lies on the other side of (one of) its thresholds in b."""
    if flip in ("ground_speed", "speed_edge"):
        limit = expert.visibility_speed_limit(a.visibility_pct)
        return (a.ground_speed_ms > limit) != (b.ground_speed_ms > limit)
    if flip in ("visibility", "speed_band", "visibility_digits"):
        bands = tuple(upper for upper, _ in expert.VISIBILITY_SPEED_LIMITS)
        return _band(a.visibility_pct, bands) != _band(b.visibility_pct, bands)
    if flip in ("battery", "battery_digits"):
        bands = (expert.CRITICAL_BATTERY_PCT, expert.LOW_BATTERY_PCT)
        return _band(a.battery_pct, bands) != _band(b.battery_pct, bands)
    if flip in ("link", "link_digits"):
        return (a.link_pct < expert.LOST_LINK_PCT) != (b.link_pct < expert.LOST_LINK_PCT)
    climbable = [s.obstacle.height_m + expert.CLIMB_MARGIN_M <= s.ceiling_m for s in (a, b)]
    return climbable[0] != climbable[1]


@pytest.mark.parametrize("flip", sorted(FLIPS))
def test_a_twin_moves_only_its_reading_across_the_threshold_and_changes_the_rule(flip):
    rng = random.Random(f"twins-{flip}")
    made = 0
    directions = set()
    n = RARE_FLIPS.get(flip, 600)
    for state in _states(n):
        moved = twin(state, flip, rng)
        if moved is None:
            continue
        made += 1
        directions.add(READING[flip](moved) > READING[flip](state))
        before, after = state.model_dump(), moved.model_dump()
        changed = {k for k in before if before[k] != after[k]}
        assert changed and changed <= CHANGED_FIELDS[flip], (flip, changed)
        assert _crossed(flip, state, moved)
        if flip in COMMAND_FLIPS:
            assert expert.decide(moved).command != expert.decide(state).command
        else:
            assert expert.decide(moved).rule != expert.decide(state).rule
        if flip == "speed_band":  # still too fast for the new band: the same rule at another speed
            assert expert.decide(state).rule == "slow"
        if flip == "ceiling":
            assert moved.ceiling_m in CEILINGS and moved.ceiling_m >= moved.mission_altitude_m
            assert moved.ceiling_m >= max(moved.altitude_m, -moved.waypoint.z)
            limit = moved.ceiling_m - expert.CLIMB_MARGIN_M
            assert abs(moved.obstacle.height_m - limit) >= THRESHOLD_GAP
            assert moved.obstacle.height_m <= limit + MAX_ROOF_OVER_LIMIT_M
        if flip == "speed_edge":  # at the limit itself or a near standstill, never between
            limit = expert.visibility_speed_limit(moved.visibility_pct)
            assert moved.ground_speed_ms == limit or moved.ground_speed_ms <= STANDSTILL_MS
            assert moved.cruise_speed_ms <= limit
        if flip in ("roof", "roof_digits", "roof_near"):
            assert {k for k in before["obstacle"] if before["obstacle"][k] != after["obstacle"][k]} == {"height_m"}
        if flip == "roof_digits":  # one trailing digit more or fewer: 13 m <-> 130..139 m
            short, long = sorted((int(state.obstacle.height_m), int(moved.obstacle.height_m)))
            assert 10 <= short <= 19 and long // 10 == short
        if flip in PERCENT_DIGIT_FIELDS:  # the second whole digit inserted or dropped, the tenths kept: 4.5 <-> 45.5
            short, long = sorted((READING[flip](state), READING[flip](moved)))
            assert 1 <= short < 10 <= long < 100 and int(long) // 10 == int(short)
            assert round(short % 1, 1) == round(long % 1, 1)
        if flip == "roof_near":
            limit = moved.ceiling_m - expert.CLIMB_MARGIN_M
            assert THRESHOLD_GAP <= abs(moved.obstacle.height_m - limit) <= NEAR_THRESHOLD_BAND
    assert made >= 15, f"only {made} twins for {flip} in {n} states"
    if flip in ONE_WAY_FLIPS:
        assert directions == {ONE_WAY_FLIPS[flip]}, f"{flip} was moved the wrong way"
    else:
        assert directions == {True, False}, f"{flip} was only moved one way"


def _returning_in_fog(speed: float) -> MissionState:
    rng = random.Random("fog")
    while True:
        s = sample_state(rng, 1, "rth_phase")
        if s.phase is Phase.RETURNING:
            break
    return s.model_copy(update={"visibility_pct": 40.0, "ground_speed_ms": speed})


def test_the_returning_pair_the_model_confused_is_reduce_speed_one_side_and_return_the_other():
    fast = _returning_in_fog(9.0)
    assert expert.decide(fast).rule == "slow"
    slow = twin(fast, "ground_speed", random.Random(1))
    assert slow is not None and slow.ground_speed_ms <= 4.0
    assert expert.decide(slow).rule == "mission_end"
    back = twin(slow, "ground_speed", random.Random(2))
    assert back is not None and back.ground_speed_ms >= 4.0 + 2.0 and expert.decide(back).rule == "slow"


def test_a_speed_edge_twin_of_a_fast_return_goes_home_at_the_limit_or_from_a_standstill():
    fast = _returning_in_fog(9.0)
    speeds = set()
    for i in range(40):
        slow = twin(fast, "speed_edge", random.Random(i))
        assert slow is not None and expert.decide(slow).rule == "mission_end"
        speeds.add(slow.ground_speed_ms)
    assert 4.0 in speeds and any(s < 1.0 for s in speeds) and max(speeds) == 4.0
    assert twin(_returning_in_fog(3.0), "speed_edge", random.Random(0)) is None  # already under the limit


def test_no_twin_where_the_reading_has_no_threshold_or_does_not_matter():
    rng = random.Random(3)
    clear = _returning_in_fog(2.0).model_copy(update={"visibility_pct": 90.0})
    assert twin(clear, "ground_speed", rng) is None  # good visibility: speed is compared with nothing
    assert twin(clear, "roof", rng) is None  # no obstacle
    landed = clear.model_copy(update={"battery_pct": 5.0})
    assert expert.decide(landed).rule == "critical_battery"
    assert twin(landed, "link", rng) is None  # critical battery outranks the link: the rule stays the same


def test_twins_are_reproducible_for_a_seeded_generator():
    states = _states(80)
    runs = [[twin(s, f, random.Random(f"{i}-{f}")) for i, s in enumerate(states) for f in FLIPS] for _ in range(2)]
    assert runs[0] == runs[1]
    assert any(t is not None and t.obstacle is not None and t.obstacle.kind is ObstacleKind.BUILDING
               for t in runs[0])


def _sft_mix():
    return load_script("sft_mix")


@pytest.mark.parametrize("mix", ["TWINS", "TWINS2", "TWINS3", "TWINS4", "TWINS5"])
def test_the_twins_mix_pairs_rows_with_labelled_twins_and_leaves_out_held_out_captions(tmp_path, mix):
    for seed, name in ((0, "seed0"), (5, "seed5"), (6, "seed6")):
        write_dataset(tmp_path / name, n=400, seed=seed, heldout=50 if seed == 0 else 0)
    sft_mix = _sft_mix()
    rows = sft_mix.twins(tmp_path / "seed0", [tmp_path / "seed5", tmp_path / "seed6"], getattr(sft_mix, mix))
    held = {json.loads(line)["caption"] for s in ("val", "test", "heldout")
            for line in (tmp_path / "seed0" / f"{s}.jsonl").read_text().splitlines()}
    sources = {r["caption"]: r for s in ("seed5", "seed6")
               for r in map(json.loads, (tmp_path / s / "train.jsonl").read_text().splitlines())}
    made = [r for r in rows if r["id"].startswith("t")]
    assert made and len(made) < len(rows)
    for r in rows:
        assert r["caption"] not in held
        state = MissionState.model_validate(r["state"])
        assert r["command"] == render(expert.decide(state).command)
        assert r["command_json"] == to_json(expert.decide(state).command)
        if not r["id"].startswith("t"):
            assert sources[r["caption"]] == r
    assert all(r["caption"] not in sources for r in made)  # captioned afresh
    assert len(made) <= len(rows) - len(made)  # each twin comes with its source row


def test_a_ceiling_twin_keeps_the_roof_and_a_speed_band_twin_keeps_the_speed():
    """The two twins that move the other number of a comparison: the ceiling, and the visibility band's limit."""
    rng = random.Random("ceiling-band")
    base = _returning_in_fog(9.0)
    roof = {"kind": ObstacleKind.BUILDING.value, "distance_m": 15.0, "height_m": 95.0, "clear_side": "left"}
    tall = MissionState.model_validate({**base.model_dump(mode="json"), "visibility_pct": 90.0, "ceiling_m": 120.0,
                                        "mission_altitude_m": 30.0, "position": {"x": 10.0, "y": 10.0, "z": -30.0},
                                        "waypoint": {"x": 50.0, "y": 50.0, "z": -30.0}, "obstacle": roof})
    assert expert.decide(tall).rule == "climb"
    lower = twin(tall, "ceiling", rng)
    assert lower is not None and lower.ceiling_m in (60.0, 80.0, 100.0) and lower.obstacle == tall.obstacle
    assert expert.decide(lower).rule == "detour"
    assert twin(lower, "ceiling", rng).ceiling_m == 120.0  # the one ceiling 95 m + 10 m clears
    moved = twin(base, "speed_band", rng)  # 40 % visibility -> 4 m/s; another band says 2 or 3 m/s
    assert moved is not None and moved.ground_speed_ms == base.ground_speed_ms
    assert expert.decide(moved).rule == "slow"
    assert expert.decide(moved).command.speed_ms in (2.0, 3.0)
    assert twin(base.model_copy(update={"ground_speed_ms": 3.5}), "speed_band", rng) is None  # not too fast here
