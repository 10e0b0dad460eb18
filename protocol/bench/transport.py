"""`privswarm bench transport`: secure-multiplication latency and link throughput between party processes.

Three party processes on 127.0.0.1 (started by protocol.bench.processes'
harness; one torch thread each, OMP_NUM_THREADS=1).  Each process opens two
zenoh sessions built by protocol.net.zenoh_config with the default LinkTuning:
one over mutual TLS (a throw-away PKI from write_dev_pki in a temporary
directory), one over plain TCP (insecure=True), so both are measured in the
same run under the same machine load.

  secure mul:  one MPC session per link type (run_party: readiness, PRG key
               agreement); x and y are 1-element shares input by parties 0 and
               1; after a warm-up, the engine's arith.mul is called N times
               back to back without truncation (out_frac = x.frac + y.frac,
               1 round) and N times with truncation (the default, 2 rounds).
               Each call is timed at party 0 (send to party 2, wait for party
               1's frame), so one figure is one multiplication round trip
               through all three processes, Python and framing included.
               Each party also measures its process CPU time (all threads)
               over the N calls: the sum over the parties per round is what a
               round costs the machine, whatever the network's latency.
  throughput:  parties 0 and 1 only.  Party 0 sends N frames of one size back
               to back, party 1 answers a 1-byte frame after the last;
               MiB/s = N * size / (first send .. answer).  Over ZenohTransport
               (transport send/recv of bytes frames, TLS and TCP) and over a
               plain Python TCP socket (8-byte length prefix, sendall /
               recv_into into a preallocated buffer, TCP_NODELAY); the three
               are interleaved per size and trial; medians over the trials.

Prints a table with the machine facts and the targets (met/missed, never
asserted: this is a benchmark, not a test) and writes JSON.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import statistics
import struct
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from protocol.bench.ops import write_report
from protocol.bench.processes import (
    DEPLOYMENT,
    _zenoh_version,
    dev_pki,
    free_addresses,
    open_party_session,
    run_party_processes,
)

KiB, MiB = 1024, 1024 * 1024
SIZES = [1 * KiB, 64 * KiB, 1 * MiB, 16 * MiB]
LINKS = ("tls", "tcp")
MUL_OPS = (("mul", "mul (no trunc)"), ("mul_trunc", "mul + trunc"))
LATENCY_TARGET_US = 150.0
"""Issue 30: a 1-element secure mul round trip with TLS at most 150 us (MP-SPDZ's replicated-ring party: 46-61 us a
round on localhost), and at most PINGPONG_RATIO_TARGET times the raw zenoh ping-pong of the same run."""
PINGPONG_RATIO_TARGET = 3.0
RATIO_TARGET = 0.70


def _settings(quick: bool) -> dict[str, Any]:
    if quick:
        return {"mul_n": 200, "mul_warmup": 20, "trials": 1, "bytes_per_trial": 4 * MiB,
                "min_frames": 2, "max_frames": 2000}
    return {"mul_n": 2000, "mul_warmup": 200, "trials": 5, "bytes_per_trial": 128 * MiB,
            "min_frames": 8, "max_frames": 20000}


def _frames(size: int, settings: dict) -> int:
    return max(settings["min_frames"], min(settings["max_frames"], settings["bytes_per_trial"] // size))


# -- in the party processes ----------------------------------------------------------
def _mul_latency_program(party, n: int, warmup: int) -> dict:
    from protocol.bench import ops as bench
    from protocol.mpc import arith, io
    from protocol.mpc.ring import decode

    torch.set_num_threads(1)
    xv, yv = torch.tensor([1.5], dtype=torch.float64), torch.tensor([-2.25], dtype=torch.float64)
    x = io.share_from_party(party, 0, xv, (1,))  # the value is used at its owner only
    y = io.share_from_party(party, 1, yv, (1,))
    ops = {"mul": lambda: arith.mul(x, y, out_frac=x.frac + y.frac), "mul_trunc": lambda: arith.mul(x, y)}
    out: dict[str, Any] = {}
    for name, fn in ops.items():
        for _ in range(warmup):
            fn()
        bench._barrier(party)
        before = party.meter.snapshot()
        times = []
        z = None
        cpu_start = time.process_time()  # every thread of the process: Python, zenoh's tx/rx, callbacks
        for _ in range(n):
            start = time.perf_counter()
            z = fn()
            times.append(time.perf_counter() - start)
        cpu_s = time.process_time() - cpu_start
        after = party.meter.snapshot()
        got = float(decode(io.reveal(z), z.frac)[0])
        out[name] = {"times_s": times, "rounds": (after.rounds - before.rounds) / n, "cpu_s_per_op": cpu_s / n,
                     "abs_error": abs(got - float(xv[0] * yv[0]))}
    bench._barrier(party)
    out["pingpong"] = _raw_pingpong(party, n, warmup)
    return out


PINGPONG_BYTES = 8
"""The raw ping-pong's payload: one int64, the size of a 1-element share (the mul's frames add the 88-byte header)."""


def _raw_pingpong(party, n: int, warmup: int) -> dict:
    """Round trips of PINGPONG_BYTES between party 0 and party 1 on the session's own transport (no framing, no
    engine), timed at party 0; party 2 idles, as a mul's third party does between its rounds. The floor a round
    is measured against: the same processes, links and zenoh sessions as the secure mul."""
    tr, payload = party.transport, b"\x01" * PINGPONG_BYTES
    times: list[float] = []
    cpu_start = 0.0
    for i in range(warmup + n):
        if i == warmup:
            cpu_start = time.process_time()
        if party.index == 0:
            start = time.perf_counter()
            tr.send(1, payload)
            tr.recv(1, 60.0, "pingpong")
            if i >= warmup:
                times.append(time.perf_counter() - start)
        elif party.index == 1:
            tr.recv(0, 60.0, "pingpong")
            tr.send(0, payload)
    return {"times_s": times, "cpu_s_per_op": (time.process_time() - cpu_start) / n}


def _recv_exact(sock: socket.socket, view: memoryview) -> None:
    got, want = 0, len(view)
    while got < want:
        k = sock.recv_into(view[got:])
        if k == 0:
            raise ConnectionError("plain TCP peer closed the connection")
        got += k


def _zenoh_sender(tr, size: int, n: int) -> float:
    frame = os.urandom(size)
    tr.send(1, frame)  # warm-up frame and its answer
    tr.recv(1, 60, "warm")
    start = time.perf_counter()
    for _ in range(n):
        tr.send(1, frame)
    tr.recv(1, 120, "ack")
    return time.perf_counter() - start


def _zenoh_receiver(tr, size: int, n: int) -> None:
    for i in range(n + 1):
        got = tr.recv(0, 120, "data")
        if len(got) != size:
            raise RuntimeError(f"zenoh frame {i} has {len(got)} bytes, expected {size}")
        if i == 0:
            tr.send(0, b"w")
    tr.send(0, b"a")


def _plain_sender(sock: socket.socket, size: int, n: int) -> float:
    frame = os.urandom(size)
    header = struct.pack("<Q", size)
    ack = bytearray(1)
    sock.sendall(header)
    sock.sendall(frame)
    _recv_exact(sock, memoryview(ack))
    start = time.perf_counter()
    for _ in range(n):
        sock.sendall(header)
        sock.sendall(frame)
    _recv_exact(sock, memoryview(ack))
    return time.perf_counter() - start


def _plain_receiver(sock: socket.socket, view: memoryview, size: int, n: int) -> None:
    for i in range(n + 1):
        _recv_exact(sock, view[:8])
        (length,) = struct.unpack_from("<Q", view)
        if length != size:
            raise RuntimeError(f"plain TCP message {i} announces {length} bytes, expected {size}")
        _recv_exact(sock, view[:length])
        if i == 0:
            sock.sendall(b"w")
    sock.sendall(b"a")


def _plain_connect(party: int, listener: socket.socket | None, address: str, stack: contextlib.ExitStack):
    if party == 0:
        assert listener is not None
        listener.settimeout(60)
        sock, _ = listener.accept()
    else:
        host, port = address.rsplit(":", 1)
        deadline = time.monotonic() + 60
        while True:
            try:
                sock = socket.create_connection((host, int(port)), timeout=5)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
    stack.callback(sock.close)
    sock.settimeout(None)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _transport_party(spec: dict, stack: contextlib.ExitStack) -> dict:
    from protocol.net.zenoh_transport import ZenohTransport, run_party

    party = spec["party"]
    settings = spec["settings"]
    listener = None
    if party == 0:  # listen at once, so party 1 never dials a closed port
        listener = socket.socket()
        stack.callback(listener.close)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        host, port = spec["plain_address"].rsplit(":", 1)
        listener.bind((host, int(port)))
        listener.listen(1)
    sessions = {link: open_party_session(spec, stack, party, spec["addresses"][link], tls=link == "tls")
                for link in LINKS}

    latency = {}
    for link in LINKS:
        session, presence = sessions[link]
        latency[link] = run_party(session, DEPLOYMENT, bytes.fromhex(spec["sid_mul"][link]), party,
                                  _mul_latency_program, settings["mul_n"], settings["mul_warmup"],
                                  presence=presence, timeout_s=60.0)
    cpu = {link: {key: got["cpu_s_per_op"] for key, got in ops.items()} for link, ops in latency.items()}
    for ops in latency.values():  # the ping-pong's times are party 0's; the others keep only their CPU
        if party != 0:
            ops["pingpong"]["times_s"] = []
    if party == 2:
        return {"latency_cpu": cpu}

    transports = {}
    for link in LINKS:
        session, presence = sessions[link]
        tr = ZenohTransport(session, DEPLOYMENT, spec["sid_thr"][link], party, peers=[1 - party], presence=presence)
        stack.callback(tr.close)
        tr.wait_ready()
        transports[link] = tr
    sock = _plain_connect(party, listener, spec["plain_address"], stack)
    view = memoryview(bytearray(max(spec["sizes"]))) if party == 1 else None

    seconds: dict[str, dict[int, list[float]]] = {k: {s: [] for s in spec["sizes"]} for k in (*LINKS, "plain")}
    for _ in range(settings["trials"]):
        for size in spec["sizes"]:
            n = _frames(size, settings)
            for kind in (*LINKS, "plain"):
                if party == 0:
                    if kind == "plain":
                        seconds[kind][size].append(_plain_sender(sock, size, n))
                    else:
                        seconds[kind][size].append(_zenoh_sender(transports[kind], size, n))
                elif kind == "plain":
                    _plain_receiver(sock, view, size, n)
                else:
                    _zenoh_receiver(transports[kind], size, n)
    if party == 1:
        return {"latency_cpu": cpu}
    return {"latency": latency, "latency_cpu": cpu,
            "seconds": {k: {str(s): v for s, v in d.items()} for k, d in seconds.items()}}


# -- the benchmark --------------------------------------------------------------------
def _percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile of an ascending list."""
    return sorted_values[max(0, math.ceil(q * len(sorted_values)) - 1)]


