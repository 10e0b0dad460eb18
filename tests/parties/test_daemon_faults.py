"""Faults and bad input at the party daemons: rejected requests, a killed party, fuzzed frames.

One deployment of three real daemon processes (mTLS, ``--op-timeout 5``, an
arrival deadline of 2 s from a config file) serves the network tests; the
killed-party tests come last in the module because they restart a party.  The
in-process fuzz drives protocol.net.messages.decode_request and
PartyDaemon._on_request of daemons that were constructed but never started
(their error reports and control messages go to a zenoh session with no
links at all, where the test listens).
"""

from __future__ import annotations

import json
import logging
import os
import random
import re
import signal
import threading
import time

import pytest
import torch
import zenoh

from parties.daemon import DaemonConfig, PartyDaemon
from parties.programs import REGISTRY
from protocol.mpc.errors import FrameError
from protocol.mpc.ring import decode, encode
from protocol.net import messages
from protocol.net import zenoh_config as zc
from tests.harness.daemons import (
    Collector,
    RawClient,
    error_reasons,
    join_message,
    make_request,
    reconstruct,
    running,
    split_message,
    warm_client,
)
from uav_node.links.mpc_client import MpcRequestError

OP_TIMEOUT_S = 5.0
ARRIVAL_DEADLINE_S = 2.0
LONG_CALL_ELEMENTS = 256 * 8192
"""The killed-party tests' ops.argmax input (max_ops_input_elements of this deployment)."""
pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def daemons(tmp_path_factory):
    config = {"arrival_deadline_s": ARRIVAL_DEADLINE_S, "max_ops_input_elements": LONG_CALL_ELEMENTS}
    with running(tmp_path_factory.mktemp("faults"), config, uavs=2, op_timeout=OP_TIMEOUT_S,
                 serve_ops_to_uavs=True) as d:
        yield d


@pytest.fixture(scope="module")
def uav0(daemons):
    return warm_client(daemons)


@pytest.fixture(scope="module")
def raw(daemons, uav0):
    return RawClient(uav0.session, daemons.deployment, "uav-0")


def _x(n: int = 6) -> torch.Tensor:
    return torch.linspace(-2, 2, n, dtype=torch.float64)


def assert_serves(client) -> None:
    """The daemons still compute a valid request correctly."""
    out = client.call("ops.relu", {"x": _x()}, timeout_s=30)
    assert torch.equal(out["y"], torch.relu(decode(encode(_x()))))


def _with_header(payload: bytes, edit) -> bytes:
    tag, version, header, frames = split_message(payload)
    doc = json.loads(header)
    edit(doc)
    return join_message(tag, version, json.dumps(doc).encode(), frames)


