"""A GPT-2 command model decodes MAX_COMMAND_TOKENS steps: exactly the longest command of the language plus its end
token in the shipped tokenizer, so every command fits and no step is wasted."""

from __future__ import annotations

import itertools
from pathlib import Path

from command_model import generate
from command_model.tokenizer import EOS_TOKEN, load_tokenizer
from uav_node import command_source
from uav_node.language import commands as c

MODEL = Path(__file__).resolve().parents[2] / "command_model" / "default"
# Values with the most characters each field allows, and shorter ones (the tokenizer may merge a sign or a point
# with its neighbours, so the longest text need not be the most tokens): every number field takes each in turn.
LONG_VALUES = ("-499.9", "-119.9", "-100.5", "-99.9", "-9.5", "499.9", "359.9", "119.9", "99.9", "49.9", "19.9",
               "9.9", "100", "5")


def _numeric_fields(cls) -> list[str]:
    return [n for n, f in cls.model_fields.items() if "float" in str(f.annotation)]


def _longest_commands():
    for cls in c.COMMAND_TYPES:
        fields = _numeric_fields(cls)
        choices = {"shape": list(c.Formation), "side": list(c.Side), "keep_formation": [False, True],
                   "zone": ["NFZ-99", "NFZ-7"]}
        others = [k for k in choices if k in cls.model_fields]
        for values in itertools.product(LONG_VALUES, repeat=len(fields)):
            for rest in itertools.product(*(choices[k] for k in others)):
                try:
                    yield c.render(cls(**dict(zip(fields, map(float, values), strict=True)),
                                       **dict(zip(others, rest, strict=True))))
                except ValueError:
                    continue


def test_the_decode_length_is_the_longest_command_plus_its_end_token():
    tok = load_tokenizer(MODEL)
    texts = sorted(set(_longest_commands()))
    lengths = [len(ids) for ids in tok([t + EOS_TOKEN for t in texts], add_special_tokens=False)["input_ids"]]
    assert max(lengths) == generate.MAX_COMMAND_TOKENS, max(zip(lengths, texts, strict=True))
    assert command_source.MAX_COMMAND_TOKENS == generate.MAX_COMMAND_TOKENS  # the UAV's mirror (no torch import)
