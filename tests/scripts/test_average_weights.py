"""scripts/model/average_weights.py: the shipped default's weights are the mean of two fine-tuned stages."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from tests.harness.scripts import load_script


def _script():
    return load_script("average_weights")


def _model(directory: Path, seed: int, n_embd: int = 8, tokenizer: str = '{"model": "bpe"}') -> dict[str, torch.Tensor]:
    directory.mkdir()
    g = torch.Generator().manual_seed(seed)
    weights = {"wte.weight": torch.randn(16, n_embd, generator=g), "ln.bias": torch.randn(n_embd, generator=g)}
    save_file(weights, str(directory / "model.safetensors"))
    config = {"n_layer": 1, "n_embd": n_embd, "n_head": 2, "n_positions": 16, "vocab_size": 16, "seed": seed}
    (directory / "config.json").write_text(json.dumps(config))
    (directory / "tokenizer.json").write_text(tokenizer)
    return weights


def test_the_mean_of_the_weights_with_the_last_models_other_files(tmp_path):
    a, b = _model(tmp_path / "a", 1), _model(tmp_path / "b", 2)
    _script().average([tmp_path / "a", tmp_path / "b"], tmp_path / "out")
    got = load_file(str(tmp_path / "out" / "model.safetensors"))
    assert set(got) == set(a)
    for k in a:
        assert torch.allclose(got[k], (a[k] + b[k]) / 2, atol=1e-6)
        assert not torch.allclose(got[k], a[k]) and not torch.allclose(got[k], b[k])
    assert json.loads((tmp_path / "out" / "config.json").read_text())["seed"] == 2
    record = json.loads((tmp_path / "out" / "averaged.json").read_text())
    assert [m["model"] for m in record["models"]] == [str(tmp_path / "a"), str(tmp_path / "b")]


@pytest.mark.parametrize("other", [{"n_embd": 4}, {"tokenizer": '{"model": "other"}'}])
def test_models_of_another_shape_or_tokenizer_are_refused(tmp_path, other):
    _model(tmp_path / "a", 1)
    _model(tmp_path / "b", 2, **other)
    with pytest.raises(SystemExit, match="shape or tokenizer"):
        _script().average([tmp_path / "a", tmp_path / "b"], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_models_holding_different_tensors_are_refused(tmp_path):
    _model(tmp_path / "a", 1)
    weights = _model(tmp_path / "b", 2)
    save_file({**weights, "extra.weight": torch.zeros(2)}, str(tmp_path / "b" / "model.safetensors"))
    with pytest.raises(SystemExit, match="different tensors"):
        _script().average([tmp_path / "a", tmp_path / "b"], tmp_path / "out")
    assert not (tmp_path / "out").exists()
