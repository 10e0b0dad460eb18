"""`privswarm bench ops --parties processes`: the engine's op benchmark across three OS processes over Zenoh.

The same cases, party program and table as protocol.bench.ops (in process), but
each party is a separate Python process (one torch thread, OMP_NUM_THREADS=1)
with its own zenoh session, the three linked over mutual TLS on 127.0.0.1
(a throw-away PKI from zenoh_config.write_dev_pki in a temporary directory).
The op inputs come from a seeded torch.Generator in protocol.bench.ops._cases, so
every process regenerates them locally; each input is still secret-shared
from its owner party exactly as in-process (the other parties never use
their copy).

This module also holds the small process harness protocol.bench.transport
uses: `run_party_processes` starts one child per spec running a function
`entry(spec, stack)` of some module, collects each child's result from a file
(torch.save, read back with weights_only=True), and only then releases the
children (closes their stdin) so that no party closes its zenoh session while
a peer may still be waiting for its last frame.  A child whose stdin reaches
EOF before it has a result (the benchmark was interrupted or failed, or its
parent died) exits at once.  Every child is killed in a finally block, on
error and on Ctrl-C; SIGTERM to the benchmark is turned into SystemExit for
the duration so that finally block runs too.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[2]
DEPLOYMENT = "bench"
_CHILD_CODE = "import sys; from protocol.bench.processes import _child_main; _child_main(sys.argv[1])"


# -- the process harness --------------------------------------------------------
def free_addresses(n: int, host: str = "127.0.0.1") -> list[str]:
    """n distinct free "host:port" addresses (bound together, then released)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind((host, 0))
            socks.append(s)
        return [f"{host}:{s.getsockname()[1]}" for s in socks]
    finally:
        for s in socks:
            s.close()


def _tail(path: Path, limit: int = 3000) -> str:
    try:
        return path.read_text(errors="replace")[-limit:]
    except OSError:
        return ""


@contextlib.contextmanager
def _sigterm_as_exit() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_party_processes(entry: str, specs: list[dict], workdir: Path, *, timeout_s: float = 900.0) -> list[Any]:
    """Run `entry` ("module:function") in one child process per spec; return their results in spec order.

    A child that fails makes this raise RuntimeError with the tail of its
    stderr (the others are killed).  The children run with cwd and PYTHONPATH
    at the repository root, OMP_NUM_THREADS=1 and one torch thread.
    """
    workdir = Path(workdir)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    procs: list[subprocess.Popen] = []
    logs: list[tuple[Path, Path]] = []
    results: list[Path] = []
    with _sigterm_as_exit():
        try:
            for k, spec in enumerate(specs):
                result = workdir / f"result-{k}.pt"
                with contextlib.suppress(FileNotFoundError):
                    result.unlink()
                spec_path = workdir / f"spec-{k}.json"
                spec_path.write_text(json.dumps({**spec, "entry": entry, "result_path": str(result)}))
                out, err = workdir / f"child-{k}.out", workdir / f"child-{k}.err"
                with open(out, "wb") as fo, open(err, "wb") as fe:
                    procs.append(subprocess.Popen(
                        [sys.executable, "-c", _CHILD_CODE, str(spec_path)],
                        cwd=ROOT, env=env, stdin=subprocess.PIPE, stdout=fo, stderr=fe,
                    ))
                logs.append((out, err))
                results.append(result)
            deadline = time.monotonic() + timeout_s
            while not all(r.exists() for r in results):
                for k, p in enumerate(procs):
                    if p.poll() is not None and not results[k].exists():
                        raise RuntimeError(f"{entry} child {k} exited with code {p.returncode}:\n{_tail(logs[k][1])}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{entry}: children did not finish within {timeout_s:.0f} s")
                time.sleep(0.02)
            values = [torch.load(r, weights_only=True) for r in results]
            for p in procs:  # release: every party has its result, so all may close their sessions
                with contextlib.suppress(OSError):
                    p.stdin.close()
            for k, p in enumerate(procs):
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    print(f"warning: {entry} child {k} did not exit after its release; killed", file=sys.stderr)
                    continue
                if p.returncode != 0:
                    print(f"warning: {entry} child {k} exited with {p.returncode} after its result:\n"
                          f"{_tail(logs[k][1])}", file=sys.stderr)
            return values
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
            for p in procs:
                with contextlib.suppress(Exception):
                    p.wait(timeout=10)
                if p.stdin is not None:
                    with contextlib.suppress(OSError):
                        p.stdin.close()