# -- bad requests ------------------------------------------------------------------------------------
# Each builder returns (request id in the keys, {party: payload}, reason regex, parties that must
# answer with an error).  The reason is what the client is told; every rejecting party also logs it.
def _case(daemons, name):
    dep = daemons.deployment
    rid, pl = make_request(dep, "uav-0", "ops.relu", {"x": _x()})
    all3 = {0, 1, 2}

    def each(fn):
        return {p: fn(p, pl[p]) for p in range(3)}

    if name == "random-bytes":
        return rid, each(lambda p, b: os.urandom(100)), "unexpected message type", all3
    if name == "empty":
        return rid, each(lambda p, b: b""), "truncated message", all3
    if name == "header-not-json":
        return rid, each(lambda p, b: join_message(b"PSRQ", 1, b"{not json", b"")), "invalid message header", all3
    if name == "unsupported-version":
        return rid, each(lambda p, b: join_message(b"PSRQ", 9, *split_message(b)[2:])), "version 9", all3
    if name == "truncated":
        return rid, each(lambda p, b: b[: len(b) - 5]), "out of bounds|ends before|truncated", all3
    if name == "trailing-bytes":
        return rid, each(lambda p, b: b + b"\0"), "trailing bytes", all3
    if name == "oversized-header":
        def pad(p, b):
            tag, version, header, frames = split_message(b)
            return join_message(tag, version, header + b" " * (messages.MAX_HEADER_BYTES + 1), frames)
        return rid, each(pad), "header length out of bounds", all3
    if name == "oversized-input":
        def huge(doc):
            doc["inputs"][0]["shape"] = [1 << 13, 1 << 12]  # 2^25 elements declared
        return rid, each(lambda p, b: _with_header(b, huge)), "elements, at most", all3
    if name == "too-many-inputs":
        def many(doc):
            doc["inputs"] = doc["inputs"] * (messages.MAX_INPUTS + 1)
        return rid, each(lambda p, b: _with_header(b, many)), "invalid message header", all3
    if name == "wrong-deployment":
        rid, pl = make_request("elsewhere", "uav-0", "ops.relu", {"x": _x()})
        return rid, dict(enumerate(pl)), "disagree", all3
    if name == "request-id-not-the-keys":
        _, pl = make_request(dep, "uav-0", "ops.relu", {"x": _x()})
        return rid, dict(enumerate(pl)), "disagree", all3
    if name == "frames-of-another-request":
        # parties 1 and 2 get this request's header with another request's input frames (another
        # session id); party 0 (seeds only) holds a valid part, which the leader expires
        _, other = make_request(dep, "uav-0", "ops.relu", {"x": _x()})
        forged = {p: join_message(*split_message(pl[p])[:3], split_message(other[p])[3]) for p in (1, 2)}
        return rid, {0: pl[0], **forged}, "different session|did not receive", all3
    if name == "misaddressed-parts":
        return rid, {0: pl[0], 1: pl[2], 2: pl[1]}, "exactly this party's two components|did not receive", all3
    if name == "unknown-program":
        rid, pl = make_request(dep, "uav-0", "ops.nope", {"x": _x()})
        return rid, dict(enumerate(pl)), "unknown program", all3
    if name == "wrong-input-names":
        rid, pl = make_request(dep, "uav-0", "ops.relu", {"z": _x()})
        return rid, dict(enumerate(pl)), "takes inputs", all3
    if name == "unknown-parameter":
        rid, pl = make_request(dep, "uav-0", "ops.relu", {"x": _x()}, {"alpha": 1})
        return rid, dict(enumerate(pl)), "no parameter", all3
    if name == "zero-temperature":
        rid, pl = make_request(dep, "uav-0", "ops.softmax", {"x": _x()}, {"temperature": 0})
        return rid, dict(enumerate(pl)), "temperature", all3
    if name == "matmul-shapes":
        rid, pl = make_request(dep, "uav-0", "ops.matmul", {"x": torch.ones(4, 3), "y": torch.ones(4, 3)})
        return rid, dict(enumerate(pl)), "cannot multiply", all3
    if name == "argmax-of-a-scalar":
        rid, pl = make_request(dep, "uav-0", "ops.argmax", {"x": torch.tensor(1.0)})
        return rid, dict(enumerate(pl)), "last axis", all3
    if name == "different-metadata":
        # every part is valid on its own, but party 2's public metadata differs
        rid, pl = make_request(dep, "uav-0", "ops.softmax", {"x": _x()})
        _, other = make_request(dep, "uav-0", "ops.softmax", {"x": _x()}, {"temperature": 2.0}, request_id=rid)
        return rid, {0: pl[0], 1: pl[1], 2: other[2]}, "different public metadata", all3
    if name == "missing-party":
        return rid, {0: pl[0], 1: pl[1]}, "did not receive this request in time", {0, 1}
    raise AssertionError(name)


BAD_REQUESTS = ["random-bytes", "empty", "header-not-json", "unsupported-version", "truncated", "trailing-bytes",
                "oversized-header", "oversized-input", "too-many-inputs", "wrong-deployment",
                "request-id-not-the-keys", "frames-of-another-request", "misaddressed-parts", "unknown-program",
                "wrong-input-names", "unknown-parameter", "zero-temperature", "matmul-shapes",
                "argmax-of-a-scalar", "different-metadata", "missing-party"]