def machine_facts() -> dict[str, Any]:
    from protocol.bench import ops as bench
    from protocol.net.zenoh_config import LinkTuning

    facts = bench.machine_facts()
    for key in ("frac_bits", "timing"):
        facts.pop(key, None)
    tuning = LinkTuning()
    facts.update(
        zenoh=_zenoh_version(),
        transport="3 party processes on 127.0.0.1; zenoh mTLS and plain-TCP sessions (LinkTuning defaults: "
        f"batch {tuning.batch_size}, tx queue {tuning.queue_size_data}, express off); plain Python TCP sockets",
    )
    return facts


def run_transport_benchmark(json_path: Path | None = None, quick: bool = False) -> dict:
    from protocol.mpc.party import new_session_id

    settings = _settings(quick)
    began = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="privswarm-bench-") as tmp:
        pki = dev_pki(Path(tmp) / "pki")
        ports = free_addresses(7)
        common = {
            "addresses": {"tls": ports[0:3], "tcp": ports[3:6]},
            "plain_address": ports[6],
            "sid_mul": {link: new_session_id().hex() for link in LINKS},
            "sid_thr": {link: new_session_id().hex() for link in LINKS},
            "pki": pki,
            "sizes": SIZES,
            "settings": settings,
        }
        results = run_party_processes("protocol.bench.transport:_transport_party",
                                      [{**common, "party": i} for i in range(3)], Path(tmp))
    measured = results[0]
    cpu_by_party = [r["latency_cpu"] for r in results]

    secure_mul = []
    for link in LINKS:
        for key, label in MUL_OPS:
            got = measured["latency"][link][key]
            us = sorted(t * 1e6 for t in got["times_s"])
            cpu_us = [c[link][key] * 1e6 for c in cpu_by_party]
            secure_mul.append({
                "link": link, "op": label, "rounds": got["rounds"], "n": len(us), "warmup": settings["mul_warmup"],
                "median_us": statistics.median(us), "p99_us": _percentile(us, 0.99),
                "mean_us": statistics.fmean(us), "min_us": us[0], "abs_error": got["abs_error"],
                "cpu_us_per_op_by_party": cpu_us,
                "cpu_us_per_round_all_parties": sum(cpu_us) / got["rounds"],
            })

    pingpong = {}
    for link in LINKS:
        us = sorted(t * 1e6 for t in measured["latency"][link]["pingpong"]["times_s"])
        pingpong[link] = {"median_us": statistics.median(us), "p99_us": _percentile(us, 0.99), "min_us": us[0],
                          "n": len(us), "cpu_us_per_op_by_party": [c[link]["pingpong"] * 1e6 for c in cpu_by_party]}
    for row in secure_mul:
        row["over_pingpong"] = row["median_us"] / pingpong[row["link"]]["median_us"]

    throughput = []
    for size in SIZES:
        n = _frames(size, settings)
        row: dict[str, Any] = {"size_bytes": size, "frames": n}
        for kind, name in (("tls", "zenoh_tls"), ("tcp", "zenoh_tcp"), ("plain", "plain_tcp")):
            rates = [n * size / s / MiB for s in measured["seconds"][kind][str(size)]]
            row[f"{name}_mib_s"] = statistics.median(rates)
            row[f"{name}_mib_s_trials"] = rates
        row["tls_over_plain"] = row["zenoh_tls_mib_s"] / row["plain_tcp_mib_s"]
        row["tcp_over_plain"] = row["zenoh_tcp_mib_s"] / row["plain_tcp_mib_s"]
        throughput.append(row)

    at_1mib = next(r for r in throughput if r["size_bytes"] == MiB)
    tls_mul = next(r for r in secure_mul if r["link"] == "tls" and r["op"] == MUL_OPS[0][1])
    mul_over_pingpong = tls_mul["median_us"] / pingpong["tls"]["median_us"]
    targets = [
        {"target": f"median 1-element secure mul round trip <= {LATENCY_TARGET_US:.0f} us with TLS",
         "value": tls_mul["median_us"], "unit": "us", "met": tls_mul["median_us"] <= LATENCY_TARGET_US},
        {"target": f"TLS 1-element mul median <= {PINGPONG_RATIO_TARGET:.0f}x the raw zenoh ping-pong of the run",
         "value": mul_over_pingpong, "unit": "ratio", "met": mul_over_pingpong <= PINGPONG_RATIO_TARGET},
        {"target": f"1 MiB throughput >= {RATIO_TARGET:.0%} of plain TCP (zenoh TLS / plain TCP)",
         "value": at_1mib["tls_over_plain"], "unit": "ratio", "met": at_1mib["tls_over_plain"] >= RATIO_TARGET},
        {"target": f"1 MiB throughput >= {RATIO_TARGET:.0%} of plain TCP (zenoh TCP / plain TCP)",
         "value": at_1mib["tcp_over_plain"], "unit": "ratio", "met": at_1mib["tcp_over_plain"] >= RATIO_TARGET},
    ]
    report = {
        "machine": machine_facts(),
        "quick": quick,
        "settings": settings,
        "secure_mul": secure_mul,
        # issue 30's keys: the TLS ping-pong's median round trip and the TLS 1-element mul's median over it
        "raw_zenoh_pingpong_us": pingpong["tls"]["median_us"],
        "mul_over_pingpong": mul_over_pingpong,
        "raw_pingpong": pingpong,
        "throughput": throughput,
        "ratio_zenoh_over_plain_at_1mib": {"tls": at_1mib["tls_over_plain"], "tcp": at_1mib["tcp_over_plain"]},
        "targets": targets,
        "elapsed_s": time.perf_counter() - began,
    }
    _print_table(report)
    return write_report(report, json_path)


