"""Run one party program on three threads over the in-memory transport.

The program is written once, `program(party, *args) -> result`, and every
party runs it; this is the unit-test and benchmark harness.  If one party
fails, the hub is aborted so the others stop promptly instead of timing out.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from protocol.mpc.errors import PeerAborted, ProtocolError
from protocol.mpc.party import Party, new_session_id
from protocol.mpc.transport import NUM_PARTIES, InMemoryHub


def run_local(
    program: Callable[..., Any],
    *args: Any,
    timeout_s: float = 60.0,
    hub: InMemoryHub | None = None,
    session_id: bytes | None = None,
) -> list[Any]:
    """Run `program` at all three parties; return the three results (index = party)."""
    hub = hub or InMemoryHub()
    session_id = session_id or new_session_id()
    results: list[Any] = [None] * NUM_PARTIES
    errors: list[BaseException | None] = [None] * NUM_PARTIES

    def body(i: int) -> None:
        party = Party(i, hub.endpoint(i), session_id, timeout_s=timeout_s)
        try:
            party.setup()
            results[i] = program(party, *args)
        except BaseException as exc:  # re-raised in the caller's thread below
            errors[i] = exc
            hub.abort()

    threads = [threading.Thread(target=body, args=(i,), name=f"party-{i}") for i in range(NUM_PARTIES)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    primary = [e for e in errors if e is not None and not isinstance(e, PeerAborted)]
    if primary:
        raise primary[0]
    if any(e is not None for e in errors):
        raise ProtocolError("a party aborted")
    return results
