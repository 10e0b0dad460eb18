"""The GPT-2 forward that the secure runtime actually computes, in floating point, for training.

The parties evaluate GELU and softmax with the engine's approximations (protocol.mpc.approx:
GELU `accurate` = x/2 + P(x^2) on +-GELU_BOUND and relu outside; exp = p(x/2^k)^(2^k),
exactly 0 below EXP_CLAMP).  A model trained with exact functions and served with these
drifts a little; one trained *through* them does not, so its plaintext run with
`install(model)` predicts what the secure run says.  The functions here are the
protocol.mpc.approx mirrors made safe for autograd (no inf/nan in a branch that torch.where
discards, which would poison the gradient).
"""

from __future__ import annotations

import torch
from torch import nn

from protocol.mpc import approx

ATTENTION_NAME = "privswarm_mpc"  # the name registered with transformers' attention interface


def _horner(t: torch.Tensor, coefs: tuple[float, ...]) -> torch.Tensor:
    """sum_k coefs[k] t^k, evaluated in Horner form (fewer full-size temporaries than powers)."""
    acc = torch.full_like(t, coefs[-1])
    for c in reversed(coefs[:-1]):
        acc = torch.addcmul(torch.full_like(t, c), acc, t)
    return acc


def gelu_accurate(x: torch.Tensor) -> torch.Tensor:
    """The engine's `accurate` GELU (protocol.mpc.approx.gelu_plain), differentiable everywhere but the bounds."""
    inside = x.clamp(-approx.GELU_BOUND, approx.GELU_BOUND)
    core = 0.5 * inside + _horner(inside * inside, approx.GELU_EVEN_COEFS)
    return torch.where(x > approx.GELU_BOUND, x, torch.where(x < -approx.GELU_BOUND, torch.zeros_like(x), core))


def exp_secure(z: torch.Tensor) -> torch.Tensor:
    """The engine's exp for z <= 0 (protocol.mpc.approx.exp_plain), with the polynomial kept finite."""
    safe = z.clamp(min=approx.EXP_CLAMP)
    y = safe / 2.0**approx.EXP_HALVINGS
    r = _horner(y, approx.EXP_COEFS)
    for _ in range(approx.EXP_HALVINGS):
        r = r * r
    return torch.where(z < approx.EXP_CLAMP, torch.zeros_like(z), r)


def softmax_secure(scores: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """max-stabilised softmax with the engine's exp; `keep` (bool, broadcastable) marks attended keys."""
    x = scores.masked_fill(~keep, -1e4)  # the secure runtime's masked value (parties/gpt2.py)
    z = x - x.amax(dim=-1, keepdim=True).detach()  # the max only shifts; no gradient needed through it
    e = exp_secure(z) * keep
    return e / e.sum(dim=-1, keepdim=True)


_KERNELS = {"gelu": gelu_accurate, "softmax": softmax_secure}


def compile_kernels() -> None:
    """Fuse the elementwise chains with torch.compile (training: ~1.7x faster steps measured on
    this 2-core CPU, 1107 -> 652 ms for a 32 x 100 batch; costs minutes of compilation once)."""
    _KERNELS["gelu"] = torch.compile(gelu_accurate, dynamic=True)
    _KERNELS["softmax"] = torch.compile(softmax_secure, dynamic=True)


class GeluAccurate(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _KERNELS["gelu"](x)


def _keep_mask(attention_mask: torch.Tensor | None, q_len: int, k_len: int, device) -> torch.Tensor:
    """A boolean attend-mask from whatever transformers passes (bool, additive float, or none = causal)."""
    if attention_mask is None:
        causal = torch.ones(q_len, k_len, dtype=torch.bool, device=device).tril(k_len - q_len)
        return causal[None, None]
    if attention_mask.dtype == torch.bool:
        return attention_mask
    return attention_mask > torch.finfo(attention_mask.dtype).min / 2


def secure_attention_forward(module, query, key, value, attention_mask, scaling=None, dropout=0.0, **kwargs):
    """transformers attention-interface function: eager attention with the secure softmax."""
    if scaling is None:
        scaling = query.size(-1) ** -0.5
    scores = torch.matmul(query, key.transpose(-1, -2)) * scaling
    keep = _keep_mask(attention_mask, query.shape[-2], key.shape[-2], query.device)
    weights = _KERNELS["softmax"](scores, keep).to(value.dtype)
    weights = nn.functional.dropout(weights, p=dropout, training=module.training)
    return torch.matmul(weights, value).transpose(1, 2), weights


def register() -> None:
    from transformers import AttentionInterface

    AttentionInterface.register(ATTENTION_NAME, secure_attention_forward)


def install(model) -> None:
    """Make a transformers GPT2LMHeadModel compute what the secure runtime computes (in float)."""
    register()
    for block in model.transformer.h:
        block.mlp.act = GeluAccurate()
    model.config._attn_implementation = ATTENTION_NAME
    model.set_attn_implementation(ATTENTION_NAME) if hasattr(model, "set_attn_implementation") else None


def uninstall(model) -> None:
    """Back to exact functions (GPT-2's tanh GELU, exact softmax)."""
    from transformers.activations import ACT2FN

    for block in model.transformer.h:
        block.mlp.act = ACT2FN[model.config.activation_function]
    model.config._attn_implementation = "eager"
    model.set_attn_implementation("eager") if hasattr(model, "set_attn_implementation") else None


__all__ = ["install", "uninstall", "compile_kernels", "gelu_accurate", "exp_secure", "softmax_secure"]
