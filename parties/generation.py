"""The model programs: secure generation on the deployment's shared model.

A UAV sends its prompt as a secret one-hot (1, T, V) at frac 0 and gets back shared token ids that only it
reconstructs.

- `command.generate`, on a lean command model (parties.lean): one pass writes all of the model's slots; no
  parameters. Public per request: T and the model.
- `gpt2.generate`, on a GPT-2 (parties.gpt2): greedy decoding with the KV cache in shares, always all
  `max_new_tokens` steps. Public per request: T and max_new_tokens. An `eos_id` (stop when every row has produced
  it) reveals, at every step, whether each row has ended, so the parties learn each command's length, which names
  the command: a daemon refuses it unless its config sets `reveal_command_length` (benchmarks only;
  docs/security.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from parties.gpt2 import GPT2Shape, SecureGPT2
from parties.lean import SecureLean
from parties.lean_model import LeanConfig
from parties.programs import UAV, ProgramError, register
from parties.weights import Manifest, PartyShares, load_party_shares, party_weights
from protocol.mpc.arith import RightLimbCache
from protocol.mpc.party import Party
from protocol.mpc.ring import RING_DTYPE
from protocol.mpc.shares import AShare, cat

PROGRAM = "gpt2.generate"
LEAN_PROGRAM = "command.generate"
PARAMS = {"max_new_tokens": (int,), "eos_id": (int,)}
MAX_NEW_TOKENS_LIMIT = 256
"""Upper bound on one request's generated tokens (a command is a short sentence)."""


@dataclass
class LoadedModel:
    """This party's shares of the deployment's model, loaded and checked at start-up."""

    manifest: Manifest
    shares: PartyShares
    shape: GPT2Shape | LeanConfig
    limb_cache: RightLimbCache = field(default_factory=RightLimbCache, repr=False)
    """The weight matrices' limbs (protocol.mpc.ring_matmul), made in the first batch and kept with the shares."""
    reveal_command_length: bool = False
    """The daemon's config switch that lets gpt2.generate stop at an end token (which leaks each command's length)."""

    @classmethod
    def load(cls, share_dir: Path, party: int, expected_hash: str | None,
             reveal_command_length: bool = False) -> LoadedModel:
        manifest, shares = load_party_shares(share_dir, party, expected_hash)
        c = manifest.config
        return cls(manifest, shares, c.lean_config() if c.is_lean else c.gpt2_shape(),
                   reveal_command_length=reveal_command_length)

    @property
    def is_lean(self) -> bool:
        return isinstance(self.shape, LeanConfig)

    def parameters(self) -> str:
        return self.manifest.parameters()


def check_request(model: LoadedModel | None, shapes: list[tuple[int, ...]], fracs: list[int], params: dict) -> None:
    """Refuse, before any computation, a generate request the model cannot take."""
    if model is None:
        raise ProgramError("this deployment serves no model (start the parties with --model-shares)")
    if model.is_lean:
        raise ProgramError(f"this deployment serves a lean command model: call {LEAN_PROGRAM}")
    if "max_new_tokens" not in params:  # the registry has checked the names and types
        raise ProgramError("gpt2.generate takes max_new_tokens and optionally eos_id")
    (shape,) = shapes
    s = model.shape
    new = params["max_new_tokens"]
    if len(shape) != 3 or shape[0] != 1 or shape[2] != s.vocab_size or fracs != [0]:
        raise ProgramError(f"gpt2.generate takes a one-hot prompt of shape (1, T, {s.vocab_size}) at frac 0")
    if not 1 <= new <= MAX_NEW_TOKENS_LIMIT:
        raise ProgramError(f"max_new_tokens must be in 1..{MAX_NEW_TOKENS_LIMIT}")
    if not 1 <= shape[1] or shape[1] + new - 1 > s.n_positions:
        raise ProgramError(f"prompt of {shape[1]} tokens plus {new} new tokens exceeds {s.n_positions} positions")
    if "eos_id" in params and not 0 <= params["eos_id"] < s.vocab_size:
        raise ProgramError("eos_id is outside the vocabulary")
    if "eos_id" in params and not model.reveal_command_length:
        raise ProgramError("eos_id (stop at the end token) reveals each command's length to every party; this "
                           "daemon refuses it (config reveal_command_length: benchmarks only)")


