"""scripts/model/score_rows.py and its hard mix: teacher-forced scoring counts what greedy decoding writes."""

from __future__ import annotations

import json

import pytest

from command_model import DEFAULT_MODEL_DIR
from command_model.generate import generate_commands, load_model
from scenarios.dataset.counterfactual import PERCENT_DIGIT_FIELDS, STANDSTILL_MS
from scenarios.dataset.generator import generate, write_dataset
from scenarios.dataset.sampler import NEAR_THRESHOLD_BAND
from tests.harness.scripts import load_script
from uav_node.language import commands as cl
from uav_node.language import expert
from uav_node.language.mission_state import MissionState

SCORED_ROWS = 40  # fresh captions; the shipped model gets most right, so wrong labels make the wrong ones


@pytest.fixture(scope="module")
def shipped():
    return load_model(DEFAULT_MODEL_DIR, "mpc")


def _scored_source(root, seed: int, wrong_every: int = 0) -> tuple[list[dict], tuple]:
    """Seed 0's splits and a 1500-row generator output under `root`, its train rows scored as right (every
    `wrong_every`-th one wrong, if set); returns the train rows and the (seed0, source, score files) arguments."""
    write_dataset(root / "seed0", n=200, seed=0, heldout=20)
    write_dataset(root / f"seed{seed}", n=1500, seed=seed, heldout=0)
    train = [json.loads(line) for line in (root / f"seed{seed}" / "train.jsonl").read_text().splitlines()]
    scores = [{"id": r["id"], "exact": not (wrong_every and i % wrong_every == 0), "min_p": 0.999, "nll": 0.0}
              for i, r in enumerate(train)]
    (root / "s.jsonl").write_text("".join(json.dumps(s) + "\n" for s in scores))
    return train, (root / "seed0", root / f"seed{seed}", [root / "s.jsonl"])


@pytest.fixture(scope="module")
def seed13(tmp_path_factory):
    """Seed 13's scored rows, shared by the hard13 and hard13d tests (generated once)."""
    return _scored_source(tmp_path_factory.mktemp("seed13"), 13)


