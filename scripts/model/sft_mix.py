"""Build the fine-tuning mixes of the shipped command model's last stages from `privswarm dataset generate` output.

The model history (docs/model-history/README.md, dataset.json) names each stage's training rows; this script
writes them, so a stage can be rerun from the same generator output:

  pool      seed 0's train split + seed 1's train split, shuffled with random.Random("privswarm-sft3"), without
            captions that occur in seed 0's val, test or heldout files (stage 3 trained on the first 36,000)
  weighted  the pool's rows after the first 36,000, each kept with probability
            min(1, WEIGHT_FLOOR + WEIGHT_GAIN * (1 - exact match of its command kind)), the kind's exact match
            being the previous default's on seed 0's test split rounded to 0.1 %; so the kinds it got wrong
            most are all kept
  fresh     seed 1's val and test splits (never trained on), without seed 0's val/test/heldout captions and
            the weighted mix's, shuffled with random.Random("privswarm-sft6")
  seed2     all of seed 2's train, val and test rows (no earlier stage saw seed 2), without seed 0's
            val/test/heldout captions, each kept with probability
            min(1, SEED2_FLOOR + SEED2_GAIN * (1 - exact match of its kind)) under the stage-5 model's
            eval-mpc.json: a milder weighting than stage 4's, so the kinds already right keep about half
            their rows; shuffled with random.Random("privswarm-sft7")
  seed3     seed 3's train split (`privswarm dataset generate --seed 3 --n 120000 --heldout 0`; no earlier
            stage saw seed 3) without seed 0's val/test/heldout captions, at the natural mix of kinds,
            shuffled with random.Random("privswarm-sft8")
  lowvis    seed 4's train split (`--seed 4 --n 120000 --heldout 0`) without seed 0's val/test/heldout captions:
            every row whose visibility is low (below the expert's LOW_VISIBILITY_PCT, where the model must
            compare the ground speed with its band's limit: the stage-7 model's exact match there was 77.8 %
            when the speed is above it and 87.0 % when not, against 93.3 % elsewhere, and 131 of its 282 test
            errors were such rows), and each other row with probability LOWVIS_OTHER_KEEP; shuffled with
            random.Random("privswarm-sft9")
  rules     seed 5's train split (`--seed 5 --n 120000 --heldout 0`) without seed 0's val/test/heldout captions,
            each row kept with probability min(1, RULES_FLOOR + RULES_GAIN * (1 - STAGE8_RULE_EXACT[rule])), the
            rule being the expert's (`uav_node.language.expert.decide`) and STAGE8_RULE_EXACT the stage-8 model's exact
            match per rule on seed 0's test split; every row below LOW_VISIBILITY_PCT is kept with at least
            RULES_LOWVIS_KEEP (48 of stage 8's 255 test errors are low-visibility rows where rule 8 does not
            apply); shuffled with random.Random("privswarm-sft10")
  speedband seed 5's and seed 6's train splits (`--seed 6 --n 120000 --heldout 0` too) without seed 0's
            val/test/heldout captions, for the comparison of the ground speed with the visibility band's limit:
            every low-visibility row at or below its band's limit (another rule decides it), twice over when the
            phase is returning (there the generator labels 10 times as many rows Reduce speed as Return to
            home, and the stage-9 model answered Reduce speed to every such return caption it was probed with), each
            low-visibility row above the limit with probability SPEEDBAND_ABOVE_KEEP and each other row with
            probability SPEEDBAND_OTHER_KEEP; shuffled with random.Random("privswarm-sft11")
  twins     counterfactual twins (`scenarios/dataset/counterfactual.py`): rows of seed 5's and seed 6's train splits
  twins2    (seed 7's for twins4, seed 8's for twins5) without seed 0's val/test/heldout captions, each paired by its
  twins3    expert rule with a copy whose one thresholded reading moved across its threshold, relabelled and
  twins4    captioned afresh, plus a share of unpaired rows; TWINS .. TWINS5 below say which rows and why
  twins5
  hard      hard-example mining: rows of seed 9 (`--seed 9 --n 120000 --heldout 0`; for hard10, hard11 and hard12
  hard10    seeds 10, 11 and 12, each `--n 60000 --heldout 0`; any split, no earlier stage trained on it), scored by
  hard11    the previous model with scripts/model/score_rows.py (`--scores`, one or more files; only the rows scored are
  hard12    drawn from), without seed 0's val/test/heldout captions: every row the model gets wrong
            (HARD_WRONG_COPIES times), every other row whose least right-token probability is below HARD_MIN_P,
            and each remaining row with probability HARD_OTHER_KEEP; shuffled with random.Random("privswarm-sft19")
            (stages 19 and 20: hard; stage 21: hard10). hard11 (stage 22) and hard12 (stage 23, not shipped) add
            speed-edge pairs (SPEED_EDGES): the source's train rows of the "slow" rule, each with probability
            SPEED_EDGE_KEEP paired with its twin slowed to the band's limit or to a near standstill
            (`dataset.counterfactual`'s speed_edge), all shuffled together with random.Random("privswarm-sft22")
  hard13    hard11's rule on seed 13 plus EDGES13 pairs: every building Detour row, ROOF_CLIMB_KEEP of the Climb
  hard13d   rows and every Lost link row beside its roof or ceiling twin, or its link twin (stage 24); hard13d
  hard14    (stage 25; hard14 is the same on seed 14, stage 27) adds building Climb and Detour rows beside their
            roof_digits twin (1x m <-> 1x0..1x9 m) where they have one and a roof_near twin otherwise
  hard15    hard14's rule on seed 15 plus DIGITS pairs: rows beside a percent digits twin (a visibility, link or
  hard16    battery reading with its second whole digit inserted or dropped: 4 % <-> 40..49 %) (stage 29; hard16
  hard17    and hard17 are the same on seeds 16 and 17, stages 31 and 33)
  hard18    hard15's rule on seeds 18 and 19 (stages 34 and 36). Later rounds take no new name:
  hard19    `--mix hard15 --source DIR` writes hard15's rule on any generator output (HARD_ROUNDS)

Each mix is written as DIR/train.jsonl plus seed 0's val.jsonl (early stopping on the same rows every stage).

  python scripts/model/sft_mix.py --seed0 data/dataset --seed1 data/seed1 \
      --eval docs/model-history/stage3-eval-mpc.json --mix weighted --out data/sft5

  python scripts/model/sft_mix.py --seed0 data/dataset --source data/seed20 --mix hard15 \
      --scores score20a.jsonl score20b.jsonl --out data/sft37

`--source` stands in for the mix's own `--seedN`. `--eval` is the stage-3 model's report for the weighted and
fresh mixes, kept in docs/model-history/ as stage3-eval-mpc.json; for seed2 (`--seed2 data/seed2`, which is
`privswarm dataset generate --seed 2 --n 60000 --heldout 0`) it is the stage-5 model's report, no longer kept as a
file (`git show beab65e:command_model/default/previous-eval-mpc.json`).
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
from dataclasses import dataclass
from pathlib import Path

from scenarios.dataset.counterfactual import PERCENT_DIGIT_FIELDS

STAGE3_ROWS = 36_000  # rows of the pool the previous stage (sft3) trained on, in pool order
WEIGHT_FLOOR = 0.35  # keep probability of a kind the previous model never got wrong
WEIGHT_GAIN = 5.0  # per unit of error rate: kinds at <= 87 % exact match are always kept
SEED2_FLOOR = 0.5  # stage 6: stage 4's weighting cost Hold 4.5 points until stage 5 restored it; keep more
SEED2_GAIN = 3.0  # per unit of error rate: kinds at <= 83.3 % exact match are always kept
LOWVIS_OTHER_KEEP = 0.25  # stage 8: rows at good visibility, kept so the rules there are not forgotten

# Stage 8 (the default before the rules mix) on seed 0's test split (n = 3000), exact match per expert rule:
# measured with command_model.generate (MPC-aware functions), rule from language.expert.decide on each row's state.
STAGE8_RULE_EXACT = {
    "takeoff": 1.000, "at_home": 1.000, "hold": 0.996, "move": 0.991, "reroute": 0.983, "orbit": 0.968,
    "formation": 0.966, "inspect": 0.946, "climb": 0.904, "low_battery": 0.898, "critical_battery": 0.818,
    "mission_end": 0.808, "slow": 0.805, "detour": 0.797, "stand_down": 0.761, "lost_link": 0.569,
}
RULES_FLOOR = 0.15  # keep probability of a rule stage 8 never got wrong: enough rows that it is not forgotten
RULES_GAIN = 5.0  # per unit of error rate: rules at <= 83 % exact match are always kept
RULES_LOWVIS_KEEP = 0.6  # low-visibility rows whichever rule decides them (see the rules mix above)

SPEEDBAND_ABOVE_KEEP = 0.5  # speedband: the other side of the comparison, so Reduce speed is not forgotten
SPEEDBAND_OTHER_KEEP = 0.08  # speedband: rows at good visibility, so the rules there are not forgotten

@dataclass(frozen=True)
class TwinMix:
    """A twins mix: which rows are paired with their counterfactual twin, and how many other rows are kept."""

    keep: dict[str, float]  # probability of pairing a row of this expert rule with its twin
    default_keep: float  # the same for any other rule
    other_keep: float  # rows without a twin, so the rules with no threshold are not forgotten
    rng: str  # the mix's random.Random seed
    only_first: frozenset[str] = frozenset()  # rules whose rows get only their first twin(s), or none
    # The flips tried, in this order before the shuffle (twins and twins2 were written with these five).
    flips: tuple[str, ...] = ("ground_speed", "visibility", "battery", "link", "roof")
    first: dict[str, tuple[str, ...]] | None = None  # readings to move first per rule (None: TWIN_FIRST)


# Readings to move first per source rule (its own comparison); the rest are tried after, in random order.
TWIN_FIRST = {"slow": "ground_speed", "lost_link": "link", "stand_down": "battery", "low_battery": "battery",
              "critical_battery": "battery", "climb": "roof", "detour": "roof", "mission_end": "ground_speed"}
# Stage 11 (from stage 10, the mean of 9 and 9b), weighted to the rules stage 10 got wrong most on seed 0's
# test split; they are the threshold comparisons (slow 79.7 %, lost link 64.6 %, stand down 82.6 %, detour
# 85.3 %, climb 90.8 %, mission end 85.8 %, critical battery 92.6 %, low battery 91.5 %).
TWINS = TwinMix(keep={"slow": 0.35, "lost_link": 0.7, "stand_down": 0.7, "low_battery": 0.4,
                      "critical_battery": 0.25, "climb": 0.2, "detour": 0.25, "mission_end": 0.5},
                default_keep=0.03, other_keep=0.05, rng="privswarm-sft12")
# Stage 13 (from stage 12, the mean of stages 10 and 11): stage 11 alone lost ground outside the paired rules
# (Hold 96.7 -> 93.8 %, Reroute 97.8 -> 94.4 %) and on both Climb and Detour (detours of vehicles and aircraft,
# which have no roof to move, had been paired with battery and link twins). So: three times the unpaired rows,
# no pairs for rules without a threshold of their own, and Climb / Detour rows paired only across the roof.
TWINS2 = TwinMix(keep={"slow": 0.35, "lost_link": 0.8, "stand_down": 0.8, "low_battery": 0.2,
                       "critical_battery": 0.3, "climb": 0.15, "detour": 0.3, "mission_end": 0.4},
                 default_keep=0.0, other_keep=0.15, rng="privswarm-sft13", only_first=frozenset({"climb", "detour"}))
# Stage 14 (from stage 13, 93.10 %): its errors were Climb -> Detour (49 of 260: under a 120 m ceiling it
# said Detour to 15 of 29 climbs over 70..100 m roofs, as if a tall roof alone decided) and Reduce speed at
# the wrong speed (32 of 261: the visibility figure copied into the speed).  So: Climb and Detour rows paired
# across the ceiling as well as the roof, and Reduce speed rows across the visibility band as well as the speed.
# Detour rows are paired less often than Climb rows: a climb's twin is a detour, and the test split has three
# climbs to a detour.
TWINS3 = TwinMix(keep={"slow": 0.45, "lost_link": 0.8, "stand_down": 0.6, "low_battery": 0.2,
                       "critical_battery": 0.3, "climb": 0.3, "detour": 0.2, "mission_end": 0.4},
                 default_keep=0.0, other_keep=0.15, rng="privswarm-sft14", only_first=frozenset({"climb", "detour"}),
                 flips=("ground_speed", "visibility", "battery", "link", "roof", "ceiling", "speed_band"),
                 first={**{rule: (flip,) for rule, flip in TWIN_FIRST.items()}, "climb": ("ceiling", "roof"),
                        "detour": ("ceiling", "roof"), "slow": ("speed_band", "ground_speed")})
# Stage 15 (from stage 14, 93.70 %): the twins3 pairs on rows of a generator output no stage saw (seed 7), with
# Detour rows paired as often as Climb rows again (stage 14: Climb 81.2 -> 89.2 %, but Detour 85.3 -> 82.5 %).
TWINS4 = TwinMix(keep={**TWINS3.keep, "detour": 0.3}, default_keep=0.0, other_keep=0.15, rng="privswarm-sft15",
                 only_first=TWINS3.only_first, flips=TWINS3.flips, first=TWINS3.first)
# Stage 17 (from stage 16, 93.97 %): Lost link is its weakest rule (66.2 %); 16 of its 22 test errors follow a
# task the caption names (Inspect, Hold, Form, Orbit) although the link is below LOST_LINK_PCT. The lost-link
# rows' own twins move the link up; here the task rows are paired too, with the link moved down, so the same
# tasking caption is seen on both sides of the threshold. On a new generator output (seed 8). Tried, not shipped:
# from stage 16 at lr 7e-5 (1373 steps, 22.0 min) Lost link rose to 81.5 % but Inspect fell 96.9 -> 87.5 %, Hold
# 97.5 -> 91.4 % and Climb 87.7 -> 80.0 %; test exact match 92.27 % (val 92.90 %), the mean with stage 16 93.90 %.
_TASK_RULES = ("inspect", "orbit", "hold", "formation")
TWINS5 = TwinMix(keep={**TWINS4.keep, **{rule: 0.12 for rule in _TASK_RULES}}, default_keep=0.0, other_keep=0.15,
                 rng="privswarm-sft17", only_first=TWINS4.only_first | frozenset(_TASK_RULES), flips=TWINS4.flips,
                 first={**TWINS4.first, **{rule: ("link",) for rule in _TASK_RULES}})
# Stage 19 (from stage 16, 93.97 %), hard-example mining. Scored on seed 0's test split, every one of stage 16's
# 181 errors has a least right-token probability below 0.7, and 669 rows (22 %) are below 0.9: the rows near a
# wrong answer, whichever rule decides them. Per-rule weighting (rules, twins) kept whole rules; this keeps the
# rows themselves.
HARD_MIN_P = 0.9
HARD_WRONG_COPIES = 2  # the rows it gets wrong, seen twice in the epoch
HARD_OTHER_KEEP = 0.25  # rows it is sure of, so what it gets right is not forgotten
# Stage 22 (from stage 21, 95.13 %): stages 20 and 21 answered Reduce speed to every short returning-in-fog
# caption at 0, 0.1, 0.5 or 4 m/s under a 4 m/s limit (scripts/model/probe_return.py: 48 of 96 under the limit right,
# stage 16 67), speeds the generator does not draw on the slow side. hard11 and hard12 pair "slow" rows with such twins.
SPEED_EDGE_KEEP = 0.25
SPEED_EDGES = TwinMix(keep={"slow": SPEED_EDGE_KEEP}, default_keep=0.0, other_keep=0.0, rng="privswarm-sft22",
                      only_first=frozenset({"slow"}), flips=("speed_edge",), first={"slow": ("speed_edge",)})
# Stage 24 (from stage 22, 95.53 %): its weakest rules were Detour (86.1 %: over a building whose roof +
# CLIMB_MARGIN_M is above the ceiling it said Climb to 25 of the 77 such test rows) and Lost link (66.2 %).
# hard13 adds to the hard11 rule every building Detour row with its roof or ceiling twin (a climb), climbs at
# ROOF_CLIMB_KEEP (the source has three climbs to a building detour), and every Lost link row with its link twin.
ROOF_CLIMB_KEEP = 0.3
EDGES13 = TwinMix(keep={"detour": 1.0, "climb": ROOF_CLIMB_KEEP, "lost_link": 1.0}, default_keep=0.0, other_keep=0.0,
                  rng="privswarm-sft24", only_first=frozenset({"detour", "climb", "lost_link"}),
                  flips=("roof", "ceiling", "link"),
                  first={"detour": ("ceiling", "roof"), "climb": ("ceiling", "roof"), "lost_link": ("link",)})
# Stage 25 (from stage 22 again): stage 24 (hard13) raised Detour 86.1 -> 90.4 % and Lost link 66.2 -> 70.8 % but
# dropped Climb 96.2 -> 90.0 %, saying Detour to 12..19 m roofs (read as 1xx m: the generator's only three-digit
# roofs start with a 1) and to 92..107 m ones under a 120 m ceiling. hard13d adds to hard13 every building Climb and
# Detour row beside its roof_digits twin (13 m <-> 130..139 m) where it has one, and beside a roof_near twin (the
# roof just across the climb limit) otherwise, at ROOF_NEAR_CLIMB_KEEP for climbs.
ROOF_NEAR_CLIMB_KEEP = 0.3
ROOF_DIGITS = TwinMix(keep={"climb": 1.0, "detour": 1.0}, default_keep=0.0, other_keep=0.0, rng="privswarm-sft25",
                      only_first=frozenset({"climb", "detour"}), flips=("roof_digits",),
                      first={"climb": ("roof_digits",), "detour": ("roof_digits",)})
ROOF_NEAR = TwinMix(keep={"climb": ROOF_NEAR_CLIMB_KEEP, "detour": 1.0}, default_keep=0.0, other_keep=0.0,
                    rng="privswarm-sft25n", only_first=frozenset({"climb", "detour"}), flips=("roof_near",),
                    first={"climb": ("roof_near",), "detour": ("roof_near",)})
# Stage 27 (from stage 26, the mean of stages 22, 24 and 25: test 95.50 %, dev 95.32 %): hard13d's rule on a new
# output (seed 14), scored by that mean, so the rows the mean gets wrong are the ones seen twice. Stage 28, the
# mean of stages 26 and 27, is the shipped default.
# Stage 29 (from stage 28, the mean of stages 26 and 27: test 95.77 %): 30 of its 127 test errors sit at a one-digit
# percent reading (scenarios.dataset.counterfactual.PERCENT_DIGIT_FIELDS): 15 Reduce speed to 3 or 4 m/s at 3..4 %
# visibility (2 m/s is right), 9 a task at a 1..9 % link, 6 no Land at a 2..6 % battery. hard15 adds to hard14's
# rule (on seed 15) rows beside a percent digits twin: the rules decided by such a reading more often, the others at
# DIGITS_OTHER_KEEP (their readings are mostly two-digit, so their twins are the one-digit side).
# Stage 31 (from stage 30, the mean of stages 28 and 29: test 95.87 %, dev 95.40 %): hard15's rule on seed 16, scored
# by stage 30. Stage 33 (from stage 32, the mean of stages 30 and 31: test 96.13 %, dev 95.75 %): the same on seed 17,
# scored by stage 32; the shipped default until stage 36 (test 96.40 %, dev 95.90 %). The pairs move errors as well
# as fix them: stage 29 alone fixed 38 of stage 28's test errors and made 38 new ones, 10 of them task rows answered
# with Return to home, Reduce speed or Land.
DIGITS_OTHER_KEEP = 0.04
DIGITS = TwinMix(keep={"slow": 0.5, "lost_link": 1.0, "critical_battery": 0.5, "stand_down": 1.0, "mission_end": 0.25,
                       "low_battery": 0.25}, default_keep=DIGITS_OTHER_KEEP, other_keep=0.0, rng="privswarm-sft29",
                 flips=tuple(PERCENT_DIGIT_FIELDS),
                 first={"slow": ("visibility_digits",), "lost_link": ("link_digits",),
                        "critical_battery": ("battery_digits",), "low_battery": ("battery_digits",)})
# Stage 34 (from stage 33): hard15's rule on seed 18 (hard18), scored by stage 33. Tried beside it, not kept: the
# same mix plus 1,149 task and Detour rows (6 %) beside their link twin under LOST_LINK_PCT (Return to home), since 16
# of stage 33's 19 Lost link test errors name the caption's task or a Detour. Both runs lifted Lost link 70.8 ->
# 78.5 %, but with the task pairs Critical battery fell 96.7 -> 92.6 % and test exact match was 96.10 % (dev 95.77 %)
# against hard18's 96.50 % (dev 96.00 %). Stage 35 is the mean of stages 33 and 34. Stage 36 (from stage 35: test
# 96.47 %, dev 95.98 %) is hard19, the same on seed 19 scored by stage 35; the shipped default until stage 38 (test
# 96.77 %, dev 96.30 %). Stages 37 and 38 are hard15's rule (`--mix hard15 --source`) on seeds 20 and 21, each from the
# stage before and scored by it: stage 37 test 97.00 %, dev 96.45 %; stage 38, the shipped default, test 97.53 %, dev
# 97.08 %. Tried and not kept: stage 39, the same on seed 22 from stage 38 (val 97.40 %, test 97.23 %, dev 97.22 %),
# and the mean of stages 38 and 39 (97.60 %, 97.43 %, 97.10 %). Over val, test and dev together (11,000 rows) the
# three are within 0.04 points of each other (stage 38 97.24 %), so one more round of this mix no longer gains.
TWIN_MIXES = {"twins": TWINS, "twins2": TWINS2, "twins3": TWINS3, "twins4": TWINS4, "twins5": TWINS5}


def _rows(path: Path) -> list[dict]:
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def _captions(paths: list[Path]) -> set[str]:
    return {r["caption"] for p in paths if p.exists() for r in _rows(p)}


def _held_out(seed0: Path) -> set[str]:
    """Captions of seed 0's val, test and heldout files: no stage trains on them."""
    return _captions([seed0 / f"{s}.jsonl" for s in ("val", "test", "heldout")])


