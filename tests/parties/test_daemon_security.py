"""Security of the party daemons on the network: mTLS admission and CN-based access control.

Two deployments of three real daemon processes per module: `secure` (mutual
TLS with the deployment's PKI, access control on: the default) and `open`
(``--insecure``: plain TCP, no access control).  Every attack is run against
`secure`, where it must fail, and the same attack (or the same probe with a
certificate that is accepted) is run where the protection is absent, where it
must succeed, so each test shows that it can detect the breach it is about.
The wildcard-subscription test is a regression test of the access-control
rules themselves (declarations filtered by CN, see protocol/net/zenoh_acl.py): it
fails with rules that filter only data.
"""

from __future__ import annotations

import json
import os
import threading
import time

import pytest
import torch

from protocol.mpc.ring import decode, encode
from protocol.net import zenoh_config as zc
from protocol.net.zenoh_transport import PartyPresence, alive_key
from protocol.pki.deployment import PARTY_ROLES, make_foreign_ca_cert
from tests.harness.daemons import (
    Collector,
    Daemons,
    RawClient,
    error_reasons,
    free_addresses,
    make_request,
    wait_until,
)
from uav_node.links.mpc_client import MpcRequestError

pytestmark = pytest.mark.timeout(120)
JOIN_WAIT_S = 3.0
"""How long a rejected peer gets to see a party (an accepted one sees all three in well under a second)."""


def _warm(d: Daemons) -> None:
    client = d.client("uav-0")
    x = torch.ones(2, dtype=torch.float64)
    client.call("ops.mul", {"x": x, "y": x}, timeout_s=60)


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    d = Daemons(tmp_path_factory.mktemp("secure"), deployment="sec", uavs=2, serve_ops_to_uavs=True)
    try:
        d.start()
        _warm(d)
        yield d
    finally:
        d.close()


@pytest.fixture(scope="module")
def open_deployment(tmp_path_factory):
    d = Daemons(tmp_path_factory.mktemp("open"), deployment="open", insecure=True, serve_ops_to_uavs=True)
    try:
        d.start()
        _warm(d)
        yield d
    finally:
        d.close()


def _relu_input() -> torch.Tensor:
    return torch.linspace(-3, 3, 8, dtype=torch.float64)


def _relu_ref() -> torch.Tensor:
    return torch.relu(decode(encode(_relu_input())))


def _logged(d: Daemons, request_id: bytes) -> list[bool]:
    """Whether each party's log mentions the request at all (accepted or rejected)."""
    return [f"request={request_id.hex()[:16]}" in d.log(i) for i in range(3)]


def _try_to_join(d: Daemons, session) -> tuple[set[str], list, list[bool]]:
    """(party roles the peer never saw, replies to a well-formed uav-0 request it put, which parties logged it)."""
    missing = d.presence(session).wait_for(PARTY_ROLES, JOIN_WAIT_S)
    rid, payloads = make_request(d.deployment, "uav-0", "ops.relu", {"x": _relu_input()})
    # A peer that got in waits for the parties' subscriptions like a real client; one that did
    # not just puts (there is nothing to wait for) and listens for a while.
    replies = RawClient(session, d.deployment, "uav-0").send(rid.hex(), dict(enumerate(payloads)),
                                                             wait_matching=not missing, timeout_s=1.5)
    return missing, replies, _logged(d, rid)


# -- admission: no certificate, certificate of another CA ------------------------------------------
def test_plain_tcp_peer_cannot_join(secure, open_deployment):
    missing, replies, logged = _try_to_join(secure, secure.open_session("uav-0", insecure=True))
    assert missing == set(PARTY_ROLES)
    assert replies == [] and logged == [False, False, False]
    # the same plain-TCP peer joins a deployment without TLS, sees the parties and gets its result
    missing, replies, logged = _try_to_join(open_deployment, open_deployment.open_session("uav-0"))
    assert missing == set() and sorted(r.party for r in replies if r.kind == "res") == [0, 1, 2]
    assert logged == [True, True, True]


