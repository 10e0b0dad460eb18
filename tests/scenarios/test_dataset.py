"""The synthetic dataset: reproducible, disjoint, labelled by the expert, and learnable from the caption."""

from __future__ import annotations

import json
import random
import re

import pytest
from pydantic import ValidationError

from scenarios.dataset import generator as ds
from scenarios.dataset.sampler import LEVELS, SCENARIOS, sample_state
from uav_node.language import captions as cap
from uav_node.language import commands as c
from uav_node.language import expert as ex
from uav_node.language.mission_state import MissionState

N = 500


@pytest.fixture(scope="module")
def pool() -> list[dict]:
    return ds.generate(N, seed=0)


@pytest.fixture(scope="module")
def heldout() -> list[dict]:
    return ds.generate_heldout(200, seed=0)


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> tuple:
    out = tmp_path_factory.mktemp("ds")
    manifest = ds.write_dataset(out, n=600, seed=3, heldout=50)
    return out, manifest


# --- reproducibility and splits -------------------------------------------------------------------

def test_same_seed_same_samples_other_seed_differs(pool):
    assert ds.generate(N, seed=0) == pool
    other = ds.generate(N, seed=1)
    assert [s["caption"] for s in other] != [s["caption"] for s in pool]


def test_written_files_are_byte_identical_for_a_seed(written, tmp_path):
    out, _ = written
    ds.write_dataset(tmp_path, n=600, seed=3, heldout=50)
    for name in ("train.jsonl", "val.jsonl", "test.jsonl", "heldout.jsonl", "manifest.json"):
        assert (tmp_path / name).read_bytes() == (out / name).read_bytes(), name


def test_splits_are_disjoint_and_counted(written):
    out, manifest = written
    splits = {name: [json.loads(line) for line in (out / f"{name}.jsonl").open()]
              for name in ("train", "val", "test", "heldout")}
    assert {k: len(v) for k, v in splits.items()} == {"train": 480, "val": 60, "test": 60, "heldout": 50}
    assert manifest["counts"] == {k: len(v) for k, v in splits.items()}
    captions = {k: {s["caption"] for s in v} for k, v in splits.items()}
    names = list(captions)
    for i, a in enumerate(names):
        assert len(captions[a]) == len(splits[a])  # no duplicate inside a split either
        for b in names[i + 1:]:
            assert not captions[a] & captions[b], (a, b)
    ids = [s["id"] for v in splits.values() for s in v]
    assert len(ids) == len(set(ids))
    assert sum(manifest["pool"]["command_types"].values()) == 600
    assert set(manifest["pool"]["levels"]) == {"1", "2", "3"}


# --- labels -------------------------------------------------------------------------------------

def test_every_label_is_the_experts_canonical_command(pool, heldout):
    for s in pool + heldout:
        cmd = c.parse(s["command"])
        state = MissionState.model_validate(s["state"])
        assert s["command"] == c.render(ex.expert_command(state))
        assert c.from_json(s["command_json"]) == cmd
        assert set(s) == {"id", "level", "style", "caption", "command", "command_json", "state"}


def _appears(value: float, caption: str) -> bool:
    """`value` is in the caption as the command writes it, or with a trailing '.0'."""
    text = c.fmt(value)
    return re.search(rf"(?<![\d.\-]){re.escape(text)}(?:\.0)?(?!\d|\.\d)", caption) is not None