def _keep_probability(eval_json: Path, floor: float, gain: float) -> dict[str, float]:
    """Per command kind: min(1, floor + gain * (1 - the evaluated model's exact match on it, to 0.1 %))."""
    by_kind = json.loads(eval_json.read_text())["results"]["model (mpc) / test"]["exact_match_by_type"]
    return {k: min(1.0, floor + (1.0 - round(v, 3)) * gain) for k, v in by_kind.items()}


def pool(seed0: Path, seed1: Path) -> list[dict]:
    held = _held_out(seed0)
    rows = [r for r in _rows(seed0 / "train.jsonl") + _rows(seed1 / "train.jsonl") if r["caption"] not in held]
    random.Random("privswarm-sft3").shuffle(rows)
    return rows


def weighted(seed0: Path, seed1: Path, eval_json: Path) -> list[dict]:
    rng = random.Random("privswarm-sft5")
    keep_p = _keep_probability(eval_json, WEIGHT_FLOOR, WEIGHT_GAIN)
    keep = [r for r in pool(seed0, seed1)[STAGE3_ROWS:] if rng.random() < keep_p[r["command_json"]["kind"]]]
    rng.shuffle(keep)
    return keep


def fresh(seed0: Path, seed1: Path, eval_json: Path) -> list[dict]:
    seen = _held_out(seed0)
    seen |= {r["caption"] for r in weighted(seed0, seed1, eval_json)}
    rows = [r for s in ("val", "test") for r in _rows(seed1 / f"{s}.jsonl") if r["caption"] not in seen]
    random.Random("privswarm-sft6").shuffle(rows)
    return rows


