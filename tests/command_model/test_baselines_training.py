"""The DP-SGD and FedAvg fine-tunes on a tiny GPT-2 (one layer, 32 wide) and a few generated rows: seconds."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from command_model.baselines import dp_sgd, federated
from command_model.tokenizer import EOS_TOKEN, load_tokenizer, save_tokenizer, train_tokenizer
from command_model.train import TrainConfig, build_model
from scenarios.dataset.generator import generate
from uav_node.language.commands import COMMAND_TYPES


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    return generate(n=120, seed=5)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory, rows):
    """A saved one-layer GPT-2 command model with its own small tokenizer."""
    d = tmp_path_factory.mktemp("tiny")
    save_tokenizer(train_tokenizer([t for r in rows for t in (r["caption"], r["command"])], vocab_size=400), d)
    tok = load_tokenizer(d)
    model = build_model(TrainConfig(n_layer=1, n_embd=32, n_head=2, n_positions=128), len(tok),
                        tok.convert_tokens_to_ids(EOS_TOKEN))
    model.config.privswarm_mpc_aware = True
    model.save_pretrained(str(d), safe_serialization=True)
    return d


def _jsonl(path, rows) -> str:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return str(path)


def test_poisson_batches_sample_each_row_independently():
    gen = torch.Generator().manual_seed(0)
    batches = dp_sgd.poisson_batches(1000, 0.02, 400, gen)
    sizes = np.array([len(b) for b in batches])
    assert abs(sizes.mean() - 20) < 1.0 and sizes.std() > 2  # Binomial(1000, 0.02): mean 20, std 4.4
    counts = np.bincount(np.concatenate([b for b in batches if b]).astype(int), minlength=1000)
    assert abs(counts.mean() - 8) < 0.5 and counts.max() < 30


def test_dp_sgd_spends_at_most_its_budget_and_keeps_the_embeddings(tmp_path, tiny_model, rows):
    private = _jsonl(tmp_path / "private.jsonl", rows[:100])
    held = _jsonl(tmp_path / "eval.jsonl", rows[90:])  # 10 of the private captions are evaluation captions
    out = tmp_path / "dp"
    cfg = dp_sgd.DpSgdConfig(rows=private, out=str(out), exclude=[held], init_from=str(tiny_model),
                             target_epsilon=4.0, target_delta=1e-3, expected_batch=8, steps=4, lr=1e-2)
    rec = dp_sgd.train_dp_sgd(cfg)
    assert rec["dropped_as_evaluation_captions"] == 10 and rec["private_rows"] <= 90
    assert rec["steps"] == 4
    assert 0 < rec["epsilon"] <= 4.0 * 1.02  # calibrated for these steps: the spend is the target, not above
    assert rec["noise_multiplier"] > 0.3
    before, after = load_file(str(tiny_model / "model.safetensors")), load_file(str(out / "model.safetensors"))
    assert torch.equal(before["transformer.wte.weight"], after["transformer.wte.weight"])
    assert not torch.equal(before["transformer.h.0.mlp.c_fc.weight"], after["transformer.h.0.mlp.c_fc.weight"])
    assert json.loads((out / "training.json").read_text())["epsilon"] == rec["epsilon"]


def test_dp_sgd_refuses_a_delta_not_below_one_over_n(tmp_path, tiny_model, rows):
    private = _jsonl(tmp_path / "private.jsonl", rows[:50])
    with pytest.raises(ValueError, match="delta"):
        dp_sgd.train_dp_sgd(dp_sgd.DpSgdConfig(rows=private, out=str(tmp_path / "x"), init_from=str(tiny_model),
                                               target_delta=0.05, steps=1))


def test_roles_split_every_command_kind_once():
    kinds = [k for role in federated.ROLES.values() for k in role]
    assert sorted(kinds) == sorted(t.model_fields["kind"].default for t in COMMAND_TYPES)


def test_partition_is_label_skewed(rows):
    parts = federated.partition(rows)
    assert sum(len(v) for v in parts.values()) == len(rows)
    for role, part in parts.items():
        assert {r["command_json"]["kind"] for r in part} <= set(federated.ROLES[role])


def test_flower_fedavg_is_the_example_weighted_mean_of_the_clients(tiny_model):
    from flwr.common import Code, FitRes, Status, ndarrays_to_parameters, parameters_to_ndarrays
    from flwr.server.strategy import FedAvg

    from command_model.generate import load_model

    models = [load_model(tiny_model, "mpc")[0] for _ in range(2)]
    with torch.no_grad():
        for p in models[1].parameters():
            p.add_(1.0)
    res = [(None, FitRes(Status(Code.OK, ""), ndarrays_to_parameters(federated.to_ndarrays(m)), n, {}))
           for m, n in zip(models, (1, 3), strict=True)]
    agg, _ = FedAvg().aggregate_fit(1, res, [])
    target = load_model(tiny_model, "mpc")[0]
    federated.load_ndarrays(target, parameters_to_ndarrays(agg))
    for (_, a), (_, b), (_, c) in zip(models[0].named_parameters(), models[1].named_parameters(),
                                      target.named_parameters(), strict=True):
        torch.testing.assert_close(c, (a + 3 * b) / 4)


def test_federated_rounds_count_each_clients_bytes(tmp_path, tiny_model, rows):
    data = _jsonl(tmp_path / "clients.jsonl", rows)
    out = tmp_path / "fed"
    rec = federated.train_federated(federated.FedConfig(rows=data, out=str(out), init_from=str(tiny_model),
                                                        rounds=2, local_steps=1, batch=4))
    params = load_model_params(out)
    n_params = sum(p.numel() for p in params)
    assert rec["rounds"] == 2
    # float32 weights plus each tensor's .npy header (Flower serialises ndarrays with numpy.save)
    assert 4 * n_params < rec["model_bytes"] <= 4 * n_params + 256 * len(params)
    for role, b in rec["bytes_per_client"].items():
        assert b["down"] == b["up"] == 2 * rec["model_bytes"], role
    assert sum(rec["clients"].values()) <= len(rows)


def load_model_params(directory):
    from command_model.generate import load_model

    return list(load_model(directory, "mpc")[0].parameters())
