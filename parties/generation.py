"""The `gpt2.generate` request: secure greedy generation on the deployment's shared model.

A UAV sends its prompt as a secret one-hot (1, T, V) at frac 0; the parties run
the shared GPT-2 (parties.gpt2) with the KV cache in shares and return shared
token ids.  Public per request: T, max_new_tokens and, only if the client asks
to stop at an end token, how many tokens were generated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from parties.gpt2 import GPT2Shape, SecureGPT2
from parties.programs import UAV, ProgramError, register
from parties.weights import Manifest, PartyShares, load_party_shares, party_weights
from protocol.mpc.arith import RightLimbCache
from protocol.mpc.party import Party
from protocol.mpc.ring import RING_DTYPE
from protocol.mpc.shares import AShare, cat

PROGRAM = "gpt2.generate"
PARAMS = {"max_new_tokens": (int,), "eos_id": (int,)}
MAX_NEW_TOKENS_LIMIT = 256
"""Upper bound on one request's generated tokens (a command is a short sentence)."""


@dataclass
class LoadedModel:
    """This party's shares of the deployment's model, loaded and checked at start-up."""

    manifest: Manifest
    shares: PartyShares
    shape: GPT2Shape
    limb_cache: RightLimbCache = field(default_factory=RightLimbCache, repr=False)
    """The weight matrices' limbs (protocol.mpc.ring_matmul), made in the first batch and kept with the shares."""

    @classmethod
    def load(cls, share_dir: Path, party: int, expected_hash: str | None) -> LoadedModel:
        manifest, shares = load_party_shares(share_dir, party, expected_hash)
        return cls(manifest, shares, manifest.config.gpt2_shape())

    def parameters(self) -> str:
        return self.manifest.parameters()


def check_request(model: LoadedModel | None, shapes: list[tuple[int, ...]], fracs: list[int], params: dict) -> None:
    """Refuse, before any computation, a generate request the model cannot take."""
    if model is None:
        raise ProgramError("this deployment serves no model (start the parties with --model-shares)")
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


def run_batched(ctx: Party, model: LoadedModel, prompts: list[AShare], params: dict) -> list[AShare]:
    """Several requests' prompts (1, T_i, V) with the same parameters as one left-padded batch.

    The padding is a public all-zero one-hot and is masked out of attention; the
    prompt lengths are public anyway.  Returns each request's shared token ids (1, steps).
    """
    total = max(p.shape[1] for p in prompts)
    padded = []
    for p in prompts:
        pad = total - p.shape[1]
        if pad:
            zeros = torch.zeros((1, pad, p.shape[2]), dtype=RING_DTYPE)
            p = cat([AShare(ctx, zeros, zeros.clone(), p.frac), p], dim=1)
        padded.append(p)
    secure = SecureGPT2(ctx, model.shape, party_weights(ctx, model.shares), limb_cache=model.limb_cache)
    eos = params.get("eos_id")
    tokens = secure.generate(cat(padded, dim=0), [p.shape[1] for p in prompts], params["max_new_tokens"],
                             eos_id=eos, stop_at_eos=eos is not None)
    return [tokens[k : k + 1] for k in range(len(prompts))]


def _generate_batch(ctx: Party, model: LoadedModel, inputs: list[dict[str, AShare]], params: dict
                    ) -> list[dict[str, AShare]]:
    return [{"tokens": t} for t in run_batched(ctx, model, [ins["prompt"] for ins in inputs], params)]


register(PROGRAM, ("prompt",), None, "greedy generation on the deployment's shared model", PARAMS,
         model_check=check_request, batched=_generate_batch, callers=(UAV,))
