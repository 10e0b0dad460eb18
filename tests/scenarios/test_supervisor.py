"""The demo's process supervisor: a child started at a lower CPU priority really runs at it."""

from __future__ import annotations

import os
import sys

import pytest

from scenarios.testbed.supervisor import Supervisor

MAX_NICE = 19  # the kernel caps niceness here (a test run already at nice 19 cannot go lower)


def _nice_of(pid: int) -> int:
    """The niceness the kernel reports for pid (field 19 of /proc/<pid>/stat)."""
    stat = open(f"/proc/{pid}/stat").read()
    return int(stat[stat.rindex(")") + 2:].split()[16])


@pytest.mark.parametrize("nice", [0, 7])
def test_a_child_runs_at_the_priority_it_was_started_with(tmp_path, nice):
    sup = Supervisor()
    try:
        child = sup.start("sleeper", [sys.executable, "-c", "import time; time.sleep(30)"], tmp_path / "log",
                          nice=nice)
        assert _nice_of(child.proc.pid) == min(os.nice(0) + nice, MAX_NICE)
        assert child.nice == nice
    finally:
        sup.close()
    assert not child.running


def test_a_child_cannot_be_started_at_a_higher_priority(tmp_path):
    with pytest.raises(ValueError, match="lower CPU priority"):
        Supervisor().start("x", [sys.executable, "-c", "pass"], tmp_path / "log", nice=-1)