def test_tls_peer_without_client_certificate_cannot_join(secure):
    no_cert = zc.TlsFiles(secure.keys.ca_cert, enable_mtls=False)  # trusts the CA, presents nothing
    missing, replies, logged = _try_to_join(secure, secure.open_session(tls=no_cert))
    assert missing == set(PARTY_ROLES)
    assert replies == [] and logged == [False, False, False]
    # Power of the probe: the very same client settings do reach a listener holding a party
    # certificate of this deployment that does not demand client certificates (mTLS off).
    import zenoh

    address = free_addresses(1)[0]
    listener_tls = zc.TlsFiles.single(secure.keys.ca_cert, secure.keys.cert_path(PARTY_ROLES[0]),
                                      secure.keys.key_path(PARTY_ROLES[0]), enable_mtls=False)
    listener = zenoh.open(zc.build_config(zc.NodeSettings(listen=(address,), tls=listener_tls, name="no-mtls")))
    try:
        token = listener.liveliness().declare_token(alive_key(secure.deployment, PARTY_ROLES[0]))
        probe = secure.open_session(tls=no_cert, connect=[address])
        presence = PartyPresence(probe, secure.deployment, None)
        try:
            assert presence.wait_for([PARTY_ROLES[0]], 10) == set()
        finally:
            presence.close()
        token.undeclare()
    finally:
        listener.close()


@pytest.mark.parametrize("impersonate", [False, True], ids=["foreign-ca", "foreign-ca-same-name"])
def test_certificate_of_another_ca_cannot_join(secure, tmp_path, impersonate):
    foreign = make_foreign_ca_cert(tmp_path, "uav-0",
                                   impersonate_ca=secure.keys.ca_cert.read_bytes() if impersonate else None)
    # The peer trusts the deployment CA (so it would accept the parties); only its own
    # certificate, CN uav-0 but issued by another CA, differs from a legitimate UAV's.
    forged = zc.TlsFiles.single(secure.keys.ca_cert, foreign.cert, foreign.key)
    missing, replies, logged = _try_to_join(secure, secure.open_session(tls=forged))
    assert missing == set(PARTY_ROLES)
    assert replies == [] and logged == [False, False, False]
    genuine = zc.TlsFiles.single(secure.keys.ca_cert, secure.keys.cert_path("uav-0"), secure.keys.key_path("uav-0"))
    missing, replies, logged = _try_to_join(secure, secure.open_session(tls=genuine))
    assert missing == set() and sorted(r.party for r in replies if r.kind == "res") == [0, 1, 2]


# -- reading another UAV's results -------------------------------------------------------------------
def _spy_on_uav0(d: Daemons, victim, expect: int = 0) -> list[tuple[str, bytes]]:
    """uav-1 subscribes to everything of uav-0's (requests, results, errors) while uav-0 computes."""
    spy = d.open_session("uav-1")
    collectors = [Collector(spy, f"{d.base}/{kind}/uav-0/**") for kind in ("req", "res", "err")]
    try:
        time.sleep(0.5)  # the declarations reach the parties
        for _ in range(2):
            assert torch.equal(victim.call("ops.relu", {"x": _relu_input()}, timeout_s=30)["y"], _relu_ref())
        with pytest.raises(MpcRequestError, match="unknown program"):
            victim.call("ops.nope", {"x": _relu_input()}, timeout_s=30)
        seen: list = []

        def enough() -> bool:  # the victim's own replies may arrive before the spy's copies
            seen.extend(s for c in collectors for s in c.drain())
            return len(seen) >= expect

        wait_until(enough, 10.0)
        time.sleep(0.5)  # anything late (or, with access control, anything leaked) still shows up
        return seen + [s for c in collectors for s in c.drain()]
    finally:
        for c in collectors:
            c.close()


