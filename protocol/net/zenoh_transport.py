"""The engine's Transport over Zenoh, so the same party programs run across processes and hosts.

Key expressions (one per directed link and MPC session):

    privswarm/<deployment>/mpc/<session_id_hex>/<from>/<to>     frames from party <from> to <to>
    privswarm/<deployment>/alive/<role>                         liveliness token of a node

A `ZenohTransport` declares one publisher per outgoing peer (reliable, with
congestion control BLOCK, so a full queue slows the sender instead of dropping
a frame) and one subscriber per incoming peer, whose callback pushes the
payload bytes straight into that peer's queue.  One publisher per link over a
reliable link keeps each link in order; Party.exchange still checks every
frame's sequence number, session and label.  Frames are copied once on the
way out (bytes -> zenoh buffer) and once on the way in (zenoh buffer -> bytes).

Before its first frame to a peer, a transport waits until that peer's
subscriber is known (zenoh pub/sub keeps nothing for late subscribers, so a
frame put before the peer subscribed would be lost).  A `PartyPresence`
declares the node's liveliness token and tracks the others'; when a peer a
transport needs loses its token (process killed, session closed, lease
expired), pending and later recv from it raise `PeerLost` within
`lost_grace_s` instead of waiting for the full timeout.  A party whose program
fails calls `abort(reason)`, which sends an abort frame (ABORT_TAG and the reason; never a valid frame,
which starts with framing.MAGIC) to its peers: they raise PeerAborted at once, carrying the reason.  The
reason is `abort_reason(exc)`: the first failure's engine-error text with the party it happened at
(an engine error names parties and ops, never a share value), or only an error's type; a party aborting
because a peer aborted passes the peer's reason on, so every party of the session, and so the client,
learns the original cause ("party 0 aborted ...: at party 1: party 2 left the network ...").  An empty
frame is an abort without a reason.

Measurements (a two-process benchmark since replaced by `privswarm bench transport`: 127.0.0.1, ZenohTransport
on both ends, so Python-side copies and callbacks are included; 2-core
"Intel(R) Xeon(R) Processor" VM, Python 3.11.7, eclipse-zenoh 1.10.2; medians
of 5 interleaved runs).  "thr" = N frames back to back until the last one is
received; "rtt" = one frame of that size each way (one two-party exchange round):

  size     | TCP chosen          | TCP, zenoh queue=2  | TLS(mTLS) chosen    | TLS, zenoh queue=2
           | thr MiB/s  rtt ms   | thr MiB/s  rtt ms   | thr MiB/s  rtt ms   | thr MiB/s  rtt ms
  1 KiB    |   309 (317k/s) 0.34 |   296 (303k/s) 0.42 |   257 (264k/s) 0.35 |   286 (292k/s) 0.34
  64 KiB   |   824         0.50  |   680         0.54  |   759         0.63  |   589         0.57
  1 MiB    |  1073         2.1   |   716         2.9   |   833         3.0   |   853         3.9
  16 MiB   |   870        35     |   786        46     |   624        45     |   619        52

The VM is noisy (other jobs share its 2 cores): the same cell moves by about
+-25% between runs, and the 1 KiB round trip ranged 0.06-0.42 ms over the day.
Findings over six runs of 3-5 repetitions each:
  * transport/link/tx/queue/size/data = 16 (zenoh's maximum; default 2): over TCP
    1.3-1.5x the throughput at 1 MiB in every run (1057-1131 vs 716-792 MiB/s)
    and faster 16 MiB transfers (661-899 vs 606-786 MiB/s); queue 4 or 8 sit in
    between.  Over TLS it helped at 1 MiB in 3 of 4 runs (833-1010 vs 603-858;
    one run 712 vs 858) and made no consistent difference at 16 MiB.  Chosen.
  * express=False (zenoh batching, the default): 2.5-4x the small-frame rate
    (1 KiB: 250-320k vs 55-125k frames/s) with no consistent latency cost, so it
    is the transport's default.
  * batch_size cannot be raised: 65535 is already zenoh's maximum (a u16, and the
    TLS record limit); 16384 was slower in both runs (1 MiB: 836-864 vs
    1057-1076 MiB/s; 16 MiB rounds 50-61 vs 33-39 ms).  rx buffer_size 1 MiB and
    4 MiB socket buffers (transport/link/tcp/so_sndbuf, so_rcvbuf) changed
    nothing beyond the noise.
  * shared memory (same host only): 1.65 GB/s at 1 MiB in one run, 0.95 in the
    other.  It stays off: the parties run on different hosts, and same-host SHM
    segments would widen who can read shares.
  * TLS costs roughly 10-30% of the throughput for large frames; small-frame
    latency is dominated by Python and scheduling, not by TLS.
A 16 MiB frame (larger than any GPT-2 message) takes ~18 ms one way over TCP
and ~25 ms over TLS.
"""

