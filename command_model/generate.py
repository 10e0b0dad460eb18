"""Plaintext greedy generation of commands from captions, with exact or MPC-aware functions.

Prompts are grouped by token length, so a batch never needs padding and every row sees
the same positions as it would alone (the secure runtime left-pads instead and masks;
both give the same tokens as an unbatched run).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import torch

from command_model.tokenizer import COMMAND_TOKEN, EOS_TOKEN, load_tokenizer
from parties import mpc_aware

MAX_COMMAND_TOKENS = 39
"""Decode steps of a GPT-2 command model: the longest canonical command of the language in the shipped tokenizer
plus its end token. Digits are one token each, so the longest command has every number at its most characters
within its bounds: 'Move to position (-499.9, -499.9, -100.5) at 19.9 m/s, maintain formation spacing' is 38
tokens. Every request runs all of them (no end-token stop, which would tell the parties the command's length), so
any command of the language fits and no step is wasted; tests/command_model/test_command_length.py checks it."""


def load_model(directory: Path, functions: str = "mpc"):
    """A saved command model and its tokenizer; functions 'mpc' (what the parties compute) or 'exact'.

    A lean command model (command_model.lean) computes only functions the parties compute exactly (ReLU, the
    quantised 1/L), so both settings load the same model."""
    from transformers import GPT2LMHeadModel

    from command_model import lean

    if lean.is_lean_dir(Path(directory)):
        if functions not in ("mpc", "exact"):
            raise ValueError("functions must be 'mpc' or 'exact'")
        model = lean.load(Path(directory))
        lean.check_codec(model.cfg)
        return model, load_tokenizer(directory)

    model = GPT2LMHeadModel.from_pretrained(str(directory), local_files_only=True, attn_implementation="eager")
    model.eval()
    if functions == "mpc":
        mpc_aware.install(model)
    elif functions != "exact":
        raise ValueError("functions must be 'mpc' or 'exact'")
    return model, load_tokenizer(directory)


@torch.inference_mode()
def greedy(model, prompts: list[list[int]], eos_id: int, max_new: int = MAX_COMMAND_TOKENS,
           batch_size: int = 64) -> list[list[int]]:
    """Greedy continuation of each prompt (token ids), stopping at EOS (not included)."""
    by_len: dict[int, list[int]] = defaultdict(list)
    for i, p in enumerate(prompts):
        by_len[len(p)].append(i)
    out: list[list[int]] = [[] for _ in prompts]
    limit = model.config.n_positions
    for length, members in by_len.items():
        for start in range(0, len(members), batch_size):
            rows = members[start:start + batch_size]
            ids = torch.tensor([prompts[i] for i in rows], dtype=torch.long)
            steps = min(max_new, limit - length)
            res = model(ids, use_cache=True)
            past, logits = res.cache, res.logits[:, -1]
            done = torch.zeros(len(rows), dtype=torch.bool)
            for t in range(steps):
                nxt = logits.argmax(-1)
                for k, i in enumerate(rows):
                    if not done[k] and int(nxt[k]) != eos_id:
                        out[i].append(int(nxt[k]))
                done |= nxt == eos_id
                if bool(done.all()) or t == steps - 1:
                    break
                pos = torch.full((len(rows), 1), length + t, dtype=torch.long)
                res = model(nxt[:, None], cache=past, position_ids=pos, use_cache=True)
                past, logits = res.cache, res.logits[:, -1]
    return out


def lean_prompts(model, tokenizer, captions: list[str]) -> list[list[int]]:
    """The lean model's prompts: caption + COMMAND_TOKEN, cut from the left to leave room for the slots (as the
    UAV cuts them, uav_node.command_source)."""
    from command_model import lean

    return lean.prompt_ids(model.cfg, tokenizer, captions)


@torch.inference_mode()
def lean_tokens(model, prompts: list[list[int]], batch_size: int = 64) -> list[list[int]]:
    """Every slot's token for each prompt (left-padded batches of similar length, as the parties batch)."""
    from command_model.lean import left_pad

    order = sorted(range(len(prompts)), key=lambda i: len(prompts[i]))
    out: list[list[int]] = [[] for _ in prompts]
    for start in range(0, len(order), batch_size):
        rows = order[start:start + batch_size]
        ids, lengths = left_pad([prompts[i] for i in rows], 0)
        for k, t in zip(rows, model.predict(ids, lengths).tolist(), strict=True):
            out[k] = t
    return out


def generate_commands(model, tokenizer, captions: list[str], batch_size: int = 64) -> list[str]:
    """The model's command text for each caption ("" where a lean model's tokens form no command)."""
    from command_model import lean

    if isinstance(model, lean.LeanCommandModel):
        return lean.decode_texts(lean_tokens(model, lean_prompts(model, tokenizer, captions), batch_size))
    eos_id = tokenizer.convert_tokens_to_ids(EOS_TOKEN)
    prompts = tokenizer([c + COMMAND_TOKEN for c in captions], add_special_tokens=False)["input_ids"]
    limit = model.config.n_positions
    outputs = greedy(model, [p[-limit + 1:] if len(p) >= limit else p for p in prompts], eos_id,
                     batch_size=batch_size)
    return [tokenizer.decode(o, skip_special_tokens=False) for o in outputs]