def _copied_numbers(cmd, state: MissionState) -> list[float]:
    """The caption numbers a command is made of: copied ones, or the inputs of a documented function."""
    if isinstance(cmd, c.TakeOff):
        return [cmd.altitude_m]
    if isinstance(cmd, (c.MoveTo, c.Reroute)):
        return [cmd.x, cmd.y, cmd.z] + ([cmd.speed_ms] if isinstance(cmd, c.MoveTo) else [])
    if isinstance(cmd, c.SetFormation):
        return [cmd.spacing_m, cmd.heading_deg]
    if isinstance(cmd, c.Hold):
        return [cmd.duration_s]
    if isinstance(cmd, c.Inspect):
        assert cmd.altitude_m == ex.INSPECT_ALTITUDE_M
        return [cmd.x, cmd.y]
    if isinstance(cmd, c.Orbit):
        assert cmd.altitude_m == ex.ORBIT_ALTITUDE_M
        radius = [cmd.radius_m] if state.event.radius_m is not None else []
        assert radius or cmd.radius_m == ex.DEFAULT_ORBIT_RADIUS_M
        return [cmd.x, cmd.y, *radius]
    if isinstance(cmd, c.Climb):
        return [cmd.altitude_m - ex.CLIMB_MARGIN_M]  # the building height
    if isinstance(cmd, c.Detour):
        assert cmd.clearance_m == ex.DETOUR_CLEARANCE_M[state.obstacle.kind]
        return []
    if isinstance(cmd, c.ReduceSpeed):
        assert cmd.speed_ms == ex.visibility_speed_limit(state.visibility_pct)
        return [state.visibility_pct]
    return []


def test_every_number_of_a_command_is_in_its_caption(pool, heldout):
    for s in pool + heldout:
        cmd = c.parse(s["command"])
        state = MissionState.model_validate(s["state"])
        for value in _copied_numbers(cmd, state):
            assert _appears(value, s["caption"]), (value, s["caption"], s["command"])
        if isinstance(cmd, c.Reroute):
            assert cmd.zone in s["caption"]
        if isinstance(cmd, c.SetFormation):
            assert re.search(rf"\b{cmd.shape.value}\b", s["caption"], re.IGNORECASE)
        if isinstance(cmd, c.Detour):
            assert re.search(rf"\b{cmd.side.value}\b", s["caption"], re.IGNORECASE)


# Values that make a factor nominal (or, for copied numbers, different): a field the caption leaves out
# may be replaced by these without changing the command, or the caption did not carry what the expert used.
_OTHER = {"battery_pct": 100.0, "link_pct": 100.0, "obstacle": None, "nfz": None, "visibility_pct": 100.0,
          "ground_speed_ms": 0.0, "event": None, "formation": None, "formation_intact": True,
          "cruise_speed_ms": 19.0, "mission_altitude_m": 111.0, "ceiling_m": 119.0, "survey_dwell_s": 599.0}


def test_the_caption_carries_everything_the_expert_used():
    for i in range(900):
        rng = random.Random(i)
        level = LEVELS[i % 3]
        fam = (*cap.TRAIN_FAMILIES, cap.HELDOUT_FAMILY)[i % 5]
        state = sample_state(rng, level)
        caption = cap.render_caption(state, fam, rng, level)
        update = {k: v for k, v in _OTHER.items() if k not in caption.fields}
        if "waypoint" not in caption.fields:
            update["waypoint"] = state.waypoint.model_copy(update={"x": 1.0, "y": 2.0, "z": -3.0})
        assert ex.expert_command(state.model_copy(update=update)) == ex.expert_command(state), caption.text


def test_every_family_and_level_appears_and_heldout_is_held_out(pool, heldout):
    assert {s["style"] for s in pool} == {f.name for f in cap.TRAIN_FAMILIES}
    assert cap.HELDOUT_FAMILY.name not in {f.name for f in cap.TRAIN_FAMILIES}
    assert {s["level"] for s in pool} == set(LEVELS)
    assert {s["style"] for s in heldout} == {cap.HELDOUT_FAMILY.name}
    assert {s["level"] for s in heldout} == set(LEVELS)