@pytest.mark.parametrize("name", BAD_REQUESTS)
def test_bad_request_is_rejected_reported_and_the_daemons_keep_serving(daemons, uav0, raw, name):
    rid, payloads, reason, answering = _case(daemons, name)
    marks = daemons.marks()
    replies = raw.send(rid.hex(), payloads, expect=len(answering), timeout_s=ARRIVAL_DEADLINE_S + 8, settle_s=0.2)
    reasons = error_reasons(replies)
    assert [r for r in replies if r.kind == "res"] == []
    assert set(reasons) == answering, (reasons, [daemons.log(i, marks[i]) for i in range(3)])
    for p, text in reasons.items():
        assert re.search(reason, text), (p, text)
        assert len(text) <= 500
    # the rejection is logged with its reason by the party that decided it
    rejected_at = [i for i in range(3)
                   if re.search(rf"event=request_rejected .*request={rid.hex()[:16]}", daemons.log(i, marks[i]))]
    assert rejected_at, [daemons.log(i, marks[i]) for i in range(3)]
    assert_serves(uav0)


def test_replayed_request_is_rejected(daemons, uav0, raw):
    rid, payloads = make_request(daemons.deployment, "uav-0", "ops.relu", {"x": _x()})
    first = raw.send(rid.hex(), dict(enumerate(payloads)))
    assert torch.equal(reconstruct(first, rid)["y"], torch.relu(decode(encode(_x()))))
    marks = daemons.marks()
    again = raw.send(rid.hex(), dict(enumerate(payloads)), settle_s=0.2)
    reasons = error_reasons(again)
    assert sorted(reasons) == [0, 1, 2] and all("duplicate request id" in r for r in reasons.values()), reasons
    assert [r for r in again if r.kind == "res"] == []
    for i in range(3):
        assert re.search(rf"event=request_rejected client=uav-0 request={rid.hex()[:16]} .*duplicate",
                         daemons.log(i, marks[i]))
    assert_serves(uav0)


# -- fuzz ------------------------------------------------------------------------------------------
class Mutator:
    """Random and structure-aware mutations of request messages (seeded, so failures reproduce)."""

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)

    def value(self, depth: int = 0):
        rng = self.rng
        c = rng.randrange(10)
        if c == 0:
            return None
        if c == 1:
            return rng.choice([True, False])
        if c == 2:
            return rng.randint(-(2**70), 2**70)
        if c == 3:
            return rng.choice([0, -1, 1, 2, 3, 255, 1 << 24, (1 << 24) + 1, 1 << 64, 40, 41])
        if c == 4:
            return rng.choice([float("nan"), float("inf"), -0.0, 1e308, 0.5])
        if c == 5:
            return "".join(rng.choice("abcdef0123456789/*\u00e9\x00\"\\") for _ in range(rng.randrange(70)))
        if c == 6 and depth < 3:
            return [self.value(depth + 1) for _ in range(rng.randrange(5))]
        if c == 7 and depth < 3:
            return {str(rng.randrange(5)): self.value(depth + 1) for _ in range(rng.randrange(4))}
        return os.urandom(16).hex()

    def edit(self, obj, depth: int = 0):
        rng = self.rng
        if isinstance(obj, dict) and obj:
            k = rng.choice(list(obj))
            r = rng.random()
            if r < 0.15:
                del obj[k]
            elif r < 0.25:
                obj[rng.choice(["x", k + "_", "extra"])] = self.value()
            elif r < 0.6 and isinstance(obj[k], (dict, list)):
                self.edit(obj[k], depth + 1)
            else:
                obj[k] = self.value()
        elif isinstance(obj, list) and obj:
            i = rng.randrange(len(obj))
            r = rng.random()
            if r < 0.2:
                obj.pop(i)
            elif r < 0.3:
                obj.append(self.value())
            elif r < 0.4:
                obj.append(obj[i])
            elif isinstance(obj[i], (dict, list)):
                self.edit(obj[i], depth + 1)
            else:
                obj[i] = self.value()

    def __call__(self, payload: bytes) -> bytes:
        rng = self.rng
        b = bytearray(payload)
        k = rng.randrange(10)
        if k == 0:
            for _ in range(rng.randint(1, 8)):
                i = rng.randrange(len(b))
                b[i] ^= 1 << rng.randrange(8)
        elif k == 1:
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif k == 2:
            b = b[: rng.randrange(len(b))]
        elif k == 3:
            b += os.urandom(rng.randint(1, 100))
        elif k == 4:
            i = rng.randrange(len(b) + 1)
            b[i:i] = os.urandom(rng.randint(1, 20))
        elif k in (5, 6, 7):
            tag, version, header, frames = split_message(bytes(b))
            doc = json.loads(header)
            for _ in range(rng.randint(1, 3)):
                self.edit(doc)
            try:
                header = json.dumps(doc).encode()
            except ValueError:  # e.g. a circular list
                pass
            if k == 7 and frames:
                fb = bytearray(frames)
                fb[rng.randrange(min(len(fb), 88))] ^= 0xFF  # inside the frame header
                frames = bytes(fb)
            b = bytearray(join_message(tag, version, header, frames))
        elif k == 8:
            b = bytearray(os.urandom(rng.randrange(300)))
            if rng.random() < 0.5:
                b[:9] = messages._PREFIX.pack(b"PSRQ", 1, rng.randrange(400))
        # k == 9: the frame unchanged (valid, or a replay of an earlier one)
        return bytes(b)


