"""Build the fine-tuning mixes of the shipped command model's last stages from `privswarm dataset generate` output.

The model card (command_model/default/README.md, dataset.json) names each stage's training rows; this script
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

Each mix is written as DIR/train.jsonl plus seed 0's val.jsonl (early stopping on the same rows every stage).

  python scripts/sft_mix.py --seed0 data/dataset --seed1 data/seed1 \
      --eval command_model/default/stage3-eval-mpc.json --mix weighted --out data/sft5

`--eval` is the stage-3 model's report for the weighted and fresh mixes, kept beside the shipped model as
stage3-eval-mpc.json; for seed2 (`--seed2 data/seed2`, which is `privswarm dataset generate --seed 2
--n 60000 --heldout 0`) it is the stage-5 model's report, kept as previous-eval-mpc.json.
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
from pathlib import Path

STAGE3_ROWS = 36_000  # rows of the pool the previous stage (sft3) trained on, in pool order
WEIGHT_FLOOR = 0.35  # keep probability of a kind the previous model never got wrong
WEIGHT_GAIN = 5.0  # per unit of error rate: kinds at <= 87 % exact match are always kept
SEED2_FLOOR = 0.5  # stage 6: stage 4's weighting cost Hold 4.5 points until stage 5 restored it; keep more
SEED2_GAIN = 3.0  # per unit of error rate: kinds at <= 83.3 % exact match are always kept
LOWVIS_OTHER_KEEP = 0.25  # stage 9: rows at good visibility, kept so the rules there are not forgotten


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
    from scenarios.expert import LOW_VISIBILITY_PCT

    held = _held_out(seed0)
    rng = random.Random("privswarm-sft9")
    rows = [r for r in _rows(seed4 / "train.jsonl") if r["caption"] not in held
            and (r["state"]["visibility_pct"] < LOW_VISIBILITY_PCT or rng.random() < LOWVIS_OTHER_KEEP)]
    rng.shuffle(rows)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed0", type=Path, required=True, help="privswarm dataset generate --seed 0 output")
    ap.add_argument("--seed1", type=Path, help="privswarm dataset generate --seed 1 --n 120000 output")
    ap.add_argument("--seed2", type=Path, help="privswarm dataset generate --seed 2 --n 60000 --heldout 0 output")
    ap.add_argument("--seed3", type=Path, help="privswarm dataset generate --seed 3 --n 120000 --heldout 0 output")
    ap.add_argument("--seed4", type=Path, help="privswarm dataset generate --seed 4 --n 120000 --heldout 0 output")
    ap.add_argument("--eval", type=Path, help="the previous default's eval-mpc.json (weighted, fresh, seed2)")
    ap.add_argument("--mix", choices=("weighted", "fresh", "seed2", "seed3", "lowvis"), required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    source = {"seed2": "seed2", "seed3": "seed3", "lowvis": "seed4"}.get(a.mix, "seed1")
    if getattr(a, source) is None:
        ap.error(f"--mix {a.mix} needs --{source}")
    if a.eval is None and a.mix not in ("seed3", "lowvis"):
        ap.error(f"--mix {a.mix} needs --eval")
    if a.mix == "seed3":
        rows = seed3_natural(a.seed0, a.seed3)
    elif a.mix == "lowvis":
        rows = seed4_low_visibility(a.seed0, a.seed4)
    elif a.mix == "seed2":
        rows = seed2_weighted(a.seed0, a.seed2, a.eval)
    else:
        rows = (weighted if a.mix == "weighted" else fresh)(a.seed0, a.seed1, a.eval)
    a.out.mkdir(parents=True, exist_ok=True)
    with open(a.out / "train.jsonl", "w", encoding="utf-8") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    shutil.copyfile(a.seed0 / "val.jsonl", a.out / "val.jsonl")
    print(f"{a.mix}: {len(rows)} rows -> {a.out}")


if __name__ == "__main__":
    main()