def test_teacher_forced_exactness_is_greedy_exact_match(shipped):
    model, tok = shipped
    rows = generate(n=SCORED_ROWS, seed=4242)
    # Half the rows get another valid command as their label, so both outcomes are scored.
    wrong = [{**r, "command": cl.render(cl.Land() if not r["command"].startswith("Land") else cl.ReturnToHome())}
             for r in rows[: SCORED_ROWS // 2]]
    rows = wrong + rows[SCORED_ROWS // 2:]
    scored = load_script("score_rows").score(model, tok, rows)
    preds = generate_commands(model, tok, [r["caption"] for r in rows])
    assert [s["exact"] for s in scored] == [p == r["command"] for p, r in zip(preds, rows, strict=True)]
    assert any(s["exact"] for s in scored) and not all(s["exact"] for s in scored)
    for s, r in zip(scored, rows, strict=True):
        assert s["id"] == r["id"] and 0.0 <= s["min_p"] <= 1.0 and s["nll"] >= 0.0
        if not s["exact"]:
            assert s["min_p"] < 0.5 + 1e-6  # a token that is not the first choice has at most half the mass


def test_the_hard_mix_keeps_wrong_rows_twice_near_misses_once_and_leaves_out_held_out_captions(tmp_path):
    write_dataset(tmp_path / "seed0", n=200, seed=0, heldout=20)
    write_dataset(tmp_path / "seed9", n=400, seed=9, heldout=0)
    train = [json.loads(line) for line in (tmp_path / "seed9" / "train.jsonl").read_text().splitlines()]
    held = {json.loads(line)["caption"] for s in ("val", "test", "heldout")
            for line in (tmp_path / "seed0" / f"{s}.jsonl").read_text().splitlines()}
    sft_mix = load_script("sft_mix")
    scores = [{"id": r["id"], "exact": i % 10 != 0, "min_p": 0.3 if i % 10 in (0, 1) else 0.999, "nll": 0.0}
              for i, r in enumerate(train[:300])]  # rows after the first 300 were not scored
    (tmp_path / "s.jsonl").write_text("".join(json.dumps(s) + "\n" for s in scores))
    rows = sft_mix.hard(tmp_path / "seed0", tmp_path / "seed9", [tmp_path / "s.jsonl"])
    count = {}
    for r in rows:
        count[r["id"]] = count.get(r["id"], 0) + 1
    for i, r in enumerate(train):
        if i >= 300 or r["caption"] in held:
            assert r["id"] not in count
        elif i % 10 == 0:
            assert count[r["id"]] == sft_mix.HARD_WRONG_COPIES
        elif i % 10 == 1:
            assert count[r["id"]] == 1
        else:
            assert count.get(r["id"], 0) <= 1
    sure = [r for i, r in enumerate(train[:300]) if i % 10 > 1 and r["caption"] not in held]
    kept = sum(r["id"] in count for r in sure) / len(sure)
    assert 0.1 < kept < 0.45  # about HARD_OTHER_KEEP of the rows the model is sure of


def test_the_hard11_mix_adds_slow_rows_paired_with_twins_at_the_limit_or_standing_still(tmp_path):
    train, args = _scored_source(tmp_path, 11, wrong_every=10)
    sft_mix = load_script("sft_mix")
    rows, hard = sft_mix.hard_with_speed_edges(*args), sft_mix.hard(*args)
    twins = [r for r in rows if r["id"].startswith("t")]
    rest = [r for r in rows if not r["id"].startswith("t")]
    assert twins and len(rest) == len(hard) + len(twins)  # every twin comes with its source row
    by_id = {r["id"]: r for r in train}
    for t in twins:
        source = MissionState.model_validate(by_id[t["id"][1:]]["state"])
        moved = MissionState.model_validate(t["state"])
        limit = expert.visibility_speed_limit(moved.visibility_pct)
        assert expert.decide(source).rule == "slow" and moved.ground_speed_ms <= limit < source.ground_speed_ms
        assert moved.ground_speed_ms == limit or moved.ground_speed_ms <= STANDSTILL_MS
        assert t["command"] == cl.render(expert.decide(moved).command)
    head = sorted(r["id"] for r in rows[:len(hard)])
    assert head != sorted(r["id"] for r in hard)  # shuffled together: the pairs are not just appended


def test_the_hard13_mix_adds_roof_and_lost_link_pairs_across_their_thresholds(seed13):
    train, args = seed13
    rows = load_script("sft_mix").hard_with_edges(*args)
    by_id = {r["id"]: r for r in train}
    rule_of = {i: expert.decide(MissionState.model_validate(r["state"])).rule for i, r in by_id.items()}
    twins = [r for r in rows if r["id"].startswith("t")]
    kept = {r["id"] for r in rows}
    assert all(t["id"][1:] in kept for t in twins)  # every twin comes with its source row
    seen = set()
    for t in twins:
        source = MissionState.model_validate(by_id[t["id"][1:]]["state"])
        moved = MissionState.model_validate(t["state"])
        before, after = rule_of[t["id"][1:]], expert.decide(moved)
        assert t["command"] == cl.render(after.command) and after.rule != before
        if before in ("detour", "climb"):
            assert {before, after.rule} == {"detour", "climb"}  # only the roof or the ceiling moved
            assert moved.obstacle.height_m != source.obstacle.height_m or moved.ceiling_m != source.ceiling_m
        elif before == "lost_link":
            assert moved.link_pct > source.link_pct
        seen.add(before)
    building_detours = [i for i, r in by_id.items() if rule_of[i] == "detour" and r["state"]["obstacle"]
                        and r["state"]["obstacle"]["kind"] == "building"]
    paired = {t["id"][1:] for t in twins}
    assert sum(i in paired for i in building_detours) >= 0.8 * len(building_detours)  # EDGES13 keeps them all
    assert {"climb", "lost_link"} <= seen


def test_the_hard13d_mix_adds_digit_pairs_where_a_roof_has_them_and_near_pairs_elsewhere(seed13):
    train, args = seed13
    sft_mix = load_script("sft_mix")
    rows, base = sft_mix.hard_with_roof_edges(*args), sft_mix.hard_with_edges(*args)
    by_id = {r["id"]: r for r in train}
    in_base = {(r["id"], r["caption"]) for r in base}
    extra = [r for r in rows if (r["id"], r["caption"]) not in in_base]
    sources = {r["id"][1:] for r in extra if r["id"].startswith("t")}
    assert len(rows) > len(base) and all(r["id"].startswith("t") or r["id"] in sources for r in extra)
    kinds = {"digits": set(), "near": set()}
    for t in (r for r in extra if r["id"].startswith("t")):
        source = MissionState.model_validate(by_id[t["id"][1:]]["state"])
        moved = MissionState.model_validate(t["state"])
        if source.obstacle is None or moved.obstacle == source.obstacle or moved.ceiling_m != source.ceiling_m:
            raise AssertionError(f"{t['id']} moved more than the roof")
        short, long = sorted((int(source.obstacle.height_m), int(moved.obstacle.height_m)))
        limit = moved.ceiling_m - expert.CLIMB_MARGIN_M
        if 10 <= short <= 19 and long // 10 == short:
            kinds["digits"].add(t["id"])
        elif abs(moved.obstacle.height_m - limit) <= NEAR_THRESHOLD_BAND:
            kinds["near"].add(t["id"])
        assert t["command"] == cl.render(expert.decide(moved).command)
    assert kinds["digits"] and kinds["near"]
    assert not kinds["digits"] & kinds["near"]  # a roof with a digit twin gets no near twin besides


def test_the_hard15_mix_adds_pairs_that_differ_in_one_whole_digit_of_a_percent_reading(tmp_path):
    train, args = _scored_source(tmp_path, 15)
    sft_mix = load_script("sft_mix")
    rows, base = sft_mix.hard_with_digit_edges(*args), sft_mix.hard_with_roof_edges(*args)
    by_id = {r["id"]: r for r in train}
    in_base = {(r["id"], r["caption"]) for r in base}
    extra = [r for r in rows if (r["id"], r["caption"]) not in in_base]
    twins = [r for r in extra if r["id"].startswith("t")]
    assert len(rows) > len(base) and {r["id"] for r in extra} <= {t["id"] for t in twins} | {t["id"][1:] for t in twins}
    moved_fields = set()
    for t in twins:
        source, moved = by_id[t["id"][1:]]["state"], t["state"]
        changed = {k for k in source if source[k] != moved[k]}
        assert len(changed) == 1 and changed <= set(PERCENT_DIGIT_FIELDS.values()), (t["id"], changed)
        (field,) = changed
        short, long = sorted((source[field], moved[field]))
        assert 1 <= short < 10 <= long < 100 and int(long) // 10 == int(short)  # 4.5 % <-> 40.5..49.5 %
        after = expert.decide(MissionState.model_validate(moved))
        assert t["command"] == cl.render(after.command) != by_id[t["id"][1:]]["command"]
        moved_fields.add(field)
    assert moved_fields == set(PERCENT_DIGIT_FIELDS.values())


def test_rows_too_long_for_the_model_are_left_out_and_the_others_scored_as_alone(shipped):
    model, tok = shipped
    rows = generate(n=6, seed=4343)
    long = {**rows[2], "id": "too-long", "caption": rows[2]["caption"] * 20}
    score = load_script("score_rows").score
    scored = score(model, tok, rows[:3] + [long] + rows[3:])
    assert [s["id"] for s in scored] == [r["id"] for r in rows]  # in row order, without the long one
    assert scored == score(model, tok, rows)


def _mix_cli(monkeypatch, *argv) -> list[dict]:
    sft_mix = load_script("sft_mix")
    monkeypatch.setattr("sys.argv", ["sft_mix.py", *map(str, argv)])
    sft_mix.main()
    out = argv[argv.index("--out") + 1]
    return [json.loads(line) for line in (out / "train.jsonl").read_text().splitlines()]


def test_a_hard_mix_by_name_or_by_rule_and_source_writes_its_rule_on_that_output(seed13, tmp_path, monkeypatch):
    _, (seed0, source, scores) = seed13
    sft_mix = load_script("sft_mix")
    by_rule = _mix_cli(monkeypatch, "--seed0", seed0, "--source", source, "--mix", "hard15", "--scores", *scores,
                       "--out", tmp_path / "a")
    assert by_rule == sft_mix.hard_with_digit_edges(seed0, source, scores)
    by_name = _mix_cli(monkeypatch, "--seed0", seed0, "--seed14", source, "--mix", "hard14", "--scores", *scores,
                       "--out", tmp_path / "b")
    assert by_name == sft_mix.hard_with_roof_edges(seed0, source, scores) != by_rule
    with pytest.raises(SystemExit):  # hard19 without its --seed19 or a --source
        _mix_cli(monkeypatch, "--seed0", seed0, "--mix", "hard19", "--scores", *scores, "--out", tmp_path / "c")