def _seed_requests(deployment: str, rng: random.Random, n: int) -> list[tuple[bytes, list[bytes]]]:
    shapes = [(3,), (2, 2), (1,), (), (4, 1)]
    out = []
    for _ in range(n):
        program = rng.choice(sorted(REGISTRY))
        names = REGISTRY[program].inputs
        shape = rng.choice(shapes)
        params = {"ops.gelu": {"variant": rng.choice(["accurate", "paper"])},
                  "ops.softmax": {"temperature": rng.choice([0.5, 2])}}.get(program, {})
        out.append(make_request(deployment, rng.choice(["uav-0", "uav-1"]), program,
                                {k: torch.randn(shape, dtype=torch.float64) for k in names}, params))
    return out


def _isolated_session():
    """A real zenoh session with no listener and no links: puts reach only its own subscribers."""
    return zenoh.open(zc.build_config(zc.NodeSettings(insecure=True, name="fuzz-sink")))


class _Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def test_fuzz_decode_request_and_on_request_never_raise():
    """>= 10^4 random and mutated request frames into decode_request and PartyDaemon._on_request."""
    deployment = "fuzz"
    rng = random.Random(20240611)
    mutate = Mutator(7)
    seeds = _seed_requests(deployment, rng, 200)
    session = _isolated_session()
    errors = Collector(session, f"privswarm/{deployment}/err/**")
    controls = Collector(session, f"privswarm/{deployment}/ctl/**")
    daemons = []
    for p in range(3):
        d = PartyDaemon(DaemonConfig(party=p, deployment=deployment, insecure=True, serve_ops_to_uavs=True,
                                     max_pending_per_client=4096,  # nothing is ever run here: all stay pending
                                     addresses=["127.0.0.1:1", "127.0.0.1:2", "127.0.0.1:3"]))
        d.session = session  # start() is never called: no listener, no subscriptions, no peers
        for j in range(3):
            if j != p:
                d._ctl_pubs[j] = session.declare_publisher(f"privswarm/{deployment}/ctl/{p}/{j}")
        daemons.append(d)
    logger = logging.getLogger("privswarm.party")
    records = _Records()
    old_level, old_propagate = logger.level, logger.propagate
    logger.addHandler(records)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    unexpected: list[str] = []
    decoded = frames = 0
    keys = ["uav-0", "uav-1", "*", "**", "a-b", "uav-0$*", "x" * 70]
    try:
        for n in range(10_200):
            rid, payloads = rng.choice(seeds)
            p = rng.randrange(3)
            header = json.loads(split_message(payloads[p])[2])
            payload = mutate(payloads[p])
            client, key_rid = header["client"], rid.hex()
            r = rng.random()
            if r < 0.05:
                client = rng.choice(keys)
            elif r < 0.1:
                key_rid = rng.choice([os.urandom(16).hex(), "*", "0" * 31, "g" * 32])
            key = f"privswarm/{deployment}/req/{client}/{key_rid}/{p}"
            if r > 0.99:
                key = rng.choice([f"privswarm/{deployment}/req/{client}/{p}", key + "/extra", ""])
            try:
                messages.decode_request(payload, p)
                decoded += 1
            except FrameError:
                pass
            except Exception as exc:  # the decoder must reject with FrameError only
                unexpected.append(f"decode #{n}: {type(exc).__name__}: {exc}")
            before = len(records.messages)
            try:
                daemons[p]._on_request(key, payload)
            except Exception as exc:
                unexpected.append(f"_on_request #{n}: {type(exc).__name__}: {exc}")
            outcome = records.messages[before:]
            if len(outcome) != 1 or not re.match(r"event=(request|request_rejected) ", outcome[0]):
                unexpected.append(f"_on_request #{n} logged {outcome}")
            frames += 1
        time.sleep(0.2)
        rejected = sum(m.startswith("event=request_rejected") for m in records.messages)
        accepted = sum(m.startswith("event=request ") for m in records.messages)
        reports = errors.drain()
    finally:
        logger.removeHandler(records)
        logger.setLevel(old_level)
        logger.propagate = old_propagate
        errors.close()
        controls.close()
        session.close()
    assert frames >= 10_000
    assert not unexpected, unexpected[:10]
    assert accepted + rejected == frames
    assert accepted > 200 and rejected > 5000 and decoded >= accepted  # the mix exercised both paths
    # every rejection whose key names a plain client and request id got an error report there
    for key, payload in reports:
        report = messages.decode_error(payload)
        assert key.split("/")[4].startswith(report.request_id[:32])
    addressable = [m for m in records.messages if m.startswith("event=request_rejected client=")]
    assert len(reports) >= 0.9 * len(addressable)


