"""Run the three party daemons as real OS processes on 127.0.0.1 for integration tests.

`Daemons` writes a deployment PKI with `protocol.pki.deployment.init_deployment` (or runs
with ``--insecure``), picks free ports, and starts ``operator-station run
--index 0|1`` and ``compute-server run`` (the installed console scripts) with
stdout/stderr captured to one log file per party.  It opens client sessions
(UAV certificates, no certificate, a foreign CA, plain TCP) and tracks every
process and session it created: `close()` terminates (SIGTERM) and then kills
(SIGKILL) every process that is still running and closes every session, so
nothing leaks even when a test fails.  As a last resort the children are
started with PR_SET_PDEATHSIG, so they get SIGKILL if the test process dies,
and an atexit hook kills whatever is still registered.

`RawClient` speaks the request protocol byte by byte (so tests can send
malformed, replayed or forged requests); `make_request` builds the three
per-party payloads of a well-formed request with the client library's own
encoding (protocol.mpc.io / protocol.net.messages).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import json
import os
import queue
import re
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import zenoh

from protocol.bench.processes import free_addresses
from protocol.mpc import io
from protocol.mpc.ring import FRAC_BITS, decode
from protocol.net import messages
from protocol.net import zenoh_config as zc
from protocol.net.keys import ROOT  # raw keys: the attack tests put on keys a real client would not
from protocol.net.zenoh_transport import PartyPresence
from protocol.pki.deployment import PARTY_ROLES, init_deployment
from scenarios.demo.run import script  # noqa: F401 (re-exported: the tests launch console scripts through it)
from uav_node.links.mpc_client import MpcClient

SCRIPTS = {0: "operator-station", 1: "operator-station", 2: "compute-server"}
STARTUP_TIMEOUT_S = 30.0

_LIVE: set[subprocess.Popen] = set()
# Deployments not yet closed, so a failing test's report can show their logs (tests/conftest.py).
OPEN_DEPLOYMENTS: list[Daemons] = []
"""Every daemon process started by any Daemons object and not yet reaped (for the atexit hook)."""


def _kill_leftovers() -> None:
    for proc in list(_LIVE):
        if proc.poll() is None:
            with contextlib.suppress(OSError):
                proc.kill()
            with contextlib.suppress(Exception):
                proc.wait(5)


atexit.register(_kill_leftovers)


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG




def wait_until(predicate, timeout_s: float, interval_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)


class Daemons:
    """The three party daemons of one deployment, as child processes."""

    def __init__(self, root: Path, *, deployment: str = "test", insecure: bool = False, uavs: int = 2,
                 op_timeout: float | None = None, max_batch: int | None = None,
                 serve_ops_to_uavs: bool = False, extra_args: tuple[str, ...] = ()) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.deployment = deployment
        self.base = f"{ROOT}/{deployment}"
        self.insecure = insecure
        self.op_timeout = op_timeout
        self.max_batch = max_batch
        self.serve_ops_to_uavs = serve_ops_to_uavs  # the engine's ops.* for UAV clients: the tests that call them
        self.extra_args = tuple(extra_args)
        self.keys = None if insecure else init_deployment(self.root / "keys", uavs)
        self.uav_roles = [f"uav-{i}" for i in range(uavs)]
        self.addresses = free_addresses(3)
        self.procs: dict[int, subprocess.Popen] = {}
        self.exit_codes: dict[int, list[int]] = {0: [], 1: [], 2: []}
        self.log_paths = {i: self.root / f"party{i}.log" for i in range(3)}
        self._sessions: list[Any] = []
        self._closers: list[Any] = []
        OPEN_DEPLOYMENTS.append(self)

    # -- processes ------------------------------------------------------------------
    def command(self, i: int) -> list[str]:
        cmd = [script(SCRIPTS[i]), "run"]
        if i < 2:
            cmd += ["--index", str(i)]
        cmd += ["--addresses", ",".join(self.addresses), "--deployment", self.deployment, "--log-level", "INFO"]
        if self.insecure:
            cmd.append("--insecure")
        else:
            cmd += ["--keys-dir", str(self.keys.directory)]
        if self.op_timeout is not None:
            cmd += ["--op-timeout", str(self.op_timeout)]
        if self.max_batch is not None:
            cmd += ["--max-batch", str(self.max_batch)]
        if self.serve_ops_to_uavs:
            cmd.append("--serve-ops-to-uavs")
        return cmd + list(self.extra_args)

    def start_party(self, i: int) -> subprocess.Popen:
        if i in self.procs and self.procs[i].poll() is None:
            raise RuntimeError(f"party {i} is already running")
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        with open(self.log_paths[i], "ab") as log:
            log.write(f"# harness: starting party {i}\n".encode())
            log.flush()
            proc = subprocess.Popen(self.command(i), stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                    cwd=self.root, env=env, preexec_fn=_die_with_parent)
        self.procs[i] = proc
        _LIVE.add(proc)
        return proc

    def start(self, parties=(0, 1, 2), timeout_s: float = STARTUP_TIMEOUT_S) -> Daemons:
        marks = {i: self.log_size(i) for i in parties}
        for i in parties:
            self.start_party(i)
        for i in parties:
            self.wait_log(i, r"event=started", timeout_s, since=marks[i])
        return self

    def alive(self, i: int) -> bool:
        return i in self.procs and self.procs[i].poll() is None

    def _reap(self, i: int, timeout_s: float) -> int:
        proc = self.procs[i]
        rc = proc.wait(timeout_s)
        _LIVE.discard(proc)
        self.exit_codes[i].append(rc)
        return rc

    def stop_party(self, i: int, timeout_s: float = 15.0) -> int:
        """SIGTERM, wait; SIGKILL if it did not exit. Returns the exit code of the SIGTERM attempt (or -9)."""
        proc = self.procs[i]
        if proc.poll() is None:
            proc.terminate()
        try:
            return self._reap(i, timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            self._reap(i, 10)
            return -9

    def kill_party(self, i: int) -> int:
        proc = self.procs[i]
        if proc.poll() is None:
            proc.kill()
        return self._reap(i, 10)

    def close(self) -> None:
        """Close every session opened here, then SIGTERM and finally SIGKILL every party process."""
        if self in OPEN_DEPLOYMENTS:
            OPEN_DEPLOYMENTS.remove(self)
        for closer in reversed(self._closers):
            with contextlib.suppress(Exception):
                closer()
        self._closers.clear()
        running = [i for i in self.procs if self.procs[i].poll() is None]
        for i in running:
            with contextlib.suppress(OSError):
                self.procs[i].terminate()
        deadline = time.monotonic() + 10
        for i in running:
            try:
                self._reap(i, max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                self.procs[i].kill()
                with contextlib.suppress(Exception):
                    self._reap(i, 10)
        for i, proc in self.procs.items():  # already-dead ones too
            if proc in _LIVE:
                with contextlib.suppress(Exception):
                    self._reap(i, 1)

    def __enter__(self) -> Daemons:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- logs -------------------------------------------------------------------------
    def log(self, i: int, since: int = 0) -> str:
        try:
            with open(self.log_paths[i], "rb") as f:
                f.seek(since)
                return f.read().decode(errors="replace")
        except FileNotFoundError:
            return ""

    def log_tails(self, lines: int = 40) -> str:
        """The last lines of every party's log, for a failing test's report."""
        out = []
        for i in range(3):
            tail = self.log(i).splitlines()[-lines:]
            out.append(f"--- party {i} ({self.log_paths[i]}) ---\n" + "\n".join(tail))
        return "\n".join(out)

    def log_size(self, i: int) -> int:
        try:
            return self.log_paths[i].stat().st_size
        except FileNotFoundError:
            return 0

    def marks(self) -> dict[int, int]:
        return {i: self.log_size(i) for i in range(3)}

    def wait_log(self, i: int, pattern: str, timeout_s: float = 10.0, since: int = 0) -> re.Match:
        rx = re.compile(pattern)
        found: list[re.Match] = []

        def check() -> bool:
            m = rx.search(self.log(i, since))
            if m:
                found.append(m)
                return True
            if i in self.procs and self.procs[i].poll() is not None:
                raise AssertionError(f"party {i} exited with {self.procs[i].returncode} while waiting for "
                                     f"{pattern!r}; log:\n{self.log(i)[-3000:]}")
            return False

        if not wait_until(check, timeout_s):
            raise AssertionError(f"party {i} did not log {pattern!r} within {timeout_s} s; log tail:\n"
                                 f"{self.log(i, since)[-3000:]}")
        return found[0]

    # -- clients ----------------------------------------------------------------------
    def _track(self, closer) -> None:
        self._closers.append(closer)

    def tls_for(self, role: str) -> zc.TlsFiles:
        return zc.TlsFiles.single(self.keys.ca_cert, self.keys.cert_path(role), self.keys.key_path(role))

    def open_session(self, role: str | None = "uav-0", *, tls: zc.TlsFiles | None = None,
                     insecure: bool | None = None, connect: list[str] | None = None):
        """A client-style zenoh peer linked to the parties (all three unless `connect` is given).

        Defaults: this deployment's certificate of `role` (or plain TCP for an insecure
        deployment).  Pass `tls` for a hand-made identity, `insecure=True` for plain TCP.
        """
        insecure = self.insecure if insecure is None else insecure
        addresses = connect or self.addresses
        kw: dict[str, Any] = {"insecure": True} if insecure else {"tls": tls or self.tls_for(role)}
        settings = zc.NodeSettings(listen=(), connect=tuple(addresses), name=f"test-{role}", **kw)
        session = zenoh.open(zc.build_config(settings))
        self._sessions.append(session)
        self._track(session.close)
        return session

    def client(self, role: str = "uav-0", session=None, wait_s: float = 30.0) -> MpcClient:
        session = session or self.open_session(role)
        c = MpcClient(session, self.deployment, role)
        self._track(c.close)
        if wait_s:
            c.wait_for_parties(wait_s)
        return c

    def presence(self, session) -> PartyPresence:
        p = PartyPresence(session, self.deployment, None)
        self._track(p.close)
        return p


# -- requests by hand ----------------------------------------------------------------------
def make_request(deployment: str, client: str, program: str, inputs: dict[str, torch.Tensor],
                 params: dict | None = None, request_id: bytes | None = None,
                 frac: int = FRAC_BITS) -> tuple[bytes, list[bytes]]:
    """(request id, [payload for party 0, 1, 2]) of a well-formed request, as MpcClient builds it."""
    request_id = request_id or os.urandom(16)
    shared = [(name, io.client_share(value, request_id, idx, frac)) for idx, (name, value) in
              enumerate(inputs.items())]
    payloads = [messages.encode_request(deployment=deployment, client=client, request_id=request_id,
                                        program=program, params=params or {}, inputs=shared, party=p)
                for p in range(3)]
    return request_id, payloads


def split_message(payload: bytes) -> tuple[bytes, int, bytes, bytes]:
    """(tag, version, JSON header bytes, frames) of a request/result/error message."""
    tag, version, length = messages._PREFIX.unpack_from(payload, 0)
    start = messages._PREFIX.size
    return tag, version, payload[start:start + length], payload[start + length:]


def join_message(tag: bytes, version: int, header: bytes, frames: bytes) -> bytes:
    return messages._PREFIX.pack(tag, version, len(header)) + header + frames


@dataclass
class Reply:
    kind: str  # "res" or "err"
    party: int
    payload: bytes


class RawClient:
    """Puts request bytes on req/<name>/<id>/<party> and collects whatever comes back for that id."""

    def __init__(self, session, deployment: str, name: str) -> None:
        self.session = session
        self.base = f"{ROOT}/{deployment}"
        self.name = name

    def send(self, request_id: str, payloads: dict[int, bytes], *, key_client: str | None = None,
             expect: int = 3, timeout_s: float = 10.0, wait_matching: bool = True,
             settle_s: float = 0.0) -> list[Reply]:
        """Send payloads[p] to party p; wait for `expect` replies (or the timeout), then `settle_s` more."""
        replies: queue.SimpleQueue = queue.SimpleQueue()
        subs = [self.session.declare_subscriber(
            f"{self.base}/{kind}/{self.name}/{request_id}/*",
            lambda s, k=kind: replies.put(Reply(k, int(str(s.key_expr).rsplit("/", 1)[1]), s.payload.to_bytes())))
            for kind in ("res", "err")]
        client = key_client or self.name
        pubs = {p: self.session.declare_publisher(f"{self.base}/req/{client}/{request_id}/{p}",
                                                  congestion_control=zenoh.CongestionControl.BLOCK,
                                                  reliability=zenoh.Reliability.RELIABLE) for p in payloads}
        got: list[Reply] = []
        try:
            deadline = time.monotonic() + timeout_s
            if wait_matching:
                for p, pub in pubs.items():
                    if not wait_until(lambda pub=pub: pub.matching_status.matching, deadline - time.monotonic(),
                                      0.001):
                        raise AssertionError(f"party {p} is not subscribed to requests")
            for p, payload in payloads.items():
                pubs[p].put(payload)
            while len(got) < expect:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                try:
                    got.append(replies.get(timeout=left))
                except queue.Empty:
                    break
            end = time.monotonic() + settle_s
            while time.monotonic() < end:
                try:
                    got.append(replies.get(timeout=max(end - time.monotonic(), 0.001)))
                except queue.Empty:
                    pass
        finally:
            for entity in [*subs, *pubs.values()]:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        return got


def reconstruct(replies: list[Reply], request_id: bytes) -> dict[str, torch.Tensor]:
    """Decode the three parties' result messages into float64 outputs."""
    by_party = {r.party: messages.decode_result(r.payload, request_id, r.party) for r in replies if r.kind == "res"}
    assert sorted(by_party) == [0, 1, 2], f"results from parties {sorted(by_party)}"
    out = {}
    for k, (name, _, frac) in enumerate(by_party[0]):
        out[name] = decode(io.client_reconstruct([by_party[p][k][1] for p in range(3)]), frac)
    return out


