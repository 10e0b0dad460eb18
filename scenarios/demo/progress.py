"""The demo's live view: the mission's progress, an estimate of the time left, and each UAV's latest cycle."""

from __future__ import annotations

import time


def mission_progress(record: dict) -> float:
    """How far one UAV is through its mission, 0 to 1, from its latest cycle record: take-off, each of the plan's
    steps, the return and the landing count one stage each (a UAV sent home early skips its remaining steps)."""
    steps = int(record.get("steps") or 0)
    stages = steps + 3
    if record.get("ended"):
        return 1.0
    phase = record.get("phase")
    if phase in (None, "on_ground"):
        done = 0
    elif phase in ("returning", "mission_complete"):
        done = steps + 1
    elif phase == "at_home":
        done = steps + 2
    else:
        done = 1 + int(record.get("reached") or 0)
    return done / stages


def time_left_s(fractions: list[float], elapsed_s: float) -> float | None:
    """Wall seconds left if the swarm keeps the pace it has had so far (None before any progress): the mean
    progress over the UAVs, since the run ends when the last one lands."""
    done = sum(fractions) / len(fractions) if fractions else 0.0
    if done <= 0.0 or elapsed_s <= 0.0:
        return None
    return elapsed_s * (1.0 - done) / done


class Progress:
    """The live view (rich): the mission's progress and an estimate of the time left, and per UAV its phase,
    steps done out of the plan, position, battery, last decision and latency."""

    def __init__(self, n: int, title: str, enabled: bool) -> None:
        self.n, self.title, self.enabled = n, title, enabled
        self.last: dict[int, dict] = {}
        self.cycles = dict.fromkeys(range(n), 0)
        self.started: float | None = None  # the first cycle record: start-up (keys, weight shares) is not pace
        self.live = None
        if enabled:
            from rich.live import Live

            self.live = Live(self._table(), refresh_per_second=2, transient=False)

    def __enter__(self) -> Progress:
        if self.live is not None:
            self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.live is not None:
            self.live.__exit__(*exc)

    def update(self, uav: int, record: dict) -> None:
        if record.get("type") == "cycle":
            if self.started is None:
                self.started = time.monotonic()
            self.cycles[uav] += 1
            self.last[uav] = record
        elif record.get("type") == "end":
            self.last[uav] = {**self.last.get(uav, {}), "ended": record.get("reason")}

    def summary(self) -> str:
        """Mission time, steps done by the swarm and the estimated time left."""
        fractions = [mission_progress(self.last[i]) if i in self.last else 0.0 for i in range(self.n)]
        t = max((r.get("t_mission", 0.0) for r in self.last.values()), default=0.0)
        steps = max((int(r.get("steps") or 0) for r in self.last.values()), default=0)
        reached = min((int(self.last.get(i, {}).get("reached") or 0) for i in range(self.n)), default=0)
        left = None if self.started is None else time_left_s(fractions, time.monotonic() - self.started)
        eta = "estimating" if left is None else f"about {left / 60:.1f} min left at this pace"
        return (f"mission {t:.0f} s, {100 * sum(fractions) / self.n:.0f} % done "
                f"(steps {reached}/{steps} by every UAV), {eta}")

    def refresh(self, status: str) -> None:
        if self.live is not None:
            self.live.update(self._table(status))

    def _table(self, status: str = "starting"):
        from rich.table import Table

        t = Table(title=f"{self.title} - {status}", caption=self.summary(), expand=False)
        for col in ("UAV", "mission t", "phase", "steps", "position (N, E, up)", "battery", "cycles",
                    "last decision", "command", "cycle ms"):
            t.add_column(col)
        for i in range(self.n):
            r = self.last.get(i, {})
            pos = r.get("position")
            t.add_row(
                f"uav-{i}", f"{r['t_mission']:.0f} s" if "t_mission" in r else "-", str(r.get("phase", "-")),
                f"{r.get('reached', 0)}/{r['steps']}" if "steps" in r else "-",
                f"{pos[0]:6.1f} {pos[1]:6.1f} {-pos[2]:5.1f}" if pos else "-",
                f"{r['battery_pct']:.0f} %" if "battery_pct" in r else "-", str(self.cycles[i]),
                str(r.get("ended") or r.get("decision", "-")) + (f" ({r['refusal_reason']})"
                                                                 if r.get("refusal_reason") else ""),
                str(r.get("command_kind") or "-"),
                f"{r['timings_ms']['cycle']:.0f}" if "cycle" in r.get("timings_ms", {}) else "-")
        return t
