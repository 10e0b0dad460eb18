"""Commands generated under 3-party secret sharing, for `privswarm eval --functions secure`.

The three parties run in this process on threads (protocol.mpc.runner.run_local), over the
in-memory transport: the same SecureGPT2 the daemons serve, with the weights shared by
party 0 and each batch of one-hot prompts shared by party 1 (standing in for the UAVs,
which share at source in a deployment).  Prompts are left-padded into one batch, as the
daemons batch a swarm's requests. A GPT-2 stops once every row has written EOS (an evaluation shortcut: the
daemons run every step); a lean model runs its one fixed pass.
"""

from __future__ import annotations

from pathlib import Path

import torch

from command_model.generate import MAX_COMMAND_TOKENS
from command_model.tokenizer import COMMAND_TOKEN, EOS_TOKEN, load_tokenizer

SECURE_TIMEOUT_S = 1800.0  # one batch's whole secure generation on two shared cores


def _party_program(party, config, weights: dict[str, torch.Tensor], padded: torch.Tensor, lengths: list[int],
                   vocab: int, eos_id: int, max_new: int) -> list[list[int]]:
    from parties.gpt2 import SecureGPT2
    from protocol.mpc import io

    torch.set_num_threads(1)
    shared = {k: io.share_from_party(party, 0, v, v.shape) for k, v in weights.items()}
    onehot = torch.nn.functional.one_hot(padded, vocab).to(torch.int64)
    prompt = io.share_from_party(party, 1, onehot, onehot.shape, frac=0)
    secure = SecureGPT2(party, config.gpt2_shape(), shared)
    tokens = secure.generate(prompt, lengths, max_new, eos_id=eos_id, stop_at_eos=True)
    return io.reveal(tokens).tolist()


def _lean_program(party, config, weights: dict[str, torch.Tensor], padded: torch.Tensor, lengths: list[int]
                  ) -> list[list[int]]:
    from parties.lean import SecureLean
    from protocol.mpc import io

    torch.set_num_threads(1)
    shared = {k: io.share_from_party(party, 0, v, v.shape) for k, v in weights.items()}
    onehot = torch.nn.functional.one_hot(padded, config.vocab_size).to(torch.int64)
    prompt = io.share_from_party(party, 1, onehot, onehot.shape, frac=0)
    return io.reveal(SecureLean(party, config, shared).generate(prompt, lengths)).tolist()


def _secure_lean(model_dir: Path, captions: list[str], batch_size: int) -> list[str]:
    """The lean model's commands: one fixed pass per batch, nothing revealed until the end (here, for evaluation)."""
    from command_model import lean
    from command_model.generate import lean_prompts
    from command_model.lean import left_pad
    from parties.weights import public_weights
    from protocol.mpc.runner import run_local

    model = lean.load(model_dir)
    config, weights = model.cfg, public_weights(model_dir)
    prompts = lean_prompts(model, load_tokenizer(model_dir), captions)
    order = sorted(range(len(prompts)), key=lambda i: len(prompts[i]))
    tokens: dict[int, list[int]] = {}
    for start in range(0, len(order), batch_size):
        rows = order[start:start + batch_size]
        padded, lengths = left_pad([prompts[i] for i in rows], 0)
        results = run_local(_lean_program, config, weights, padded, lengths, timeout_s=SECURE_TIMEOUT_S)
        for k, i in enumerate(rows):
            tokens[i] = results[0][k]
    return lean.decode_texts([tokens[i] for i in range(len(captions))])


def secure_generate_commands(model_dir: Path, captions: list[str], batch_size: int = 16) -> list[str]:
    """The command the parties generate for each caption (revealed here, for evaluation only)."""
    from command_model import lean

    if lean.is_lean_dir(Path(model_dir)):
        return _secure_lean(Path(model_dir), captions, batch_size)
    from parties.gpt2 import usable_steps
    from parties.weights import load_hf_gpt2
    from protocol.mpc.runner import run_local

    config, weights = load_hf_gpt2(model_dir)
    tokenizer = load_tokenizer(model_dir)
    eos_id = tokenizer.convert_tokens_to_ids(EOS_TOKEN)
    prompts = tokenizer([c + COMMAND_TOKEN for c in captions], add_special_tokens=False)["input_ids"]
    out: list[str] = []
    order = sorted(range(len(prompts)), key=lambda i: len(prompts[i]))  # similar lengths: less padding
    texts: dict[int, str] = {}
    for start in range(0, len(order), batch_size):
        rows = order[start:start + batch_size]
        lengths = [len(prompts[i]) for i in rows]
        total = max(lengths)
        max_new = min(MAX_COMMAND_TOKENS, usable_steps(min(lengths), config.n_positions))
        padded = torch.full((len(rows), total), eos_id, dtype=torch.long)
        for k, i in enumerate(rows):
            padded[k, total - lengths[k]:] = torch.tensor(prompts[i])
        results = run_local(_party_program, config, weights, padded, lengths, config.vocab_size, eos_id, max_new,
                            timeout_s=SECURE_TIMEOUT_S)
        for k, i in enumerate(rows):
            ids = results[0][k][: usable_steps(lengths[k], config.n_positions)]
            ids = ids[: ids.index(eos_id)] if eos_id in ids else ids
            texts[i] = tokenizer.decode(ids)
    out = [texts[i] for i in range(len(captions))]
    return out