def error_reasons(replies: list[Reply]) -> dict[int, str]:
    return {r.party: messages.decode_error(r.payload).reason for r in replies if r.kind == "err"}


@contextlib.contextmanager
def running(root: Path, config: dict | None = None, **kwargs: Any) -> Iterator[Daemons]:
    """Daemons started for a test module's fixture, with `config` as their daemon config file when given, and
    closed on the way out whatever happened."""
    extra = tuple(kwargs.pop("extra_args", ()))
    if config is not None:
        path = Path(root) / "daemon.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(config))
        extra = ("--config", str(path), *extra)
    d = Daemons(root, extra_args=extra, **kwargs)
    try:
        d.start()
        yield d
    finally:
        d.close()


def warm_client(d: Daemons, name: str = "uav-0"):
    """A client of `d` that has completed one request, so the parties' mesh is known to be up (an ops.mul: `d`
    serves the engine's ops to UAVs, serve_ops_to_uavs)."""
    client = d.client(name)
    x = torch.ones(2, dtype=torch.float64)
    client.call("ops.mul", {"x": x, "y": x}, timeout_s=60)
    return client


class Collector:
    """A subscriber that keeps every (key, payload) it receives."""

    def __init__(self, session, key_expr: str) -> None:
        self.samples: queue.SimpleQueue = queue.SimpleQueue()
        self._sub = session.declare_subscriber(
            key_expr, lambda s: self.samples.put((str(s.key_expr), s.payload.to_bytes())))

    def drain(self) -> list[tuple[str, bytes]]:
        out = []
        while True:
            try:
                out.append(self.samples.get_nowait())
            except queue.Empty:
                return out

    def collect(self, count: int, timeout_s: float) -> list[tuple[str, bytes]]:
        """Wait up to ``timeout_s`` for ``count`` samples in all; return what arrived.

        A client's own reply can reach its subscriber before the same sample reaches this one,
        so counting right after a call returns races the delivery.
        """
        out = self.drain()
        deadline = time.monotonic() + timeout_s
        while len(out) < count:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                out.append(self.samples.get(timeout=remaining))
            except queue.Empty:
                break
        return out

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


__all__ = ["PARTY_ROLES", "Collector", "Daemons", "RawClient", "Reply", "error_reasons", "free_addresses",
           "join_message", "make_request", "reconstruct", "split_message", "wait_until", "warm_client"]
