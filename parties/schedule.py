"""The leader's schedule: which client requests run, together and in what order.

Decided from public metadata only.  Every party tells the leader (operator
station 0) the digest of each request's public part (program, parameters,
input shapes) when it has received and validated its own part; a request is
ready once all three digests are in and equal, and runs in the order it became
ready.  A request whose digests differ (the client sent the parties different
public metadata) or that not every party received within the deadline is
rejected.  Nothing secret reaches the scheduler.

A batch takes at most one request per client while other clients wait (then fills up oldest first), so a
client that queues many requests delays another's by at most one batch. When a batch starts: at once if it is
full, or once every client of the previous batch (its cohort, public:
the leader authenticates every client) has a ready request again, or once the oldest ready request has waited
`batch_window_s`. So a swarm that asks every decision cycle shares one session without idle time: the batch
starts when its last member's request is ready, not a fixed window later, and the window only bounds the wait
for a member that stopped asking (landed, lost its link) or for the first cycle.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field

from protocol.mpc.transport import NUM_PARTIES

FAIR_GRACE_S = 0.05
"""After a session, how long the leader waits for the other parties' reports of a request it holds from a client
that has none ready: they ran the same session and report what arrived meanwhile as it ends, a few ms later
(measured: 1-6 ms on one host). Without it the next batch starts on the reports already in, and a client whose
request arrived during the session waits two batches behind a client that queued several."""
DEFAULT_ARRIVAL_DEADLINE_S = 10.0
"""How long the leader waits for the last party to report a request before rejecting it."""


@dataclass
class _Pending:
    first_seen: float
    digests: dict[int, str] = field(default_factory=dict)


class Scheduler:
    def __init__(self, max_batch: int = 8, arrival_deadline_s: float = DEFAULT_ARRIVAL_DEADLINE_S,
                 batch_window_s: float = 0.0) -> None:
        if max_batch < 1:
            raise ValueError("max_batch must be at least 1")
        if batch_window_s < 0:
            raise ValueError("batch_window_s must not be negative")
        self.max_batch = max_batch
        self.batch_window_s = batch_window_s
        self.arrival_deadline_s = arrival_deadline_s
        self._pending: dict[str, _Pending] = {}
        self._ready: OrderedDict[str, float] = OrderedDict()  # request id -> when it became ready
        self._rejected: list[tuple[str, str]] = []
        self._done: set[str] = set()
        self._last_finished = -float("inf")
        self._clients: dict[str, str] = {}  # request id -> its client, as the leader authenticated it
        self._cohort: frozenset[str] = frozenset()  # the clients of the last batch
        self._served: dict[str, int] = {}  # client -> the number of the last batch that served it
        self._batches = 0

    def note(self, party: int, request_id: str, digest: str, now: float | None = None,
             client: str | None = None) -> None:
        """Party `party` holds a valid part of `request_id` with this public digest (and, from the leader's own
        part, the client that sent it)."""
        if party not in range(NUM_PARTIES):
            raise ValueError(f"no party {party}")
        if client is not None and request_id not in self._done:
            self._clients[request_id] = client
        if request_id in self._done:
            # A late part of a request already run or rejected: reject it again, so that the party holding it
            # drops it (it would otherwise wait at that party forever, counted in its client's requests in flight).
            self._rejected.append((request_id, "this request was already run or rejected (a late part of it)"))
            return
        if request_id in self._ready:
            return
        now = time.monotonic() if now is None else now
        entry = self._pending.setdefault(request_id, _Pending(now))
        entry.digests[party] = digest
        if len(entry.digests) == NUM_PARTIES:
            del self._pending[request_id]
            if len(set(entry.digests.values())) == 1:
                self._ready[request_id] = now
            else:
                self._reject(request_id, "the parties received different public metadata for this request")

    def _reject(self, request_id: str, reason: str) -> None:
        self._done.add(request_id)
        self._clients.pop(request_id, None)
        self._rejected.append((request_id, reason))

    def withdraw(self, request_ids, reason: str) -> None:
        """Reject these requests if they have not run yet (the leader lost the parts it held of them)."""
        for request_id in request_ids:
            if request_id in self._done:
                continue
            self._pending.pop(request_id, None)
            self._ready.pop(request_id, None)
            self._reject(request_id, reason)

    def expire(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        for request_id, entry in list(self._pending.items()):
            if now - entry.first_seen > self.arrival_deadline_s:
                del self._pending[request_id]
                missing = sorted(set(range(NUM_PARTIES)) - set(entry.digests))
                self._reject(request_id, f"parties {missing} did not receive this request in time")

    def batch_finished(self, now: float | None = None) -> None:
        """The leader's last session ended: the clients it served ask again within moments.

        The leader runs a session on the thread that reads the parties' reports, so a report that arrived
        during the session is still queued, not lost: every pending request's arrival deadline starts again
        now.  Otherwise the first report read after a long session could expire a request whose other report
        is queued right behind it (seen in the demo: a 27.6 s session, "parties [1] did not receive this
        request in time" for a request party 1 had reported 1 ms after the others)."""
        self._last_finished = time.monotonic() if now is None else now
        for entry in self._pending.values():
            entry.first_seen = max(entry.first_seen, self._last_finished)

    def next_batch(self, now: float | None = None) -> list[str]:
        """The next requests to run together: up to max_batch, once the batch is full, or every client of the
        previous batch has a ready request, or the oldest ready one has waited batch_window_s, counted from
        when it became ready or the last session ended, whichever is later.

        So requests of a swarm arriving together share one session, and a request that became ready while
        a session ran waits for that session's clients to ask again: otherwise a swarm splits into two
        batches that take turns (one ready during the other's session), each paying a session's rounds."""
        if not self._ready:
            return []
        now = time.monotonic() if now is None else now
        since = max(next(iter(self._ready.values())), self._last_finished)
        waiting = {self._clients.get(r) for r in self._ready}
        # A request the leader holds (its client known) from a client with nothing ready, not yet reported by
        # the others: just after a session it is about to be ready, so let it join this pick.
        held_elsewhere = any(r in self._clients and self._clients[r] not in waiting for r in self._pending)
        if held_elsewhere and now - self._last_finished < FAIR_GRACE_S:
            return []
        cohort_back = bool(self._cohort) and self._cohort <= waiting
        if len(self._ready) < self.max_batch and not cohort_back and now - since < self.batch_window_s:
            return []
        batch = self._fair_pick()
        for request_id in batch:
            del self._ready[request_id]
            self._done.add(request_id)
        clients = {self._clients.pop(r, None) for r in batch} - {None}
        self._cohort = frozenset(clients)  # type: ignore[arg-type]
        return batch

    def _fair_pick(self) -> list[str]:
        """Up to max_batch ready requests: first each waiting client's oldest, the client served longest ago
        first (then by age), then the rest oldest first. So a client that queued many requests cannot hold back
        another's, which waits for at most one batch, even with batches of one."""
        first, rest, seen = [], [], set()
        for request_id in self._ready:
            client = self._clients.get(request_id, request_id)  # unknown client: its own
            (rest if client in seen else first).append(request_id)
            seen.add(client)
        order = {r: k for k, r in enumerate(self._ready)}
        first.sort(key=lambda r: (self._served.get(self._clients.get(r, r), -1), order[r]))
        batch = (first + rest)[: self.max_batch]
        self._batches += 1
        for r in batch:
            if r in self._clients:  # the leader always knows; an unknown client is not kept (unbounded keys)
                self._served[self._clients[r]] = self._batches
        return batch

    def take_rejections(self) -> list[tuple[str, str]]:
        out, self._rejected = self._rejected, []
        return out
