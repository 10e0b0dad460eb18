"""The MPC-lean command model (parties.lean_model) evaluated on secret shares, in one pass.

Every request of a model runs the same computation: embed the secret one-hot prompt, append the model's public slot
positions, run the blocks and read the slots' logits, then one secure argmax per slot. The parties never open
anything: the shared token ids go back to the UAV, which alone reconstructs them and renders the command. What is
public is the prompt's length (the batch's shapes) and the model.

Rounds (the README's protocol table): the embedding's one-hot product 1; per block a linear map with its truncation
2 each (four of them), the scores' product 2, the attention's and the MLP's ReLU 10 each, the weights-times-values
product 2 (the public 1/L is applied to its output as an integer, dropped by the projection's truncation): 32 per
block; the head 2; with copy heads, their query and
key maps 2 each, the scores 2, their ReLU 10 and the product with the public map of the prompt's one-hot 1 (no
truncation: the map is 0/1 at frac 0); the argmax over the head's outputs by the tournament's cost model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from parties.gpt2 import attach_limbs, weight
from parties.lean_model import ATTN_SCALE_BITS, LeanConfig, layout, prompt_mask
from protocol.mpc import approx, arith, compare, nonlinear
from protocol.mpc.arith import RightLimbCache
from protocol.mpc.errors import ProtocolError
from protocol.mpc.party import Party
from protocol.mpc.ring import RING_DTYPE, encode
from protocol.mpc.shares import AShare, cat

Weight = AShare | torch.Tensor

RIGHT_OPERANDS = (".weight",)
"""Every exported matrix is a matmul's right operand; the wte one-hot product included."""


def length_multipliers(inv_len: torch.Tensor) -> torch.Tensor:
    """The public integers round(2^K / L) behind layout()'s quantised 1/L (B, S): the scores' truncation then drops
    K more bits."""
    return torch.round(inv_len * 2.0**ATTN_SCALE_BITS).to(RING_DTYPE)


def relu_attention_unscaled(q: AShare, k: AShare, v: AShare, mask: torch.Tensor) -> AShare:
    """ReLU(q k^T) v over the keys where `mask` is True, each product truncated to frac F (2 + 10 + 2 rounds); the
    1/L is applied after it (`_scaled_linear`). Folding 1/L into the scores' truncation instead bounds
    |q k^T| * round(2^K / L) by 2^26, which a first token's score against itself (L = 1, so times 2^12) passed in
    about 1 % of real captions, and the wrapped truncation gave that row garbage; here the bounds are
    |q k^T| < 2^26 and |ReLU(q k^T) v| < 2^26 (about 45,000 and a few hundred thousand at most on the test captions)."""
    party = q.party
    with party.label("scores"):
        scores = arith.matmul(q, k.transpose(-1, -2))
    weights = compare.relu(scores)
    keep = mask.to(RING_DTYPE)
    weights = AShare(party, weights.a * keep, weights.b * keep, weights.frac)
    return arith.matmul(weights, v)


def _scaled_linear(ctx: AShare, mult: torch.Tensor, w: Weight, b: Weight) -> AShare:
    """(ctx * round(2^K / L) / 2^K) @ w + b, the integer applied locally (exact) and 2^K dropped by the product's own
    truncation, so the 1/L costs no round. Needs |result| < 2^(62 - 2F - K) = 2^14 (a block's attention output,
    a few hundred at most)."""
    frac = ctx.frac
    scaled = AShare(ctx.party, ctx.a * mult[..., None], ctx.b * mult[..., None], frac + ATTN_SCALE_BITS)
    if isinstance(w, AShare):
        y = arith.matmul(scaled, w, out_frac=frac)
    else:
        y = arith.rescale(arith.matmul_public(scaled, w), frac)
    return y + arith.operand(b)


