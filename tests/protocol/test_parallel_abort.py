"""protocol.mpc.parallel.run_parallel when a peer fails inside the branches: the peer's error reaches the caller."""

from __future__ import annotations

import torch

from protocol.mpc import io, nonlinear
from protocol.mpc.errors import PeerTimeout
from protocol.mpc.runner import run_local

TIMEOUT_S = 2.0


def _program(party):
    x = io.share_from_party(party, 0, torch.full((4,), -1.0, dtype=torch.float64), (4,))
    if party.index == 2:  # leaves before exp: the others time out inside exp's parallel branches
        return None
    try:
        with party.label("outer"):
            nonlinear.exp(x)  # clamp and polynomial as run_parallel branches
    except PeerTimeout as exc:
        return type(exc).__name__, exc.peer, list(party.meter._stack)
    except Exception as exc:  # noqa: BLE001  what the caller got instead
        return type(exc).__name__, repr(exc), list(party.meter._stack)
    return "no error", None, None


def test_a_peer_lost_inside_parallel_branches_reaches_the_caller_with_its_name():
    results = run_local(_program, timeout_s=TIMEOUT_S)
    for index in (0, 1):
        assert results[index] == ("PeerTimeout", 2, []), results[index]
