"""The lean command model's prompt: the caption's text in the BPE tokenizer, its numbers as command-encoding tokens.

Why: the lean model writes each number of a command as two tokens of the command encoding, a high and a low digit
pair of its value in tenths (uav_node.language.codec). With the caption's numbers written the same way, copying a
number from the caption is copying two tokens, which a one-pass model learns far more easily than assembling digit
pairs from the BPE's single digits and a decimal point; and a number takes two prompt positions instead of up to
five, which shortens the secure pass (its bytes grow with the prompt).

A number here is a run of digits with an optional one-digit decimal part and an optional minus sign, not attached to
a letter, '#' or another number ("M1", "uav-3", "#4" and "14.95" stay BPE text), whose value the encoding has
tokens for (codec.number_tokens). A zone name "NFZ-k" is the text "NFZ-" then the zone's token, as a Reroute writes
it (codec.zone_token), so the model copies it like a number. Prompt ids: the BPE's ids below `base` (the
tokenizer's vocabulary size), a number or zone token `t` as `base + t`.
"""

from __future__ import annotations

import re

from command_model.tokenizer import COMMAND_TOKEN
from uav_node.language import codec

_NUMBER = re.compile(r"-?\d+(?:\.\d+)?")
_ATTACHED = re.compile(r"[A-Za-z0-9#.]")
_ZONE = re.compile(r"(?<![A-Za-z0-9])NFZ-([1-9][0-9]?)(?![0-9]|\.[0-9])")


class Zone(int):
    """A zone's k in split_numbers' output (an int subclass, so pieces stay text and integers)."""

    def __repr__(self) -> str:
        return f"Zone({int(self)})"


def split_numbers(text: str) -> list[str | int]:
    """The caption as text pieces, numbers (integer tenths) and zones (Zone(k)), in order."""
    out: list[str | int] = []
    at = 0
    zones = {m.start(1): m for m in _ZONE.finditer(text)}
    for m in _NUMBER.finditer(text):
        start, raw = m.start(), m.group(0)
        zone = zones.get(start) or zones.get(start + 1)
        if zone is not None and zone.end(1) == m.end():  # "NFZ-15": the number's match is "-15"
            cut = zone.start(1)
            if cut > at:
                out.append(text[at:cut])
            out.append(Zone(int(zone.group(1))))
            at = zone.end(1)
            continue
        if start > 0 and _ATTACHED.match(text[start - 1]):
            continue  # "M1", "x1.5", and "NFZ-15" (a hyphen after a letter: a name, not a sign)
        end = m.end()
        if end < len(text) and text[end] in "0123456789":
            continue
        whole, _, frac = raw.lstrip("-").partition(".")
        if len(frac) > 1:
            continue
        tenths = int(whole) * 10 + (int(frac) if frac else 0)
        tenths = -tenths if raw.startswith("-") else tenths
        if codec.number_tokens(tenths) is None:
            continue
        if start > at:
            out.append(text[at:start])
        out.append(tenths)
        at = end
    if at < len(text):
        out.append(text[at:])
    return out


def encode_prompts(tokenizer, captions: list[str], roles: bool = False) -> list[list[int]]:
    """Each caption's prompt ids (caption, then COMMAND_TOKEN); the tokenizer runs once over all text pieces. With
    `roles` (parties.lean_model.PROMPT_NUMBER_ROLES) a number's low part `t` is `base + codec.VOCAB_SIZE + t`."""
    base = len(tokenizer)
    low = base + codec.VOCAB_SIZE if roles else base
    pieces = [split_numbers(c) + [COMMAND_TOKEN] for c in captions]
    texts = [p for row in pieces for p in row if isinstance(p, str)]
    ids = iter(tokenizer(texts, add_special_tokens=False)["input_ids"]) if texts else iter(())
    out = []
    for row in pieces:
        prompt: list[int] = []
        for p in row:
            if isinstance(p, str):
                prompt += next(ids)
            elif isinstance(p, Zone):
                prompt.append(base + codec.zone_token(int(p)))
            else:
                high, low_part = codec.number_tokens(p)
                prompt += [base + high, low + low_part]
        out.append(prompt)
    return out


def vocab_size(tokenizer, roles: bool = False) -> int:
    """The prompt vocabulary: the BPE's and the command encoding's tokens (twice with `roles`)."""
    return len(tokenizer) + codec.VOCAB_SIZE * (2 if roles else 1)