def test_command_types_are_balanced(pool):
    counts = {}
    for s in pool:
        counts[s["command_json"]["kind"]] = counts.get(s["command_json"]["kind"], 0) + 1
    assert len(counts) == len(c.COMMAND_TYPES)
    assert min(counts.values()) >= 0.03 * len(pool)


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_every_scenario_reaches_its_rule_at_every_level(scenario):
    for level in LEVELS:
        for seed in range(8):
            state = sample_state(random.Random(f"{scenario}/{level}/{seed}"), level, scenario)
            assert ex.decide(state).rule == SCENARIOS[scenario].rule


def test_typos_never_touch_numbers_zone_names_or_protected_words():
    text = "battery level 72.5%, NFZ-12 on the path to (10, 20, -30), clear side left, wedge formation"
    for seed in range(200):
        out = cap._typos(text, random.Random(seed))
        for token in ("72.5%,", "NFZ-12", "(10,", "20,", "-30),", "left,", "wedge"):
            assert token in out.split(" ")


# --- the expert's priority order on hand-built states -------------------------------------------

def _state(**over) -> MissionState:
    base = {
        "uav_id": 1, "swarm_size": 4, "position": {"x": 20.0, "y": 30.0, "z": -12.0}, "home": {"x": 5.0, "y": 5.0},
        "phase": "transit", "mission_altitude_m": 30.0, "ceiling_m": 60.0,
        "waypoint": {"x": 60.0, "y": 25.0, "z": -30.0}, "cruise_speed_ms": 6.0, "ground_speed_ms": 6.0,
        "survey_dwell_s": 45.0, "formation": {"shape": "V", "spacing_m": 5.0, "heading_deg": 90.0},
        "formation_intact": True, "obstacle": None, "nfz": None, "moving_obstacles": 2, "wind_speed_ms": 3.0,
        "wind_dir_deg": 270.0, "gust_ms": None, "visibility_pct": 85.0, "battery_pct": 72.0, "link_pct": 90.0,
        "event": None, "time_of_day": "14:20", "temperature_c": 21.0, "building_count": 300, "gps_satellites": 14,
        "traffic": "light",
    }
    base.update(over)
    return MissionState.model_validate(base)


BUILDING = {"kind": "building", "distance_m": 12.0, "height_m": 18.0, "clear_side": "left"}
NFZ = {"name": "NFZ-3", "on_path": True, "target": {"x": 60.0, "y": 25.0, "z": -30.0}}
DETECTION = {"kind": "detection", "location": {"x": 10.0, "y": 10.0}, "what": "movement"}


