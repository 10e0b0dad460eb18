"""What the DP-SGD and federated fine-tunes share: the base model, rows to batches, a per-example loss, saving.

Both start from a trained command model (the shipped one by default) and fine-tune it on rows it was not trained
on, with the MPC-aware functions installed (as `privswarm train sft` does), so every row of the comparison runs
the same functions in plaintext.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from command_model import data
from command_model.tokenizer import EOS_TOKEN


def load_base(model_dir: Path):
    """The model to fine-tune (train mode, MPC-aware functions) and its tokenizer."""
    from command_model.generate import load_model

    model, tokenizer = load_model(Path(model_dir), "mpc")
    if not hasattr(model, "transformer"):
        raise ValueError(f"{model_dir}: the baselines fine-tune a GPT-2 command model")
    model.train()
    return model, tokenizer


def read_rows(path: Path, exclude: list[str], limit: int | None = None) -> tuple[list[dict], int]:
    """The fine-tune's rows, without any whose caption is in an `exclude` JSONL (the evaluation splits): a model
    is measured on captions it was not tuned on. Returns the rows and how many were dropped."""
    banned = {r["caption"] for e in exclude for r in data.read_jsonl(Path(e))}
    rows = data.read_jsonl(Path(path), limit)
    kept = [r for r in rows if r["caption"] not in banned]
    return kept, len(rows) - len(kept)


def encode(tokenizer, rows: list[dict], n_positions: int) -> list[data.Encoded]:
    """Rows to training examples (those too long for the model's positions are dropped, as in SFT)."""
    examples, _ = data.encode_examples(tokenizer, rows, n_positions)
    return examples


def batch(tokenizer, examples: list[data.Encoded]) -> dict[str, torch.Tensor]:
    return data.collate(examples, tokenizer.convert_tokens_to_ids(EOS_TOKEN))


def per_example_loss(model, b: dict[str, torch.Tensor]) -> torch.Tensor:
    """Each example's mean token cross-entropy over its command tokens, shape (B,).

    Per example rather than the batch's token mean: DP-SGD clips each example's gradient, so an example's loss must
    depend on that example alone; FedAvg uses the same loss so that the two fine-tunes differ only in privacy."""
    logits = model(input_ids=b["input_ids"], attention_mask=b["attention_mask"]).logits[:, :-1]
    labels = b["labels"][:, 1:]
    ce = torch.nn.functional.cross_entropy(logits.transpose(1, 2), labels, ignore_index=data.IGNORE_INDEX,
                                           reduction="none")
    counts = (labels != data.IGNORE_INDEX).sum(dim=1).clamp(min=1)
    return ce.sum(dim=1) / counts


def save(model, tokenizer, out: Path, record: dict) -> None:
    """The fine-tuned model as a loadable command model directory, with its training record."""
    from parties import mpc_aware

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model.config._attn_implementation = "eager"  # what a loader gets; load_model re-installs the MPC functions
    model.save_pretrained(str(out), safe_serialization=True)
    model.config._attn_implementation = mpc_aware.ATTENTION_NAME
    tokenizer.save_pretrained(str(out))
    (out / "training.json").write_text(json.dumps(record, indent=2))
