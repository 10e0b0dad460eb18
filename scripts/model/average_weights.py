"""Average the weights of fine-tuned command models of the same shape (uniform "model soup").

Two fine-tuning stages from the same starting point that trade errors between rules (one better at
Climb, the other at Detour, say) average into a model better than either: stage 10 (the default before stage 13)
is the mean of stage 9's and stage 9b's weights (docs/model-history/README.md).  Every file except
model.safetensors is copied from the last model named, so the tokenizer and config must agree;
that is checked before anything is written.  averaged.json records which models were averaged (and each
one's training summary), so the model card can say the weights are a mean and not the last run's.

  python scripts/model/average_weights.py runs/sft10 runs/sft11 --out runs/stage10
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

SHAPE_KEYS = ("n_layer", "n_embd", "n_head", "n_positions", "vocab_size")


AVERAGED_FILE = "averaged.json"


def _summary(model: Path) -> dict:
    """What the card needs of a source model: its directory and its training run's headline figures."""
    path = model / "training.json"
    t = json.loads(path.read_text()) if path.exists() else {}
    return {"model": str(model), **{k: t[k] for k in ("steps", "best_val_loss", "wall_minutes", "stop_reason")
                                    if k in t}}


def average(models: list[Path], out: Path) -> None:
    """Write the element-wise mean of the models' weights (accumulated in float64) to out."""
    configs = [json.loads((m / "config.json").read_text()) for m in models]
    tokenizers = {(m / "tokenizer.json").read_bytes() for m in models}
    if len({tuple(c[k] for k in SHAPE_KEYS) for c in configs}) != 1 or len(tokenizers) != 1:
        raise SystemExit("the models differ in shape or tokenizer: their weights cannot be averaged")
    weights = [load_file(str(m / "model.safetensors")) for m in models]
    if len({frozenset(w) for w in weights}) != 1:
        raise SystemExit("the models hold different tensors")
    mean = {k: (sum(w[k].to(torch.float64) for w in weights) / len(weights)).to(weights[-1][k].dtype)
            for k in weights[-1]}
    out.mkdir(parents=True, exist_ok=True)
    for f in models[-1].iterdir():
        if f.is_file() and f.name != "model.safetensors":
            shutil.copyfile(f, out / f.name)
    save_file(mean, str(out / "model.safetensors"), metadata={"format": "pt"})
    (out / AVERAGED_FILE).write_text(json.dumps({"models": [_summary(m) for m in models]}, indent=2) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", type=Path, nargs="+", help="saved model directories (privswarm train sft --out)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    if len(a.models) < 2:
        ap.error("name at least two models")
    average(a.models, a.out)
    print(f"mean of {len(a.models)} models -> {a.out}")


if __name__ == "__main__":
    main()