def seed2_weighted(seed0: Path, seed2: Path, eval_json: Path) -> list[dict]:
    keep_p = _keep_probability(eval_json, SEED2_FLOOR, SEED2_GAIN)
    held = _held_out(seed0)
    rng = random.Random("privswarm-sft7")
    rows = [r for s in ("train", "val", "test") for r in _rows(seed2 / f"{s}.jsonl") if r["caption"] not in held]
    keep = [r for r in rows if rng.random() < keep_p[r["command_json"]["kind"]]]
    rng.shuffle(keep)
    return keep


def seed3_natural(seed0: Path, seed3: Path) -> list[dict]:
    held = _held_out(seed0)
    rows = [r for r in _rows(seed3 / "train.jsonl") if r["caption"] not in held]
    random.Random("privswarm-sft8").shuffle(rows)
    return rows


def seed4_low_visibility(seed0: Path, seed4: Path) -> list[dict]:
    from uav_node.language.expert import LOW_VISIBILITY_PCT

    held = _held_out(seed0)
    rng = random.Random("privswarm-sft9")
    rows = [r for r in _rows(seed4 / "train.jsonl") if r["caption"] not in held
            and (r["state"]["visibility_pct"] < LOW_VISIBILITY_PCT or rng.random() < LOWVIS_OTHER_KEEP)]
    rng.shuffle(rows)
    return rows


