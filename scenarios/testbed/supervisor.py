"""Start, watch and stop the demo's processes: three party daemons, the simulator, one node per UAV.

Why a module of its own: the demo must end cleanly whatever happens (Ctrl-C, a party killed, a node
failing), leave no orphaned process, and report each process's CPU time and peak memory.  So every
child is started in its own session with PR_SET_PDEATHSIG (it dies with the demo, even on SIGKILL)
and reaped with `os.wait4` (exact CPU time from the kernel's rusage).  Its peak memory is the
high-water mark VmHWM read from /proc while it runs: rusage's ru_maxrss would not do, since Linux
keeps it across exec and every child would report at least the demo's own size at fork.
`close()` stops whatever is still running: SIGTERM, a grace period, then SIGKILL.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import re
import signal
import subprocess
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

STOP_GRACE_S = 20.0  # a node finishing its MAVLink hold and a party closing its Zenoh session take ~1-3 s
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def _child_setup(nice: int) -> Callable[[], None]:
    """What runs in the child between fork and exec: die with the demo, then lower the CPU priority by `nice`."""
    def setup() -> None:
        _die_with_parent()
        if nice:
            os.nice(nice)
    return setup


def _vm_hwm_mb(pid: int) -> float | None:
    """A live process's peak resident set (VmHWM, kB in /proc/<pid>/status) in MB; None once it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


@dataclass
class Child:
    """One supervised process and, once it has exited, what it cost."""

    name: str
    command: list[str]
    log_path: Path
    proc: subprocess.Popen
    started: float
    returncode: int | None = None
    cpu_s: float | None = None  # user + system CPU seconds (rusage at exit)
    peak_rss_mb: float | None = None  # the highest VmHWM seen (the process's own peak resident set)
    wall_s: float | None = None
    stopped_by_us: bool = False
    nice: int = 0  # how much lower than the demo's its CPU priority is

    @property
    def running(self) -> bool:
        return self.returncode is None

    def describe_exit(self) -> str:
        rc = self.returncode
        if rc is None:
            return "running"
        if rc < 0:
            with contextlib.suppress(ValueError):
                return f"killed by {signal.Signals(-rc).name}"
        return f"exit code {rc}"


@dataclass
class Supervisor:
    env: dict[str, str] = field(default_factory=lambda: dict(os.environ))
    children: dict[str, Child] = field(default_factory=dict)
    pid_file: Path | None = None  # rewritten at every start: {name: {pid, command, log}} (what is running)

    def _write_pids(self) -> None:
        if self.pid_file is None:
            return
        table = {c.name: {"pid": c.proc.pid, "command": c.command, "log": str(c.log_path)}
                 for c in self.children.values()}
        tmp = self.pid_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(table, indent=1))
        tmp.replace(self.pid_file)

    def start(self, name: str, command: list[str], log_path: Path, cwd: Path | None = None,
              env: dict[str, str] | None = None, nice: int = 0) -> Child:
        """Start `command` as `name`, its output to log_path; `nice` > 0 runs it at a lower CPU priority."""
        if nice < 0:
            raise ValueError("a child can only be started at a lower CPU priority (nice >= 0)")
        if name in self.children and self.children[name].running:
            raise RuntimeError(f"{name} is already running")
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "ab") as log:
            proc = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log, stderr=log, cwd=cwd,
                                    env={**self.env, **(env or {})}, preexec_fn=_child_setup(nice),
                                    start_new_session=True)  # Ctrl-C reaches the demo only; it stops the rest
        child = Child(name, command, log_path, proc, time.monotonic(), nice=nice)
        self.children[name] = child
        self._write_pids()
        return child

    def _reap(self, child: Child, block: bool) -> bool:
        if not child.running:
            return True
        try:
            pid, status, usage = os.wait4(child.proc.pid, 0 if block else os.WNOHANG)
        except ChildProcessError:  # reaped elsewhere
            child.returncode = child.proc.poll() if child.proc.returncode is None else child.proc.returncode
            child.returncode = -1 if child.returncode is None else child.returncode
            return True
        if pid == 0:
            return False
        child.returncode = os.waitstatus_to_exitcode(status)
        child.proc.returncode = child.returncode
        child.cpu_s = usage.ru_utime + usage.ru_stime
        child.wall_s = time.monotonic() - child.started
        return True

    def poll(self) -> list[Child]:
        """Sample the running children's peak memory, reap whatever has exited since the last call;
        returns the children that exited now."""
        exited = []
        for child in self.children.values():
            if not child.running:
                continue
            hwm = _vm_hwm_mb(child.proc.pid)
            if hwm is not None:
                child.peak_rss_mb = max(child.peak_rss_mb or 0.0, hwm)
            if self._reap(child, block=False):
                exited.append(child)
        return exited

    def send_signal(self, names: Iterable[str], sig: int = signal.SIGTERM) -> None:
        for name in names:
            child = self.children.get(name)
            if child is not None and child.running:
                child.stopped_by_us = True
                with contextlib.suppress(ProcessLookupError):
                    child.proc.send_signal(sig)

    def wait(self, names: Iterable[str], timeout_s: float) -> list[str]:
        """Wait for `names` to exit; returns those still running after `timeout_s`."""
        names = list(names)
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll()
            left = [n for n in names if n in self.children and self.children[n].running]
            if not left or time.monotonic() >= deadline:
                return left
            time.sleep(0.05)

    def stop(self, names: Iterable[str], grace_s: float = STOP_GRACE_S) -> None:
        """SIGTERM, wait up to `grace_s`, then SIGKILL (and reap) what is left."""
        names = list(names)
        self.send_signal(names, signal.SIGTERM)
        for name in self.wait(names, grace_s):
            child = self.children[name]
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.proc.pid, signal.SIGKILL)
            self._reap(child, block=True)

    def close(self) -> None:
        """Stop every child still running, newest first (nodes, then the simulator, then the parties)."""
        for name in reversed(list(self.children)):
            if self.children[name].running:
                self.stop([name])


class StartupError(RuntimeError):
    """A child that exited or stayed silent during its start-up (the message names its log)."""


def read_new_lines(path: Path, offset: int) -> tuple[list[dict], int]:
    """Whole JSON lines appended to `path` since byte `offset` (a partial last line waits for next time)."""
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read()
    except FileNotFoundError:
        return [], offset
    end = data.rfind(b"\n")
    if end < 0:
        return [], offset
    out = []
    for line in data[: end + 1].splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out, offset + end + 1


def wait_for_text(sup: Supervisor, child: Child, pattern: str, timeout_s: float) -> None:
    """Wait until `child`'s log matches `pattern` (its start-up line); StartupError names the log if it exits or
    times out first."""
    rx = re.compile(pattern)
    deadline = time.monotonic() + timeout_s
    while True:
        text = child.log_path.read_text(errors="replace") if child.log_path.exists() else ""
        if rx.search(text):
            return
        sup.poll()
        if not child.running:
            raise StartupError(f"{child.name} exited during start-up ({child.describe_exit()}); its log "
                            f"{child.log_path} ends:\n{tail_text(text)}")
        if time.monotonic() > deadline:
            raise StartupError(f"{child.name} did not start within {timeout_s:.0f} s; its log {child.log_path} "
                            f"ends:\n{tail_text(text)}")
        time.sleep(0.1)


def tail_text(text: str, lines: int = 15) -> str:
    return "\n".join(text.splitlines()[-lines:])
