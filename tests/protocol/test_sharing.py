"""Inputs and outputs (protocol.mpc.io): party inputs, client inputs, reveals, client outputs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.mpc import io, ring
from protocol.mpc.errors import ProtocolError, ShareError
from protocol.mpc.party import new_session_id
from tests.protocol.conftest import components, open_arith, random_int64, run

INT64 = st.integers(min_value=-(1 << 63), max_value=(1 << 63) - 1)


def _share_and_open(party, owner, value, shape, frac):
    x = io.share_from_party(party, owner, value if party.index == owner else None, shape, frac)
    return components(x), io.reveal(x), x.frac


@pytest.mark.parametrize("owner", [0, 1, 2])
def test_share_from_each_owner_float(owner, rng):
    vals = torch.from_numpy(rng.uniform(-1000, 1000, (4, 5)))
    res = run(_share_and_open, owner, vals, (4, 5), ring.FRAC_BITS)
    parts = [r[0] for r in res]
    ref = ring.encode(vals)
    assert torch.equal(open_arith(parts), ref)  # components reconstruct (replicated consistently)
    for _, revealed, frac in res:  # every party gets the same opening
        assert torch.equal(revealed, ref)
        assert frac == ring.FRAC_BITS
    assert torch.allclose(ring.decode(res[1][1]), vals, atol=2.0**-19, rtol=0)


@pytest.mark.parametrize("owner", [0, 1, 2])
def test_share_from_each_owner_ring_values(owner, gen):
    vals = random_int64((257,), gen)
    vals[:4] = torch.tensor([-(1 << 63), (1 << 63) - 1, 0, -1])
    res = run(_share_and_open, owner, vals, (257,), 0)
    for _, revealed, frac in res:
        assert torch.equal(revealed, vals)
        assert frac == 0


def test_shares_are_not_the_value(gen):
    vals = torch.zeros(1000, dtype=torch.int64)
    res = run(_share_and_open, 0, vals, (1000,), 0)
    for (a, b), _, _ in res:
        # each component of a share of 0 is uniform: practically never 0
        assert int((a == 0).sum()) == 0 and int((b == 0).sum()) == 0
        assert not torch.equal(a, -b)


@settings(max_examples=25, deadline=None)
@given(st.lists(INT64, min_size=1, max_size=40), st.integers(0, 2))
def test_share_reveal_round_trip_property(values, owner):
    vals = torch.tensor(values, dtype=torch.int64)
    res = run(_share_and_open, owner, vals, (len(values),), 0)
    assert torch.equal(open_arith([r[0] for r in res]), vals)
    for r in res:
        assert r[1].tolist() == values


def test_share_scalar_and_empty():
    def prog(party):
        s = io.share_from_party(party, 2, torch.tensor(3.25), ())
        e = io.share_from_party(party, 1, torch.empty(0, 3), (0, 3))
        return io.reveal(s), io.reveal(e)

    for s, e in run(prog):
        assert s.shape == () and float(ring.decode(s)) == 3.25
        assert e.shape == (0, 3)


def test_share_from_party_rejects_wrong_declared_shape():
    def prog(party):
        io.share_from_party(party, 0, torch.zeros(3), (4,))

    with pytest.raises(ShareError, match="declared"):
        run(prog, timeout_s=5)


def test_share_from_party_rejects_bad_dtype():
    def prog(party):
        io.share_from_party(party, 0, torch.zeros(3, dtype=torch.int32), (3,))

    with pytest.raises(ShareError, match="float"):
        run(prog, timeout_s=5)


def test_share_from_party_costs():
    def prog(party):
        before = party.meter.snapshot()
        io.share_from_party(party, 1, torch.zeros(10), (10,))
        after = party.meter.snapshot()
        return after.rounds - before.rounds, after.bytes_sent - before.bytes_sent

    assert run(prog) == [(1, 0), (1, 16 * 10), (1, 0)]


# -- reveal ------------------------------------------------------------------------
def test_reveal_costs_one_round_eight_bytes():
    def prog(party):
        x = io.share_from_party(party, 0, torch.zeros(50), (50,))
        before = party.meter.snapshot()
        io.reveal(x)
        after = party.meter.snapshot()
        return after.rounds - before.rounds, after.bytes_sent - before.bytes_sent

    assert run(prog) == [(1, 400)] * 3


@pytest.mark.parametrize("receiver", [0, 1, 2])
def test_reveal_to_single_party(receiver, rng):
    vals = torch.from_numpy(rng.normal(0, 100, 33))

    def prog(party):
        x = io.share_from_party(party, (receiver + 1) % 3, vals if party.index == (receiver + 1) % 3 else None, (33,))
        before = party.meter.snapshot()
        out = io.reveal_to(x, receiver)
        after = party.meter.snapshot()
        return out, after.rounds - before.rounds, after.bytes_sent - before.bytes_sent

    res = run(prog)
    for i, (out, rounds, nbytes) in enumerate(res):
        assert rounds == 1
        if i == receiver:
            assert torch.equal(out, ring.encode(vals))
        else:
            assert out is None
        assert nbytes == (33 * 8 if i == (receiver - 1) % 3 else 0)


# -- client input --------------------------------------------------------------------
def _receive(party, msgs, shape, input_id):
    x = io.receive_client_share(party, msgs[party.index], shape, input_id)
    return components(x), io.reveal(x), x.frac


@pytest.mark.parametrize("shape", [(1,), (7,), (3, 4)])
def test_client_share_reconstructs(shape, rng):
    vals = torch.from_numpy(rng.uniform(-50, 50, shape))
    sid = new_session_id()
    msgs = io.client_share(vals, sid, input_id=4)
    res = run(_receive, msgs, shape, 4, session_id=sid)
    ref = ring.encode(vals)
    assert torch.equal(open_arith([r[0] for r in res]), ref)
    for _, revealed, frac in res:
        assert torch.equal(revealed, ref)
        assert frac == ring.FRAC_BITS


@pytest.mark.parametrize("n", [1, 10, 1000])
def test_client_upload_bytes_exact(n):
    msgs = io.client_share(torch.zeros(n), new_session_id(), input_id=0)
    assert [m.upload_bytes() for m in msgs] == [32, 16 + 8 * n, 16 + 8 * n]
    # and the messages really have that content: seeds of 16 bytes, one full component
    assert sorted(msgs[0].seeds) == [0, 1] and msgs[0].component is None
    for m in msgs:
        assert all(isinstance(s, bytes) and len(s) == 16 for s in m.seeds.values())
    assert msgs[1].component[0] == 2 and msgs[1].component[1].numel() == n
    assert msgs[0].seeds[1] == msgs[1].seeds[1] and msgs[0].seeds[0] == msgs[2].seeds[0]


def test_client_share_of_ring_values_and_frac(gen):
    vals = random_int64((20,), gen)
    sid = new_session_id()
    msgs = io.client_share(vals, sid, input_id=1, frac=0)
    res = run(_receive, msgs, (20,), 1, session_id=sid)
    assert torch.equal(res[0][1], vals)
    assert res[0][2] == 0


def test_client_share_bound_to_session():
    vals = torch.arange(16, dtype=torch.float64)
    msgs = io.client_share(vals, new_session_id(), input_id=0)
    res = run(_receive, msgs, (16,), 0)  # parties run under a different session id
    assert not bool((res[0][1] == ring.encode(vals)).any())


def test_client_share_bound_to_input_id():
    vals = torch.arange(16, dtype=torch.float64)
    sid = new_session_id()
    msgs = [dataclasses.replace(m, input_id=9) for m in io.client_share(vals, sid, input_id=3)]
    res = run(_receive, msgs, (16,), 9, session_id=sid)  # ids agree, but seeds were expanded for id 3
    assert not bool((res[0][1] == ring.encode(vals)).any())


def _expect_rejection(party, msgs, shape, input_id):
    with pytest.raises(ShareError) as info:
        io.receive_client_share(party, msgs[party.index], shape, input_id)
    return str(info.value)


def _run_reject(msgs, shape=(5,), input_id=2):
    return run(_expect_rejection, msgs, shape, input_id)


@pytest.fixture
def client_msgs():
    return io.client_share(torch.ones(5), new_session_id(), input_id=2)


def test_receive_rejects_wrong_shape(client_msgs):
    for text in _run_reject(client_msgs, shape=(6,)):
        assert "does not match" in text


def test_receive_rejects_wrong_input_id(client_msgs):
    for text in _run_reject(client_msgs, input_id=3):
        assert "does not match" in text


def test_receive_rejects_misaddressed_messages(client_msgs):
    rotated = [client_msgs[1], client_msgs[2], client_msgs[0]]  # party i gets party i+1's message
    for text in _run_reject(rotated):
        assert "misaddressed" in text or "lacks" in text


def test_receive_rejects_misaddressed_component(client_msgs):
    bad = [m if i != 1 else dataclasses.replace(m, component=(0, m.component[1])) for i, m in enumerate(client_msgs)]

    def prog(party):
        if party.index != 1:
            return None
        with pytest.raises(ShareError, match="misaddressed component"):
            io.receive_client_share(party, bad[1], (5,), 2)
        return "ok"

    assert run(prog)[1] == "ok"


@pytest.mark.parametrize(
    "mutate",
    [
        lambda m: dataclasses.replace(m, component=(2, m.component[1][:4])),  # wrong component shape
        lambda m: dataclasses.replace(m, component=(2, m.component[1].to(torch.int32))),  # wrong dtype
        lambda m: dataclasses.replace(m, component=None),  # missing component
        lambda m: dataclasses.replace(m, seeds={1: b"short"}),  # malformed seed
        lambda m: dataclasses.replace(m, seeds={0: bytes(16)}),  # seed for a component party 1 must not hold
    ],
)
def test_receive_rejects_malformed_party1_message(client_msgs, mutate):
    bad = mutate(client_msgs[1])

    def prog(party):
        if party.index != 1:
            return None
        with pytest.raises(ShareError):
            io.receive_client_share(party, bad, (5,), 2)
        return "ok"

    assert run(prog)[1] == "ok"


# -- client output ---------------------------------------------------------------------
def _client_outputs(party, vals):
    x = io.share_from_party(party, 0, vals if party.index == 0 else None, tuple(vals.shape))
    m1 = io.output_for_client(x)
    m2 = io.output_for_client(x)
    return m1, m2, x.a.clone()


def test_output_for_client_reconstructs_and_rerandomises(rng):
    vals = torch.from_numpy(rng.uniform(-10, 10, 200))
    ref = ring.encode(vals)
    run1, run2 = run(_client_outputs, vals), run(_client_outputs, vals)
    for res in (run1, run2):
        first = [r[0] for r in res]
        second = [r[1] for r in res]
        assert torch.equal(io.client_reconstruct(first), ref)
        assert torch.equal(io.client_reconstruct(second), ref)
        for m1, m2, own in res:
            assert bool((m1 != own).all())  # not the party's plain component
            assert bool((m1 != m2).all())  # fresh randomness for every call
    for i in range(3):  # each party's message differs between two runs of the same x
        assert bool((run1[i][0] != run2[i][0]).all())


def test_client_reconstruct_validation():
    m = torch.zeros(3, dtype=torch.int64)
    with pytest.raises(ShareError):
        io.client_reconstruct([m, m])
    with pytest.raises(ShareError):
        io.client_reconstruct([m, m, torch.zeros(4, dtype=torch.int64)])
    with pytest.raises(ShareError):
        io.client_reconstruct([m, m, torch.zeros(3, dtype=torch.int32)])


def test_failure_in_one_party_aborts_the_others_promptly():
    import time

    def prog(party):
        if party.index == 1:
            raise ShareError("boom")
        io.reveal(io.share_from_party(party, 0, torch.zeros(2), (2,)))

    t0 = time.monotonic()
    with pytest.raises(ProtocolError, match="boom"):
        run(prog, timeout_s=20)
    assert time.monotonic() - t0 < 10


def test_setup_refuses_a_peer_with_other_engine_parameters():
    """Parties agree protocol version and parameters at set-up; a mismatch is a clear error."""
    import threading

    from protocol.mpc.errors import ProtocolError
    from protocol.mpc.party import Party, new_session_id
    from protocol.mpc.transport import InMemoryHub

    hub, sid = InMemoryHub(), new_session_id()
    errors = [None] * 3

    def body(i):
        party = Party(i, hub.endpoint(i), sid, timeout_s=5, parameters="model=abc" if i != 2 else "model=xyz")
        try:
            party.setup()
        except ProtocolError as exc:
            errors[i] = exc

    threads = [threading.Thread(target=body, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(e is not None and "different protocol version" in str(e) for e in errors)


# -- boolean client input (a prompt's one-hot) -----------------------------------------------
def _receive_bits(party, msgs, shape, input_id):
    x = io.receive_client_input(party, msgs[party.index], shape, input_id)
    return io.reveal(x), x.frac


@pytest.mark.parametrize("shape", [(1,), (13,), (2, 3, 64), (1, 5, 2048)])
def test_boolean_client_share_becomes_the_arithmetic_bits(shape, gen):
    bits = torch.randint(0, 2, shape, generator=gen, dtype=torch.int64)
    sid = new_session_id()
    msgs = io.client_share_bits(bits, sid, input_id=1)
    for revealed, frac in run(_receive_bits, msgs, shape, 1, session_id=sid):
        assert torch.equal(revealed, bits) and frac == 0


def test_boolean_client_upload_is_bit_packed():
    shape = (1, 64, 2048)  # a 64-token prompt over the command model's vocabulary
    onehot = torch.nn.functional.one_hot(torch.arange(64).reshape(1, 64), 2048)
    msgs = io.client_share_bits(onehot, new_session_id(), input_id=0)
    assert [m.upload_bytes() for m in msgs] == [32, 16 + 16384, 16]  # party 1 relays c2 to party 2
    assert all(m.kind == "bits" and m.shape == shape for m in msgs)
    # party 1's component alone is uniformly random bits, not the one-hot
    comp = msgs[1].component[1]
    assert comp.dtype == torch.uint8 and 0.4 < float(np.unpackbits(comp.numpy()).mean()) < 0.6


def test_boolean_client_share_rejects_non_bits_and_mismatched_kinds():
    with pytest.raises(ShareError, match="only 0 and 1"):
        io.client_share_bits(torch.tensor([0, 2, 1]), new_session_id(), input_id=0)
    ring_msgs = io.client_share(torch.ones(8), new_session_id(), input_id=0)
    bit_msgs = io.client_share_bits(torch.ones(8, dtype=torch.int64), new_session_id(), input_id=0)

    def prog(party):
        with pytest.raises(ShareError, match="does not match"):
            io.receive_client_bits(party, ring_msgs[party.index], (8,), 0)
        with pytest.raises(ShareError, match="does not match"):
            io.receive_client_share(party, bit_msgs[party.index], (8,), 0)
        if party.index == 1:
            short = dataclasses.replace(bit_msgs[1], component=(2, bit_msgs[1].component[1][:0]))
            with pytest.raises(ShareError, match="malformed"):
                io.receive_client_bits(party, short, (8,), 0)
        return "ok"

    assert run(prog) == ["ok"] * 3


def test_party_1_refuses_a_boolean_upload_without_component_2_in_full():
    """Party 1 relays the full component it got as component 2: a client sending component 1 in full (and a seed
    for 2), or no full component at all, would leave parties 1 and 2 with different component-2 shares or fail
    the relay of the whole batch."""
    from protocol.mpc.boolean import bits_to_plane
    from protocol.mpc.prg import fresh_key

    shape = (8,)
    packed = bits_to_plane(torch.ones(8, dtype=torch.uint8))
    wrong = [io.ClientInput(0, shape, 0, {2: fresh_key()}, (1, packed), "bits"),
             io.ClientInput(0, shape, 0, {1: fresh_key(), 2: fresh_key()}, None, "bits")]

    def prog(party):
        if party.index == io.RELAYED_BY:  # it refuses before the relay round, so the others are not involved
            for msg in wrong:
                with pytest.raises(ShareError, match="component 2 in full"):
                    io.receive_client_bits(party, msg, shape, 0)

    run(prog)
