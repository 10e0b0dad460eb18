"""The MPC-lean command model tied to the command encoding: its configuration and training targets.

The model itself (parties.lean_model) knows only vocabulary sizes; here its slots and outputs are the codec's
(uav_node.language.codec): slot k writes the command's k-th token, then pad tokens after the end token.
"""

from __future__ import annotations

import torch

from parties.lean_model import (
    PROMPT_BPE,
    PROMPT_NUMBER_ROLES,
    PROMPT_NUMBERS,
    LeanCommandModel,
    LeanConfig,
    is_lean_dir,
    load,
    save,
)
from uav_node.language import codec, commands

__all__ = ["COPY", "INCREMENT", "PROMPT_BPE", "PROMPT_NUMBERS", "PROMPT_NUMBER_ROLES", "LeanCommandModel",
           "LeanConfig", "config_for", "copy_map", "decode_texts", "is_lean_dir", "left_pad", "load", "prompt_ids",
           "save", "targets"]


def config_for(vocab_size: int, n_positions: int, **shape: int) -> LeanConfig:
    """A lean model writing this codec's commands."""
    return LeanConfig(vocab_size=vocab_size, n_positions=n_positions, n_slots=codec.MAX_COMMAND_TOKENS,
                      n_out=codec.VOCAB_SIZE, **shape)


COPY = "copy"
INCREMENT = "increment"
COPY_KINDS = (COPY, INCREMENT)
"""A copy head's map: COPY writes a prompt's number or zone token as itself; INCREMENT writes a digit pair as the
next one (a climb's altitude is the caption's whole-metre building height + 10 m: the same low pair, the high pair
plus one; uav_node.language.expert.CLIMB_MARGIN_M)."""


def copy_map(kind: str, base: int, roles: bool = False) -> tuple[tuple[int, int], ...]:
    """The (prompt id, output id) pairs of a copy head for prompts whose number tokens start at `base`
    (command_model.prompt_numbers); with `roles`, low parts have ids of their own from base + codec.VOCAB_SIZE."""
    pairs, neg_high = codec.number_token_ids()
    if kind == COPY:
        lows = tuple((base + codec.VOCAB_SIZE + t, t) for t in pairs) if roles else ()
        return tuple((base + t, t) for t in (*pairs, *neg_high)) + lows
    if kind == INCREMENT:
        return tuple((base + t, t + 1) for t in pairs[:-1])
    raise ValueError(f"unknown copy head {kind!r}: one of {COPY_KINDS}")


def check_codec(cfg: LeanConfig) -> None:
    if (cfg.n_slots, cfg.n_out) != (codec.MAX_COMMAND_TOKENS, codec.VOCAB_SIZE):
        raise ValueError(f"the model writes {cfg.n_slots} tokens of {cfg.n_out}, the command encoding needs "
                         f"{codec.MAX_COMMAND_TOKENS} of {codec.VOCAB_SIZE}")


def targets(command_text: str) -> list[int]:
    """The n_slots codec tokens a command is trained to: its encoding, then pad tokens."""
    ids = codec.encode(commands.parse(command_text))
    return ids + [codec.PAD_ID] * (codec.MAX_COMMAND_TOKENS - len(ids))


def left_pad(seqs: list[list[int]], pad_id: int) -> tuple[torch.Tensor, list[int]]:
    """Prompts as one (B, T) batch, right-aligned after pad_id (masked out: parties.lean_model.layout), and their
    lengths."""
    width = max(len(s) for s in seqs)
    ids = torch.full((len(seqs), width), pad_id, dtype=torch.long)
    for i, s in enumerate(seqs):
        ids[i, width - len(s):] = torch.tensor(s, dtype=torch.long)
    return ids, [len(s) for s in seqs]


def decode_texts(token_rows) -> list[str]:
    """Each row's canonical sentence, or "" where the tokens do not form a command (never flown)."""
    out = []
    for row in token_rows:
        try:
            out.append(codec.decode_text([int(t) for t in row]))
        except commands.CommandParseError:
            out.append("")
    return out


def prompt_ids(cfg: LeanConfig, tokenizer, captions: list[str]) -> list[list[int]]:
    """Each caption's prompt (caption + COMMAND_TOKEN) as the model reads it, cut from the left to leave room for
    the slots; the UAV builds the same (uav_node.command_source)."""
    from command_model.prompt_numbers import encode_prompts
    from command_model.tokenizer import COMMAND_TOKEN

    if cfg.prompt in (PROMPT_NUMBERS, PROMPT_NUMBER_ROLES):
        prompts = encode_prompts(tokenizer, captions, roles=cfg.prompt == PROMPT_NUMBER_ROLES)
    elif cfg.prompt == PROMPT_BPE:
        prompts = tokenizer([c + COMMAND_TOKEN for c in captions], add_special_tokens=False)["input_ids"]
    else:
        raise ValueError(f"unknown prompt format {cfg.prompt!r}")
    limit = cfg.n_positions - cfg.n_slots
    return [p[-limit:] for p in prompts]
