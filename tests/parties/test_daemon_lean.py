"""A lean command model served end to end: a UAV client and three party daemons (real processes, mTLS) serving
`command.generate` from `privswarm model share` files, checked against the float model; the GPT-2 program's
end-token stop refused unless the daemon's config names the leak."""

from __future__ import annotations

import threading

import pytest
import torch

from parties import generation, lean_model
from parties.programs import ProgramError
from parties.weights import share_model
from tests.harness.daemons import Daemons, warm_client
from tests.parties.conftest import TINY_VOCAB, tiny_shared_model
from uav_node.links.mpc_client import MpcRequestError, generate_command

pytestmark = pytest.mark.timeout(300)


def tiny_lean(seed: int = 7) -> lean_model.LeanCommandModel:
    cfg = lean_model.LeanConfig(vocab_size=TINY_VOCAB, n_positions=32, n_layer=1, n_embd=32, n_head=2, n_inner=64,
                                n_slots=5, n_out=16)
    torch.manual_seed(seed)
    m = lean_model.LeanCommandModel(cfg)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0.0, 0.3)
    return m.eval()


@pytest.fixture(scope="module")
def lean_daemons(tmp_path_factory):
    root = tmp_path_factory.mktemp("lean-daemons")
    model = tiny_lean()
    lean_model.save(model, root / "model")
    share_model(root / "model", root / "shares")
    model = lean_model.load(root / "model")  # the float32 weights the shares hold
    config = root / "daemon.json"
    config.write_text('{"batch_window_s": 1.0}')
    with Daemons(root, uavs=2, serve_ops_to_uavs=True,
                 extra_args=("--model-shares", str(root / "shares"), "--config", str(config))) as d:
        d.start()
        yield model, d


def _plain(model, ids: list[int]) -> list[int]:
    return model.predict(torch.tensor([ids]), [len(ids)])[0].tolist()


def test_uav_gets_the_float_models_tokens_from_one_fixed_pass(lean_daemons):
    model, d = lean_daemons
    client = warm_client(d)
    for prompt in ([5, 9, 2, 33], [60, 1, 17, 17, 40, 8, 3]):
        got = generate_command(client, prompt, TINY_VOCAB)
        assert got == _plain(model, prompt) and len(got) == model.cfg.n_slots


def test_two_uavs_share_a_batch_and_bad_requests_are_refused(lean_daemons):
    model, d = lean_daemons
    clients = [warm_client(d, "uav-0"), warm_client(d, "uav-1")]
    prompts = [[7, 3, 30], [12, 50, 1, 9, 44, 2]]
    got: dict[int, list[int]] = {}

    def ask(k: int) -> None:
        got[k] = generate_command(clients[k], prompts[k], TINY_VOCAB)

    threads = [threading.Thread(target=ask, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert got == {k: _plain(model, prompts[k]) for k in range(2)}
    with pytest.raises(MpcRequestError, match="slots exceed its 32 positions"):
        generate_command(clients[0], list(range(28)), TINY_VOCAB)
    with pytest.raises(MpcRequestError, match="lean command model: call command.generate"):
        onehot = torch.nn.functional.one_hot(torch.tensor([[1, 2]]), TINY_VOCAB).to(torch.int64)
        clients[0].call("gpt2.generate", {"prompt": onehot}, {"max_new_tokens": 2}, frac=0, raw=True)
    with pytest.raises(MpcRequestError, match="has no parameter .max_new_tokens."):
        onehot = torch.nn.functional.one_hot(torch.tensor([[1, 2]]), TINY_VOCAB).to(torch.int64)
        clients[0].call("command.generate", {"prompt": onehot}, {"max_new_tokens": 2}, frac=0, raw=True)
    assert generate_command(clients[0], prompts[0], TINY_VOCAB) == _plain(model, prompts[0])  # still serving


def test_the_end_token_stop_is_refused_unless_the_config_names_the_leak(tmp_path):
    tiny_shared_model(tmp_path)
    shape = [(1, 4, TINY_VOCAB)]
    params = {"max_new_tokens": 3, "eos_id": 0}
    strict = generation.LoadedModel.load(tmp_path / "shares", 0, None)
    with pytest.raises(ProgramError, match="reveals each command's length"):
        generation.check_request(strict, shape, [0], params)
    generation.check_request(strict, shape, [0], {"max_new_tokens": 3})
    leaky = generation.LoadedModel.load(tmp_path / "shares", 0, None, reveal_command_length=True)
    generation.check_request(leaky, shape, [0], params)
