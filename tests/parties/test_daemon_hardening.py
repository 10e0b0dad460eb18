"""Hardening of the party daemons against a UAV identity that misuses its access (issue 32).

Two deployments of three real daemon processes (mutual TLS, access control):

* `strict`: the defaults, serving a tiny shared GPT-2: a UAV identity may call only
  gpt2.generate; the engine's ops.* are refused to it at once (parties.programs.authorize).
* `bench`: ``--serve-ops-to-uavs`` (benchmarks and tests): the ops are served, within the
  per-request element bound, the per-client bound on requests in flight and the request size
  bound (parties.daemon); a grossly oversized request is dropped at the link
  (protocol.net.zenoh_config low_pass_filter) before it reaches the daemon.
"""

from __future__ import annotations

import re
import time

import pytest
import torch

from parties.daemon import REQUEST_LINK_SLACK, DaemonConfig
from protocol.mpc.ring import decode, encode
from protocol.net import messages
from tests.harness.daemons import (
    Daemons,
    RawClient,
    error_reasons,
    make_request,
    reconstruct,
    wait_until,
    warm_client,
)
from tests.parties.conftest import TINY_VOCAB, tiny_shared_model
from uav_node.links.mpc_client import MpcRequestError, generate

pytestmark = pytest.mark.timeout(240)
VOCAB = TINY_VOCAB
AT_ONCE_S = 3.0
"""A refusal is sent on receipt: well within this (a served op or a scheduling deadline takes longer)."""


@pytest.fixture(scope="module")
def strict(tmp_path_factory):
    root = tmp_path_factory.mktemp("strict")
    tiny_shared_model(root)
    with Daemons(root, uavs=2, extra_args=("--model-shares", str(root / "shares"))) as d:
        d.start()
        yield d


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    with Daemons(tmp_path_factory.mktemp("bench"), uavs=2, serve_ops_to_uavs=True) as d:
        d.start()
        warm_client(d)
        yield d


def _x(n: int = 8) -> torch.Tensor:
    return torch.linspace(-3, 0, n, dtype=torch.float64)  # ops.exp takes x <= 0


def _send(d: Daemons, client: str, program: str, inputs: dict, parties=(0, 1, 2), **kw):
    rid, payloads = make_request(d.deployment, client, program, inputs)
    raw = RawClient(d.open_session(client), d.deployment, client)
    started = time.monotonic()
    replies = raw.send(rid.hex(), {p: payloads[p] for p in parties}, **kw)
    return rid, replies, time.monotonic() - started


# -- 1. programs by role -------------------------------------------------------------------------------
def test_a_uav_identity_is_refused_the_engines_ops_and_still_served_generate(strict):
    rid, replies, took = _send(strict, "uav-0", "ops.exp", {"x": _x()}, timeout_s=10)
    reasons = error_reasons(replies)
    assert sorted(reasons) == [0, 1, 2] and [r for r in replies if r.kind == "res"] == [], replies
    assert all("'ops.exp' is not served to UAV identities" in r and "gpt2.generate" in r for r in reasons.values())
    assert took < AT_ONCE_S
    for i in range(3):
        strict.wait_log(i, rf"event=request_rejected client=uav-0 request={rid.hex()[:16]} .*not served", 5)
    # the same UAV identity is served the program it may call, and the daemons are all still up
    client = strict.client("uav-0")
    with pytest.raises(MpcRequestError, match="not served to UAV identities"):
        client.call("ops.relu", {"x": _x()}, timeout_s=10)
    assert len(generate(client, [5, 9, 2, 33], VOCAB, 3)) == 3
    assert all(strict.alive(i) for i in range(3))


def test_with_the_switch_the_engines_ops_are_served_to_a_uav(bench):
    rid, replies, _ = _send(bench, "uav-0", "ops.exp", {"x": _x()}, timeout_s=30)
    assert error_reasons(replies) == {}
    got = reconstruct(replies, rid)["y"]
    assert torch.allclose(got, torch.exp(decode(encode(_x()))), atol=1e-3)


def test_an_op_over_the_element_bound_is_refused_at_once(bench):
    limit = DaemonConfig.model_fields["max_ops_input_elements"].default
    # [n, 1] * [1, n]: 2n input elements, n^2 outputs
    n = 1024
    _, replies, took = _send(bench, "uav-1", "ops.mul", {"x": torch.ones(n, 1, dtype=torch.float64),
                                                          "y": torch.ones(1, n, dtype=torch.float64)}, timeout_s=10)
    reasons = error_reasons(replies)
    assert n * n > limit and sorted(reasons) == [0, 1, 2], replies
    assert all(f"{n * n} output elements exceeds this party's limit of {limit}" in r for r in reasons.values())
    assert took < AT_ONCE_S


