"""scripts/probe_return.py: its captions carry the expert's answer for the speed they state."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

from scenarios.expert import visibility_speed_limit

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "probe_return.py"


def _script():
    spec = importlib.util.spec_from_file_location("probe_return", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_under_the_limit_the_answer_is_return_to_home_and_above_it_reduce_speed():
    probes = _script().probe_captions()
    assert len(probes) == 96 + 48 and len({c for c, _ in probes}) == len(probes)
    for caption, want in probes:
        speed = float(re.search(r"(?:speed|doing) ([\d.]+) m/s", caption).group(1))
        vis = float(re.search(r"visibility(?: is)? (\d+)%", caption).group(1))
        limit = visibility_speed_limit(vis)
        assert limit is not None, caption
        if speed > limit:
            assert want == f"Reduce speed to {limit:g} m/s due to low visibility", caption
        else:
            assert want == "Return to home", caption
    assert sum(w == "Return to home" for _, w in probes) == 96