def seed5_rules(seed0: Path, seed5: Path) -> list[dict]:
    from uav_node.language.expert import LOW_VISIBILITY_PCT, decide
    from uav_node.language.mission_state import MissionState

    held = _held_out(seed0)
    rng = random.Random("privswarm-sft10")
    keep = []
    for r in _rows(seed5 / "train.jsonl"):
        if r["caption"] in held:
            continue
        rule = decide(MissionState.model_validate(r["state"])).rule
        p = min(1.0, RULES_FLOOR + RULES_GAIN * (1.0 - STAGE8_RULE_EXACT[rule]))
        if r["state"]["visibility_pct"] < LOW_VISIBILITY_PCT:
            p = max(p, RULES_LOWVIS_KEEP)
        if rng.random() < p:
            keep.append(r)
    rng.shuffle(keep)
    return keep


def speed_band(seed0: Path, seed5: Path, seed6: Path) -> list[dict]:
    from uav_node.language.expert import visibility_speed_limit

    held = _held_out(seed0)
    rng = random.Random("privswarm-sft11")
    keep = []
    for r in _rows(seed5 / "train.jsonl") + _rows(seed6 / "train.jsonl"):
        if r["caption"] in held:
            continue
        st = r["state"]
        limit = visibility_speed_limit(st["visibility_pct"])
        if limit is None:
            copies = int(rng.random() < SPEEDBAND_OTHER_KEEP)
        elif st["ground_speed_ms"] > limit:
            copies = int(rng.random() < SPEEDBAND_ABOVE_KEEP)
        else:
            copies = 2 if st["phase"] == "returning" else 1
        keep.extend([r] * copies)
    rng.shuffle(keep)
    return keep