@pytest.mark.parametrize("over, expected", [
    ({"battery_pct": 8.0, "obstacle": BUILDING}, "Land"),
    ({"battery_pct": 8.0, "phase": "on_ground", "position": {"x": 5.0, "y": 5.0, "z": 0.0}}, "Land"),
    ({"phase": "at_home", "position": {"x": 5.0, "y": 5.0, "z": -8.0}, "obstacle": BUILDING}, "Land"),
    ({"phase": "on_ground", "position": {"x": 5.0, "y": 5.0, "z": 0.0}, "nfz": NFZ}, "Take off to 30 m altitude"),
    ({"phase": "on_ground", "position": {"x": 5.0, "y": 5.0, "z": 0.0}, "battery_pct": 25.0}, "Land"),
    ({"phase": "on_ground", "position": {"x": 5.0, "y": 5.0, "z": 0.0}, "link_pct": 10.0}, "Land"),
    ({"battery_pct": 25.0, "obstacle": BUILDING}, "Return to home"),
    ({"link_pct": 12.0, "obstacle": BUILDING}, "Return to home"),
    ({"obstacle": BUILDING, "nfz": NFZ}, "Climb to 28 m altitude to clear obstacle"),
    ({"obstacle": {**BUILDING, "height_m": 55.0}}, "Detour left around obstacle with 10 m clearance"),
    ({"obstacle": {**BUILDING, "height_m": 50.0}}, "Climb to 60 m altitude to clear obstacle"),  # exactly the ceiling
    ({"obstacle": {"kind": "ground_vehicle", "distance_m": 9.0, "clear_side": "right"}},
     "Detour right around obstacle with 5 m clearance"),
    ({"obstacle": {"kind": "crossing_aircraft", "distance_m": 20.0, "clear_side": "left"}},
     "Detour left around obstacle with 20 m clearance"),
    ({"obstacle": {**BUILDING, "distance_m": 45.0}},
     "Move to position (60, 25, -30) at 6 m/s, maintain formation spacing"),
    ({"nfz": NFZ, "visibility_pct": 30.0, "ground_speed_ms": 8.0}, "Reroute around no-fly zone NFZ-3 to (60, 25, -30)"),
    ({"nfz": {"name": "NFZ-3", "on_path": False}},
     "Move to position (60, 25, -30) at 6 m/s, maintain formation spacing"),
    ({"visibility_pct": 30.0, "ground_speed_ms": 8.0, "event": DETECTION},
     "Reduce speed to 3 m/s due to low visibility"),
    ({"visibility_pct": 10.0, "ground_speed_ms": 8.0}, "Reduce speed to 2 m/s due to low visibility"),
    ({"visibility_pct": 45.0, "ground_speed_ms": 8.0}, "Reduce speed to 4 m/s due to low visibility"),
    ({"visibility_pct": 30.0, "ground_speed_ms": 3.0, "cruise_speed_ms": 3.0},
     "Move to position (60, 25, -30) at 3 m/s, maintain formation spacing"),
    ({"event": DETECTION, "formation_intact": False}, "Inspect point (10, 10) from 15 m altitude"),
    ({"event": {"kind": "operator_inspect", "location": {"x": 40.0, "y": 62.0},
                "text": "inspect the rooftop at (40, 62)"}}, "Inspect point (40, 62) from 15 m altitude"),
    ({"event": {"kind": "operator_monitor", "location": {"x": 40.0, "y": 62.0},
                "text": "monitor the plaza at (40, 62)"}}, "Orbit point (40, 62) at radius 15 m, altitude 25 m"),
    ({"event": {"kind": "operator_monitor", "location": {"x": 40.0, "y": 62.0}, "radius_m": 30.0,
                "text": "circle the plaza at (40, 62) at radius 30 m"}},
     "Orbit point (40, 62) at radius 30 m, altitude 25 m"),
    ({"event": {"kind": "operator_note", "text": "good work so far"}},
     "Move to position (60, 25, -30) at 6 m/s, maintain formation spacing"),
    ({"formation_intact": False, "phase": "survey"}, "Form a V formation with 5 m spacing, heading 90 degrees"),
    ({"phase": "formation_change"}, "Form a V formation with 5 m spacing, heading 90 degrees"),
    ({"phase": "survey"}, "Hold position for 45 s"),
    ({"formation": None}, "Move to position (60, 25, -30) at 6 m/s"),
    ({"phase": "mission_complete"}, "Return to home"),
    ({"phase": "returning"}, "Return to home"),
])
def test_priority_order(over, expected):
    assert c.render(ex.expert_command(_state(**over))) == expected


@pytest.mark.parametrize("over", [
    {"battery_pct": 120.0},
    {"visibility_pct": -1.0},
    {"uav_id": 4},  # not below swarm_size
    {"swarm_size": 65},  # above MAX_SWARM_SIZE (the dataset samples 2..8; bigger scenario swarms are valid)
    {"position": {"x": 150.0, "y": 30.0, "z": -12.0}},  # outside the city
    {"phase": "on_ground"},  # airborne position
    {"phase": "at_home"},  # not at home
    {"phase": "transit", "position": {"x": 20.0, "y": 30.0, "z": 0.0}},
    {"phase": "hovering"},
    {"phase": "formation_change", "formation": None},
    {"formation": None, "formation_intact": False},
    {"obstacle": {"kind": "building", "distance_m": 12.0, "clear_side": "left"}},  # no height
    {"obstacle": {"kind": "ground_vehicle", "distance_m": 12.0, "height_m": 3.0, "clear_side": "left"}},
    {"obstacle": {**BUILDING, "clear_side": "up"}},
    {"nfz": {"name": "NFZ-0", "on_path": False}},
    {"nfz": {"name": "zone 3", "on_path": False}},
    {"nfz": {"name": "NFZ-3", "on_path": True}},  # no target
    {"event": {"kind": "detection", "what": "movement"}},  # no location
    {"event": {"kind": "operator_inspect", "location": {"x": 1.0, "y": 2.0}}},  # no text
    {"mission_altitude_m": 80.0},  # above the ceiling
    {"time_of_day": "25:00"},
    {"colour": "red"},
])
def test_bad_states_are_rejected(over):
    with pytest.raises(ValidationError):
        _state(**over)


