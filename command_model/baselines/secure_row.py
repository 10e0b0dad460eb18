"""The MPC row of the comparison: commands generated under 3-party secret sharing, timed and metered.

As `command_model.secure_eval` (three parties on threads over the in-memory transport, weights shared by party 0,
the prompts' one-hots by party 1 standing in for the UAV), but as the daemons run it: every request runs all
`MAX_COMMAND_TOKENS` decode steps (no end-token stop, which would tell the parties the command's length). The
timer and the meter start once the weights (shared once, at a deployment's set-up) and the prompt (here shared by
party 1; in a deployment by the UAV, whose bits the daemons convert, not timed here) are in shares. The UAV's
upload is what `protocol.mpc.io.client_share_bits` makes of the prompt's one-hot (seeds and the bit-packed
component), and its download the three parties' `output_for_client` messages for the tokens.

In-process parties have no network: latency here is compute plus the in-memory transport, below what the
Zenoh deployment takes (README: `privswarm bench gpt2`).
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

from command_model.generate import MAX_COMMAND_TOKENS
from command_model.tokenizer import COMMAND_TOKEN, EOS_TOKEN, load_tokenizer

SECURE_TIMEOUT_S = 3600.0  # one batch's secure generation on two shared cores, all decode steps


def _program(party, config, weights: dict[str, torch.Tensor], padded: torch.Tensor, lengths: list[int],
             vocab: int, max_new: int) -> dict:
    from parties.gpt2 import SecureGPT2
    from protocol.mpc import io

    torch.set_num_threads(1)
    shared = {k: io.share_from_party(party, 0, v, v.shape) for k, v in weights.items()}
    onehot = torch.nn.functional.one_hot(padded, vocab).to(torch.int64)
    prompt = io.share_from_party(party, 1, onehot, onehot.shape, frac=0)
    before, started = party.meter.snapshot(), time.perf_counter()
    tokens = SecureGPT2(party, config.gpt2_shape(), shared).generate(prompt, lengths, max_new)
    seconds = time.perf_counter() - started
    after = party.meter.snapshot()
    to_client = io.output_for_client(tokens)
    return {"tokens": io.reveal(tokens).tolist(), "seconds": seconds, "rounds": after.rounds - before.rounds,
            "bytes": after.bytes_sent - before.bytes_sent,
            "to_client_bytes": to_client.numel() * to_client.element_size()}


def upload_bytes(onehot: torch.Tensor) -> int:
    """What a UAV uploads to the three parties for one prompt's one-hot (seed-compressed, bit-packed)."""
    from protocol.mpc import io

    return sum(m.upload_bytes() for m in io.client_share_bits(onehot, b"\0" * 16, 0))


BATCH = 4
"""Captions per secure batch: the demo's swarm of four UAVs (the daemons batch a swarm's requests)."""


def _secure_batch(config, weights, tokenizer, captions: list[str]) -> dict:
    """One left-padded batch under MPC: its commands, wall time, rounds and bytes."""
    from parties.gpt2 import usable_steps
    from protocol.mpc.runner import run_local

    eos_id = tokenizer.convert_tokens_to_ids(EOS_TOKEN)
    prompts = tokenizer([c + COMMAND_TOKEN for c in captions], add_special_tokens=False)["input_ids"]
    lengths = [len(p) for p in prompts]
    total = max(lengths)
    max_new = min(MAX_COMMAND_TOKENS, usable_steps(min(lengths), config.n_positions))
    padded = torch.full((len(prompts), total), eos_id, dtype=torch.long)
    for k, p in enumerate(prompts):
        padded[k, total - len(p):] = torch.tensor(p)
    results = run_local(_program, config, weights, padded, lengths, config.vocab_size, max_new,
                        timeout_s=SECURE_TIMEOUT_S)
    texts = []
    for k, ids in enumerate(results[0]["tokens"]):
        ids = ids[: usable_steps(lengths[k], config.n_positions)]
        texts.append(tokenizer.decode(ids[: ids.index(eos_id)] if eos_id in ids else ids))
    return {"commands": texts, "decode_steps": max_new, "wall_s": max(r["seconds"] for r in results),
            "rounds": max(r["rounds"] for r in results), "party_bytes": sum(r["bytes"] for r in results),
            "upload_bytes": sum(upload_bytes(torch.nn.functional.one_hot(torch.tensor(p), config.vocab_size))
                                for p in prompts),
            "download_bytes": sum(r["to_client_bytes"] for r in results)}


def secure_commands(model_dir: Path, captions: list[str], batch: int = BATCH) -> dict:
    """The parties' command for each caption, in batches of `batch` in caption order, with each batch's wall time,
    rounds and bytes (per command: the totals over the captions)."""
    from parties.weights import load_hf_gpt2

    config, weights = load_hf_gpt2(model_dir)
    tokenizer = load_tokenizer(model_dir)
    batches = [_secure_batch(config, weights, tokenizer, captions[i:i + batch])
               for i in range(0, len(captions), batch)]
    n = len(captions)
    return {"commands": [c for b in batches for c in b["commands"]], "batch": batch, "batches": len(batches),
            "decode_steps": [b["decode_steps"] for b in batches],
            "batch_wall_s": [b["wall_s"] for b in batches],
            "wall_s": float(sorted(b["wall_s"] for b in batches)[len(batches) // 2]),
            "rounds": [b["rounds"] for b in batches],
            "party_bytes_per_command": sum(b["party_bytes"] for b in batches) / n,
            "uav_upload_bytes_per_command": sum(b["upload_bytes"] for b in batches) / n,
            "uav_download_bytes_per_command": sum(b["download_bytes"] for b in batches) / n}