def _twin_row(row: dict, rng: random.Random, mix: TwinMix) -> dict | None:
    """`row`'s counterfactual twin as a dataset row, or None when no reading of its state has one."""
    from scenarios.dataset.counterfactual import twin
    from uav_node.language.captions import TRAIN_FAMILIES, render_caption
    from uav_node.language.commands import render, to_json
    from uav_node.language.expert import decide
    from uav_node.language.mission_state import MissionState

    state = MissionState.model_validate(row["state"])
    rule = decide(state).rule
    first_by_rule = mix.first if mix.first is not None else {r: (f,) for r, f in TWIN_FIRST.items()}
    first = list(first_by_rule.get(rule, ()))
    order = [f for f in mix.flips if f not in first]
    rng.shuffle(order)
    if rule in mix.only_first:
        order = []
    if len(first) > 1:  # a single first flip draws nothing, as when twins and twins2 were written
        rng.shuffle(first)
    order = first + order
    fam = next(f for f in TRAIN_FAMILIES if f.name == row["style"])
    for flip in order:
        moved = twin(state, flip, rng)
        if moved is None:
            continue
        caption = render_caption(moved, fam, rng, row["level"])
        if not caption.within_budget:
            continue
        command = decide(moved).command
        return {"id": f"t{row['id']}", "level": row["level"], "style": fam.name, "caption": caption.text,
                "command": render(command), "command_json": to_json(command), "state": moved.model_dump(mode="json")}
    return None