def test_a_client_over_its_in_flight_quota_is_refused_at_once(bench):
    quota = DaemonConfig.model_fields["max_pending_per_client"].default
    # Requests sent to party 1 only stay pending there (the leader never gets them, and rejects them
    # only at its arrival deadline, 10 s): `quota` of them fill uav-1's quota at party 1.
    for _ in range(quota):
        _, replies, _ = _send(bench, "uav-1", "ops.relu", {"x": _x()}, parties=(1,), expect=0, timeout_s=0.3)
        assert replies == []
    rid, replies, took = _send(bench, "uav-1", "ops.relu", {"x": _x()}, parties=(1,), expect=1, timeout_s=5)
    assert error_reasons(replies) == {1: f"too many requests in flight: {quota} of this client's requests are "
                                         f"pending here, at most {quota} allowed"}, replies
    assert took < AT_ONCE_S
    # another client is not held by uav-1's quota
    client = bench.client("uav-0")
    assert torch.equal(client.call("ops.relu", {"x": _x()}, timeout_s=30)["y"], torch.relu(decode(encode(_x()))))


@pytest.fixture(scope="module")
def one_at_a_time(tmp_path_factory):
    """Ops served to UAVs, one request per batch: the order in which the leader serves clients is visible."""
    root = tmp_path_factory.mktemp("fair")
    (root / "daemon.json").write_text('{"max_batch": 1}')
    with Daemons(root, uavs=2, serve_ops_to_uavs=True, extra_args=("--config", str(root / "daemon.json"))) as d:
        d.start()
        warm_client(d)
        yield d


def test_a_second_client_is_served_while_a_first_floods(one_at_a_time):
    """uav-0 fills its quota of requests in flight; uav-1's single request, sent last, is served next, not after
    all of uav-0's (the leader takes the client served longest ago first: parties.schedule)."""
    import threading

    d = one_at_a_time
    quota = DaemonConfig.model_fields["max_pending_per_client"].default
    flood, other = d.client("uav-0"), d.client("uav-1")
    x = torch.linspace(-3, 0, DaemonConfig.model_fields["max_ops_input_elements"].default, dtype=torch.float64)
    done: list[tuple[str, float]] = []
    lock = threading.Lock()

    def call(client, name: str) -> None:
        client.call("ops.exp", {"x": x}, timeout_s=120)
        with lock:
            done.append((name, time.monotonic()))

    marks = d.marks()
    threads = [threading.Thread(target=call, args=(flood, f"flood-{k}")) for k in range(quota)]
    for t in threads:
        t.start()
    def flood_arrived() -> bool:  # every flood request has reached every party before uav-1 asks
        return all(len(re.findall(r"event=request client=uav-0 \S+ program=ops\.exp", d.log(i, marks[i]))) >= quota
                   for i in range(3))

    assert wait_until(flood_arrived, 30, 0.005)
    late = threading.Thread(target=call, args=(other, "other"))
    late.start()
    for t in [*threads, late]:
        t.join(120)
    order = [name for name, _ in sorted(done, key=lambda e: e[1])]
    assert len(order) == quota + 1
    assert order.index("other") <= 2, f"uav-1 waited behind uav-0's flood: {order}"


# -- 2. bounded messages -------------------------------------------------------------------------------------------
def _bench_request_limit() -> int:
    n = DaemonConfig.model_fields["max_ops_input_elements"].default
    return messages.request_bytes_bound([messages.RING_ELEMENT_BYTES * n, 0])


def test_an_oversized_request_is_refused_before_decoding_and_the_daemon_keeps_serving(bench):
    limit = _bench_request_limit()
    marks = bench.marks()
    for i in range(3):
        bench.wait_log(i, rf"event=started .*max_request_bytes={limit} ", 1)
    # A ring input's full component goes to parties 1 and 2 (party 0 gets seeds only: a small message, which
    # its element bound refuses).  Over the daemon's limit, under the link's: an error report, at once.
    n = limit // messages.RING_ELEMENT_BYTES + 1
    rid, replies, took = _send(bench, "uav-0", "ops.relu", {"x": torch.zeros(n, dtype=torch.float64)}, timeout_s=10)
    reasons = error_reasons(replies)
    assert sorted(reasons) == [0, 1, 2], replies
    assert all(f"exceeds this party's limit of {limit} bytes" in reasons[p] for p in (1, 2)), reasons
    assert took < AT_ONCE_S
    # Far over it (a real generate request is ~33 KB): dropped at the link, never reaches the daemon.
    n = 2 * REQUEST_LINK_SLACK * limit // messages.RING_ELEMENT_BYTES
    rid, replies, _ = _send(bench, "uav-0", "ops.relu", {"x": torch.zeros(n, dtype=torch.float64)}, parties=(1, 2),
                            expect=1, timeout_s=5)
    assert replies == []
    assert all(f"request={rid.hex()[:16]}" not in bench.log(i, marks[i]) for i in (1, 2))
    # still serving, correctly
    client = bench.client("uav-0")
    assert torch.equal(client.call("ops.relu", {"x": _x()}, timeout_s=30)["y"], torch.relu(decode(encode(_x()))))
    for i in range(3):
        log = bench.log(i, marks[i])
        assert bench.alive(i) and "event=internal_error" not in log and "Traceback" not in log
