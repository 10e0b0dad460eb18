"""scenarios.testbed.netem_relay: the release-time rule, and a real relay process on 127.0.0.1 delaying an echo."""

from __future__ import annotations

import json
import math
import random
import socket
import subprocess
import sys
import time

from scenarios.testbed.netem_relay import LOSS_STALL_S, MSS_BYTES, Direction, Shape


def test_release_times_keep_order_add_delay_and_jitter_and_stall_on_loss():
    d = Direction([Shape(delay_ms=20, jitter_ms=50)], random.Random(1))
    now, last = 0.0, 0.0
    for _ in range(2000):
        now += 0.001
        t = d.release_at(now, 100)
        # order kept, at least the delay, at most delay + jitter unless held back behind an earlier chunk
        assert last <= t and now + 0.020 <= t <= max(last, now + 0.070)
        last = t
    assert d.stalls == 0
    d = Direction([Shape(delay_ms=1, loss=0.999)], random.Random(3))
    assert d.release_at(5.0, 1) == 5.001 + LOSS_STALL_S and d.stalls == 1  # a loss: a retransmission stall
    loss = 0.01
    d = Direction([Shape(loss=loss)], random.Random(2))
    n, size = 20000, 10 * MSS_BYTES
    for _ in range(n):
        d.release_at(0.0, size)
    p_chunk = 1 - (1 - loss) ** math.ceil(size / MSS_BYTES)
    assert abs(d.stalls / n - p_chunk) < 5 * math.sqrt(p_chunk * (1 - p_chunk) / n), (d.stalls, p_chunk)


def test_a_profile_change_applies_to_every_direction():
    shape = [Shape(delay_ms=1)]
    a, b = Direction(shape, random.Random(0)), Direction(shape, random.Random(0))
    shape[0] = Shape(delay_ms=30)
    assert a.release_at(10.0, 1) == b.release_at(10.0, 1) == 10.030


def _echo_server() -> tuple[socket.socket, int]:
    srv = socket.create_server(("127.0.0.1", 0))
    return srv, srv.getsockname()[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_relay_process_delays_each_direction_and_changes_profile(tmp_path):
    import threading

    srv, target = _echo_server()

    def echo() -> None:
        conn, _ = srv.accept()
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    threading.Thread(target=echo, daemon=True).start()
    port = _free_port()
    cfg = tmp_path / "relay.json"
    cfg.write_text(json.dumps({"links": [{"name": "t", "listen": ["127.0.0.1", port], "target": ["127.0.0.1", target]}],
                               "shape": {"delay_ms": 50}}))
    relay = subprocess.Popen([sys.executable, "-m", "scenarios.testbed.netem_relay", str(cfg)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert relay.stdout.readline().strip() == "relay ready"
        with socket.create_connection(("127.0.0.1", port), timeout=10) as c:
            def rtt(payload: bytes) -> float:
                start = time.perf_counter()
                c.sendall(payload)
                got = b""
                while len(got) < len(payload):
                    got += c.recv(65536)
                assert got == payload
                return time.perf_counter() - start

            slow = [rtt(bytes([k]) * 1000) for k in range(3)]
            relay.stdin.write(json.dumps({"delay_ms": 0}) + "\n")
            relay.stdin.flush()
            assert relay.stdout.readline().startswith("profile ")
            fast = [rtt(b"x" * 1000) for _ in range(3)]
        assert min(slow) >= 0.100, slow  # 50 ms each way
        assert max(fast) < min(slow), (fast, slow)
    finally:
        relay.stdin.close()
        relay.wait(10)
        srv.close()