def twins(seed0: Path, sources: list[Path], mix: TwinMix = TWINS) -> list[dict]:
    from uav_node.language.expert import decide
    from uav_node.language.mission_state import MissionState

    held = _held_out(seed0)
    rng = random.Random(mix.rng)
    keep = []
    for r in [row for source in sources for row in _rows(source / "train.jsonl")]:
        if r["caption"] in held:
            continue
        rule = decide(MissionState.model_validate(r["state"])).rule
        if rng.random() < mix.keep.get(rule, mix.default_keep):
            t = _twin_row(r, rng, mix)
            if t is not None and t["caption"] not in held:
                keep.extend([r, t])
                continue
        if rng.random() < mix.other_keep:
            keep.append(r)
    rng.shuffle(keep)
    return keep


def hard(seed0: Path, source: Path, score_files: list[Path]) -> list[dict]:
    """The hard mix (module docstring) of `source`'s scored rows."""
    scores = {s["id"]: s for p in score_files for s in _rows(p)}
    held = _held_out(seed0)
    rng = random.Random("privswarm-sft19")
    keep = []
    for r in [row for split in ("train", "val", "test") for row in _rows(source / f"{split}.jsonl")]:
        s = scores.get(r["id"])
        if s is None or r["caption"] in held:
            continue
        if not s["exact"]:
            keep.extend([r] * HARD_WRONG_COPIES)
        elif s["min_p"] < HARD_MIN_P or rng.random() < HARD_OTHER_KEEP:
            keep.append(r)
    rng.shuffle(keep)
    return keep