from __future__ import annotations

import queue
import re
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

from protocol.mpc.errors import PeerAborted, PeerLost, PeerTimeout, ProtocolError, Stopped
from protocol.mpc.transport import NUM_PARTIES
from protocol.net.keys import KeySpace, check_chunk, party_role

DEFAULT_READY_TIMEOUT_S = 30.0
DEFAULT_LOST_GRACE_S = 0.5
ABORT_DELIVERY_WAIT_S = 1.0
"""How long abort() waits for a peer's subscriber that is not known yet.  The parties of a session subscribe
within milliseconds of each other (CI log: 6 ms apart), so one that is just joining gets the abort frame and
fails at once, instead of waiting out its ready timeout for peers that have left the session."""
ABORT_TAG = b"\x00abort\x00"
"""An abort frame: this tag, then the reason in UTF-8 (a valid frame starts with framing.MAGIC, b"PS")."""
STOP_POLL_S = 0.1
"""How often a transport with a `stop` event looks at it while it waits for a peer (a stop is seen this soon)."""
MAX_ABORT_REASON = 400
"""Characters of an abort's reason kept, sent or received (an error message, not data)."""
_UNPRINTABLE = re.compile(r"[^\x20-\x7e]")


def _clean_reason(text: str) -> str:
    """Printable ASCII, at most MAX_ABORT_REASON characters: what an abort's reason may carry on or off the wire."""
    return _UNPRINTABLE.sub("?", text)[:MAX_ABORT_REASON]


def abort_reason(party: int, exc: BaseException) -> str:
    """What party `party` tells its peers when it gives up on a session because of `exc`: a peer's own
    reason passed on (the original cause), an engine error's text (ProtocolError: parties and ops, never
    values) with this party's index, else only the error's type (its message is not known to be free of
    data; the daemon reports such errors to clients the same way)."""
    if isinstance(exc, PeerAborted) and exc.cause:
        return _clean_reason(exc.cause)
    if isinstance(exc, ProtocolError):
        return _clean_reason(f"at party {party}: {exc}")
    return f"at party {party}: internal error ({type(exc).__name__})"

class _Wake:
    """Queue sentinel: re-check the transport's state (peer lost, transport closed)."""


_WAKE = _Wake()


def mpc_key(deployment: str, session_id_hex: str, frm: int, to: int) -> str:
    """Key expression of the link frm -> to of one MPC session (protocol.net.keys)."""
    return KeySpace(deployment).mpc(session_id_hex, frm, to)


def alive_key(deployment: str, role: str) -> str:
    """Key expression of the liveliness token of `role` ("*" to watch every role; protocol.net.keys)."""
    return KeySpace(deployment).alive(role)


class PartyPresence:
    """This node's liveliness token and a live view of which roles are present.

    `role=None` watches without announcing.  Listeners are called as
    `listener(role, alive)` from zenoh's callback thread; keep them short.
    """

    def __init__(self, session: Any, deployment: str, role: str | None) -> None:
        self.deployment = check_chunk(deployment, "deployment")
        self.role = role
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._changed = threading.Condition(self._lock)
        self._listeners: list[Callable[[str, bool], None]] = []
        self._closed = False
        liveliness = session.liveliness()
        self._subscriber = liveliness.declare_subscriber(alive_key(deployment, "*"), self._on_sample, history=True)
        self._token = liveliness.declare_token(alive_key(deployment, role)) if role is not None else None

    def _on_sample(self, sample: Any) -> None:
        import zenoh

        role = str(sample.key_expr).rsplit("/", 1)[-1]
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            if alive == (role in self._alive):
                return
            if alive:
                self._alive.add(role)
            else:
                self._alive.discard(role)
            listeners = list(self._listeners)
            self._changed.notify_all()
        for listener in listeners:
            listener(role, alive)

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def is_alive(self, role: str) -> bool:
        with self._lock:
            return role in self._alive

    def wait_for(self, roles: Iterable[str], timeout_s: float) -> set[str]:
        """Wait until every role in `roles` is present; return the missing ones (empty on success)."""
        wanted = set(roles)
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while not wanted <= self._alive:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(left)
            return wanted - self._alive

    def add_listener(self, listener: Callable[[str, bool], None]) -> None:
        with self._lock:
            self._listeners.append(listener)

    def remove_listener(self, listener: Callable[[str, bool], None]) -> None:
        with self._lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._listeners.clear()
        if self._token is not None:
            self._token.undeclare()
        self._subscriber.undeclare()


