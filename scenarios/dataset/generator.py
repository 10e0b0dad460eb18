"""The synthetic caption -> command dataset: seeded generation, disjoint splits, a held-out style set.

Every sample is drawn from its own `random.Random`, seeded from (seed, stream, index) by a
string (hashed with SHA-512 by `random`, independent of PYTHONHASHSEED), so a dataset is a
pure function of its seed: the same seed writes byte-identical files, on any machine.

The train/val/test pool holds unique captions only (a repeated caption is skipped and the
next index drawn), so no caption can sit in two splits.  A draw whose caption plus command
would not fit the command model's context (captions.TOKEN_LIMIT, estimated) is skipped too;
the manifest counts both.  heldout.jsonl is written in the
held-out style family, which never appears in the pool.
"""

from __future__ import annotations

import json
import random
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from scenarios.dataset.sampler import LEVELS, sample_state
from uav_node.language.captions import HELDOUT_FAMILY, TRAIN_FAMILIES, Family, render_caption
from uav_node.language.commands import render, to_json
from uav_node.language.expert import decide

GENERATOR_VERSION = "3"  # bump whenever a change alters the samples a seed produces
LEVEL_WEIGHTS = (0.3, 0.4, 0.3)  # curriculum levels 1, 2, 3
SPLITS = (("train", 0.8), ("val", 0.1), ("test", 0.1))
HELDOUT_SPLIT = "heldout"
DEFAULT_N = 30000
DEFAULT_HELDOUT = 1000
PROGRESS_EVERY = 250  # samples between progress callbacks
MAX_DRAWS_PER_SAMPLE = 20  # give up if captions repeat this much: the generator lost its diversity

Progress = Callable[[int, int], None]


def _rng(seed: int, stream: str, index: int) -> random.Random:
    return random.Random(f"privswarm-dataset/v{GENERATOR_VERSION}/{seed}/{stream}/{index}")


def make_sample(seed: int, stream: str, index: int, families: tuple[Family, ...]) -> tuple[dict, str, bool]:
    """One sample, the expert rule that labelled it and whether it fits the model's context."""
    rng = _rng(seed, stream, index)
    level = rng.choices(LEVELS, weights=LEVEL_WEIGHTS)[0]
    fam = rng.choice(families)
    state = sample_state(rng, level)
    decision = decide(state)
    caption = render_caption(state, fam, rng, level)
    sample = {"id": f"{stream[0]}{index:06d}", "level": level, "style": fam.name, "caption": caption.text,
              "command": render(decision.command), "command_json": to_json(decision.command),
              "state": state.model_dump(mode="json")}
    return sample, decision.rule, caption.within_budget


def _unique(n: int, seed: int, stream: str, families: tuple[Family, ...], progress: Progress | None,
            done: int, total: int) -> tuple[list[dict], list[str], dict[str, int]]:
    samples: list[dict] = []
    rules: list[str] = []
    seen: set[str] = set()
    index = 0
    skipped = {"duplicate_caption": 0, "over_token_budget": 0}
    while len(samples) < n:
        if index > MAX_DRAWS_PER_SAMPLE * (n + 1):
            raise RuntimeError(f"only {len(samples)} usable captions after {index} draws")
        sample, rule, fits = make_sample(seed, stream, index, families)
        index += 1
        if not fits:  # the command model's trainer would drop it: draw the next one instead
            skipped["over_token_budget"] += 1
            continue
        if sample["caption"] in seen:
            skipped["duplicate_caption"] += 1
            continue
        seen.add(sample["caption"])
        samples.append(sample)
        rules.append(rule)
        if progress is not None and (len(samples) % PROGRESS_EVERY == 0 or len(samples) == n):
            progress(done + len(samples), total)
    return samples, rules, skipped


def generate(n: int = DEFAULT_N, seed: int = 0, progress: Progress | None = None) -> list[dict]:
    """`n` samples with unique captions in the training style families (before splitting)."""
    return _unique(n, seed, "sample", TRAIN_FAMILIES, progress, 0, n)[0]


def generate_heldout(n: int = DEFAULT_HELDOUT, seed: int = 0, progress: Progress | None = None) -> list[dict]:
    """`n` samples in the held-out style family: the out-of-distribution robustness set."""
    return _unique(n, seed, HELDOUT_SPLIT, (HELDOUT_FAMILY,), progress, 0, n)[0]


def split(samples: list[dict], seed: int) -> dict[str, list[dict]]:
    """A seeded 80/10/10 shuffle split (captions are unique, so the splits are disjoint)."""
    order = list(range(len(samples)))
    random.Random(f"privswarm-dataset/v{GENERATOR_VERSION}/{seed}/split").shuffle(order)
    out: dict[str, list[dict]] = {}
    start = 0
    for i, (name, share) in enumerate(SPLITS):
        end = len(order) if i == len(SPLITS) - 1 else start + round(share * len(order))
        out[name] = [samples[j] for j in order[start:end]]
        start = end
    return out


def _command_type(sample: dict) -> str:
    from uav_node.language.commands import from_json

    return type(from_json(sample["command_json"])).__name__


def _stats(samples: list[dict], rules: list[str] | None = None) -> dict:
    stats = {"count": len(samples),
             "command_types": dict(sorted(Counter(map(_command_type, samples)).items())),
             "levels": {str(k): v for k, v in sorted(Counter(s["level"] for s in samples).items())},
             "styles": dict(sorted(Counter(s["style"] for s in samples).items()))}
    if rules is not None:
        stats["expert_rules"] = dict(sorted(Counter(rules).items()))
    return stats


def _write_jsonl(path: Path, samples: list[dict]) -> None:
    with path.open("w", encoding="utf-8", newline="\n") as f:
        for s in samples:
            f.write(json.dumps(s, ensure_ascii=False) + "\n")


def write_dataset(out_dir: str | Path, n: int = DEFAULT_N, seed: int = 0, progress: Progress | None = None,
                  heldout: int = DEFAULT_HELDOUT) -> dict:
    """Write train/val/test/heldout .jsonl and manifest.json into `out_dir`; returns the manifest."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    total = n + heldout
    pool, pool_rules, skipped = _unique(n, seed, "sample", TRAIN_FAMILIES, progress, 0, total)
    held, held_rules, held_skipped = _unique(heldout, seed, HELDOUT_SPLIT, (HELDOUT_FAMILY,), progress, n, total)
    splits = split(pool, seed)
    rule_of = {s["id"]: r for s, r in zip(pool, pool_rules, strict=True)}
    for name, samples in splits.items():
        _write_jsonl(out / f"{name}.jsonl", samples)
    _write_jsonl(out / f"{HELDOUT_SPLIT}.jsonl", held)
    manifest = {
        "generator": "scenarios.dataset.generator", "generator_version": GENERATOR_VERSION, "seed": seed,
        "counts": {**{k: len(v) for k, v in splits.items()}, HELDOUT_SPLIT: len(held)},
        "skipped_draws": {"pool": skipped, HELDOUT_SPLIT: held_skipped},
        "level_weights": dict(zip(map(str, LEVELS), LEVEL_WEIGHTS, strict=True)),
        "style_families": {"train_val_test": [f.name for f in TRAIN_FAMILIES], HELDOUT_SPLIT: [HELDOUT_FAMILY.name]},
        "pool": _stats(pool, pool_rules),
        "splits": {k: _stats(v, [rule_of[s["id"]] for s in v]) for k, v in splits.items()},
        HELDOUT_SPLIT: _stats(held, held_rules),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return manifest
