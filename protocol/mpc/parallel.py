"""Independent protocol branches in lock-step: each round carries every branch's messages.

`run_parallel(party, f, g)` computes f() and g() (protocol code written as usual, calling
`party.exchange` inside) so that their rounds overlap: round r of the pair is one exchange
holding round r of f and round r of g, so the pair costs max(rounds(f), rounds(g)) rounds
instead of the sum.  E.g. exp's clamp comparison (an 8-round MSB) runs beside its
polynomial and squarings, and GELU's range comparisons beside its powers.

How: each branch runs on its own thread, but only one thread runs at a time, handing over
at its exchanges in a fixed order (branch 0, 1, ...), so every party draws its PRGs and
rotates its helper role in the same order and all parties stay in step.  When every live
branch waits in an exchange, their messages to each peer are concatenated into one frame
(as bytes, in branch order) and the replies are split the same way; the round is metered
once, under the caller's label.  Each branch keeps its own label stack.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

import torch

from protocol.mpc.errors import ProtocolError
from protocol.mpc.party import Party

Request = tuple[dict[int, torch.Tensor], dict[int, tuple[tuple[int, ...], torch.dtype]]]


class _Aborted(Exception):
    """Raised inside a branch to unwind it when another branch has failed."""


class _Branch:
    def __init__(self, fn: Callable[[], Any], stack: list[str]) -> None:
        self.fn = fn
        self.stack = list(stack)
        # Hand-over signals: counting like Semaphore(0), but C-implemented (a round trip between two threads
        # costs ~20 us of CPU here against ~35-45 us through threading.Semaphore's Python-level Condition).
        self.go: queue.SimpleQueue[None] = queue.SimpleQueue()
        self.paused: queue.SimpleQueue[None] = queue.SimpleQueue()
        self.request: Request | None = None
        self.reply: dict[int, torch.Tensor] = {}
        self.result: Any = None
        self.error: BaseException | None = None
        self.done = False
        self.abort = False


def _as_bytes(tensor: torch.Tensor) -> torch.Tensor:
    return tensor.detach().contiguous().reshape(-1).view(torch.uint8)


def _nbytes(shape: tuple[int, ...], dtype: torch.dtype) -> int:
    return int(torch.Size(shape).numel()) * torch.empty((), dtype=dtype).element_size()


def _merged_exchange(real: Callable[..., dict[int, torch.Tensor]], live: list[_Branch]) -> None:
    """One round carrying every live branch's request; hands each branch its replies."""
    sends: dict[int, list[torch.Tensor]] = {}
    expect: dict[int, int] = {}
    for br in live:
        assert br.request is not None
        out, want = br.request
        for peer, tensor in out.items():
            sends.setdefault(peer, []).append(_as_bytes(tensor))
        for peer, (shape, dtype) in want.items():
            expect[peer] = expect.get(peer, 0) + _nbytes(tuple(shape), dtype)
    got = real({peer: torch.cat(parts) for peer, parts in sends.items()},
               {peer: ((n,), torch.uint8) for peer, n in expect.items()})
    offsets = dict.fromkeys(expect, 0)
    for br in live:
        assert br.request is not None
        reply = {}
        for peer, (shape, dtype) in br.request[1].items():
            n = _nbytes(tuple(shape), dtype)
            chunk = got[peer][offsets[peer]: offsets[peer] + n].clone()  # own storage: aligned for the view
            offsets[peer] += n
            reply[peer] = chunk.view(dtype).reshape(tuple(shape))
        br.reply, br.request = reply, None


def run_parallel(party: Party, *fns: Callable[[], Any]) -> list[Any]:
    """Results of the independent branches fns (in order), their rounds overlapped.

    The branches must not depend on each other's results and must only communicate
    through `party.exchange` (every protocol of this engine does).
    """
    if len(fns) <= 1:
        return [fn() for fn in fns]
    if "exchange" in vars(party):
        raise ProtocolError("run_parallel does not nest")
    real = party.exchange
    local = threading.local()
    meter = party.meter
    base_stack = meter._stack
    branches = [_Branch(fn, base_stack) for fn in fns]

    def exchange(sends, expect):
        br: _Branch | None = getattr(local, "branch", None)
        if br is None:
            return real(sends, expect)
        br.request = (sends, expect)
        br.paused.put(None)
        br.go.get()
        if br.abort:
            raise _Aborted
        return br.reply

    def body(br: _Branch) -> None:
        local.branch = br
        br.go.get()
        try:
            if not br.abort:
                br.result = br.fn()
        except BaseException as exc:  # handed to the caller's thread below
            br.error = exc
        br.done = True
        br.paused.put(None)

    threads = [threading.Thread(target=body, args=(br,), name=f"branch-{k}", daemon=True)
               for k, br in enumerate(branches)]
    party.exchange = exchange  # type: ignore[method-assign]  # this party object only, until we return
    try:
        for t in threads:
            t.start()
        live = branches
        while live:
            for br in live:  # each branch runs alone up to its next exchange (or its end), in order
                meter._stack = br.stack
                br.go.put(None)
                br.paused.get()
            meter._stack = base_stack
            failed = [br.error for br in live if br.error is not None]
            if failed:
                raise failed[0]
            live = [br for br in live if not br.done]
            if live:
                _merged_exchange(real, live)
        return [br.result for br in branches]
    finally:
        # Unwind each unfinished branch alone, on its own label stack: released together onto the caller's
        # stack, their label exits popped the caller's labels, and a peer's timeout inside a branch reached
        # the caller as "IndexError: pop from empty list" instead of naming the peer.
        for br in branches:
            if not br.done:
                br.abort = True
                meter._stack = br.stack
                br.go.put(None)
                br.paused.get()
        meter._stack = base_stack
        del party.exchange
        for t in threads:
            t.join()