def _peer_aborted(frm: int, frame: bytes, label: str) -> PeerAborted:
    """The error for an abort frame (empty, or ABORT_TAG + a reason naming no secret) from party `frm`."""
    cause = _clean_reason(frame[len(ABORT_TAG):].decode("utf-8", "replace")) if frame else None
    return PeerAborted(f"party {frm} aborted the session (op '{label}')", cause)


class ZenohTransport:
    """One party's endpoint of one MPC session over a zenoh session (implements protocol.mpc.transport.Transport).

    The zenoh session is the caller's (one per party process, shared by its
    MPC sessions); close() undeclares only what this transport declared.
    """

    def __init__(
        self,
        session: Any,
        deployment: str,
        session_id_hex: str,
        party: int,
        *,
        presence: PartyPresence | None = None,
        peers: Iterable[int] | None = None,
        priority: Any = None,
        express: bool = False,
        ready_timeout_s: float = DEFAULT_READY_TIMEOUT_S,
        lost_grace_s: float = DEFAULT_LOST_GRACE_S,
        stop: threading.Event | None = None,
    ) -> None:
        """`stop`, once set, makes every wait for a peer raise `Stopped` within STOP_POLL_S: a party asked to stop
        (SIGTERM) gives up its session at once, and run_party tells the peers by an abort frame."""
        import zenoh

        if party not in range(NUM_PARTIES):
            raise ValueError(f"party index must be 0, 1 or 2, got {party}")
        self.party = party
        self.deployment = deployment
        self.session_id_hex = session_id_hex
        self.peers = tuple(sorted(set(peers) if peers is not None else set(range(NUM_PARTIES)) - {party}))
        if party in self.peers or not set(self.peers) <= set(range(NUM_PARTIES)):
            raise ValueError(f"invalid peers {self.peers} for party {party}")
        self.ready_timeout_s = ready_timeout_s
        self.lost_grace_s = lost_grace_s
        self._stop = stop
        self._presence = presence
        self._lost: set[int] = set()
        self._ready: set[int] = set()
        # (peer, frame) of the first abort frame received: _wait_peer checks it, since a peer that aborts and
        # closes before this party has seen its subscribers would otherwise stall wait_ready for its timeout
        self._abort_seen: tuple[int, bytes] | None = None
        self._closed = False
        self._close_lock = threading.Lock()
        self._queues: dict[int, queue.SimpleQueue] = {p: queue.SimpleQueue() for p in self.peers}
        self._subs: dict[int, Any] = {}
        self._pubs: dict[int, Any] = {}
        try:
            for p in self.peers:
                self._subs[p] = session.declare_subscriber(
                    mpc_key(deployment, session_id_hex, p, party), self._make_callback(p, self._queues[p])
                )
            for p in self.peers:
                self._pubs[p] = session.declare_publisher(
                    mpc_key(deployment, session_id_hex, party, p),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                    priority=priority if priority is not None else zenoh.Priority.DATA,
                    express=express,
                )
        except BaseException:
            self.close()
            raise
        if presence is not None:
            presence.add_listener(self._on_presence)

    def __repr__(self) -> str:
        return f"ZenohTransport(party={self.party}, session={self.session_id_hex[:8]}, peers={self.peers})"

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _make_callback(self, peer: int, q: queue.SimpleQueue) -> Callable[[Any], None]:
        put = q.put

        def on_sample(sample: Any) -> None:
            frame = sample.payload.to_bytes()
            if (not frame or frame.startswith(ABORT_TAG)) and self._abort_seen is None:
                self._abort_seen = (peer, frame)
            put(frame)

        return on_sample

    def _on_presence(self, role: str, alive: bool) -> None:
        if alive:
            return
        for p in self.peers:
            if role == party_role(p):
                self._lost.add(p)
                self._queues[p].put(_WAKE)

    def _queue(self, peer: int) -> queue.SimpleQueue:
        try:
            return self._queues[peer]
        except KeyError:
            raise ProtocolError(f"party {self.party} has no link with party {peer}") from None

    # -- readiness --------------------------------------------------------------
    def wait_ready(self, timeout_s: float | None = None) -> None:
        """Wait until every peer's subscriber for this session is known; PeerTimeout names a missing one."""
        for p in self.peers:
            self._wait_peer(p, self.ready_timeout_s if timeout_s is None else timeout_s)

    def _wait_peer(self, peer: int, timeout_s: float) -> None:
        if peer in self._ready:
            return
        pub = self._pubs[peer]
        deadline = time.monotonic() + timeout_s
        delay = 0.0005
        while not pub.matching_status.matching:
            self._check_stop()
            if self._abort_seen is not None:
                raise _peer_aborted(*self._abort_seen, "connect")
            if peer in self._lost:
                raise PeerLost(peer, "connect")
            if self._closed:
                raise ProtocolError("transport closed")
            if time.monotonic() >= deadline:
                raise PeerTimeout(peer, "connect", timeout_s)
            time.sleep(delay)
            delay = min(delay * 2, 0.02)
        self._ready.add(peer)

    def _check_stop(self) -> None:
        if self._stop is not None and self._stop.is_set():
            raise Stopped(f"party {self.party} is shutting down")

    # -- Transport interface ----------------------------------------------------
    def send(self, to: int, frame: bytes) -> None:
        self._queue(to)
        if self._closed:
            raise ProtocolError("transport closed")
        if self._abort_seen is not None:  # a peer gave up and said why: that, not its leaving, is the cause
            raise _peer_aborted(*self._abort_seen, "send")
        if to in self._lost:
            raise PeerLost(to, "send")
        if not frame or frame.startswith(ABORT_TAG):
            raise ProtocolError("refusing to send an empty or abort-tagged frame (reserved for abort)")
        self._wait_peer(to, self.ready_timeout_s)
        self._pubs[to].put(frame)

    def recv(self, frm: int, timeout_s: float, label: str) -> bytes:
        q = self._queue(frm)
        deadline = time.monotonic() + timeout_s
        lost_by: float | None = None
        while True:
            if self._closed:
                raise ProtocolError("transport closed")
            self._check_stop()
            lost = frm in self._lost
            if lost and lost_by is None:  # frames the peer sent before leaving may still be in flight
                lost_by = time.monotonic() + self.lost_grace_s
            wait = max(min(deadline, lost_by if lost_by is not None else deadline) - time.monotonic(), 0.0)
            sliced = self._stop is not None and wait > STOP_POLL_S  # wake to look at `stop` while waiting
            try:
                item = q.get(timeout=STOP_POLL_S if sliced else wait)
            except queue.Empty:
                if sliced:
                    continue
                if lost:
                    raise PeerLost(frm, label) from None
                raise PeerTimeout(frm, label, timeout_s) from None
            if item is _WAKE:
                continue
            if not item or item.startswith(ABORT_TAG):
                raise _peer_aborted(frm, item, label)
            return item

    def abort(self, reason: str | None = None) -> None:
        """Tell the peers this party gave up on the session (they raise PeerAborted carrying `reason`, which
        must name no secret: use abort_reason)."""
        frame = ABORT_TAG + _clean_reason(reason).encode() if reason else b""
        deadline = time.monotonic() + ABORT_DELIVERY_WAIT_S
        for p, pub in list(self._pubs.items()):
            if p in self._lost:
                continue
            try:
                while p not in self._ready and not pub.matching_status.matching and time.monotonic() < deadline:
                    time.sleep(0.002)  # zenoh keeps nothing for late subscribers: a frame put now would be lost
                pub.put(frame)
            except Exception:  # best effort: the session may already be gone
                pass

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        if self._presence is not None:
            self._presence.remove_listener(self._on_presence)
        for entity in [*self._pubs.values(), *self._subs.values()]:
            try:
                entity.undeclare()
            except Exception:  # the zenoh session may be closed already
                pass
        for q in self._queues.values():
            q.put(_WAKE)


def run_party(
    session: Any,
    deployment: str,
    session_id: bytes,
    party: int,
    program: Callable[..., Any],
    *args: Any,
    presence: PartyPresence | None = None,
    timeout_s: float | None = None,
    ready_timeout_s: float = DEFAULT_READY_TIMEOUT_S,
    parameters: str = "",
    **transport_kw: Any,
) -> Any:
    """Run `program(party, *args)` as party `party` of one MPC session over `session`.

    The network counterpart of protocol.mpc.runner.run_local for one party: wait
    for the peers' subscribers, agree the PRG keys, run the program.  If it
    fails, the peers are told (abort) before the error propagates.
    """
    from protocol.mpc.party import DEFAULT_TIMEOUT_S, Party

    transport = ZenohTransport(
        session, deployment, session_id.hex(), party, presence=presence, ready_timeout_s=ready_timeout_s, **transport_kw
    )
    try:
        transport.wait_ready()
        ctx = Party(party, transport, session_id, timeout_s=DEFAULT_TIMEOUT_S if timeout_s is None else timeout_s,
                    parameters=parameters)
        ctx.setup()
        return program(ctx, *args)
    except BaseException as exc:
        transport.abort(abort_reason(party, exc))
        raise
    finally:
        transport.close()
