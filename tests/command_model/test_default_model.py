"""The shipped default command model: present, small, loadable offline, and right on fresh captions."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

from command_model import DEFAULT_MODEL_DIR, evaluate
from command_model.generate import generate_commands, load_model
from scenarios.dataset.generator import generate
from tests.harness.scripts import load_script
from uav_node.language import commands as cl

MAX_SHIPPED_MB = 20.0  # the bound on what the repository carries
SHIPPED_FILES = {"model.safetensors", "config.json", "generation_config.json", "tokenizer.json",
                 "tokenizer_config.json", "README.md", "training.json",
                 "averaged.json"}  # averaged.json: only when the weights are a mean (scripts/model/average_weights.py)
REPO = Path(__file__).resolve().parents[2]
FRESH_SEED = 987  # not the dataset's seed 0: captions the model has not been trained on
FRESH_SAMPLES = 120
# A regression guard, not the target: the shipped model (stage 38) measures its model card's exact match on the
# 3000-caption test split (dataset generator v3) and 100 % (120) on these 120 fresh captions (stage 36: 119, stage 33:
# 118, stages 22 and 28: 116, stages 16 and 20: 115).
# An untrained or swapped model scores about 0 %, so this still fails on a broken model or tokenizer.
MIN_EXACT_MATCH = 0.75
# The secure demo's formation-change caption with the local time right before the battery: the stage-5 model
# answered Land for 6 of these 15 (it read the hour as the battery level); stages 7 to 10, 13, 16, 20, 22, 28, 36 and
# 38 (the default) answer all 15 right, stage 33 14: Land at 16:37 with 50 % battery.
TIME_BEFORE_BATTERY = [
    f"formation change ordered, NFZ-1 active but off the route, local time {hour}:37, {battery}% battery, "
    "target formation wedge with 6 m spacing, heading 0.0\u00b0."
    for hour in ("09", "13", "14", "16", "21") for battery in (33, 40, 50)]
MIN_TIME_BEFORE_BATTERY_RIGHT = 13  # of 15: a margin for a retrained model, well above the previous default's 9
# scripts/probe_return.py's short returning-in-fog captions: stage 10 answered Reduce speed to all 96 under the
# limit (the urban-8 stuck return), stage 13 got 63 of them and stage 16 67, both 48 of the 48 above. Stages 20
# and 21 (hard-example mining on the generator's rows) fell back to 48, wrong at 0, 0.1, 0.5 and 4 m/s. Stage 22
# (mining plus twins slowed to the band's limit or a near standstill) got 72. Stage 28 (the same mining with roof and
# link pairs as well) got 84, wrong only at 4 m/s (the limit itself). Stage 33 (with percent digits pairs as well)
# got 80: wrong at 4 m/s and Land to the four "ground speed 1.0 m/s; 55% battery" probes. Stage 36 (two more rounds
# of that mix) got 83: wrong at 4 m/s and Land to one of those four. Stage 38 (the default, two rounds more) gets 88,
# and 48 of 48 above: wrong only at 4 m/s, 8 of the 12 there. This bound leaves 12 probes of slack below stage 38,
# and fails on a return to stage 22's 72.
MIN_RETURN_UNDER_LIMIT_RIGHT = 76  # of 96
MIN_SLOW_ABOVE_LIMIT_RIGHT = 44  # of 48: right on one side must not come from always saying Return to home


def test_shipped_files_and_size():
    names = {p.name for p in DEFAULT_MODEL_DIR.iterdir()}
    assert {"config.json", "model.safetensors", "tokenizer.json", "README.md", "training.json"} <= names
    # Package data holds the model only; the training history and eval reports live in docs/model-history/.
    assert names <= SHIPPED_FILES, names - SHIPPED_FILES
    size_mb = sum(p.stat().st_size for p in DEFAULT_MODEL_DIR.iterdir() if p.is_file()) / 1e6
    assert size_mb <= MAX_SHIPPED_MB
    config = json.loads((DEFAULT_MODEL_DIR / "config.json").read_text())
    assert (config["n_layer"], config["n_embd"], config["n_head"], config["n_positions"]) == (4, 256, 4, 128)
    assert config["vocab_size"] <= 2048
    assert config["privswarm_mpc_aware"] is True


def test_the_card_cites_the_eval_reports_kept_in_the_history():
    """The reports the card's evaluation commands write (`--out`, in the card's table order) are in docs/model-history/.

    The card's table is theirs, so card and records cannot drift apart.
    """
    card = (DEFAULT_MODEL_DIR / "README.md").read_text()
    reports = re.findall(r"--out (docs/model-history/\S+\.json)`", card)
    assert reports, "the card names no evaluation report"
    assert "docs/model-history/README.md" in card
    results = {}
    for rel in reports:
        path = REPO / rel
        assert path.exists(), path
        for k, v in json.loads(path.read_text())["results"].items():
            results[k if k not in results else f"{k} (n={v['n']})"] = v
    assert evaluate.table(results) in card


@pytest.fixture(scope="module")
def shipped():
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    return load_model(DEFAULT_MODEL_DIR, "mpc")


def test_shipped_model_writes_the_experts_command_for_fresh_captions(shipped):
    model, tokenizer = shipped
    rows = generate(n=FRESH_SAMPLES, seed=FRESH_SEED)
    preds = generate_commands(model, tokenizer, [r["caption"] for r in rows])
    exact = sum(p == r["command"] for p, r in zip(preds, rows, strict=True)) / len(rows)
    parsed = 0
    for p in preds:
        try:
            cl.parse(p)
            parsed += 1
        except cl.CommandParseError:
            pass
    assert exact >= MIN_EXACT_MATCH, [(r["caption"], p) for p, r in zip(preds, rows, strict=True)
                                      if p != r["command"]][:5]
    assert parsed / len(rows) >= 0.98


def test_a_local_time_before_the_battery_is_not_read_as_the_battery(shipped):
    model, tokenizer = shipped
    want = cl.render(cl.SetFormation(shape="wedge", spacing_m=6, heading_deg=0))
    preds = generate_commands(model, tokenizer, TIME_BEFORE_BATTERY)
    right = sum(p == want for p in preds)
    assert right >= MIN_TIME_BEFORE_BATTERY_RIGHT, [(c[57:80], p) for c, p in zip(TIME_BEFORE_BATTERY, preds,
                                                                                    strict=True) if p != want]


def test_a_uav_returning_in_fog_under_the_limit_is_sent_home_not_slowed(shipped):
    probes = load_script("probe_return").probe_captions()
    preds = generate_commands(*shipped, [c for c, _ in probes])
    under = sum(p == w for (_, w), p in zip(probes, preds, strict=True) if w == "Return to home")
    above = sum(p == w for (_, w), p in zip(probes, preds, strict=True) if w != "Return to home")
    assert under >= MIN_RETURN_UNDER_LIMIT_RIGHT and above >= MIN_SLOW_ABOVE_LIMIT_RIGHT, (under, above)