def _child_main(spec_path: str) -> None:
    """Entry of a child: run the spec's function, write its result, wait for the release, then clean up."""
    spec = json.loads(Path(spec_path).read_text())
    torch.set_num_threads(1)
    has_result = threading.Event()
    released = threading.Event()

    def watch_stdin() -> None:
        with contextlib.suppress(Exception):
            sys.stdin.buffer.read()
        if not has_result.is_set():  # the parent gave up (error, Ctrl-C) or died
            os._exit(3)
        released.set()

    threading.Thread(target=watch_stdin, name="parent-watch", daemon=True).start()
    module, _, name = spec["entry"].partition(":")
    fn: Callable[[dict, contextlib.ExitStack], Any] = getattr(importlib.import_module(module), name)
    code = 0
    try:
        with contextlib.ExitStack() as stack:
            value = fn(spec, stack)
            result = Path(spec["result_path"])
            partial = result.with_suffix(".partial")
            torch.save(value, partial)
            has_result.set()
            partial.rename(result)
            released.wait(timeout=300)
    except BaseException:
        traceback.print_exc()
        code = 1
    # os._exit: zenoh's threads must not keep the process alive; sessions are closed by now
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


# -- zenoh sessions of the party processes ----------------------------------------
def open_party_session(spec: dict, stack: contextlib.ExitStack, party: int, addresses: list[str], tls: bool):
    """A zenoh session of party `party` in the mesh `addresses` (TLS from spec["pki"], else plain TCP)
    with its liveliness token; both are closed by `stack`."""
    import zenoh

    from protocol.net import zenoh_config as zc
    from protocol.net.zenoh_transport import PartyPresence, party_role

    if tls:
        ca, certs = spec["pki"]
        kw: dict[str, Any] = {"tls": zc.TlsFiles.single(ca, *certs[party_role(party)])}
    else:
        kw = {"insecure": True}
    session = zenoh.open(zc.party_config(party, addresses, **kw))
    stack.callback(session.close)
    presence = PartyPresence(session, DEPLOYMENT, party_role(party))
    stack.callback(presence.close)
    return session, presence


def dev_pki(directory: Path) -> tuple[str, dict[str, list[str]]]:
    """A throw-away CA and the three party certificates (JSON-friendly paths)."""
    from protocol.net import zenoh_config as zc
    from protocol.pki.deployment import PARTY_ROLES

    ca, certs = zc.write_dev_pki(directory, list(PARTY_ROLES))
    return str(ca), {name: [str(c), str(k)] for name, (c, k) in certs.items()}


# -- the op benchmark across processes --------------------------------------------
def _ops_party(spec: dict, stack: contextlib.ExitStack) -> list:
    from protocol.bench import ops as bench
    from protocol.net.zenoh_transport import run_party

    party = spec["party"]
    session, presence = open_party_session(spec, stack, party, spec["addresses"], tls=True)
    cases = bench._cases(spec["quick"])
    out = run_party(session, DEPLOYMENT, bytes.fromhex(spec["sid"]), party, bench._bench_program,
                    cases, spec["repeats"], presence=presence, timeout_s=600.0)
    # only party 0's revealed outputs are read (for the error column)
    return [(times, counts, revealed if party == 0 else None, cpu) for times, counts, revealed, cpu in out]


def run_ops_benchmark_processes(json_path: Path | None = None, quick: bool = False) -> dict:
    """protocol.bench.ops's op benchmark with the three parties as OS processes over Zenoh with mutual TLS."""
    from protocol.bench import ops as bench
    from protocol.mpc.party import new_session_id

    cases = bench._cases(quick)
    repeats = 1 if quick else 3
    with tempfile.TemporaryDirectory(prefix="privswarm-bench-") as tmp:
        pki = dev_pki(Path(tmp) / "pki")
        addresses = free_addresses(3)
        sid = new_session_id().hex()
        specs = [{"party": i, "addresses": addresses, "sid": sid, "pki": pki, "quick": quick, "repeats": repeats}
                 for i in range(3)]
        per_party = run_party_processes("protocol.bench.processes:_ops_party", specs, Path(tmp))
    machine = bench.machine_facts()
    machine["transport"] = "zenoh mTLS on 127.0.0.1 (3 processes, real framing)"
    machine["parties"] = "as 3 processes"
    machine["timing"] = ("ms: wall time of the op, max over parties (each its own process clock, started after "
                         "a barrier); cpu ms: thread CPU time of the busiest party")
    machine["zenoh"] = _zenoh_version()
    return bench._report(cases, per_party, repeats, quick, machine, json_path)


def _zenoh_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("eclipse-zenoh")
    except metadata.PackageNotFoundError:
        return "?"
