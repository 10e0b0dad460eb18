"""A GPT-2 output that does not end within its steps is refused, never parsed as a shorter command."""

from __future__ import annotations

from pathlib import Path

import pytest

from uav_node import command_source
from uav_node.command_source import NO_END_MARK, PlaintextSource
from uav_node.language import commands as c

MODEL = Path(__file__).resolve().parents[2] / "command_model" / "default"
CAPTION = ("You have finished all tasks. Your battery reads 38.1%. You are cleared to (84, 14, -60.0) at 4.0 "
           "metres per second.")


def test_a_command_cut_off_by_the_step_limit_does_not_parse(monkeypatch):
    src = PlaintextSource(MODEL)
    whole = src.command(CAPTION)
    assert not whole.text.endswith(NO_END_MARK) and c.parse(whole.text)  # it ends within the 39 steps
    monkeypatch.setattr(command_source, "MAX_COMMAND_TOKENS", 2)  # now it cannot
    cut = src.command(CAPTION)
    assert cut.text.endswith(NO_END_MARK) and cut.generated_tokens == 2
    with pytest.raises(c.CommandParseError):
        c.parse(cut.text)
