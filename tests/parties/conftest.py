"""What the party tests share: a tiny GPT-2, saved and split into weight shares as `privswarm model share` does."""

from __future__ import annotations

from pathlib import Path

import torch
from transformers import GPT2Config, GPT2LMHeadModel

from parties.weights import share_model

TINY_VOCAB = 64


def tiny_shared_model(root: Path, seed: int = 3) -> GPT2LMHeadModel:
    """A 1-layer GPT-2 (vocabulary TINY_VOCAB, 32 positions) saved under root/model and shared under root/shares."""
    torch.manual_seed(seed)
    cfg = GPT2Config(n_layer=1, n_embd=32, n_head=2, vocab_size=TINY_VOCAB, n_positions=32, initializer_range=0.2)
    model = GPT2LMHeadModel(cfg).eval()
    model.save_pretrained(root / "model", safe_serialization=True)
    share_model(root / "model", root / "shares")
    return model