def run_batched(ctx: Party, model: LoadedModel, prompts: list[AShare], params: dict) -> list[AShare]:
    """Several requests' prompts (1, T_i, V) with the same parameters as one left-padded batch.

    The padding is a public all-zero one-hot and is masked out of attention; the
    prompt lengths are public anyway.  Returns each request's shared token ids (1, steps).
    """
    batch, lengths = left_padded(ctx, prompts)
    secure = SecureGPT2(ctx, model.shape, party_weights(ctx, model.shares), limb_cache=model.limb_cache)
    eos = params.get("eos_id")
    if eos is not None and not model.reveal_command_length:  # check_request refuses it first
        raise ProgramError("eos_id is refused by this daemon (reveal_command_length)")
    tokens = secure.generate(batch, lengths, params["max_new_tokens"], eos_id=eos, stop_at_eos=eos is not None)
    return [tokens[k : k + 1] for k in range(len(prompts))]


def _generate_batch(ctx: Party, model: LoadedModel, inputs: list[dict[str, AShare]], params: dict
                    ) -> list[dict[str, AShare]]:
    return [{"tokens": t} for t in run_batched(ctx, model, [ins["prompt"] for ins in inputs], params)]


def check_lean_request(model: LoadedModel | None, shapes: list[tuple[int, ...]], fracs: list[int],
                       params: dict) -> None:
    """Refuse, before any computation, a command.generate request the model cannot take."""
    if model is None:
        raise ProgramError("this deployment serves no model (start the parties with --model-shares)")
    if not model.is_lean:
        raise ProgramError(f"this deployment serves a GPT-2: call {PROGRAM}")
    (shape,) = shapes
    c = model.shape
    if len(shape) != 3 or shape[0] != 1 or shape[2] != c.vocab_size or fracs != [0]:
        raise ProgramError(f"{LEAN_PROGRAM} takes a one-hot prompt of shape (1, T, {c.vocab_size}) at frac 0")
    if not 1 <= shape[1] <= c.n_positions - c.n_slots:
        raise ProgramError(f"a prompt of {shape[1]} tokens and the model's {c.n_slots} slots exceed its "
                           f"{c.n_positions} positions")


def left_padded(ctx: Party, prompts: list[AShare]) -> tuple[AShare, list[int]]:
    """Several (1, T_i, V) prompts as one (B, T, V) batch, left-padded with a public all-zero one-hot."""
    total = max(p.shape[1] for p in prompts)
    padded = []
    for p in prompts:
        pad = total - p.shape[1]
        if pad:
            zeros = torch.zeros((1, pad, p.shape[2]), dtype=RING_DTYPE)
            p = cat([AShare(ctx, zeros, zeros.clone(), p.frac), p], dim=1)
        padded.append(p)
    return cat(padded, dim=0), [p.shape[1] for p in prompts]


def run_lean_batched(ctx: Party, model: LoadedModel, prompts: list[AShare]) -> list[AShare]:
    """Every request's shared slot tokens (1, n_slots): one pass over the batch, the same for every request."""
    batch, lengths = left_padded(ctx, prompts)
    secure = SecureLean(ctx, model.shape, party_weights(ctx, model.shares), limb_cache=model.limb_cache)
    tokens = secure.generate(batch, lengths)
    return [tokens[k : k + 1] for k in range(len(prompts))]


def _lean_batch(ctx: Party, model: LoadedModel, inputs: list[dict[str, AShare]], params: dict
                ) -> list[dict[str, AShare]]:
    return [{"tokens": t} for t in run_lean_batched(ctx, model, [ins["prompt"] for ins in inputs])]


register(PROGRAM, ("prompt",), None, "greedy generation on the deployment's shared GPT-2", PARAMS,
         model_check=check_request, batched=_generate_batch, callers=(UAV,))
register(LEAN_PROGRAM, ("prompt",), None, "the command's tokens from the deployment's lean command model, in one "
         "pass of a fixed length", {}, model_check=check_lean_request, batched=_lean_batch, callers=(UAV,))
