"""SIGTERM mid-batch: a party gives up its session at once, tells its peers and the client, and exits 0.

Three real daemon processes (mTLS over Zenoh) with a 60 s op timeout, so that nothing here can be a timeout:
a long ops.argmax is running when one party gets SIGTERM (docker compose down, a supervisor).  That party
must exit 0 within a few seconds; the client's request must fail as soon, naming the shutdown; the other two
must fail the batch because the stopping party aborted it (the abort frame's reason), stay up, and serve
again once it is back.  The simulator's SIGTERM (exit 0 with its report) is here too.
"""

from __future__ import annotations

import re
import signal
import subprocess
import time

import pytest
import torch

from protocol.mpc.ring import decode, encode
from tests.harness.daemons import running, script, warm_client
from tests.parties.test_daemon_faults import LONG_CALL_ELEMENTS, _start_long_call, assert_serves
from uav_node.links.mpc_client import MpcRequestError

OP_TIMEOUT_S = 60.0
EXIT_WITHIN_S = 5.0
"""How soon after SIGTERM a party must have exited, and its client must know (the issue's "a few seconds")."""
pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def daemons(tmp_path_factory):
    with running(tmp_path_factory.mktemp("shutdown"), {"max_ops_input_elements": LONG_CALL_ELEMENTS}, uavs=1,
                 op_timeout=OP_TIMEOUT_S, serve_ops_to_uavs=True) as d:
        yield d


@pytest.fixture(scope="module")
def uav0(daemons):
    return warm_client(daemons)


@pytest.mark.parametrize("victim", [2, 1, 0], ids=["compute-server", "operator-station-1", "leader"])
def test_sigterm_mid_batch_aborts_it_tells_everyone_and_exits_0(daemons, uav0, victim):
    marks = daemons.marks()
    x = torch.randn(256, 8192, generator=torch.Generator().manual_seed(victim), dtype=torch.float64)
    thread, outcome = _start_long_call(daemons, uav0, x, marks)
    daemons.procs[victim].send_signal(signal.SIGTERM)
    signalled = time.monotonic()
    code = daemons.procs[victim].wait(EXIT_WITHIN_S + 10)
    exited_s = time.monotonic() - signalled
    thread.join(30)
    assert not thread.is_alive()
    log = daemons.log(victim, marks[victim])
    assert code == 0, log[-3000:]
    assert exited_s <= EXIT_WITHIN_S, f"party {victim} took {exited_s:.1f} s to exit after SIGTERM"
    assert re.search(rf"event=batch_failed .*reason=party {victim} is shutting down", log), log[-3000:]
    assert "event=stopped" in log and "Traceback" not in log, log[-3000:]
    error = outcome.get("error")
    assert isinstance(error, MpcRequestError), outcome  # told, not left to its 60 s timeout
    assert outcome["done"] - signalled <= EXIT_WITHIN_S, outcome["done"] - signalled
    assert re.search(rf"secure computation failed: .*party {victim} is shutting down", str(error)), error
    for i in sorted(set(range(3)) - {victim}):  # told by the abort frame, with the cause
        daemons.wait_log(i, rf"event=batch_failed .*aborted the session .*at party {victim}: party {victim} is "
                            r"shutting down", 10, since=marks[i])
        assert daemons.alive(i)
    daemons.start((victim,))
    uav0.wait_for_parties(30)
    out = uav0.call("ops.argmax", {"x": x[:4, :64]}, timeout_s=60)
    assert torch.equal(out["y"].argmax(-1), decode(encode(x[:4, :64])).argmax(-1))
    assert_serves(uav0)


def test_idle_parties_exit_0_on_sigterm_at_once(daemons, uav0):
    assert_serves(uav0)
    for i in range(3):
        daemons.procs[i].send_signal(signal.SIGTERM)
    started = time.monotonic()
    codes = [daemons.procs[i].wait(EXIT_WITHIN_S + 10) for i in range(3)]
    assert codes == [0, 0, 0] and time.monotonic() - started <= EXIT_WITHIN_S, codes


def test_the_simulator_exits_0_on_sigterm_with_its_report(tmp_path):
    out = tmp_path / "sim.out"
    with open(out, "wb") as f:
        sim = subprocess.Popen([script("swarm-sim"), "run", "--scenario", "urban-2", "--idle", "--base-port", "0",
                                "--duration", "600", "--status-every", "5", "--trace", str(tmp_path / "t.jsonl")],
                               stdout=f, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while "MAVLink uav-1" not in out.read_text():
            assert sim.poll() is None and time.monotonic() < deadline, out.read_text()
            time.sleep(0.2)
        time.sleep(6)  # one status line at t=5 s, none at each second between
        sim.send_signal(signal.SIGTERM)
        code = sim.wait(EXIT_WITHIN_S + 10)
    finally:
        if sim.poll() is None:
            sim.kill()
    text = out.read_text()
    assert code == 0, text
    assert "stopped (SIGTERM)" in text and "MAVLink uav-0: accepted" in text, text
    assert re.findall(r"^t=\s*(\d+)\.\d s", text, re.M)[:1] == ["5"], text
    assert (tmp_path / "t.jsonl").stat().st_size > 0
    sim2 = subprocess.Popen([script("swarm-sim"), "run", "--scenario", "urban-2", "--idle", "--base-port", "0",
                             "--duration", "600", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    time.sleep(8)
    sim2.send_signal(signal.SIGINT)  # Ctrl-C keeps its conventional status
    assert sim2.wait(EXIT_WITHIN_S + 10) == 130