def hard_with_speed_edges(seed0: Path, source: Path, score_files: list[Path]) -> list[dict]:
    """The hard11 and hard12 mixes: the hard mix of `source` plus its slow rows' speed-edge pairs, shuffled together."""
    rows = hard(seed0, source, score_files) + twins(seed0, [source], SPEED_EDGES)
    random.Random("privswarm-sft22").shuffle(rows)
    return rows


def hard_with_edges(seed0: Path, source: Path, score_files: list[Path]) -> list[dict]:
    """The hard13 mix: hard_with_speed_edges plus the EDGES13 pairs of `source`, shuffled together."""
    rows = hard_with_speed_edges(seed0, source, score_files) + twins(seed0, [source], EDGES13)
    random.Random("privswarm-sft24").shuffle(rows)
    return rows


def hard_with_roof_edges(seed0: Path, source: Path, score_files: list[Path]) -> list[dict]:
    """The hard13d and hard14 mixes: hard_with_edges plus `source`'s ROOF_DIGITS pairs, and ROOF_NEAR pairs for the
    building rows without one."""
    digits = twins(seed0, [source], ROOF_DIGITS)
    paired = {r["id"] for r in digits}
    near = [r for r in twins(seed0, [source], ROOF_NEAR) if r["id"].removeprefix("t") not in paired]
    rows = hard_with_edges(seed0, source, score_files) + digits + near
    random.Random("privswarm-sft25").shuffle(rows)
    return rows


def hard_with_digit_edges(seed0: Path, source: Path, score_files: list[Path]) -> list[dict]:
    """The hard15 mix: hard_with_roof_edges plus `source`'s DIGITS pairs, shuffled together."""
    rows = hard_with_roof_edges(seed0, source, score_files) + twins(seed0, [source], DIGITS)
    random.Random("privswarm-sft29").shuffle(rows)
    return rows


