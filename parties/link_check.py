"""End-to-end echo over a party-to-party link each time it (re)connects.

Why: eclipse-zenoh 1.10 can leave a relinked link working in one direction only.
When a peer hangs (SIGSTOP, a stalled host) while this node is sending to it, the
node's TX task stays blocked in a socket write until the peer resumes, and the
teardown of the old transport with it.  Two teardowns are then pending (lease
expiry and the failed blocked push, see zenoh issue #1886 and PR #1979) and the
second one runs only once the resumed peer resets the old connection, which is
the moment the peer reconnects with the same zenoh id: it removes the *new*
transport from zenoh's table by that id.  The new link's tasks keep running
(keep-alives, and the peer's messages still arrive), but everything this node
sends to the peer is dropped silently and for good: the leader's run orders
never reached a resumed party, which kept receiving requests and joined no
session.  Neither side can see it in zenoh's API.

What is done: a party checks every link it connects (party i connects to the
parties j < i, protocol.net.zenoh_config.party_settings) when the peer's liveliness
token appears: it sends `ping` on its control channel to the peer and waits for
the `pong`.  No echo within the timeout means one direction is dead, and the
daemon reopens its zenoh session (parties.daemon): that closes its sockets, so
the stale transport at the peer ends too, and the new session has a fresh zenoh
id, so no stale teardown can match its transports.  Pings are answered and
pongs recorded on this module's thread, never on the daemon's main loop, which
may be busy in a long batch.  Echoes carry a random nonce and nothing else.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

log = logging.getLogger("privswarm.party")

DEFAULT_TIMEOUT_S = 10.0
"""How long a link may take to echo after it came up: a tiny message answered off the peer's main loop,
so only a link or host that is unusable anyway (an MPC op would time out first) takes that long."""
POLL_S = 0.05

_PREFIX = b'{"type":"p'  # how Echo.model_dump_json starts; other control messages do not


class Echo(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["ping", "pong"]
    nonce: Annotated[str, Field(pattern=r"^[0-9a-f]{32}$")]


@dataclass
class _Probe:
    nonce: str
    since: float
    sent: float | None = None


class LinkChecker:
    """Echo probes of this party's links; `failed()` names the peers whose link did not echo.

    `send(peer, payload)` puts on this party's control channel to `peer`; `ready(peer)` says
    whether that channel's publisher is matched (a put before would be lost).  Both are called
    on the checker's own thread and may fail while the daemon reopens its session.
    """

    def __init__(self, send: Callable[[int, bytes], None], ready: Callable[[int], bool],
                 timeout_s: float = DEFAULT_TIMEOUT_S, clock: Callable[[], float] = time.monotonic) -> None:
        self._send = send
        self._ready = ready
        self.timeout_s = timeout_s
        self._clock = clock
        self._lock = threading.Lock()
        self._probes: dict[int, _Probe] = {}
        self._failed: list[int] = []
        self._replies: queue.SimpleQueue[tuple[int, str] | None] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="link-check", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._replies.put(None)
        if self._thread.is_alive():
            self._thread.join(5)

    # -- called from zenoh callbacks and the daemon ----------------------------------
    def watch(self, peer: int) -> None:
        """The link to `peer` (re)connected: echo over it (a probe already pending restarts)."""
        with self._lock:
            self._probes[peer] = _Probe(os.urandom(16).hex(), self._clock())

    def intercept(self, sender: int, payload: bytes) -> bool:
        """Handle `payload` if it is an echo from `sender` (True), else leave it to the caller."""
        if not payload.startswith(_PREFIX):
            return False
        try:
            echo = Echo.model_validate_json(payload)
        except ValidationError:
            return False  # the caller rejects it as a malformed control message
        if echo.type == "ping":
            self._replies.put((sender, echo.nonce))
        else:
            with self._lock:
                probe = self._probes.get(sender)
                if probe is not None and probe.nonce == echo.nonce:
                    del self._probes[sender]
        return True

    def pending(self) -> set[int]:
        with self._lock:
            return set(self._probes)

    def failed(self) -> list[int]:
        """Peers whose link did not echo in time since the last call (each reported once)."""
        with self._lock:
            out, self._failed = self._failed, []
        return out

    def reset(self) -> None:
        """Forget every probe (the daemon reopened its session; new links get new probes)."""
        with self._lock:
            self._probes.clear()
            self._failed.clear()

    # -- the checker's thread --------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._replies.get(timeout=POLL_S)
            except queue.Empty:
                item = None
            if item is not None:
                peer, nonce = item
                self._put(peer, Echo(type="pong", nonce=nonce))
            self._check()

    def _check(self) -> None:
        now = self._clock()
        to_send = []
        with self._lock:
            for peer, probe in list(self._probes.items()):
                started = probe.since if probe.sent is None else probe.sent
                if now - started > self.timeout_s:
                    del self._probes[peer]
                    self._failed.append(peer)
                    log.warning(f"event=link_check_failed peer={peer} "
                                f"stage={'connect' if probe.sent is None else 'echo'} timeout_s={self.timeout_s}")
                elif probe.sent is None:
                    to_send.append((peer, probe))
        for peer, probe in to_send:
            try:
                ready = self._ready(peer)
            except Exception:  # noqa: BLE001  the session is being reopened
                ready = False
            if ready and self._put(peer, Echo(type="ping", nonce=probe.nonce)):
                with self._lock:
                    if self._probes.get(peer) is probe:
                        probe.sent = self._clock()

    def _put(self, peer: int, echo: Echo) -> bool:
        try:
            self._send(peer, echo.model_dump_json().encode())
            return True
        except Exception:  # noqa: BLE001  the session is being reopened; a probe times out, a pong is lost
            return False