def test_sample_state_rejects_unknown_levels():
    with pytest.raises(ValueError):
        sample_state(random.Random(0), 4)


def test_captions_and_commands_fit_the_command_models_context(pool, heldout):
    for s in pool + heldout:
        fam = cap.FAMILIES[s["style"]]
        need = fam.token_factor * cap.estimate_tokens(s["caption"]) + cap.estimate_tokens(s["command"])
        assert need <= cap.TOKEN_LIMIT - cap.TOKEN_MARGIN, s["caption"]


# The readings a decision may compare against a threshold or copy, by Decision.fields key: each must be
# written in the caption as a number (uav_node.language.commands.fmt, maybe with ".0"), not only its clause present.
_DECISIVE_NUMBERS = {
    "battery": lambda s: [s.battery_pct], "link": lambda s: [s.link_pct], "visibility": lambda s: [s.visibility_pct],
    "ground_speed": lambda s: [s.ground_speed_ms], "ceiling": lambda s: [s.ceiling_m],
    "mission_altitude": lambda s: [s.mission_altitude_m],
    "obstacle": lambda s: [s.obstacle.distance_m] + ([s.obstacle.height_m] if s.obstacle.height_m else []),
}


def _says(text: str, v: float) -> bool:
    return re.search(rf"(?<![\d.]){re.escape(c.fmt(v))}(\.0)?(?![\d]|\.\d)", text) is not None


def test_the_decisive_fields_of_the_experts_decision_are_in_the_caption():
    """Every field the expert's decision read is stated, with its number, in every family and level."""
    for scenario in sorted(SCENARIOS):
        for i in range(30):
            rng = random.Random(f"decisive/{scenario}/{i}")
            level = LEVELS[i % 3]
            state = sample_state(rng, level, scenario)
            decision = ex.decide(state)
            fam = (*cap.TRAIN_FAMILIES, cap.HELDOUT_FAMILY)[i % 5]
            caption = cap.render_caption(state, fam, rng, level)
            assert decision.fields <= caption.clauses, (scenario, caption.text)
            for key in decision.fields & set(_DECISIVE_NUMBERS):
                for v in _DECISIVE_NUMBERS[key](state):
                    assert _says(caption.text, v), (key, v, caption.text)


def test_percent_readings_reach_their_thresholds_on_both_sides():
    """Battery readings are sampled right up to the expert's thresholds, also with one decimal (as onboard)."""
    seen = set()
    for i in range(3000):
        state = sample_state(random.Random(f"readings/{i}"), LEVELS[i % 3])
        seen.add(state.battery_pct)
        assert ex.decide(state).rule != "low_battery" or state.battery_pct < ex.LOW_BATTERY_PCT
    for threshold in (ex.CRITICAL_BATTERY_PCT, ex.LOW_BATTERY_PCT):
        assert threshold in seen and threshold - 1 in seen
        decimals = {b for b in seen if b != int(b)}
        assert any(threshold - 2 < b < threshold for b in decimals)
        assert any(threshold < b < threshold + 2 for b in decimals)