def test_uav_cannot_read_another_uavs_results(secure, open_deployment):
    assert _spy_on_uav0(secure, secure.client("uav-0")) == []
    # without access control the same subscriptions see uav-0's results and error reports
    seen = _spy_on_uav0(open_deployment, open_deployment.client("uav-0"), expect=6)
    kinds = sorted({key.split("/")[2] for key, _ in seen})
    assert kinds == ["err", "res"] and sum(key.split("/")[2] == "res" for key, _ in seen) == 6


def test_uav_wildcard_subscription_neither_leaks_nor_breaks_sessions(secure):
    """A UAV subscribing to the whole deployment gets nothing, and the parties' sessions still work.

    Regression: before subscription declarations were filtered by CN, such a subscriber
    matched every party's MPC publishers, so the transport believed its peer subscribed,
    sent its first frame too early (lost) and every request failed.
    """
    spy = secure.open_session("uav-1")
    collectors = [Collector(spy, key) for key in (f"{secure.base}/**", f"{secure.base}/mpc/**", "**")]
    victim = secure.client("uav-0")
    try:
        time.sleep(0.5)
        for _ in range(3):
            assert torch.equal(victim.call("ops.relu", {"x": _relu_input()}, timeout_s=30)["y"], _relu_ref())
        time.sleep(0.3)
        assert [c.drain() for c in collectors] == [[], [], []]
    finally:
        for c in collectors:
            c.close()


# -- publishing on another party's channel ---------------------------------------------------------
def _forge_party0_orders(d: Daemons, forger) -> tuple[str, str]:
    """As the holder of the compute-server identity, write on party 0's channels to party 1.

    Returns (party 1's log over the attempt, the forged session id).  Also writes junk on
    the forger's own channel ctl/2/1, which party 1 must receive and reject (positive control).
    """
    time.sleep(1.0)  # links up and party 1's subscriptions known to the forger
    mark = d.log_size(1)
    forger.put(f"{d.base}/ctl/2/1", b"not a control message")
    sid = os.urandom(16).hex()
    order = json.dumps({"type": "run", "request_ids": [os.urandom(16).hex()], "session_id": sid}).encode()
    for _ in range(3):
        forger.put(f"{d.base}/ctl/0/1", order)
        forger.put(f"{d.base}/mpc/{sid}/0/1", b"")
        forger.put(f"{d.base}/mpc/{os.urandom(16).hex()}/0/1", b"junk frame")
    d.wait_log(1, r"event=control_rejected", 10, since=mark)
    time.sleep(0.5)
    return d.log(1, mark), sid


def test_party_cannot_publish_on_another_partys_channel(secure, open_deployment):
    # a 4th session holding the compute-server certificate, linked to parties 0 and 1
    forger = secure.open_session("compute-server", connect=secure.addresses[:2])
    log, sid = _forge_party0_orders(secure, forger)
    assert log.count("event=control_rejected") == 1  # its own channel works: the junk arrived
    assert "event=batch_failed" not in log and sid[:16] not in log
    client = secure.client("uav-0")
    assert torch.equal(client.call("ops.relu", {"x": _relu_input()}, timeout_s=30)["y"], _relu_ref())
    # without access control, party 1 acts on the forged order from "party 0"
    forger = open_deployment.open_session(None, connect=open_deployment.addresses[:2])
    log, sid = _forge_party0_orders(open_deployment, forger)
    assert f"event=batch_failed session={sid[:16]}" in log