def test_fuzz_over_the_network_then_serves(daemons, uav0):
    """A few hundred mutated frames to real daemons, plus random well-formed requests that reach
    the scheduler and the engine; afterwards the daemons are alive and compute correctly."""
    rng = random.Random(99)
    mutate = Mutator(3)
    marks = daemons.marks()
    session = uav0.session
    replies = Collector(session, f"{daemons.base}/err/uav-0/**")
    try:
        seeds = _seed_requests(daemons.deployment, rng, 30)
        seeds = [(rid, pl) for rid, pl in seeds if json.loads(split_message(pl[0])[2])["client"] == "uav-0"]
        sent = 0
        for _ in range(400):
            rid, payloads = rng.choice(seeds)
            p = rng.randrange(3)
            key_rid = rid.hex() if rng.random() < 0.7 else os.urandom(16).hex()
            session.put(f"{daemons.base}/req/uav-0/{key_rid}/{p}", mutate(payloads[p]))
            sent += 1
        assert sent >= 400
        # random well-formed requests, the same public part at every party: each must be answered
        shapes = [(), (1,), (3,), (2, 3), (0,), (3, 0), (2, 1, 2)]
        for n in range(40):
            program = rng.choice(sorted(REGISTRY))
            params = {"ops.gelu": {"variant": rng.choice(["accurate", "paper", "exact"])},
                      "ops.softmax": {"temperature": rng.choice([0.5, 1, 1e-9, 1e9])}}.get(program, {})
            frac = rng.choice([0, 8, 18, 18, 30, 40])
            inputs = {k: torch.randn(rng.choice(shapes), dtype=torch.float64) for k in REGISTRY[program].inputs}
            rid, payloads = make_request(daemons.deployment, "uav-0", program, inputs, params, frac=frac)
            got = RawClient(session, daemons.deployment, "uav-0").send(rid.hex(), dict(enumerate(payloads)),
                                                                      timeout_s=OP_TIMEOUT_S + 10)
            assert sorted(r.party for r in got) == [0, 1, 2], (n, program, params, frac, inputs, got)
    finally:
        replies.close()
    assert len(replies.drain()) > 100  # rejections were reported back
    assert_serves(uav0)
    for i in range(3):
        assert daemons.alive(i)
        log = daemons.log(i, marks[i])
        assert log.count("event=request_rejected") > 50
        assert "event=internal_error" not in log and "Traceback" not in log, log[-3000:]


# -- a party hung or killed mid-program (last: these stop or restart a party) -------------------------
def _start_long_call(daemons, client, x, marks):
    """uav-0's ops.argmax over x on a thread; returns (thread, outcome) once the batch is running."""
    outcome: dict[str, object] = {}

    def call() -> None:
        try:
            outcome["result"] = client.call("ops.argmax", {"x": x}, timeout_s=60)
        except Exception as exc:  # noqa: BLE001  inspected by the test
            outcome["error"] = exc
        outcome["done"] = time.monotonic()

    thread = threading.Thread(target=call)
    thread.start()
    for i in range(3):
        daemons.wait_log(i, r"event=request client=uav-0 request=\w+ program=ops\.argmax", 30, since=marks[i])
    time.sleep(0.3)  # the batch is scheduled and running
    assert thread.is_alive(), "the program finished before the fault could be injected; make it longer"
    return thread, outcome


