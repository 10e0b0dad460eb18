"""The MPC row on a tiny GPT-2: batches in caption order, all decode steps, metered traffic, the UAV's upload."""

from __future__ import annotations

import pytest
import torch

from command_model.baselines.secure_row import secure_commands, upload_bytes
from command_model.generate import MAX_COMMAND_TOKENS
from command_model.tokenizer import COMMAND_TOKEN, EOS_TOKEN, load_tokenizer, save_tokenizer, train_tokenizer
from command_model.train import TrainConfig, build_model

CAPTIONS = ["Battery is at 54%. Climb to 20 m", "Hold position", "Land now, battery 9%"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny-secure")
    save_tokenizer(train_tokenizer(CAPTIONS * 4 + ["Take off to 20 m altitude", "Land"], vocab_size=300), d)
    tok = load_tokenizer(d)
    model = build_model(TrainConfig(n_layer=1, n_embd=16, n_head=2, n_positions=24), len(tok),
                        tok.convert_tokens_to_ids(EOS_TOKEN))
    model.save_pretrained(str(d), safe_serialization=True)
    return d


def test_upload_is_two_seeds_per_side_and_the_packed_bits():
    onehot = torch.nn.functional.one_hot(torch.tensor([1, 2, 3, 4]), 256)
    assert upload_bytes(onehot) == 4 * 16 + 4 * 256 // 8  # README: 16.4 kB for a 64-token caption at 2048


def test_secure_row_runs_every_step_in_batches_and_meters_them(tiny):
    from parties.gpt2 import usable_steps

    tok = load_tokenizer(tiny)
    lengths = [len(tok(c + COMMAND_TOKEN, add_special_tokens=False)["input_ids"]) for c in CAPTIONS]
    out = secure_commands(tiny, CAPTIONS, batch=2)
    assert out["batches"] == 2 and len(out["commands"]) == 3
    want = [min(MAX_COMMAND_TOKENS, usable_steps(min(lengths[i:i + 2]), 24)) for i in (0, 2)]
    assert out["decode_steps"] == want  # every step the positions allow, never an end-token stop
    assert all(r > s for r, s in zip(out["rounds"], want, strict=True))  # at least a round per decode step
    assert out["party_bytes_per_command"] > 0 and out["wall_s"] > 0
    assert out["uav_download_bytes_per_command"] == 3 * 8 * (2 * want[0] + want[1]) / 3  # an int64 per party
