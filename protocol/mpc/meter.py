"""Communication metering: rounds, bytes and messages per op label.

Every exchange a party takes part in counts as one round under the label path
that is active at that moment (e.g. "gelu/msb/and"), so callers can report
communication by phase by opening their own label around a block of ops.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from dataclasses import dataclass, field


@dataclass
class Counter:
    rounds: int = 0
    bytes_sent: int = 0
    messages: int = 0

    def add(self, other: Counter) -> None:
        self.rounds += other.rounds
        self.bytes_sent += other.bytes_sent
        self.messages += other.messages


@dataclass
class Meter:
    """Counts per label path, plus bytes per destination party."""

    by_label: dict[str, Counter] = field(default_factory=lambda: defaultdict(Counter))
    bytes_to: dict[int, int] = field(default_factory=lambda: defaultdict(int))
    total: Counter = field(default_factory=Counter)
    seconds_by_label: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    """Wall seconds spent inside each label path (nested paths are counted in their parents too)."""
    _stack: list[str] = field(default_factory=list)

    @property
    def path(self) -> str:
        return "/".join(self._stack) or "-"

    @property
    def current(self) -> str:
        return self._stack[-1] if self._stack else "-"

    def label(self, name: str) -> contextlib.AbstractContextManager[None]:
        """Count the rounds and time inside the block under `name` (appended to the current path)."""
        return _LabelScope(self, name)

    def record_round(self, sent: dict[int, int]) -> None:
        entry = self.by_label[self.path]
        entry.rounds += 1
        self.total.rounds += 1
        for peer, nbytes in sent.items():
            entry.bytes_sent += nbytes
            entry.messages += 1
            self.total.bytes_sent += nbytes
            self.total.messages += 1
            self.bytes_to[peer] += nbytes

    def snapshot(self) -> Counter:
        return Counter(self.total.rounds, self.total.bytes_sent, self.total.messages)

    def by_prefix(self, depth: int = 1) -> dict[str, Counter]:
        """Aggregate counts by the first `depth` components of the label path."""
        out: dict[str, Counter] = defaultdict(Counter)
        for path, counter in self.by_label.items():
            out["/".join(path.split("/")[:depth])].add(counter)
        return dict(out)

    def phase_summary(self, depth: int = 2) -> dict[str, dict[str, float]]:
        """Public per-phase figures (rounds, bytes sent, wall ms) by the first `depth` label components.

        Only counts and times: what a party may log and a benchmark may report (no share values).
        """
        out: dict[str, dict[str, float]] = {}
        for name, counter in self.by_prefix(depth).items():
            out[name] = {"rounds": counter.rounds, "bytes": counter.bytes_sent, "messages": counter.messages}
        for path, seconds in self.seconds_by_label.items():
            parts = path.split("/")
            if len(parts) <= depth:
                out.setdefault(path, {"rounds": 0, "bytes": 0, "messages": 0})["ms"] = round(seconds * 1e3, 3)
        return out


class _LabelScope:
    """Meter.label's context: a plain class, not a contextlib generator, since ops open one or more per
    round (a generator context costs about twice as much to enter and leave)."""

    __slots__ = ("_meter", "_name", "_path", "_started")

    def __init__(self, meter: Meter, name: str) -> None:
        self._meter = meter
        self._name = name

    def __enter__(self) -> None:
        meter = self._meter
        meter._stack.append(self._name)
        self._path = meter.path
        self._started = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        meter = self._meter
        meter.seconds_by_label[self._path] += time.perf_counter() - self._started
        meter._stack.pop()