def _size_name(size: int) -> str:
    return f"{size // MiB} MiB" if size >= MiB else f"{size // KiB} KiB"


def _print_table(report: dict) -> None:
    m, s = report["machine"], report["settings"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, python {m['python']}, torch {m['torch']}, zenoh {m['zenoh']}, "
          f"{m['torch_threads_per_party']} torch thread per party")
    print(f"         {m['transport']}")
    print(f"\nsecure multiplication of 1-element shares, 3 processes, timed at party 0 "
          f"({s['mul_n']} back to back after {s['mul_warmup']} warm-up)")
    header = (f"{'link':5s} {'op':16s} {'rounds':>6s} {'median us':>10s} {'p99 us':>9s} {'mean us':>9s} "
              f"{'min us':>8s} {'CPU us/round (3 parties)':>25s}")
    print(header)
    print("-" * len(header))
    for r in report["secure_mul"]:
        print(f"{r['link']:5s} {r['op']:16s} {r['rounds']:6.0f} {r['median_us']:10.1f} {r['p99_us']:9.1f} "
              f"{r['mean_us']:9.1f} {r['min_us']:8.1f} {r['cpu_us_per_round_all_parties']:25.1f}")
    for link, pp in report["raw_pingpong"].items():
        print(f"{link:5s} {'raw ping-pong':16s} {'-':>6s} {pp['median_us']:10.1f} {pp['p99_us']:9.1f} {'':>9s} "
              f"{pp['min_us']:8.1f} {sum(pp['cpu_us_per_op_by_party']):25.1f}")
    print(f"  raw ping-pong: {PINGPONG_BYTES} bytes party 0 -> 1 -> 0 on the same sessions, no engine; "
          "mul median over it: " + ", ".join(f"{r['link']} {r['op']} {r['over_pingpong']:.2f}x"
                                             for r in report["secure_mul"]))
    print("  CPU us/round: process time of the three party processes (every thread: Python, zenoh's tx/rx, "
          "callbacks),\n  summed, per round: on C cores a round takes at least this / C of wall time")
    print(f"\nthroughput party 0 -> party 1 (frames back to back until answered; median of {s['trials']} "
          "interleaved trials)")
    header = (f"{'size':>7s} {'frames':>6s} {'zenoh TLS MiB/s':>16s} {'zenoh TCP MiB/s':>16s} "
              f"{'plain TCP MiB/s':>16s} {'TLS/plain':>9s} {'TCP/plain':>9s}")
    print(header)
    print("-" * len(header))
    for r in report["throughput"]:
        print(f"{_size_name(r['size_bytes']):>7s} {r['frames']:6d} {r['zenoh_tls_mib_s']:16.1f} "
              f"{r['zenoh_tcp_mib_s']:16.1f} {r['plain_tcp_mib_s']:16.1f} {r['tls_over_plain']:9.2f} "
              f"{r['tcp_over_plain']:9.2f}")
    print("\ntargets")
    for t in report["targets"]:
        value = f"{t['value']:.1f} us" if t["unit"] == "us" else f"{t['value']:.2f}"
        print(f"  {t['target']}: {value} [{'met' if t['met'] else 'MISSED'}]")
    print(f"\nelapsed {report['elapsed_s']:.1f} s")
