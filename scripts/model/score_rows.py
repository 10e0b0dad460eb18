"""Score dataset rows with a trained command model, for hard-example mining (`sft_mix.py --mix hard`).

One teacher-forced forward per row gives, for every command token, the probability the model
gives the right token and whether it is the model's first choice.  Greedy decoding writes the
right command exactly when the right token is the first choice at every step (the prefix it
conditions on is then the right one too), so `exact` here is what `privswarm eval` would
count, without generating; `min_p` is how close the row is to being got wrong.

Writes one JSON line per row: {"id", "exact", "min_p", "nll"}. A row too long for the model's positions
is left out and counted (training drops such rows too, and the hard mix draws only from scored rows).

    python scripts/model/score_rows.py MODEL_DIR ROWS.jsonl OUT.jsonl [--limit N] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

from command_model import data
from command_model.generate import load_model
from command_model.tokenizer import EOS_TOKEN

BATCH_SIZE = 64  # rows of one token length per forward; the generator's batch size too


@torch.inference_mode()
def score(model, tokenizer, rows: list[dict]) -> list[dict]:
    """Per-row exactness, least right-token probability and summed NLL of the command, in row order, for the
    rows that fit the model's positions (the others are left out: the caller counts them)."""
    examples, _ = data.encode_examples(tokenizer, rows, sys.maxsize)  # keep all, to know which row is which
    by_len: dict[int, list[int]] = defaultdict(list)
    for i, e in enumerate(examples):
        if len(e.ids) <= model.config.n_positions:
            by_len[len(e.ids)].append(i)
    out: dict[int, dict] = {}
    for members in by_len.values():
        for start in range(0, len(members), BATCH_SIZE):
            idx = members[start:start + BATCH_SIZE]
            ids = torch.tensor([examples[i].ids for i in idx], dtype=torch.long)
            logp = torch.log_softmax(model(ids).logits.float(), -1)
            for k, i in enumerate(idx):
                n0 = examples[i].n_prompt
                target = ids[k, n0:]
                pred = logp[k, n0 - 1:-1]
                lp = pred.gather(1, target[:, None])[:, 0]
                out[i] = {"id": rows[i]["id"], "exact": bool((pred.argmax(-1) == target).all()),
                          "min_p": round(float(lp.min().exp()), 5), "nll": round(float(-lp.sum()), 5)}
    return [out[i] for i in sorted(out)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("rows", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--limit", type=int)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--functions", choices=("mpc", "exact"), default="mpc")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model, tokenizer = load_model(a.model, a.functions)
    assert tokenizer.convert_tokens_to_ids(EOS_TOKEN) != tokenizer.unk_token_id
    rows = data.read_jsonl(a.rows, a.limit)
    t0 = time.monotonic()
    scored = score(model, tokenizer, rows)
    took = time.monotonic() - t0
    with open(a.out, "w", encoding="utf-8") as f:
        for s in scored:
            f.write(json.dumps(s) + "\n")
    exact = sum(s["exact"] for s in scored) / max(len(scored), 1)
    skipped = len(rows) - len(scored)
    print(f"{len(scored)} rows in {took:.1f} s; exact (teacher-forced argmax) {exact:.2%}; {skipped} rows longer "
          f"than the model's {model.config.n_positions} positions left out -> {a.out}")


if __name__ == "__main__":
    main()
