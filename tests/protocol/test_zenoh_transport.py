"""The engine over real zenoh sessions on 127.0.0.1: threads, separate processes, TLS, failures.

Ports are picked by binding a socket to port 0 and closing it (zenoh's listen
endpoints need a concrete port).  Every session and child process is closed or
killed in a finally block.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
import zenoh  # noqa: E402  (a hard dependency: a missing zenoh must fail, not skip)

from protocol.bench.processes import free_addresses  # noqa: E402
from protocol.mpc import arith, io, ring  # noqa: E402
from protocol.mpc.errors import PeerAborted, PeerLost, PeerTimeout, ProtocolError
from protocol.mpc.party import new_session_id  # noqa: E402
from protocol.net import zenoh_config as zc  # noqa: E402
from protocol.net.zenoh_transport import PartyPresence, ZenohTransport, alive_key, mpc_key, party_role, run_party

ROOT = Path(__file__).resolve().parents[2]
DEPLOYMENT = "test"
ROLES = [party_role(i) for i in range(3)]
pytestmark = pytest.mark.timeout(60)




def tls_for(pki, name: str) -> zc.TlsFiles:
    ca, certs = pki
    return zc.TlsFiles.single(ca, *certs[name])


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return zc.write_dev_pki(tmp_path_factory.mktemp("pki"), [*ROLES, "uav-0"])


class Mesh:
    """Three party sessions (and presences) in this process."""

    def __init__(self, addresses: list[str], pki=None, parties=(0, 1, 2)) -> None:
        self.addresses = addresses
        self.sessions: dict[int, object] = {}
        self.presence: dict[int, PartyPresence] = {}
        for i in parties:
            kw = {"tls": tls_for(pki, party_role(i))} if pki else {"insecure": True}
            self.sessions[i] = zenoh.open(zc.party_config(i, addresses, **kw))
            self.presence[i] = PartyPresence(self.sessions[i], DEPLOYMENT, party_role(i))
        for i, p in self.presence.items():
            missing = p.wait_for([party_role(j) for j in parties], 10)
            assert not missing, f"party {i} does not see {missing}"

    def close_party(self, i: int) -> None:
        self.presence.pop(i).close()
        self.sessions.pop(i).close()

    def close(self) -> None:
        for i in list(self.sessions):
            with contextlib.suppress(Exception):
                self.close_party(i)


@contextlib.contextmanager
def mesh(pki=None, parties=(0, 1, 2)):
    m = Mesh(free_addresses(3), pki, parties)
    try:
        yield m
    finally:
        m.close()


def run_threads(target, n=3, timeout=40.0):
    """Run target(i) on n threads; return (results, errors) lists."""
    results: list = [None] * n
    errors: list = [None] * n

    def body(i):
        try:
            results[i] = target(i)
        except BaseException as exc:
            errors[i] = exc

    threads = [threading.Thread(target=body, args=(i,), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout)
        assert not t.is_alive(), "a party thread hung"
    return results, errors


# -- the engine program run everywhere ------------------------------------------
def mul_program(party, x, y):
    a = io.share_from_party(party, 0, torch.tensor(x) if party.index == 0 else None, (len(x),))
    b = io.share_from_party(party, 1, torch.tensor(y) if party.index == 1 else None, (len(y),))
    return ring.decode(io.reveal(arith.mul(a, b))).tolist()


def inputs(seed=7, n=32):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, generator=g) * 4).tolist(), (torch.randn(n, generator=g) * 4).tolist()


def check_product(result, x, y):
    expect = torch.tensor(x, dtype=torch.float64) * torch.tensor(y, dtype=torch.float64)
    got = torch.tensor(result, dtype=torch.float64)
    assert torch.allclose(got, expect, atol=1e-3), (got - expect).abs().max()


# -- child processes ----------------------------------------------------------
def _child_main(spec_json: str) -> None:
    """Entry of a party process: `python -c ... _child_main(spec)`; prints one JSON line."""
    spec = json.loads(spec_json)
    i = spec["party"]
    kw = {"tls": zc.TlsFiles.single(spec["ca"], *spec["cert"])} if spec.get("ca") else {"insecure": True}
    if "lease_ms" in spec:
        kw["tuning"] = zc.LinkTuning(lease_ms=spec["lease_ms"])
    session = zenoh.open(zc.party_config(i, spec["addresses"], **kw))
    presence = PartyPresence(session, DEPLOYMENT, party_role(i))
    try:
        if spec["mode"] == "idle":  # declare the transport, then wait to be killed
            transport = ZenohTransport(session, DEPLOYMENT, spec["sid"], i, presence=presence)
            print(json.dumps({"ready": True}), flush=True)
            time.sleep(120)
            transport.close()
            return
        x, y = spec["x"], spec["y"]
        result = run_party(session, DEPLOYMENT, bytes.fromhex(spec["sid"]), i, mul_program, x, y,
                           presence=presence, timeout_s=30)
        print(json.dumps({"party": i, "result": result}), flush=True)
    finally:
        presence.close()
        session.close()


def spawn_party(spec: dict) -> subprocess.Popen:
    code = "import sys; from tests.protocol.test_zenoh_transport import _child_main; _child_main(sys.argv[1])"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-c", code, json.dumps(spec)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@contextlib.contextmanager
def processes():
    procs: list[subprocess.Popen] = []
    try:
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()  # SIGKILL also ends a stopped process
            with contextlib.suppress(Exception):
                p.communicate(timeout=10)


def run_processes(pki=None) -> list[dict]:
    addresses = free_addresses(3)
    x, y = inputs(11)
    sid = new_session_id().hex()
    with processes() as procs:
        for i in (2, 1, 0):  # any start order works: connectors retry
            spec = {"party": i, "addresses": addresses, "sid": sid, "mode": "mul", "x": x, "y": y}
            if pki:
                spec.update(ca=str(pki[0]), cert=[str(p) for p in pki[1][party_role(i)]])
            procs.append(spawn_party(spec))
        outs = []
        for p in procs:
            out, err = p.communicate(timeout=45)
            assert p.returncode == 0, err[-3000:]
            outs.append(json.loads(out.strip().splitlines()[-1]))
    for o in outs:
        check_product(o["result"], x, y)
    return outs


# -- (a) the engine over zenoh, three parties on threads ------------------------------
def test_engine_runs_over_zenoh_threads():
    x, y = inputs()
    sid = new_session_id()
    with mesh() as m:
        results, errors = run_threads(
            lambda i: run_party(m.sessions[i], DEPLOYMENT, sid, i, mul_program, x, y,
                                presence=m.presence[i], timeout_s=20)
        )
    assert errors == [None, None, None], errors
    for r in results:
        check_product(r, x, y)


def test_engine_runs_over_mutual_tls(pki):
    x, y = inputs(3)
    sid = new_session_id()
    with mesh(pki) as m:
        for i, session in m.sessions.items():
            links = session.info.links()
            assert len(links) == 2
            for link in links:
                assert link.src.startswith("tls/") and link.dst.startswith("tls/")
            # mTLS: each link is authenticated by the peer's certificate common name
            assert {link.auth_identifier for link in links} == {party_role(j) for j in range(3) if j != i}
        results, errors = run_threads(
            lambda i: run_party(m.sessions[i], DEPLOYMENT, sid, i, mul_program, x, y,
                                presence=m.presence[i], timeout_s=20)
        )
    assert errors == [None, None, None], errors
    for r in results:
        check_product(r, x, y)


def test_tls_refuses_a_certificate_from_another_ca(pki, tmp_path):
    foreign_ca, foreign = zc.write_dev_pki(tmp_path / "foreign", [party_role(1)])
    addresses = free_addresses(3)
    s0 = zenoh.open(zc.party_config(0, addresses, tls=tls_for(pki, party_role(0))))
    try:
        foreign_tls = zc.TlsFiles.single(foreign_ca, *foreign[party_role(1)])
        intruder = zenoh.open(zc.party_config(1, addresses, tls=foreign_tls))
        try:
            time.sleep(1.5)
            assert s0.info.peers_zid() == []
            assert intruder.info.peers_zid() == []
        finally:
            intruder.close()
    finally:
        s0.close()


def test_client_peer_links_to_every_party(pki):
    with mesh(pki) as m:
        uav = zenoh.open(zc.client_config(m.addresses, tls=tls_for(pki, "uav-0")))
        try:
            want = {str(s.zid()) for s in m.sessions.values()}
            deadline = time.monotonic() + 10
            while {str(z) for z in uav.info.peers_zid()} != want and time.monotonic() < deadline:
                time.sleep(0.05)
            assert {str(z) for z in uav.info.peers_zid()} == want  # one direct link per party
            assert {link.auth_identifier for link in uav.info.links()} == set(ROLES)
        finally:
            uav.close()


# -- (b) three OS processes ---------------------------------------------------------
def test_engine_runs_across_three_processes():
    outs = run_processes()
    assert sorted(o["party"] for o in outs) == [0, 1, 2]


def test_engine_runs_across_three_processes_over_tls(pki):
    run_processes(pki)


# -- (c) timeouts name the missing peer --------------------------------------------
def test_recv_timeout_names_the_missing_peer():
    with mesh(parties=(0, 1)) as m:
        sid = new_session_id().hex()
        t0 = ZenohTransport(m.sessions[0], DEPLOYMENT, sid, 0, presence=m.presence[0])
        t1 = ZenohTransport(m.sessions[1], DEPLOYMENT, sid, 1, presence=m.presence[1])
        try:
            with pytest.raises(PeerTimeout) as info:
                t0.wait_ready(0.5)
            assert info.value.peer == 2 and "party 2" in str(info.value)
            t1.send(0, b"frame from 1")
            assert t0.recv(1, 5, "op") == b"frame from 1"
            start = time.monotonic()
            with pytest.raises(PeerTimeout) as info:
                t0.recv(2, 0.3, "mul")
            assert 0.25 < time.monotonic() - start < 2
            assert info.value.peer == 2 and info.value.label == "mul"
            assert "party 2" in str(info.value) and "'mul'" in str(info.value)
            assert not isinstance(info.value, PeerLost)
        finally:
            t0.close()
            t1.close()


# -- (d) a lost party is reported quickly --------------------------------------------
def _recv_in_thread(transport, frm, timeout_s):
    box: dict = {}

    def body():
        start = time.monotonic()
        try:
            box["frame"] = transport.recv(frm, timeout_s, "waiting")
        except BaseException as exc:
            box["error"] = exc
        box["elapsed"] = time.monotonic() - start

    t = threading.Thread(target=body, daemon=True)
    t.start()
    return t, box


def test_closing_a_party_session_raises_peer_lost():
    with mesh() as m:
        sid = new_session_id().hex()
        transports = {i: ZenohTransport(m.sessions[i], DEPLOYMENT, sid, i, presence=m.presence[i]) for i in range(3)}
        try:
            for t in transports.values():
                t.wait_ready(10)
            thread, box = _recv_in_thread(transports[0], 2, 30)
            transports[2].send(0, b"sent before leaving")
            time.sleep(0.2)
            m.close_party(2)
            thread.join(10)
            # the frame sent before the session closed is still delivered...
            assert box.get("frame") == b"sent before leaving", box
            # ...and the next recv fails fast instead of waiting 30 s
            start = time.monotonic()
            with pytest.raises(PeerLost) as info:
                transports[0].recv(2, 30, "after")
            assert time.monotonic() - start < 3
            assert info.value.peer == 2 and "party 2" in str(info.value)
            with pytest.raises(PeerLost):
                transports[0].send(2, b"x")
            # the link with the surviving peer is unaffected
            transports[1].send(0, b"still here")
            assert transports[0].recv(1, 5, "op") == b"still here"
        finally:
            for t in transports.values():
                t.close()


@pytest.mark.parametrize("how", ["kill", "freeze"])
def test_lost_party_process_raises_peer_lost_quickly(how):
    """SIGKILL closes the TCP link at once; SIGSTOP (a hung host) is detected by the 1 s lease."""
    addresses = free_addresses(3)
    sid = new_session_id().hex()
    with processes() as procs:
        procs.append(spawn_party({"party": 2, "addresses": addresses, "sid": sid, "mode": "idle", "lease_ms": 1000}))
        m = Mesh(addresses, parties=(0, 1))
        try:
            assert not m.presence[0].wait_for([party_role(2)], 20), "party 2 process never came up"
            transport = ZenohTransport(m.sessions[0], DEPLOYMENT, sid, 0, peers=[2], presence=m.presence[0])
            try:
                transport.wait_ready(20)
                thread, box = _recv_in_thread(transport, 2, 30)
                time.sleep(0.3)
                assert thread.is_alive()
                os.kill(procs[0].pid, signal.SIGKILL if how == "kill" else signal.SIGSTOP)
                thread.join(10)
                assert isinstance(box.get("error"), PeerLost), box
                assert box["elapsed"] < 5, box["elapsed"]
                assert box["error"].peer == 2 and "party 2" in str(box["error"])
            finally:
                transport.close()
        finally:
            m.close()


def test_failing_party_aborts_the_others():
    sid = new_session_id()

    def program(party):
        if party.index == 1:
            raise RuntimeError("party 1 fails on purpose")
        others = [j for j in range(3) if j != party.index]  # both survivors wait for party 1
        return party.exchange({j: torch.ones(4, dtype=torch.int64) for j in others},
                              {j: ((4,), torch.int64) for j in others})

    with mesh() as m:
        start = time.monotonic()
        _, errors = run_threads(
            lambda i: run_party(m.sessions[i], DEPLOYMENT, sid, i, program, presence=m.presence[i], timeout_s=30)
        )
        elapsed = time.monotonic() - start
    assert isinstance(errors[1], RuntimeError)
    assert isinstance(errors[0], PeerAborted) and isinstance(errors[2], PeerAborted), errors
    assert elapsed < 10


def test_peer_that_aborts_and_leaves_before_this_party_is_ready_fails_it_fast():
    """A peer can abort (e.g. on a forged frame) and close before this party has seen its subscribers:
    wait_ready must raise PeerAborted at once, not wait out the ready timeout for a peer that is gone
    (seen in CI: parties 0 and 2 stalled 30 s on such a session and missed the next request)."""
    with mesh(parties=(0, 1)) as m:
        sid = new_session_id().hex()
        t0 = ZenohTransport(m.sessions[0], DEPLOYMENT, sid, 0, peers=[1], presence=m.presence[0], ready_timeout_s=8)
        t1 = ZenohTransport(m.sessions[1], DEPLOYMENT, sid, 1, peers=[0], presence=m.presence[1])
        try:
            t1.wait_ready(10)  # party 0's subscriber is known: the abort frame reaches it
            t1.abort("party 1 failed: ProtocolError")
            t1.close()
            time.sleep(0.5)  # party 1's subscriber is gone before party 0 looks
            start = time.monotonic()
            with pytest.raises(PeerAborted) as info:
                t0.wait_ready()
                t0.recv(1, 8, "setup")  # if party 0 still saw party 1's subscriber, the frame is read here
            assert time.monotonic() - start < 2
            assert "party 1 aborted" in str(info.value)
        finally:
            t0.close()
            t1.close()


def test_abort_reaches_a_peer_that_joins_the_session_just_after():
    """Parties 0 and 1 can abort a session (a forged frame) before party 2 has subscribed to it: the abort
    must still reach party 2, or it waits out its ready timeout for peers that are gone and misses the next
    request (seen in CI: the compute server stalled behind such a session)."""
    with mesh(parties=(0, 1)) as m:
        sid = new_session_id().hex()
        t1 = ZenohTransport(m.sessions[1], DEPLOYMENT, sid, 1, peers=[0], presence=m.presence[1])
        aborting = threading.Thread(target=lambda: (t1.abort("party 1 failed: ProtocolError"), t1.close()))
        aborting.start()
        time.sleep(0.2)  # party 0 joins after party 1 gave up
        t0 = ZenohTransport(m.sessions[0], DEPLOYMENT, sid, 0, peers=[1], presence=m.presence[0], ready_timeout_s=8)
        try:
            start = time.monotonic()
            with pytest.raises(PeerAborted) as info:
                t0.wait_ready()
                t0.recv(1, 8, "setup")
            assert time.monotonic() - start < 2
            assert "party 1 aborted" in str(info.value)
        finally:
            aborting.join(5)
            t0.close()
            t1.close()


# -- (e) order and large frames --------------------------------------------------------
def test_order_of_1000_frames_and_a_16_mib_frame():
    with mesh(parties=(0, 1)) as m:
        sid = new_session_id().hex()
        t0 = ZenohTransport(m.sessions[0], DEPLOYMENT, sid, 0, peers=[1], presence=m.presence[0])
        t1 = ZenohTransport(m.sessions[1], DEPLOYMENT, sid, 1, peers=[0], presence=m.presence[1])
        try:
            t0.wait_ready(10)
            for k in range(1000):
                t0.send(1, k.to_bytes(4, "little") * (1 + k % 7))
            got = [t1.recv(0, 10, "order") for _ in range(1000)]
            assert [int.from_bytes(g[:4], "little") for g in got] == list(range(1000))
            assert [len(g) for g in got] == [4 * (1 + k % 7) for k in range(1000)]
            big = os.urandom(16 << 20)
            t0.send(1, big)
            t0.send(1, b"after big")
            assert t1.recv(0, 30, "big") == big
            assert t1.recv(0, 5, "after") == b"after big"
        finally:
            t0.close()
            t1.close()


def test_closed_transport_and_bad_arguments():
    with mesh(parties=(0, 1)) as m:
        sid = new_session_id().hex()
        t = ZenohTransport(m.sessions[0], DEPLOYMENT, sid, 0, peers=[1])
        with pytest.raises(ProtocolError):
            t.recv(2, 0.1, "op")  # no link with 2
        with pytest.raises(ProtocolError):
            t.send(1, b"")  # empty frames are reserved for abort
        thread, box = _recv_in_thread(t, 1, 30)
        time.sleep(0.1)
        t.close()
        thread.join(5)
        assert isinstance(box.get("error"), ProtocolError) and box["elapsed"] < 5
        with pytest.raises(ProtocolError):
            t.send(1, b"x")
        t.close()  # idempotent
    with pytest.raises(ValueError):
        mpc_key("bad/deployment", sid, 0, 1)
    with pytest.raises(ValueError):
        mpc_key(DEPLOYMENT, "XYZ", 0, 1)
    assert mpc_key("d1", "ab" * 16, 2, 0) == f"privswarm/d1/mpc/{'ab' * 16}/2/0"
    assert alive_key("d1", "party1") == "privswarm/d1/alive/party1"


# -- configuration ---------------------------------------------------------------------
def test_party_configs_form_an_explicit_mesh(caplog):
    addresses = ["10.0.0.1:7447", "10.0.0.2:7447", "10.0.0.3:7447"]
    docs = [zc.settings_json(zc.party_settings(i, addresses, insecure=True)) for i in range(3)]
    assert "plain TCP" in caplog.text
    for i, doc in enumerate(docs):
        assert doc["mode"] == "peer"
        assert doc["listen"]["endpoints"] == [f"tcp/{addresses[i]}"]
        assert doc["connect"]["endpoints"] == [f"tcp/{a}" for a in addresses[:i]]
        assert doc["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
        assert doc["transport"]["link"]["protocols"] == ["tcp"]
        assert "access_control" not in doc
    client = zc.settings_json(zc.client_settings(addresses, insecure=True))
    assert client["listen"]["endpoints"] == [] and len(client["connect"]["endpoints"]) == 3


def test_tls_config_keys_and_validation(pki):
    addresses = ["a.example:7447", "b.example:7447", "c.example:7447"]
    acl = {"enabled": True, "default_permission": "deny", "rules": [], "subjects": [], "policies": []}
    cfg = zc.party_config(1, addresses, tls=tls_for(pki, party_role(1)), access_control=acl)
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
                "connect_private_key"):
        assert tls[key] and Path(tls[key]).exists()
    assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tls/a.example:7447"]
    assert json.loads(cfg.get_json("access_control"))["default_permission"] == "deny"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(ValueError, match="TLS files are required"):
        zc.party_config(0, addresses)
    with pytest.raises(ValueError, match="contradicts"):
        zc.party_config(0, addresses, tls=tls_for(pki, party_role(0)), insecure=True)
    with pytest.raises(ValueError, match="does not match"):
        zc.party_config(0, ["tcp/a:1", "b:2", "c:3"], tls=tls_for(pki, party_role(0)))
    with pytest.raises(ValueError, match="host:port"):
        zc.party_config(0, ["a", "b:2", "c:3"], insecure=True)
    with pytest.raises(ValueError):
        zc.party_config(3, addresses, insecure=True)