def test_hung_party_fails_the_request_within_the_timeout(daemons, uav0):
    """SIGSTOP the compute server mid-program (no TCP close): the others give up within the op
    timeout (or the zenoh lease) and the client is told.

    Regression: a party blocked sending to the stopped peer (congestion control BLOCK) stayed
    stuck for zenoh's 30 s block timeout whatever --op-timeout said, deaf even to SIGTERM.
    """
    marks = daemons.marks()
    x = torch.randn(256, 8192, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    thread, outcome = _start_long_call(daemons, uav0, x, marks)
    proc = daemons.procs[2]
    proc.send_signal(signal.SIGSTOP)
    stopped_at = time.monotonic()
    try:
        thread.join(60)
        assert not thread.is_alive()
        error = outcome.get("error")
        assert isinstance(error, MpcRequestError), outcome
        assert re.search(r"secure computation failed: .*(left the network|timed out|aborted)", str(error)), error
        assert outcome["done"] - stopped_at <= OP_TIMEOUT_S + 3.0
        for i in (0, 1):  # both survivors, the one blocked sending to party 2 included
            daemons.wait_log(i, r"event=batch_failed", max(stopped_at + OP_TIMEOUT_S + 3.0 - time.monotonic(), 0.1),
                             since=marks[i])
    finally:
        proc.send_signal(signal.SIGCONT)
    # The resumed party fails its stale session (a peer left or timed out) and stays alive.
    daemons.wait_log(2, r"event=batch_failed", OP_TIMEOUT_S * 3, since=marks[2])
    assert daemons.alive(2)


def test_resumed_party_serves_again(daemons, uav0):
    """After the SIGSTOP/SIGCONT of the test above, the three daemons serve again.

    Regression (issue 3): after the lease-expiry relink the leader's run orders sometimes never
    reached the resumed party (it kept receiving requests and joined no session): zenoh had left
    the relinked leader -> party 2 direction dead (parties/link_check.py says how).  The resumed
    party's link check finds that and reopens its zenoh session.
    """
    uav0.wait_for_parties(30)
    deadline = time.monotonic() + 45
    while True:  # its links to the others may still be coming back up (lease expiry closed them)
        try:
            assert_serves(uav0)
            break
        except MpcRequestError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    assert daemons.alive(2)


@pytest.mark.parametrize("victim", [2, 0], ids=["compute-server", "leader"])
def test_killed_party_fails_the_request_within_the_timeout_and_restart_recovers(daemons, uav0, victim):
    marks = daemons.marks()
    x = torch.randn(256, 8192, generator=torch.Generator().manual_seed(victim), dtype=torch.float64)
    thread, outcome = _start_long_call(daemons, uav0, x, marks)
    try:
        killed_at = time.monotonic()
        assert daemons.kill_party(victim) == -9
    finally:
        thread.join(60)
    assert not thread.is_alive()
    error = outcome.get("error")
    assert isinstance(error, MpcRequestError), outcome
    assert re.search(r"secure computation failed: .*(left the network|timed out|aborted)", str(error)), error
    # whichever survivor's report came first, it names the lost party: a survivor told by the other that the
    # session was aborted says why (the abort carries the original cause, protocol.net.zenoh_transport.abort_reason)
    assert re.search(rf"party {victim} left the network|waiting for party {victim}", str(error)), error
    assert outcome["done"] - killed_at <= OP_TIMEOUT_S + 2.0
    survivors = sorted(set(range(3)) - {victim})
    failures = [daemons.wait_log(i, r"event=batch_failed .*reason=(.*)", OP_TIMEOUT_S + 2, since=marks[i]).group(1)
                for i in survivors]
    assert all(f"party {victim}" in reason for reason in failures), failures
    assert all(daemons.alive(i) for i in survivors)
    # restart the killed party: the next request succeeds
    daemons.start((victim,))
    uav0.wait_for_parties(30)
    out = uav0.call("ops.argmax", {"x": x[:4, :64]}, timeout_s=60)
    assert torch.equal(out["y"].argmax(-1), decode(encode(x[:4, :64])).argmax(-1))
    assert_serves(uav0)


def test_a_request_to_a_dead_party_fails_at_once_and_names_it(daemons, uav0):
    """Issue 32: the client's presence view already shows the party gone, so the request is not sent and the UAV
    is told within a couple of seconds instead of waiting out its timeout (600 s in the demo)."""
    from uav_node.links.mpc_client import PRESENCE_SETTLE_S

    assert daemons.kill_party(1) == -9
    deadline = time.monotonic() + 30
    while uav0.presence.is_alive("operator-station-1"):
        assert time.monotonic() < deadline, "the killed party's liveliness token did not go"
        time.sleep(0.05)
    started = time.monotonic()
    with pytest.raises(MpcRequestError, match="operator-station-1 are not present"):
        uav0.call("ops.mul", {"x": torch.ones(2), "y": torch.ones(2)}, timeout_s=600)
    assert time.monotonic() - started <= PRESENCE_SETTLE_S + 1.0
    daemons.start((1,))
    uav0.wait_for_parties(30)
    assert_serves(uav0)


def test_a_node_waiting_on_a_killed_party_holds_within_two_decision_periods(daemons, uav0, tmp_path):
    """Issue 32: the node holds within two decision periods of a party's death, whether its failsafe timer sees the
    liveliness token go while the cycle waits for a long secure call, or the call fails first."""
    from tests.uav_node.test_node import ALT, _node_on_bench, short_scenario
    from uav_node.command_source import SourceError
    from uav_node.language import commands as c
    from uav_node.world.scenario import parse_scenario

    period_s = 0.5
    node = _node_on_bench(tmp_path, parse_scenario(short_scenario()), "urban-2", (5.0, 38.0, 0.0),
                          period_s=period_s, lost_link_cycles=20)
    node.client.fly((5.0, 38.0, -ALT), 3000)
    node.mission.command_completed(c.TakeOff(altitude_m=ALT))
    node._setup_logging = lambda: None
    node._records = open(tmp_path / "uav-0.jsonl", "a", encoding="utf-8")  # noqa: SIM115

    class LongSecureCall:  # the real client and parties; a long program stands in for the model's pass
        name = "secure"

        def command(self, caption, state):
            x = torch.randn(256, 8192, generator=torch.Generator().manual_seed(11), dtype=torch.float64)
            try:
                uav0.call("ops.argmax", {"x": x}, timeout_s=60)
            except MpcRequestError as exc:
                raise SourceError(str(exc)) from exc
            raise AssertionError("the call should have failed: a party was killed")

        def missing_parties(self):
            return uav0.missing_parties()

        def close(self):
            pass

    node.source = LongSecureCall()
    node._watchdog = threading.Thread(target=node._watchdog_loop, daemon=True)
    node._watchdog.start()
    marks = daemons.marks()
    box: dict = {}
    cycle = threading.Thread(target=lambda: box.setdefault("rec", node.run_cycle()))
    cycle.start()
    try:
        for i in range(3):
            daemons.wait_log(i, r"event=request client=uav-0 request=\w+ program=ops\.argmax", 30, since=marks[i])
        time.sleep(0.3)
        assert node._call_started is not None
        assert daemons.kill_party(2) == -9
        killed_at = time.time()
        cycle.join(30)
        assert not cycle.is_alive()
        node.request_stop("test done")
        records = [json.loads(line) for line in (tmp_path / "uav-0.jsonl").read_text().splitlines()]
        # The timer holds during the call, or, when the survivors' abort ends the call first, the cycle's failure
        # path holds under the same rules: one hold either way, naming the party.
        holds = [r for r in [*records, box["rec"]] if r.get("failsafe") == "mpc_lost_hold"]
        assert len(holds) == 1 and holds[0]["missing_parties"] == ["compute-server"], (records, box["rec"])
        assert node.client.calls[-1] == "hold"
        assert box["rec"]["decision"] == "source_error"
        held_after_s = holds[0]["t_action"] - killed_at  # when the hold was sent, not when the loss was seen
        assert held_after_s <= 2 * period_s, f"the hold came {held_after_s:.2f} s after the kill"
        print(f"failsafe hold {held_after_s:.3f} s after the kill ({holds[0].get('type')} record)")
    finally:
        node.request_stop("test done")
        node._records.close()
        daemons.start((2,))
        uav0.wait_for_parties(30)
        assert_serves(uav0)
