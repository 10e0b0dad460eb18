"""The transport interface the engine runs on, and its in-memory implementation.

A transport moves opaque frames (bytes) between the three parties, in order and
without loss per link.  The in-memory transport connects three party threads
of one process with queues; the protocols, framing and validation that run on
it are exactly those that run over Zenoh.
"""

from __future__ import annotations

import queue
from typing import Protocol

from protocol.mpc.errors import PeerAborted, PeerTimeout

_ABORT = b""  # sentinel frame: never a valid frame (shorter than any header)

NUM_PARTIES = 3


class Transport(Protocol):
    """What a party needs from the network: ordered, lossless frames per peer."""

    def send(self, to: int, frame: bytes) -> None: ...

    def recv(self, frm: int, timeout_s: float, label: str) -> bytes: ...

    def close(self) -> None: ...


class InMemoryHub:
    """Queues for every ordered pair of parties; hands out one endpoint per party."""

    def __init__(self, num_parties: int = NUM_PARTIES) -> None:
        self.num_parties = num_parties
        self._queues = {
            (i, j): queue.SimpleQueue() for i in range(num_parties) for j in range(num_parties) if i != j
        }
        self.taps: list = []  # optional observers: callables (frm, to, frame)
        self.aborted = False

    def endpoint(self, party: int) -> InMemoryTransport:
        return InMemoryTransport(self, party)

    def deliver(self, frm: int, to: int, frame: bytes) -> None:
        for tap in self.taps:
            tap(frm, to, frame)
        self._queues[(frm, to)].put(frame)

    def take(self, frm: int, to: int, timeout_s: float, label: str) -> bytes:
        try:
            frame = self._queues[(frm, to)].get(timeout=timeout_s)
        except queue.Empty:
            raise PeerTimeout(frm, label, timeout_s) from None
        if frame is _ABORT:
            raise PeerAborted(f"session aborted while waiting for party {frm} (op '{label}')")
        return frame

    def abort(self) -> None:
        """Wake every waiting receiver with an abort (used when one party fails)."""
        self.aborted = True
        for q in self._queues.values():
            q.put(_ABORT)


class InMemoryTransport:
    """One party's endpoint on an InMemoryHub."""

    def __init__(self, hub: InMemoryHub, party: int) -> None:
        self.hub = hub
        self.party = party

    def send(self, to: int, frame: bytes) -> None:
        self.hub.deliver(self.party, to, frame)

    def recv(self, frm: int, timeout_s: float, label: str) -> bytes:
        return self.hub.take(frm, self.party, timeout_s, label)

    def close(self) -> None:
        pass
