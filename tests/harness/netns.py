"""The compose topology in network namespaces for a test module: started, skipped where not permitted, closed.

Both netns modules (tests/system/test_netns.py, tests/system/test_netns_mission.py) need the same guard around
scenarios.testbed.netns.ComposeNetns: namespaces need root and `ip netns` (check_permitted says why not), and the
topology's processes, namespaces and veths must go whatever the tests do.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from scenarios.testbed.netns import ComposeNetns, NetnsUnavailable, check_permitted


def require_netns() -> None:
    """Skip the calling module's fixture where network namespaces are not permitted (names the reason)."""
    try:
        check_permitted()
    except NetnsUnavailable as exc:
        pytest.skip(f"network namespaces are not permitted here: {exc}")


@contextlib.contextmanager
def running_topology(root: Path, **kwargs) -> Iterator[ComposeNetns]:
    """ComposeNetns(root, **kwargs) started; closed (processes, namespaces, links) on the way out."""
    h = ComposeNetns(root, **kwargs)
    h.start()
    try:
        yield h
    finally:
        h.close()