# The hard mixes' rules, by the name of the mix that introduced each and the function that writes it.
HARD_RULES = {"hard": hard, "hard11": hard_with_speed_edges, "hard13": hard_with_edges,
              "hard13d": hard_with_roof_edges, "hard15": hard_with_digit_edges}
# Every hard mix a stage trained on: its rule and the seed of the generator output it was written from (`--seedN`).
# A new round needs no name here: `--mix hard15 --source DIR` is hard15's rule on any output (stage 37: seed 20).
HARD_ROUNDS = {"hard": ("hard", 9), "hard10": ("hard", 10), "hard11": ("hard11", 11), "hard12": ("hard11", 12),
               "hard13": ("hard13", 13), "hard13d": ("hard13d", 13), "hard14": ("hard13d", 14),
               **{f"hard{n}": ("hard15", n) for n in range(15, 20)}}
# The other mixes' generator outputs, by seed (seed1 for weighted and fresh).
OTHER_SOURCES = {"seed2": 2, "seed3": 3, "lowvis": 4, "rules": 5, "speedband": 6, "twins": 6, "twins2": 6,
                 "twins3": 6, "twins4": 7, "twins5": 8}
# `privswarm dataset generate --seed N` arguments of each seed's output.
SEED_OUTPUTS = {1: "--n 120000", 2: "--n 60000 --heldout 0", **dict.fromkeys(range(3, 10), "--n 120000 --heldout 0"),
                **dict.fromkeys(range(10, 20), "--n 60000 --heldout 0")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed0", type=Path, required=True, help="privswarm dataset generate --seed 0 output")
    for n, args in SEED_OUTPUTS.items():
        ap.add_argument(f"--seed{n}", type=Path, help=f"privswarm dataset generate --seed {n} {args} output")
    ap.add_argument("--source", type=Path, help="the mix's generator output, in place of its --seedN (any seed)")
    ap.add_argument("--scores", type=Path, nargs="+", help="score_rows.py output (the hard mixes)")
    ap.add_argument("--eval", type=Path, help="the previous default's eval-mpc.json (weighted, fresh, seed2)")
    ap.add_argument("--mix", choices=("weighted", "fresh", "seed2", "seed3", "lowvis", "rules", "speedband",
                                      *HARD_ROUNDS, *TWIN_MIXES), required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    seed = HARD_ROUNDS[a.mix][1] if a.mix in HARD_ROUNDS else OTHER_SOURCES.get(a.mix, 1)
    source = a.source or getattr(a, f"seed{seed}")
    if source is None:
        ap.error(f"--mix {a.mix} needs --seed{seed} or --source")
    if a.eval is None and a.mix not in ("seed3", "lowvis", "rules", "speedband", *HARD_ROUNDS, *TWIN_MIXES):
        ap.error(f"--mix {a.mix} needs --eval")
    if a.mix in HARD_ROUNDS:
        if not a.scores:
            ap.error(f"--mix {a.mix} needs --scores")
        rows = HARD_RULES[HARD_ROUNDS[a.mix][0]](a.seed0, source, a.scores)
    elif a.mix == "seed3":
        rows = seed3_natural(a.seed0, source)
    elif a.mix == "lowvis":
        rows = seed4_low_visibility(a.seed0, source)
    elif a.mix in ("twins4", "twins5"):
        rows = twins(a.seed0, [source], TWIN_MIXES[a.mix])
    elif a.mix in ("speedband", "twins", "twins2", "twins3"):  # seed 5's rows beside the source's (seed 6)
        if a.seed5 is None:
            ap.error(f"--mix {a.mix} needs --seed5 too")
        if a.mix == "speedband":
            rows = speed_band(a.seed0, a.seed5, source)
        else:
            rows = twins(a.seed0, [a.seed5, source], TWIN_MIXES[a.mix])
    elif a.mix == "rules":
        rows = seed5_rules(a.seed0, source)
    elif a.mix == "seed2":
        rows = seed2_weighted(a.seed0, source, a.eval)
    else:
        rows = (weighted if a.mix == "weighted" else fresh)(a.seed0, source, a.eval)
    a.out.mkdir(parents=True, exist_ok=True)
    with open(a.out / "train.jsonl", "w", encoding="utf-8") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    shutil.copyfile(a.seed0 / "val.jsonl", a.out / "val.jsonl")
    print(f"{a.mix}: {len(rows)} rows -> {a.out}")


if __name__ == "__main__":
    main()
