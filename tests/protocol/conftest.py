"""Helpers for the engine's tests.

Programs run at all three parties on threads (`protocol.mpc.runner.run_local`).
Helpers here either run a program and pick results, or build / open shares
directly from their components so that a test can check the replicated-sharing
invariant (party i's second component is party i+1's first) independently of
the protocol's own reveal.
"""

from __future__ import annotations

import torch

from protocol.mpc.runner import run_local
from protocol.mpc.shares import AShare, BShare


def run(program, *args, **kwargs) -> list:
    """Run `program(party, *args)` at the three parties; return all three results."""
    return run_local(program, *args, **kwargs)


def run0(program, *args, **kwargs):
    """Run a program and return party 0's result."""
    return run_local(program, *args, **kwargs)[0]


def components(share: AShare | BShare) -> tuple[torch.Tensor, torch.Tensor]:
    """A party's two components (to return from a program and open in the test)."""
    return share.a.clone(), share.b.clone()


def _check_replicated(parts: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
    assert len(parts) == 3
    for i in range(3):
        mine_next = parts[i][1]
        theirs = parts[(i + 1) % 3][0]
        j = (i + 1) % 3
        assert torch.equal(mine_next, theirs), f"party {i}'s component {j} disagrees with party {j}'s"


def open_arith(parts: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """Reconstruct an arithmetic share from the three parties' component pairs."""
    _check_replicated(parts)
    return parts[0][0] + parts[1][0] + parts[2][0]


def open_bool(parts: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """Reconstruct a boolean (XOR) share from the three parties' component pairs."""
    _check_replicated(parts)
    return parts[0][0] ^ parts[1][0] ^ parts[2][0]


def split_arith(value: torch.Tensor, gen: torch.Generator) -> list[torch.Tensor]:
    """Test-side dealer: three random int64 components summing to `value` mod 2^64."""
    c0 = random_int64(value.shape, gen)
    c1 = random_int64(value.shape, gen)
    return [c0, c1, value - c0 - c1]


def split_bool(value: torch.Tensor, gen: torch.Generator) -> list[torch.Tensor]:
    """Test-side dealer: three random components XOR-ing to `value` (int64 or uint8)."""
    if value.dtype == torch.uint8:
        c0 = torch.randint(0, 256, value.shape, generator=gen, dtype=torch.uint8)
        c1 = torch.randint(0, 256, value.shape, generator=gen, dtype=torch.uint8)
    else:
        c0 = random_int64(value.shape, gen)
        c1 = random_int64(value.shape, gen)
    return [c0, c1, value ^ c0 ^ c1]


def ashare_from(party, comps: list[torch.Tensor], frac: int) -> AShare:
    i = party.index
    return AShare(party, comps[i].clone(), comps[(i + 1) % 3].clone(), frac)


def bshare_from(party, comps: list[torch.Tensor]) -> BShare:
    i = party.index
    return BShare(party, comps[i].clone(), comps[(i + 1) % 3].clone())


def random_int64(shape, gen: torch.Generator) -> torch.Tensor:
    """Uniform int64 over the whole ring (torch.randint cannot reach the extremes)."""
    hi = torch.randint(-(1 << 31), 1 << 31, tuple(shape), generator=gen, dtype=torch.int64)
    lo = torch.randint(0, 1 << 32, tuple(shape), generator=gen, dtype=torch.int64)
    return (hi << 32) | lo
