"""Probe a command model with short "returning in low visibility" captions on both sides of the speed limit.

Why: in the urban-8 demo a returning UAV in fog, already under its visibility band's limit, was told
"Reduce speed" cycle after cycle and never went home.  The expert's answer depends only on the speed:
above the band's limit -> Reduce speed to it, at or under it -> Return to home.  These captions state
nothing else that matters, in three phrasings, so a model that answers by the phase and the fog alone
gets one side wrong.  Under the limit: speeds 0..4 m/s written eight ways (96 captions, the set the model
card's figures count); above it: 48 captions at 6..11 m/s.

  python scripts/model/probe_return.py command_model/default --out bench-results/probe-return.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

VISIBILITIES_PCT = (37, 40, 45, 48)  # all in the < 50 % band: limit 4 m/s (uav_node.language.expert)
UNDER_SPEEDS = ("0", "0.1", "0.5", "1", "1.0", "2", "3", "4")  # at or under the limit, as captions write them
ABOVE_SPEEDS = ("6", "7.5", "9", "11")  # at least THRESHOLD_GAP over the limit, as the generator samples
PHRASINGS = (
    "on the way home, current speed {sp} m/s, visibility {vis}%, charge 42%.",
    "Returning to base; visibility {vis}%; ground speed {sp} m/s; 55% battery",
    "you are returning home; you are doing {sp} m/s; you are at 45% charge; your visibility is {vis}%.",
)


def probe_captions() -> list[tuple[str, str]]:
    """(caption, the expert's command) for every probe."""
    from uav_node.language.commands import ReduceSpeed, ReturnToHome, render
    from uav_node.language.expert import visibility_speed_limit

    out = []
    for speeds in (UNDER_SPEEDS, ABOVE_SPEEDS):
        for sp in speeds:
            for vis in VISIBILITIES_PCT:
                limit = visibility_speed_limit(vis)
                want = render(ReduceSpeed(speed_ms=limit) if float(sp) > limit else ReturnToHome())
                out += [(p.format(sp=sp, vis=vis), want) for p in PHRASINGS]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="a command model directory")
    ap.add_argument("--out", type=Path, help="JSON report")
    a = ap.parse_args()
    import torch

    from command_model.generate import generate_commands, load_model

    torch.set_num_threads(2)
    model, tokenizer = load_model(a.model, "mpc")
    probes = probe_captions()
    preds = generate_commands(model, tokenizer, [c for c, _ in probes])
    sides: dict[str, list[int]] = {"under the limit (Return to home)": [0, 0], "above it (Reduce speed)": [0, 0]}
    for (_, want), got in zip(probes, preds, strict=True):
        side = sides["under the limit (Return to home)" if want == "Return to home" else "above it (Reduce speed)"]
        side[0] += int(got == want)
        side[1] += 1
    for name, (right, n) in sides.items():
        print(f"{name}: {right} of {n} right")
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"model": str(a.model), "right": {k: v[0] for k, v in sides.items()},
                                     "n": {k: v[1] for k, v in sides.items()},
                                     "probes": [{"caption": c, "expert": w, "model": p}
                                                for (c, w), p in zip(probes, preds, strict=True)]}, indent=2))


if __name__ == "__main__":
    main()