@dataclass
class SecureLean:
    party: Party
    cfg: LeanConfig
    weights: dict[str, Weight]
    limb_cache: RightLimbCache | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.limb_cache = attach_limbs(self.weights, self.limb_cache, RIGHT_OPERANDS)

    def w(self, name: str) -> Weight:
        return weight(self.weights, name)

    @property
    def frac(self) -> int:
        return arith.frac_of(self.w("wte"))

    def embed(self, onehot: AShare, positions: torch.Tensor) -> AShare:
        """The prompt's one-hot (B, P, V) at frac 0 times wte, then the slots; plus the public positions' rows."""
        with self.party.label("embedding"):
            wte = self.w("wte")
            if isinstance(wte, AShare):
                tok = arith.matmul(onehot, wte)  # frac 0 x frac F: one resharing, no truncation
            else:
                table = encode(wte.to(torch.float64), self.frac)
                tok = AShare(self.party, onehot.a @ table, onehot.b @ table, onehot.frac + self.frac)
            tok = tok if tok.frac == self.frac else arith.rescale(tok, self.frac)
            slots = arith.operand(self.w("slots"))
            bsz = onehot.shape[0]
            if isinstance(slots, AShare):
                slots = slots.unsqueeze(0).expand(bsz, -1, -1)
                x = cat([tok, slots], dim=1)
            else:
                x = cat([tok, _public(self.party, slots.unsqueeze(0).expand(bsz, -1, -1), self.frac)], dim=1)
            return x + arith.operand(self.w("wpe")[positions])

    def _attention(self, i: int, x: AShare, mask: torch.Tensor, mult: torch.Tensor, queries: int | None) -> AShare:
        """x + proj(ReLU(q k^T / L) v), the 1/sqrt(d_h) already in the query columns; `queries`: only the last ones."""
        c = self.cfg
        p = f"h.{i}."
        bsz, s, d = x.shape
        with self.party.label("attention"):
            qkv = arith.linear(x, self.w(p + "attn.weight"), self.w(p + "attn.bias"))
            q, k, v = qkv[..., :d], qkv[..., d:2 * d], qkv[..., 2 * d:]
            if queries is not None:
                x, q, mask, mult = x[:, -queries:], q[:, -queries:], mask[:, -queries:], mult[:, -queries:]
            n_q = q.shape[1]
            q = q.reshape(bsz, n_q, c.n_head, c.head_dim).permute(0, 2, 1, 3)
            k = k.reshape(bsz, s, c.n_head, c.head_dim).permute(0, 2, 1, 3)
            v = v.reshape(bsz, s, c.n_head, c.head_dim).permute(0, 2, 1, 3)
            if c.attention == "softmax":
                scores = arith.matmul(q, k.transpose(-1, -2))  # 1/sqrt(d_h) is in the query columns
                ctx = nonlinear.attention(scores, v, mask=mask[:, None])  # softmax(scores) v
                ctx = ctx.permute(0, 2, 1, 3).reshape(bsz, n_q, d)
                return x + arith.linear(ctx, self.w(p + "proj.weight"), self.w(p + "proj.bias"))
            ctx = relu_attention_unscaled(q, k, v, mask[:, None]).permute(0, 2, 1, 3).reshape(bsz, n_q, d)
            return x + _scaled_linear(ctx, mult, self.w(p + "proj.weight"), self.w(p + "proj.bias"))

    def _mlp(self, i: int, x: AShare) -> AShare:
        p = f"h.{i}."
        with self.party.label("mlp"):
            fc = arith.linear(x, self.w(p + "fc.weight"), self.w(p + "fc.bias"))
            hidden = nonlinear.gelu(fc, approx.DEFAULT_GELU) if self.cfg.mlp == "gelu" else compare.relu(fc)
            return x + arith.linear(hidden, self.w(p + "out.weight"), self.w(p + "out.bias"))

    def logits(self, onehot: AShare, lengths: list[int]) -> AShare:
        """The slots' logits (B, n_slots, n_out) of left-padded prompts (B, P, V)."""
        bsz, total, vocab = onehot.shape
        if len(lengths) != bsz:
            raise ProtocolError(f"{len(lengths)} prompt lengths for a batch of {bsz} prompts")
        if vocab != self.cfg.vocab_size:
            raise ProtocolError(f"prompt one-hot has {vocab} columns, the model's vocabulary {self.cfg.vocab_size}")
        if any(n < 1 or n > total for n in lengths):
            raise ProtocolError(f"prompt lengths {lengths} must be in 1..{total}")
        if total + self.cfg.n_slots > self.cfg.n_positions:
            raise ProtocolError(f"a prompt of {total} tokens and {self.cfg.n_slots} slots exceed "
                                f"{self.cfg.n_positions} positions")
        positions, mask, inv_len = layout(lengths, total, self.cfg.n_slots)
        mult = length_multipliers(inv_len)
        x = self.embed(onehot, positions)
        last = self.cfg.n_layer - 1
        for i in range(self.cfg.n_layer):
            if i == last:
                keys_in = x[:, :total]
            x = self._attention(i, x, mask, mult, self.cfg.n_slots if i == last else None)
            x = self._mlp(i, x)
        with self.party.label("lm_head"):
            logits = arith.linear(x, self.w("head.weight"), self.w("head.bias"))
        if self.cfg.n_copy:
            logits = logits + self._copy(x, keys_in, onehot, prompt_mask(lengths, total))
        return logits

    def _copy(self, slots: AShare, keys_in: AShare, onehot: AShare, real: torch.Tensor) -> AShare:
        """The copy heads' logits (B, n_slots, n_out): ReLU(q k^T) over the real prompt positions, times each
        position's one-hot through the head's public map (parties.lean_model.LeanCommandModel.copy_logits)."""
        c = self.cfg
        bsz, n_s, _ = slots.shape
        total = keys_in.shape[1]
        with self.party.label("copy"):
            q = arith.linear(slots, self.w("copy.q.weight"), self.w("copy.q.bias"))
            k = arith.linear(keys_in, self.w("copy.k.weight"), self.w("copy.k.bias"))
            q = q.reshape(bsz, n_s, c.n_copy, c.copy_dim).permute(0, 2, 1, 3)
            k = k.reshape(bsz, total, c.n_copy, c.copy_dim).permute(0, 2, 1, 3)
            weights = compare.relu(arith.matmul(q, k.transpose(-1, -2)))  # (B, H, S, P)
            keep = real[:, None, None, :].to(RING_DTYPE)
            weights = AShare(self.party, weights.a * keep, weights.b * keep, weights.frac)
            values = AShare(self.party, _mapped(onehot.a, c), _mapped(onehot.b, c), onehot.frac)  # (B, H, P, n_out)
            out = arith.matmul(weights, values)  # frac F x frac 0: one resharing, no truncation
            return out.sum(1)

    def generate(self, onehot: AShare, lengths: list[int]) -> AShare:
        """Shared token ids (B, n_slots) at frac 0: every slot's argmax, for every request the same pass."""
        with self.party.label("forward"):
            logits = self.logits(onehot, lengths)
            with self.party.label("argmax"):
                hot = compare.argmax(logits, dim=-1)  # (B, n_slots, n_out), frac 0
        index = torch.arange(self.cfg.n_out, dtype=RING_DTYPE)
        return AShare(self.party, (hot.a * index).sum(-1), (hot.b * index).sum(-1), 0)


def _mapped(share: torch.Tensor, cfg: LeanConfig) -> torch.Tensor:
    """One share of the prompt's one-hot (B, P, V) through each copy map: (B, H, P, n_out). A map sends each prompt id
    to at most one output id, so this is a column gather and a sum, exact mod 2^64 and local."""
    out = torch.zeros(share.shape[0], cfg.n_copy, share.shape[1], cfg.n_out, dtype=share.dtype)
    for h, pairs in enumerate(cfg.copy_maps):
        src = torch.tensor([a for a, _ in pairs], dtype=torch.long)
        dst = torch.tensor([b for _, b in pairs], dtype=torch.long)
        out[:, h].index_add_(-1, dst, share[..., src])
    return out


def _public(party: Party, value: torch.Tensor, frac: int) -> AShare:
    from protocol.mpc.shares import public_share

    return public_share(party, value.to(torch.float64), frac)
