"""Where a party's round goes: a per-round breakdown of wall time, for benchmarks (off on deployed paths).

Why: a round of the secure model costs about 1.5 ms of wall time on two cores, ten times the network's own round
trip, and the fix depends on which part dominates. With a profile attached (`Party.profile`), every
`Party.exchange` splits its time into

- ``compute``: from the end of the previous round to the start of this one (the engine's Python and torch ops that
  prepare the message; the first round of a window counts from `start()`),
- ``encode``: framing the outgoing tensors (protocol.mpc.framing),
- ``send``: handing the frames to the transport (zenoh's put, including any back-pressure),
- ``wait``: blocking on the transport until each expected frame is there: the peer's own compute, the network and
  the wake-up of this thread,
- ``decode``: validating and copying the received frames,

and counts the torch calls made in the window (a `TorchFunctionMode`: every torch function and tensor method called
from Python on the party's own thread, the unit whose fixed cost of a few microseconds dominates small-tensor
rounds; the mode is thread-local, so calls in protocol.mpc.parallel's branch threads are not counted). Only counts
and times are recorded, never a value. A profile slows the engine a little (two clock reads per phase and the
mode's hook per torch call), so benchmarks report it beside, not instead of, their unprofiled figures.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from torch.overrides import TorchFunctionMode

PHASES = ("compute", "encode", "send", "wait", "decode")


class _OpCounter(TorchFunctionMode):
    """Counts torch calls; returns every result unchanged."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.calls += 1
        return func(*args, **(kwargs or {}))


@dataclass
class RoundProfile:
    """Seconds per phase and torch calls over a window of rounds; `start()`/`stop()` bound the window."""

    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))
    rounds: int = 0
    torch_calls: int = 0
    process_cpu_s: float = 0.0
    wall_s: float = 0.0
    _mark: float | None = None
    _counter: _OpCounter | None = None
    _started: tuple[float, float] = (0.0, 0.0)

    @property
    def active(self) -> bool:
        return self._mark is not None

    def start(self) -> None:
        self._counter = _OpCounter()
        self._counter.__enter__()
        now = time.perf_counter()
        self._started = (now, time.process_time())
        self._mark = now

    def stop(self) -> None:
        if self._mark is None:
            return
        now = time.perf_counter()
        self.seconds["compute"] += now - self._mark
        self._mark = None
        assert self._counter is not None
        self._counter.__exit__(None, None, None)
        self.torch_calls += self._counter.calls
        self._counter = None
        self.wall_s += now - self._started[0]
        self.process_cpu_s += time.process_time() - self._started[1]

    def begin_round(self) -> float:
        """The compute phase ends here (called only while active); returns the clock for this round's phases."""
        now = time.perf_counter()
        self.seconds["compute"] += now - self._mark  # type: ignore[operator]
        return now

    def phase(self, name: str, since: float) -> float:
        now = time.perf_counter()
        self.seconds[name] += now - since
        return now

    def end_round(self) -> None:
        self.rounds += 1
        self._mark = time.perf_counter()

    def per_round_us(self) -> dict[str, float]:
        """Microseconds per round of each phase, the torch calls per round, and the process CPU per round."""
        n = max(self.rounds, 1)
        out = {f"{k}_us": v / n * 1e6 for k, v in self.seconds.items()}
        out["torch_calls_per_round"] = self.torch_calls / n
        out["process_cpu_us"] = self.process_cpu_s / n * 1e6
        out["wall_us"] = self.wall_s / n * 1e6
        out["rounds"] = self.rounds
        return out

