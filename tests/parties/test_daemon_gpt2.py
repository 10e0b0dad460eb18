"""Secure generation end to end: a UAV client, three party daemons (real processes, mTLS) serving a
shared GPT-2 from `privswarm model share` files, checked against plaintext transformers."""

from __future__ import annotations

import pytest
import torch

from tests.harness.daemons import Daemons, warm_client
from tests.parties.conftest import TINY_VOCAB, tiny_shared_model
from uav_node.links.mpc_client import MpcRequestError, generate

pytestmark = pytest.mark.timeout(300)
VOCAB = TINY_VOCAB


@pytest.fixture(scope="module")
def model_and_daemons(tmp_path_factory):
    root = tmp_path_factory.mktemp("gpt2-daemons")
    model = tiny_shared_model(root)
    config = root / "daemon.json"
    config.write_text('{"batch_window_s": 1.0, "reveal_command_length": true}')  # a wide window: two concurrent
    # UAV requests share a batch; the end-token stop (a length leak) is allowed here to test it
    with Daemons(root, uavs=2, serve_ops_to_uavs=True,  # warm_client's ops.mul
                 extra_args=("--model-shares", str(root / "shares"), "--config", str(config))) as d:
        d.start()
        yield model, d


def _greedy(model, ids: list[int], n: int) -> list[int]:
    out = torch.tensor([ids])
    with torch.no_grad():
        for _ in range(n):
            out = torch.cat([out, model(out).logits[:, -1].argmax(-1, keepdim=True)], 1)
    return out[0, len(ids):].tolist()


def test_uav_gets_the_plaintext_models_greedy_continuation(model_and_daemons):
    model, d = model_and_daemons
    client = warm_client(d)
    for prompt in ([5, 9, 2, 33], [60, 1, 17, 17, 40, 8, 3]):
        assert generate(client, prompt, VOCAB, 5) == _greedy(model, prompt, 5)
    # only the requesting client got anything: the request/result keys are its own (see test_daemons)


def test_generate_stops_at_eos_and_bad_requests_are_refused(model_and_daemons):
    model, d = model_and_daemons
    client = warm_client(d, "uav-1")
    prompt = [4, 8, 15, 16]
    reference = _greedy(model, prompt, 6)
    eos = reference[2]
    got = generate(client, prompt, VOCAB, 6, eos_id=eos)
    assert got == reference[: reference.index(eos) + 1]
    with pytest.raises(MpcRequestError, match="exceeds 32 positions"):
        generate(client, list(range(30)), VOCAB, 8)
    with pytest.raises(MpcRequestError, match="one-hot prompt"):
        onehot = torch.nn.functional.one_hot(torch.tensor([[1, 2]]), VOCAB + 1).to(torch.int64)
        client.call("gpt2.generate", {"prompt": onehot}, {"max_new_tokens": 2}, frac=0, raw=True)
    assert generate(client, prompt, VOCAB, 2) == reference[:2]  # still serving


def test_concurrent_uav_prompts_of_different_lengths_run_as_one_batch(model_and_daemons):
    """Two UAVs' requests scheduled together run as one left-padded forward; each gets its own
    continuation (and only its own: results go to each requester's keys)."""
    import threading

    model, d = model_and_daemons
    clients = [warm_client(d, "uav-0"), warm_client(d, "uav-1")]
    prompts = [[7, 3, 30], [12, 50, 1, 9, 44, 2]]
    got: dict[int, list[int]] = {}

    def ask(k: int) -> None:
        got[k] = generate(clients[k], prompts[k], VOCAB, 4)

    threads = [threading.Thread(target=ask, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert got == {k: _greedy(model, prompts[k], 4) for k in range(2)}
    assert any("event=batch_done" in line and "requests=2" in line for line in d.log(0).splitlines()), \
        "the two requests were never scheduled together"