def _inject_aborts_into_live_session(d: Daemons, forger) -> tuple[Exception | None, list[str]]:
    """Learn each MPC session id from party 0's run orders to the compute server (which the
    forger's identity may read) and put abort frames on party 0 -> party 1 of that session
    while uav-0's request runs.  Returns (the client's error or None, the session ids seen)."""
    stop = threading.Event()
    sessions: list[str] = []

    def spam(sid: str) -> None:
        end = time.monotonic() + 5
        while time.monotonic() < end and not stop.is_set():
            forger.put(f"{d.base}/mpc/{sid}/0/1", b"")  # an empty frame is the engine's abort signal
            time.sleep(0.002)

    def on_order(sample) -> None:
        sid = json.loads(sample.payload.to_bytes()).get("session_id")
        if sid:
            sessions.append(sid)
            threading.Thread(target=spam, args=(sid,), daemon=True).start()

    sub = forger.declare_subscriber(f"{d.base}/ctl/0/2", on_order)
    client = d.client("uav-0")
    time.sleep(0.5)
    x = torch.randn(32, 4096, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    try:
        out = client.call("ops.argmax", {"x": x}, timeout_s=60)
        assert torch.equal(out["y"].argmax(-1), decode(encode(x)).argmax(-1))
        return None, sessions
    except MpcRequestError as exc:
        return exc, sessions
    finally:
        stop.set()
        sub.undeclare()


def test_party_cannot_inject_frames_into_another_pairs_link(secure, open_deployment):
    forger = secure.open_session("compute-server", connect=secure.addresses[:2])
    time.sleep(1.0)
    marks = secure.marks()
    error, sessions = _inject_aborts_into_live_session(secure, forger)
    assert sessions, "the forger should see party 0's run order to the compute server"
    assert error is None, error
    assert all("event=batch_failed" not in secure.log(i, marks[i]) for i in range(3))
    # without access control, the same frames abort the session
    forger = open_deployment.open_session(None, connect=open_deployment.addresses[:2])
    time.sleep(1.0)
    error, sessions = _inject_aborts_into_live_session(open_deployment, forger)
    assert sessions and error is not None and "aborted" in str(error)


# -- submitting requests in another UAV's name --------------------------------------------------------
def _impersonate_uav0(d: Daemons, attacker_session, owner_session) -> tuple[list[bool], list]:
    rid, payloads = make_request(d.deployment, "uav-0", "ops.relu", {"x": _relu_input()})
    watch = Collector(owner_session, f"{d.base}/res/uav-0/{rid.hex()}/*")
    try:
        time.sleep(0.3)
        RawClient(attacker_session, d.deployment, "uav-0").send(rid.hex(), dict(enumerate(payloads)),
                                                                expect=0, settle_s=1.5)
        return _logged(d, rid), watch.drain()
    finally:
        watch.close()


def test_uav_cannot_submit_requests_in_another_uavs_name(secure, open_deployment):
    logged, results = _impersonate_uav0(secure, secure.open_session("uav-1"), secure.open_session("uav-0"))
    assert logged == [False, False, False] and results == []  # never processed, never answered
    # Control: without access control the same forgery is processed (the parties' logs are read
    # after a bounded wait, since a loaded machine may take longer than the settle time).
    d = open_deployment
    rid, payloads = make_request(d.deployment, "uav-0", "ops.relu", {"x": _relu_input()})
    watch = Collector(d.open_session("uav-0"), f"{d.base}/res/uav-0/{rid.hex()}/*")
    try:
        time.sleep(0.3)
        RawClient(d.open_session("uav-1"), d.deployment, "uav-0").send(rid.hex(), dict(enumerate(payloads)))
        for i in range(3):
            d.wait_log(i, f"request={rid.hex()[:16]}", 10.0)
        results: list = []

        def three_results() -> bool:
            results.extend(watch.drain())
            return len(results) >= 3

        assert wait_until(three_results, 10.0), results
    finally:
        watch.close()


def test_request_header_naming_another_client_is_rejected(secure):
    """uav-1 may write req/uav-1/...; a request there whose header says client uav-0 is refused
    (the parties would otherwise send the result to uav-0's keys)."""
    session = secure.open_session("uav-1")
    rid, payloads = make_request(secure.deployment, "uav-0", "ops.relu", {"x": _relu_input()})
    replies = RawClient(session, secure.deployment, "uav-1").send(rid.hex(), dict(enumerate(payloads)))
    reasons = error_reasons(replies)
    assert sorted(reasons) == [0, 1, 2] and all("disagree" in r for r in reasons.values()), reasons
    for i in range(3):
        assert f"event=request_rejected client=uav-1 request={rid.hex()[:16]}" in secure.log(i)
