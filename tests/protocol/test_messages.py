"""Client request/result/error messages: round trips and rejection of bad input."""

from __future__ import annotations

import dataclasses
import json
import os
import random

import pytest
import torch

from protocol.mpc import io
from protocol.mpc.errors import FrameError
from protocol.mpc.ring import decode, encode
from protocol.net import messages

DEPLOYMENT = "test-dep"


def _request(party: int, value: torch.Tensor | None = None) -> tuple[bytes, bytes, torch.Tensor]:
    value = torch.randn(3, 5) if value is None else value
    request_id = os.urandom(16)
    parts = io.client_share(value, request_id, 0)
    data = messages.encode_request(deployment=DEPLOYMENT, client="uav-1", request_id=request_id, program="ops.gelu",
                                   params={"variant": "accurate"}, inputs=[("x", parts)], party=party)
    return data, request_id, value


@pytest.mark.parametrize("party", [0, 1, 2])
def test_request_round_trip_gives_this_party_its_components(party):
    data, request_id, _ = _request(party)
    header, inputs = messages.decode_request(data, party)
    assert header.program == "ops.gelu" and header.params == {"variant": "accurate"}
    assert len(inputs) == 1 and inputs[0].shape == (3, 5)
    comps = set(inputs[0].seeds) | ({inputs[0].component[0]} if inputs[0].component else set())
    assert comps == {party, (party + 1) % 3}


def test_all_three_parts_reconstruct_the_client_value_and_digests_agree():
    value = torch.randn(4, 2)
    request_id = os.urandom(16)
    parts = io.client_share(value, request_id, 0)
    comps, digests = {}, set()
    for party in range(3):
        data = messages.encode_request(deployment=DEPLOYMENT, client="uav-1", request_id=request_id,
                                       program="ops.mul", params={}, inputs=[("x", parts)], party=party)
        header, (inp,) = messages.decode_request(data, party)
        digests.add(header.public_digest())
        for c, seed in inp.seeds.items():
            comps[c] = io._expand(seed, request_id, 0, c, inp.shape)
        if inp.component:
            comps[inp.component[0]] = inp.component[1]
    assert len(digests) == 1
    assert torch.allclose(decode(comps[0] + comps[1] + comps[2]), decode(encode(value)))


def test_request_for_another_party_is_refused():
    data, _, _ = _request(1)
    with pytest.raises(messages.MessageError, match="this party's two components"):
        messages.decode_request(data, 0)


def test_header_validation_errors_are_clear():
    data, _, _ = _request(0)
    prefix = messages._PREFIX
    _, _, length = prefix.unpack_from(data, 0)
    header = json.loads(data[prefix.size : prefix.size + length])
    for field, bad in [("program", "Bad Name!"), ("request_id", "zz"), ("inputs", [{"name": "x", "shape": [1 << 25],
                                                                                   "frac": 18}])]:
        h = dict(header, **{field: bad})
        body = json.dumps(h).encode()
        forged = prefix.pack(b"PSRQ", 1, len(body)) + body + data[prefix.size + length :]
        with pytest.raises(messages.MessageError, match="invalid message header"):
            messages.decode_request(forged, 0)


def test_truncated_and_mutated_requests_never_crash():
    data, _, _ = _request(1)
    rng = random.Random(5)
    for _ in range(2000):
        mutated = bytearray(data)
        kind = rng.randrange(3)
        if kind == 0:
            mutated = mutated[: rng.randrange(len(mutated))]
        elif kind == 1:
            for _ in range(rng.randrange(1, 8)):
                mutated[rng.randrange(len(mutated))] ^= 1 << rng.randrange(8)
        else:
            mutated += os.urandom(rng.randrange(1, 64))
        try:
            messages.decode_request(bytes(mutated), 1)
        except FrameError:
            pass  # MessageError is a FrameError; anything else is a bug


def test_result_round_trip_and_wrong_request():
    request_id = os.urandom(16)
    out = torch.randint(-5, 5, (2, 3))
    data = messages.encode_result(request_id, 2, [("y", out, 18)])
    ((name, tensor, frac),) = messages.decode_result(data, request_id, 2)
    assert name == "y" and frac == 18 and torch.equal(tensor, out)
    with pytest.raises(messages.MessageError):
        messages.decode_result(data, os.urandom(16), 2)
    with pytest.raises(messages.MessageError):
        messages.decode_result(data, request_id, 1)


def test_error_report_round_trip():
    report = messages.decode_error(messages.encode_error("ab" * 16, 1, "bad input"))
    assert report.party == 1 and report.reason == "bad input"


def test_boolean_input_round_trip_carries_the_packed_component_and_its_kind():
    onehot = torch.nn.functional.one_hot(torch.tensor([[3, 1, 4]]), 16)
    request_id = os.urandom(16)
    parts = io.client_share_bits(onehot, request_id, 0)
    digests = set()
    for party in range(3):
        data = messages.encode_request(deployment=DEPLOYMENT, client="uav-1", request_id=request_id,
                                       program="gpt2.generate", params={}, inputs=[("prompt", parts)], party=party)
        header, (inp,) = messages.decode_request(data, party)
        digests.add(header.public_digest())
        assert header.inputs[0].kind == "bits" and inp.kind == "bits" and inp.shape == (1, 3, 16)
        if inp.component is not None:
            assert inp.component[1].dtype == torch.uint8 and inp.component[1].shape == (6,)
    assert len(digests) == 1


def test_boolean_input_with_a_ring_sized_component_is_refused():
    onehot = torch.nn.functional.one_hot(torch.tensor([[3, 1, 4]]), 16)
    request_id = os.urandom(16)
    bits = io.client_share_bits(onehot, request_id, 0)
    ring_parts = io.client_share(onehot.to(torch.int64), request_id, 0, frac=0)
    forged = [dataclasses.replace(bits[p], component=ring_parts[p].component if p == 1 else bits[p].component)
              for p in range(3)]
    data = messages.encode_request(deployment=DEPLOYMENT, client="uav-1", request_id=request_id,
                                   program="gpt2.generate", params={}, inputs=[("prompt", forged)], party=1)
    with pytest.raises(FrameError):
        messages.decode_request(data, 1)
