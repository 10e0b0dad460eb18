"""GPT-2 evaluated on secret shares: embedding of a secret one-hot prompt, the
blocks exactly as GPT-2 computes them (pre-LN, causal attention, GELU MLP,
residuals, final LayerNorm, LM head), and greedy generation with the keys and
values of earlier positions cached in shares.

Weights are either secret shares (AShare, the default deployment) or public
tensors (public-weights mode: the prompt and the output stay secret).  HF
GPT-2 uses Conv1D, so every projection is x @ W + b with W of shape (in, out).
Several sequences (UAV prompts of different lengths) run as one batch: prompts
are left-padded to a common length and the public padding is masked out, so
every round of the protocol is shared by the whole batch.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field

import torch

from protocol.mpc import approx, arith, compare, io, nonlinear
from protocol.mpc.arith import RightLimbCache
from protocol.mpc.errors import ProtocolError
from protocol.mpc.party import Party
from protocol.mpc.ring import RING_DTYPE, encode
from protocol.mpc.shares import AShare, cat

Weight = AShare | torch.Tensor


@dataclass(frozen=True)
class GPT2Shape:
    n_layer: int
    n_embd: int
    n_head: int
    vocab_size: int
    n_positions: int
    layer_norm_epsilon: float = approx.LAYERNORM_EPS

    @property
    def head_dim(self) -> int:
        return self.n_embd // self.n_head

    @classmethod
    def from_hf(cls, config) -> GPT2Shape:
        if config.n_embd % config.n_head:
            raise ValueError("n_embd must be a multiple of n_head")
        return cls(config.n_layer, config.n_embd, config.n_head, config.vocab_size, config.n_positions,
                   config.layer_norm_epsilon)


@dataclass
class KVCache:
    """Per layer, the shared keys and values (batch, heads, positions, head_dim) seen so far."""

    keys: list[AShare | None]
    values: list[AShare | None]

    @classmethod
    def empty(cls, n_layer: int) -> KVCache:
        return cls([None] * n_layer, [None] * n_layer)


def _scores(q: AShare, k: AShare, head_dim: int) -> tuple[AShare, float]:
    """q k^T and the softmax temperature still to apply: for a power-of-two sqrt(head_dim)
    (GPT-2's 64) the division is folded into the product's truncation, exact to an ulp
    and 2 rounds fewer than scaling afterwards."""
    root = math.sqrt(head_dim)
    mantissa, exponent = math.frexp(root)
    if mantissa == 0.5 and exponent >= 1:
        shift = exponent - 1
        frac = max(q.frac, k.frac)
        return arith.matmul(q, k.transpose(-1, -2), out_frac=frac - shift).with_frac(frac), 1.0
    return arith.matmul(q, k.transpose(-1, -2)), root


def _residual_projection(x: AShare, inp: AShare, w: Weight, b: Weight | None) -> tuple[AShare, AShare | None]:
    """x + inp @ w + b, and its mean over the last axis in the same truncation round when the width
    is a power of two (the next LayerNorm's mean: 2 rounds fewer); None otherwise.

    The mean is floor((sum of x + b) + (sum of the untruncated products)) / n (or one more), so it
    may differ by an ulp from the mean of the truncated outputs, as any truncated mean does."""
    n = w.shape[-1]
    if n & (n - 1):
        out = x + arith.linear(inp, w, b)
        return out, None
    party = inp.party
    z, w_frac = arith.additive_product(party, inp, w), arith.frac_of(w)
    rest = x if b is None else x + arith.operand(b)
    if rest.frac != inp.frac:
        raise ProtocolError("the residual and the projection's input must share a fixed-point scale")
    with party.label("matmul"):
        total = z.sum(-1, keepdim=True) + (rest.a.sum(-1, keepdim=True) << w_frac)
        proj, mean = arith.truncate_many(party, [(z, inp.frac + w_frac, inp.frac),
                                                 (total, inp.frac + w_frac + n.bit_length() - 1, inp.frac)])
    return rest + proj, mean


RIGHT_OPERANDS = ("attn.c_attn.weight", "attn.c_proj.weight", "mlp.c_fc.weight", "mlp.c_proj.weight",
                  "transformer.wte.weight")
"""The weights used as a matmul's right operand (the embedding's one-hot @ wte included), whose limbs are cached."""
HEAD_T = "lm_head.weight^T"
"""The limb cache's name for the transposed LM head (wte's, when tied)."""


@dataclass
class SecureGPT2:
    party: Party
    shape: GPT2Shape
    weights: dict[str, Weight]
    gelu: str = approx.DEFAULT_GELU
    timings: list[tuple[str, float]] = field(default_factory=list, repr=False)
    """(phase, seconds) of the last generate(): "prefill" (prompt to first logits) and one "decode" per token."""
    step_rounds: list[tuple[str, int]] = field(default_factory=list, repr=False)
    """(phase, rounds) of the last generate(), one entry per entry of `timings`."""
    step_cpu: list[tuple[str, float]] = field(default_factory=list, repr=False)
    """(phase, CPU seconds of this party's thread) of the last generate(), one entry per entry of `timings`
    (protocol.mpc.parallel branches run on threads of their own and are not counted: see step_process_cpu)."""
    step_process_cpu: list[tuple[str, float]] = field(default_factory=list, repr=False)
    """(phase, CPU seconds of the whole process: all threads, incl. the transport's) per entry of `timings`;
    a party's own figure when it runs in a process of its own."""
    limb_cache: RightLimbCache | None = field(default=None, repr=False)
    """Limbs of the weight matrices as matmul right operands (protocol.mpc.ring_matmul); a daemon passes its
    model's, which outlives the session, so they are made once per daemon; None: this object's own."""
    _wte_t: Weight | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.limb_cache = attach_limbs(self.weights, self.limb_cache, RIGHT_OPERANDS)

    def w(self, name: str) -> Weight:
        return weight(self.weights, name)

    # -- pieces ---------------------------------------------------------------------
    def embed(self, onehot: AShare, positions: torch.Tensor) -> AShare:
        """one-hot (B, T, V) at frac 0 times wte, plus the public positions' wpe rows."""
        with self.party.label("embedding"):
            wte = self.w("transformer.wte.weight")
            if isinstance(wte, AShare):
                tok = arith.matmul(onehot, wte)  # frac 0 x frac F: no truncation, one resharing
            else:  # a public table: the product of an integer one-hot with encoded rows is exact and local
                table = encode(wte.to(torch.float64), self.frac)
                tok = AShare(self.party, onehot.a @ table, onehot.b @ table, onehot.frac + self.frac)
            tok = tok if tok.frac == self.frac else arith.rescale(tok, self.frac)
            wpe = self.w("transformer.wpe.weight")
            pos = arith.operand(wpe[positions])
            return tok + pos

    @property
    def frac(self) -> int:
        wte = self.w("transformer.wte.weight")
        return arith.frac_of(wte)

    def _ln_linear(self, x: AShare, mean: AShare | None, ln: str, w: str | Weight, b: str | None) -> AShare:
        """LayerNorm `ln` of x, then the linear layer w, b (nonlinear.layernorm_linear: 2 rounds fewer)."""
        gamma, beta = self.w(ln + ".weight"), self.w(ln + ".bias")
        weight = self.w(w) if isinstance(w, str) else w
        bias = None if b is None else self.w(b)
        return nonlinear.layernorm_linear(x, arith.operand(gamma), arith.operand(beta), weight, bias,
                                          self.shape.layer_norm_epsilon, mean)

    def _attention(self, i: int, residual: AShare, mean: AShare | None, cache: KVCache | None,
                   mask: torch.Tensor) -> tuple[AShare, AShare | None]:
        """residual + attention(ln_1(residual)), and its mean (see _residual_projection)."""
        s = self.shape
        p = f"transformer.h.{i}.attn."
        bsz, t, d = residual.shape
        with self.party.label("layernorm"):
            qkv = self._ln_linear(residual, mean, f"transformer.h.{i}.ln_1", p + "c_attn.weight", p + "c_attn.bias")
        with self.party.label("attention"):

            def heads(z: AShare) -> AShare:
                return z.reshape(bsz, t, s.n_head, s.head_dim).permute(0, 2, 1, 3)

            q, k, v = heads(qkv[..., :d]), heads(qkv[..., d : 2 * d]), heads(qkv[..., 2 * d :])
            if cache is not None:
                if cache.keys[i] is not None:
                    k = cat([cache.keys[i], k], dim=2)
                    v = cat([cache.values[i], v], dim=2)
                cache.keys[i], cache.values[i] = k.contiguous(), v.contiguous()
            scores, temperature = _scores(q, k, s.head_dim)
            ctx = nonlinear.attention(scores, v, mask=mask, temperature=temperature)  # softmax(scores) @ v
            ctx = ctx.permute(0, 2, 1, 3).reshape(bsz, t, d)
            return _residual_projection(residual, ctx, self.w(p + "c_proj.weight"), self.w(p + "c_proj.bias"))

    def _mlp(self, i: int, residual: AShare, mean: AShare | None) -> tuple[AShare, AShare | None]:
        """residual + MLP(ln_2(residual)), and its mean (see _residual_projection)."""
        p = f"transformer.h.{i}.mlp."
        with self.party.label("layernorm"):
            fc = self._ln_linear(residual, mean, f"transformer.h.{i}.ln_2", p + "c_fc.weight", p + "c_fc.bias")
        with self.party.label("mlp"):
            hidden = nonlinear.gelu(fc, self.gelu)
            return _residual_projection(residual, hidden, self.w(p + "c_proj.weight"), self.w(p + "c_proj.bias"))

    def blocks(self, x: AShare, mask: torch.Tensor, cache: KVCache | None = None) -> AShare:
        """All transformer blocks (before the final LayerNorm); mask (B, 1, Tq, Tk), True = attend."""
        return self.blocks_with_mean(x, mask, cache)[0]

    def blocks_with_mean(self, x: AShare, mask: torch.Tensor,
                         cache: KVCache | None = None) -> tuple[AShare, AShare | None]:
        """blocks(), and the output's mean over the last axis when it came for free (else None)."""
        mean = None
        for i in range(self.shape.n_layer):
            x, mean = self._attention(i, x, mean, cache, mask)
            x, mean = self._mlp(i, x, mean)
        return x, mean

    def lm_head(self, h: AShare, mean: AShare | None = None) -> AShare:
        """Final LayerNorm and logits (..., V); tied to wte unless the model has lm_head.weight.
        `mean`: h's mean over the last axis if the caller has it (blocks_with_mean)."""
        if self._wte_t is None:
            head = self.weights.get("lm_head.weight", self.w("transformer.wte.weight"))
            if isinstance(head, AShare):
                assert self.limb_cache is not None
                self._wte_t = self.limb_cache.attach(HEAD_T, head.T)
            else:
                self._wte_t = head.T.contiguous().to(torch.float64)
        with self.party.label("lm_head"):
            return self._ln_linear(h, mean, "transformer.ln_f", self._wte_t, None)

    # -- whole passes -------------------------------------------------------------
    def forward_logits(self, onehot: AShare, lengths: list[int]) -> AShare:
        """Logits (B, T, V) of left-padded prompts (no cache): the plain forward, for tests."""
        _check_batch(lengths, onehot.shape[0])
        positions, mask = prompt_layout(lengths, onehot.shape[1])
        x = self.embed(onehot, positions)
        return self.lm_head(*self.blocks_with_mean(x, mask))

    def generate(self, prompt: AShare, lengths: list[int], max_new_tokens: int, eos_id: int | None = None,
                 stop_at_eos: bool = False) -> AShare:
        """Greedy generation; returns shared token ids (B, steps) at frac 0.

        Rows of a batch may have different budgets: row i can write usable_steps(n_i) tokens
        before its positions run out, and max_new_tokens only has to fit the shortest prompt.
        With stop_at_eos, each step reveals one public bit per batch ("every
        sequence has produced eos"), so the parties learn the generated length;
        otherwise all max_new_tokens steps run and nothing but the lengths of
        the prompts is public.
        """
        if max_new_tokens < 1:
            raise ProtocolError("max_new_tokens must be at least 1")
        bsz, total, vocab = prompt.shape
        _check_batch(lengths, bsz)
        if stop_at_eos and eos_id is None:
            raise ProtocolError("stop_at_eos needs an eos_id")
        if eos_id is not None and not 0 <= eos_id < vocab:
            raise ProtocolError(f"eos_id {eos_id} is outside the vocabulary of {vocab}")
        if min(lengths) + max_new_tokens - 1 > self.shape.n_positions:
            raise ProtocolError(f"prompt of {min(lengths)} plus {max_new_tokens} new tokens exceeds "
                                f"{self.shape.n_positions} positions")
        positions, mask = prompt_layout(lengths, total)
        cache = KVCache.empty(self.shape.n_layer)
        self.timings, self.step_rounds, self.step_cpu, self.step_process_cpu = [], [], [], []
        started, rounds, cpu = time.perf_counter(), self.party.meter.total.rounds, time.thread_time()
        process_cpu = time.process_time()
        with self.party.label("prefill"):
            hidden, mean = _last(*self.blocks_with_mean(self.embed(prompt, positions), mask, cache))
        self.timings.append(("prefill", time.perf_counter() - started))
        self.step_rounds.append(("prefill", self.party.meter.total.rounds - rounds))
        self.step_cpu.append(("prefill", time.thread_time() - cpu))
        self.step_process_cpu.append(("prefill", time.process_time() - process_cpu))
        keep = mask[:, 0, -1, :]  # (B, T): which key positions are real tokens
        ids: list[AShare] = []
        vocab_index = torch.arange(vocab, dtype=RING_DTYPE)
        finished = None
        profile = self.party.profile  # a benchmark's per-round breakdown of the decode steps (None when deployed)
        for step in range(max_new_tokens):
            started, rounds, cpu = time.perf_counter(), self.party.meter.total.rounds, time.thread_time()
            process_cpu = time.process_time()
            if profile is not None:
                profile.start()
            with self.party.label("decode"), _stopping(profile):
                logits = self.lm_head(hidden, mean)
                with self.party.label("argmax"):
                    onehot = compare.argmax(logits, dim=-1)  # (B, 1, V), frac 0
                ids.append(AShare(self.party, (onehot.a * vocab_index).sum(-1), (onehot.b * vocab_index).sum(-1), 0))
                stop = step == max_new_tokens - 1
                if stop_at_eos and eos_id is not None:
                    done = io.reveal(onehot[:, 0, eos_id]).bool()
                    finished = done if finished is None else finished | done
                    stop = stop or bool(finished.all())
                if not stop:
                    # A row whose own context is full keeps its last position; its later tokens are
                    # past its budget (usable_steps) and dropped by the caller, as plaintext stops there.
                    last = self.shape.n_positions - 1
                    pos = torch.tensor([[min(n + step, last)] for n in lengths], dtype=torch.long)
                    keep = torch.cat([keep, torch.ones(bsz, 1, dtype=torch.bool)], dim=1)
                    hidden, mean = self.blocks_with_mean(self.embed(onehot, pos), keep[:, None, None, :], cache)
            self.timings.append(("decode", time.perf_counter() - started))
            self.step_rounds.append(("decode", self.party.meter.total.rounds - rounds))
            self.step_cpu.append(("decode", time.thread_time() - cpu))
            self.step_process_cpu.append(("decode", time.process_time() - process_cpu))
            if stop:
                break
        return cat(ids, dim=1)


@contextlib.contextmanager
def _stopping(profile):
    """Stop a benchmark's round profile when the step ends, also on an error (its torch mode must not stay pushed)."""
    try:
        yield
    finally:
        if profile is not None:
            profile.stop()


def attach_limbs(weights: dict[str, Weight], cache: RightLimbCache | None, suffixes: tuple[str, ...]
                 ) -> RightLimbCache:
    """The cache (a new one if None) with the limbs of every shared matrix whose name ends with one of `suffixes`."""
    cache = RightLimbCache() if cache is None else cache
    for name, w in weights.items():
        if isinstance(w, AShare) and name.endswith(suffixes):
            cache.attach(name, w)  # a matrix only: attach leaves anything else as it is
    return cache


def weight(weights: dict[str, Weight], name: str) -> Weight:
    try:
        return weights[name]
    except KeyError:
        raise ProtocolError(f"model weights lack '{name}'") from None


def _last(x: AShare, mean: AShare | None) -> tuple[AShare, AShare | None]:
    """The last position of (B, T, d) hidden states and of their means."""
    return x[:, -1:, :], (None if mean is None else mean[:, -1:, :])


def usable_steps(length: int, n_positions: int) -> int:
    """How many tokens a prompt of `length` can be continued by before its positions run out."""
    return n_positions - length + 1


def _check_batch(lengths: list[int], batch: int) -> None:
    if len(lengths) != batch:
        raise ProtocolError(f"{len(lengths)} prompt lengths for a batch of {batch} prompts")


def prompt_layout(lengths: list[int], total: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Public positions (B, T) and attention mask (B, 1, T, T) of left-padded prompts."""
    if any(n < 1 or n > total for n in lengths):
        raise ProtocolError(f"prompt lengths {lengths} must be in 1..{total}")
    t = torch.arange(total)
    pad = torch.tensor([total - n for n in lengths])[:, None]
    positions = (t[None, :] - pad).clamp(min=0)
    real = t[None, :] >= pad  # (B, T)
    causal = torch.tril(torch.ones(total, total, dtype=torch.bool))
    mask = causal[None, :, :] & real[:, None, :]
    # A padded query row attends at least to itself, so its softmax is defined (its output is never used).
    mask = mask | torch.eye(total, dtype=torch.bool)[None]
    return positions, mask[:, None, :, :]
