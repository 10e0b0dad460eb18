"""scripts/model/probe_return.py: its captions carry the expert's answer for the speed they state."""

from __future__ import annotations

import re

from tests.harness.scripts import load_script
from uav_node.language.expert import visibility_speed_limit


def _script():
    return load_script("probe_return")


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
