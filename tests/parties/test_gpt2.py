"""Correctness of the secure GPT-2 (parties/gpt2.py) against plaintext Hugging Face
transformers on the same weights.

Models are small GPT-2s with transformers' own (seeded) random initialisation;
HF's reference runs in float64, each prompt on its own without padding and with
no KV cache, while the secure model runs every prompt of a test as one batch of
left-padded prompts (the padding is random tokens, so it must be masked out).

The secure logits carry approximation error (up to ~0.016 measured), so tests
demanding identical tokens use prompts whose HF greedy continuation has a top-1
minus top-2 logit margin of at least MARGIN at every step (6x that error); the
statistical test (200 prompts) takes random prompts as they come.  Run with -s to
see the measured errors and agreement figures.
"""

from __future__ import annotations

import time

import pytest
import torch
import torch.nn.functional as F
from transformers import GPT2Config, GPT2LMHeadModel

from parties.gpt2 import GPT2Shape, SecureGPT2, prompt_layout
from protocol.mpc import approx, compare, io
from protocol.mpc.errors import ProtocolError
from protocol.mpc.ring import decode
from protocol.mpc.runner import run_local
from protocol.mpc.shares import AShare, cat

torch.set_num_threads(1)

LOGIT_ABS_BOUND = 0.05  # measured max abs error 0.0065-0.016 over the configs below
LOGIT_REL_BOUND = 0.05  # the same error relative to the largest |logit| (measured 0.0023-0.016)
MARGIN = 0.1  # top-1 minus top-2 HF logit at every greedy step, for exact-token tests
TIMEOUT_S = 300.0
WIDE_INIT = 0.2
"""initializer_range of the generation tests' models.  With transformers' default (0.02)
86% of greedy continuations repeat one token, which would hide a wrong cache or
position; at 0.2 a 6-token continuation has ~4.8 distinct tokens."""


# -- models and prompts -------------------------------------------------------------
def hf_model(n_layer, n_embd, n_head, vocab, n_positions, tied=True, seed=0, **kw) -> GPT2LMHeadModel:
    """A GPT-2 with transformers' random init, seeded; float64, eval mode."""
    cfg = GPT2Config(n_layer=n_layer, n_embd=n_embd, n_head=n_head, vocab_size=vocab, n_positions=n_positions,
                     activation_function="gelu_new", tie_word_embeddings=tied, bos_token_id=0, eos_token_id=0,
                     **kw)
    torch.manual_seed(seed)
    return GPT2LMHeadModel(cfg).eval().double()


def weights_of(model: GPT2LMHeadModel) -> dict[str, torch.Tensor]:
    """The state dict in float64, without HF's causal-mask buffers."""
    return {k: v.detach().clone().double() for k, v in model.state_dict().items()
            if not k.endswith(".attn.bias") and not k.endswith(".attn.masked_bias")}


def left_pad(prompts: list[torch.Tensor], total: int, vocab: int, gen: torch.Generator) -> torch.Tensor:
    """(B, total) ids: each prompt right-aligned after random padding tokens."""
    out = torch.randint(0, vocab, (len(prompts), total), generator=gen)
    for i, p in enumerate(prompts):
        out[i, total - len(p):] = p
    return out


@torch.no_grad()
def hf_greedy(model, prompts: list[torch.Tensor], steps: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Per prompt, unpadded, no cache: greedy tokens (steps,) and top-1 minus top-2 margins (steps,).
    Prompts of equal length run together (still no padding)."""
    toks: list[torch.Tensor | None] = [None] * len(prompts)
    margins: list[torch.Tensor | None] = [None] * len(prompts)
    by_len: dict[int, list[int]] = {}
    for i, p in enumerate(prompts):
        by_len.setdefault(len(p), []).append(i)
    for idx in by_len.values():
        out = torch.stack([prompts[i] for i in idx])
        got, gaps = [], []
        for _ in range(steps):
            logits = model(out, use_cache=False).logits[:, -1]
            top = logits.topk(2, dim=-1).values
            nxt = logits.argmax(-1, keepdim=True)
            got.append(nxt[:, 0])
            gaps.append(top[:, 0] - top[:, 1])
            out = torch.cat([out, nxt], 1)
        for j, i in enumerate(idx):
            toks[i] = torch.stack(got, 1)[j]
            margins[i] = torch.stack(gaps, 1)[j]
    return toks, margins


def safe_prompts(model, count, lengths, steps, vocab, gen, tries=400):
    """`count` random prompts (lengths cycling through `lengths`) whose HF greedy margins are all >= MARGIN."""
    chosen, toks = [], []
    for _ in range(tries):
        p = torch.randint(0, vocab, (lengths[len(chosen) % len(lengths)],), generator=gen)
        t, m = hf_greedy(model, [p], steps)
        if float(m[0].min()) >= MARGIN:
            chosen.append(p)
            toks.append(t[0])
            if len(chosen) == count:
                return chosen, toks
    raise AssertionError(f"only {len(chosen)} of {count} prompts with margin {MARGIN} in {tries} tries")


def secure(model, padded: torch.Tensor, body, public: bool = False, **model_kw):
    """Run body(secure_model, shared_onehot_prompts) at the three parties; party 0's result.

    Weights are shared by party 0 (or passed as public float64 tensors), the one-hot
    prompts (B, T, V) at frac 0 by party 1."""
    sd = weights_of(model)
    shape = GPT2Shape.from_hf(model.config)
    vocab = model.config.vocab_size

    def prog(p):
        w = sd if public else {k: io.share_from_party(p, 0, v, v.shape) for k, v in sd.items()}
        onehot = F.one_hot(padded, vocab).to(torch.int64)
        x = io.share_from_party(p, 1, onehot, onehot.shape, frac=0)
        return body(SecureGPT2(p, shape, w, **model_kw), x)

    return run_local(prog, timeout_s=TIMEOUT_S)[0]


def reveal_real(x) -> torch.Tensor:
    return decode(io.reveal(x), x.frac)


def reveal_ids(x) -> torch.Tensor:
    assert x.frac == 0
    return io.reveal(x)


# -- 1. logits ---------------------------------------------------------------------
CONFIGS = [  # (n_layer, n_embd, n_head, vocab, n_positions, padded prompt length T)
    (1, 32, 2, 64, 32, 32),
    (2, 64, 4, 128, 64, 16),
    (3, 48, 3, 100, 40, 14),
]


def test_hf_default_activation_is_gelu_new():
    # The configs here name it explicitly; make sure that is what HF GPT-2 uses by default.
    assert GPT2Config().activation_function == "gelu_new"
    assert GPT2Config().layer_norm_epsilon == approx.LAYERNORM_EPS


@pytest.mark.parametrize("init", [0.02, WIDE_INIT], ids=["init0.02", f"init{WIDE_INIT}"])
@pytest.mark.parametrize("tied", [True, False], ids=["tied", "untied"])
@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: "L{}-d{}-h{}-V{}-P{}".format(*c[:5]))
def test_logits_match_hf(config, tied, init):
    n_layer, n_embd, n_head, vocab, n_pos, total = config
    seed = 4 * CONFIGS.index(config) + 2 * int(tied) + int(init == WIDE_INIT)
    model = hf_model(n_layer, n_embd, n_head, vocab, n_pos, tied=tied, seed=seed, initializer_range=init)
    sd = weights_of(model)
    if tied:
        assert torch.equal(sd.get("lm_head.weight", sd["transformer.wte.weight"]), sd["transformer.wte.weight"])
    else:  # the test would not tell a wrong head from the right one otherwise
        assert (sd["lm_head.weight"] - sd["transformer.wte.weight"]).abs().max() > 0.01
    gen = torch.Generator().manual_seed(seed)
    lengths = [total, 1, total - 1, total // 2, 3, total]
    prompts = [torch.randint(0, vocab, (n,), generator=gen) for n in lengths]
    padded = left_pad(prompts, total, vocab, gen)

    logits = secure(model, padded, lambda m, x: reveal_real(m.forward_logits(x, lengths)))
    assert logits.shape == (len(lengths), total, vocab)

    err, scale, err32 = 0.0, 0.0, 0.0
    model32 = hf_model(n_layer, n_embd, n_head, vocab, n_pos, tied=tied, seed=seed, initializer_range=init).float()
    with torch.no_grad():
        for i, p in enumerate(prompts):
            ref = model(p[None], use_cache=False).logits[0]
            ref32 = model32(p[None], use_cache=False).logits[0].double()
            got = logits[i, total - len(p):]  # the real positions; padded rows are never used
            err = max(err, float((got - ref).abs().max()))
            err32 = max(err32, float((ref32 - ref).abs().max()))
            scale = max(scale, float(ref.abs().max()))
    print(f"\nconfig {config[:5]} tied={tied} init={init}: secure max abs logit error {err:.4g} "
          f"(relative {err / scale:.3g}, max |logit| {scale:.3g}; HF float32 vs float64 {err32:.2g})")
    assert err <= LOGIT_ABS_BOUND
    assert err <= LOGIT_REL_BOUND * scale


# -- 2. batched greedy generation --------------------------------------------------
SMALL = (2, 64, 4, 128, 64)


def test_greedy_generation_batch_of_200_left_padded():
    model = hf_model(*SMALL, seed=1, initializer_range=WIDE_INIT)
    vocab, steps, total = SMALL[3], 6, 12
    gen = torch.Generator().manual_seed(2)
    lengths = [int(n) for n in torch.randint(4, total + 1, (200,), generator=gen)]
    lengths[:2] = [4, total]
    prompts = [torch.randint(0, vocab, (n,), generator=gen) for n in lengths]
    padded = left_pad(prompts, total, vocab, gen)

    t0 = time.perf_counter()
    got = secure(model, padded, lambda m, x: reveal_ids(m.generate(x, lengths, steps)))
    secs = time.perf_counter() - t0
    ref, margins = hf_greedy(model, prompts, steps)
    ref = torch.stack(ref)
    assert got.shape == (200, steps)

    same = got == ref
    seq_ok = float(same.all(1).double().mean())
    tok_ok = float(same.double().mean())  # position by position (a divergence costs the rest)
    with torch.no_grad():  # each secure token against HF's greedy choice after the same (secure) prefix
        chose = torch.stack([model(torch.cat([p, got[i, :-1]])[None], use_cache=False).logits[0, len(p) - 1:]
                             .argmax(-1) for i, p in enumerate(prompts)])
    decision_ok = float((chose == got).double().mean())
    # Where a sequence first departs from HF, HF's own top-2 margin must be within twice the logit error bound.
    first = [(i, int((~same[i]).nonzero()[0])) for i in range(len(prompts)) if not same[i].all()]
    gaps = [float(margins[i][j]) for i, j in first]
    print(f"\nB=200, lengths 4..{total}, {steps} new tokens ({secs:.1f} s secure): {seq_ok:.1%} sequences identical, "
          f"{tok_ok:.2%} tokens agree by position, {decision_ok:.2%} of secure tokens are HF's greedy choice "
          f"for the same prefix; HF margins where sequences depart: {[round(g, 4) for g in gaps]}")
    assert seq_ok >= 0.95
    assert decision_ok >= 0.99
    assert tok_ok >= 0.97
    assert all(g <= 2 * LOGIT_ABS_BOUND for g in gaps)


# -- 3. KV cache -------------------------------------------------------------------
def test_kv_cache_matches_full_recompute():
    model = hf_model(*SMALL, seed=3, initializer_range=WIDE_INIT)
    vocab, steps, total = SMALL[3], 5, 9
    gen = torch.Generator().manual_seed(4)
    prompts, hf_toks = safe_prompts(model, 4, [total, 3, 6, 5], steps, vocab, gen)
    lengths = [len(p) for p in prompts]
    padded = left_pad(prompts, total, vocab, gen)

    def body(m, x):
        cached = m.generate(x, lengths, steps)
        cur, lens, picked = x, list(lengths), []
        for _ in range(steps):  # no cache: the whole (growing) prompt again each step
            onehot = compare.argmax(m.forward_logits(cur, lens)[:, -1:, :], dim=-1)
            picked.append(onehot)
            cur, lens = cat([cur, onehot], dim=1), [n + 1 for n in lens]
        return reveal_ids(cached), reveal_ids(cat(picked, dim=1))

    cached, onehots = secure(model, padded, body)
    assert torch.equal(onehots.sum(-1), torch.ones(len(prompts), steps, dtype=onehots.dtype))
    recomputed = onehots.argmax(-1)
    print(f"\ncached {cached.tolist()}\nrecomputed {recomputed.tolist()}")
    assert torch.equal(cached, recomputed)
    assert torch.equal(cached, torch.stack(hf_toks))


def test_weight_limbs_are_made_once_per_model_and_give_hf_tokens(monkeypatch):
    """With the daemon's model-wide limb cache, every matrix used as a right operand (and the transposed head)
    brings its limbs into a second session's SecureGPT2 without making them again, and the tokens are HF's
    (the kernels used where the native one is not built: protocol.mpc.native)."""
    from parties.gpt2 import HEAD_T, RIGHT_OPERANDS
    from protocol.mpc import native

    monkeypatch.setattr(native, "library", lambda: None)

    model = hf_model(*SMALL, seed=3, initializer_range=WIDE_INIT)
    vocab, steps, total = SMALL[3], 4, 9
    gen = torch.Generator().manual_seed(5)
    prompts, hf_toks = safe_prompts(model, 2, [total, 5], steps, vocab, gen)
    lengths = [len(p) for p in prompts]
    padded = left_pad(prompts, total, vocab, gen)

    def body(m, x):
        cache = m.limb_cache
        first = m.generate(x, lengths, steps)
        made = cache.nbytes
        again = SecureGPT2(m.party, m.shape, {k: AShare(m.party, w.a, w.b, w.frac) for k, w in m.weights.items()},
                           limb_cache=cache)
        second = again.generate(x, lengths, steps)
        with_limbs = sorted(k for k, w in again.weights.items() if w.right_limbs is not None)
        return (reveal_ids(first), reveal_ids(second), made, cache.nbytes, with_limbs,
                again._wte_t.right_limbs is not None, cache._entries[HEAD_T][2] is again._wte_t.right_limbs)

    first, second, made, after, with_limbs, head_has, head_same = secure(model, padded, body)  # own cache each
    assert with_limbs == sorted(k for k in weights_of(model) if k.endswith(RIGHT_OPERANDS))
    assert len(with_limbs) == 4 * SMALL[0] + 1
    assert head_has and head_same and made == after > 0
    assert torch.equal(first, torch.stack(hf_toks)) and torch.equal(second, first)


# -- 4. public weights --------------------------------------------------------------
def test_public_weights_match_hf():
    model = hf_model(*SMALL, seed=5, initializer_range=WIDE_INIT)
    vocab, steps, total = SMALL[3], 5, 8
    gen = torch.Generator().manual_seed(6)
    prompts, hf_toks = safe_prompts(model, 3, [total, 4, 6], steps, vocab, gen)
    lengths = [len(p) for p in prompts]
    padded = left_pad(prompts, total, vocab, gen)
    positions, _ = prompt_layout(lengths, total)

    def body(m, x):
        assert not any(isinstance(w, AShare) for w in m.weights.values())
        return (reveal_real(m.embed(x, positions)), reveal_real(m.forward_logits(x, lengths)),
                reveal_ids(m.generate(x, lengths, steps)))

    emb, logits, toks = secure(model, padded, body, public=True)
    with torch.no_grad():
        ref_emb = model.transformer.wte(padded) + model.transformer.wpe(positions)
        emb_err = float((emb - ref_emb).abs().max())
        logit_err = max(float((logits[i, total - len(p):] - model(p[None]).logits[0]).abs().max())
                        for i, p in enumerate(prompts))
    print(f"\npublic weights: embedding error {emb_err:.3g}, logit error {logit_err:.3g}, "
          f"tokens {toks.tolist()} vs HF {torch.stack(hf_toks).tolist()}")
    assert emb_err <= 1e-3
    assert logit_err <= LOGIT_ABS_BOUND
    assert torch.equal(toks, torch.stack(hf_toks))


# -- 5. GELU variant ----------------------------------------------------------------
class _PlainGelu(torch.nn.Module):
    def __init__(self, variant: str) -> None:
        super().__init__()
        self.variant = variant

    def forward(self, x):
        return approx.gelu_plain(x, self.variant)


def test_gelu_variants():
    assert approx.DEFAULT_GELU == "accurate"
    model = hf_model(*SMALL, seed=7)
    vocab, total = SMALL[3], 8
    gen = torch.Generator().manual_seed(8)
    lengths = [total, 5]
    prompts = [torch.randint(0, vocab, (n,), generator=gen) for n in lengths]
    padded = left_pad(prompts, total, vocab, gen)

    def body(m, x):
        assert m.gelu == "accurate"  # the default
        paper = SecureGPT2(m.party, m.shape, m.weights, gelu="paper")
        return reveal_real(m.forward_logits(x, lengths)), reveal_real(paper.forward_logits(x, lengths))

    accurate, paper = secure(model, padded, body)
    # Plaintext mirror of the `paper` variant: HF with its GELU replaced by the piecewise-linear one.
    mirror = hf_model(*SMALL, seed=7)
    for block in mirror.transformer.h:
        block.mlp.act = _PlainGelu("paper")
    err_acc = err_paper = diff = 0.0
    with torch.no_grad():
        for i, p in enumerate(prompts):
            real = slice(total - len(p), None)
            err_acc = max(err_acc, float((accurate[i, real] - model(p[None]).logits[0]).abs().max()))
            err_paper = max(err_paper, float((paper[i, real] - mirror(p[None]).logits[0]).abs().max()))
            diff = max(diff, float((paper[i, real] - accurate[i, real]).abs().max()))
    print(f"\naccurate vs HF {err_acc:.3g}; paper vs its plaintext mirror {err_paper:.3g}; "
          f"paper vs accurate {diff:.3g}")
    assert err_acc <= LOGIT_ABS_BOUND
    assert err_paper <= LOGIT_ABS_BOUND
    assert diff >= 5 * max(err_acc, err_paper)


# -- 6. errors ----------------------------------------------------------------------
def _run_tiny(body, n_positions=16, batch=2, total=10):
    model = hf_model(1, 16, 2, 32, n_positions, seed=9)
    gen = torch.Generator().manual_seed(10)
    padded = torch.randint(0, 32, (batch, total), generator=gen)
    return secure(model, padded, body)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda m, x: m.generate(x, [10, 10], 8), "exceeds 16 positions"),  # 10 + 8 - 1 = 17 > 16
        (lambda m, x: m.generate(x, [10, 4], 0), "at least 1"),
        (lambda m, x: m.generate(x, [10, 4], -3), "at least 1"),
        (lambda m, x: m.generate(x, [10, 0], 2), "must be in 1..10"),
        (lambda m, x: m.generate(x, [11, 4], 2), "must be in 1..10"),
        (lambda m, x: m.forward_logits(x, [10, -1]), "must be in 1..10"),
        (lambda m, x: m.forward_logits(x, [10, 11]), "must be in 1..10"),
    ],
    ids=["too-long", "zero-new", "negative-new", "zero-length", "length>T", "fwd-negative", "fwd-length>T"],
)
def test_bad_requests_raise_protocol_error(call, message):
    with pytest.raises(ProtocolError, match=message.replace(".", r"\.")):
        _run_tiny(call)


@pytest.mark.parametrize("lengths", [[4], [10, 10, 10]], ids=["too-few", "too-many"])
@pytest.mark.parametrize("method", ["generate", "forward_logits"])
def test_lengths_must_match_batch(method, lengths):
    """One length per prompt (B = 2 here): a list of another size must be refused, not broadcast."""
    def call(m, x):
        if method == "generate":
            return reveal_ids(m.generate(x, lengths, 2))
        return reveal_real(m.forward_logits(x, lengths))

    with pytest.raises(ProtocolError, match="length"):
        _run_tiny(call)


def test_generation_may_reach_the_last_position():
    """The limit is exact: prompt 10 + 7 new tokens feeds positions 0..15 of 16, and matches HF."""
    model = hf_model(1, 32, 2, 64, 16, seed=11, initializer_range=WIDE_INIT)
    gen = torch.Generator().manual_seed(12)
    prompts, hf_toks = safe_prompts(model, 2, [10, 7], 7, 64, gen)
    lengths = [len(p) for p in prompts]
    padded = left_pad(prompts, 10, 64, gen)
    toks = secure(model, padded, lambda m, x: reveal_ids(m.generate(x, lengths, 7)))
    assert torch.equal(toks, torch.stack(hf_toks))


def test_rows_keep_their_own_position_budget():
    """A short prompt batched with a long one is not cut at the long one's budget (usable_steps)."""
    from parties.gpt2 import usable_steps

    model = hf_model(1, 32, 2, 64, 16, seed=21, initializer_range=WIDE_INIT)
    gen = torch.Generator().manual_seed(22)
    (long_p,), (long_t,) = safe_prompts(model, 1, [14], usable_steps(14, 16), 64, gen)
    (short_p,), (short_t,) = safe_prompts(model, 1, [5], 10, 64, gen)
    padded = left_pad([long_p, short_p], 14, 64, gen)
    toks = secure(model, padded, lambda m, x: reveal_ids(m.generate(x, [14, 5], 10)))
    assert torch.equal(toks[1], short_t)  # all 10 tokens, past the long row's 3
    assert torch.equal(toks[0, :usable_steps(14, 16)], long_t)


# -- 7. stop at eos -----------------------------------------------------------------
def test_stop_at_eos():
    model = hf_model(*SMALL, seed=13, initializer_range=WIDE_INIT)
    vocab, steps, total = SMALL[3], 8, 7
    gen = torch.Generator().manual_seed(14)
    # A prompt whose continuation has a token first appearing at step 2, to serve as eos.
    for _ in range(50):
        (p0,), (t0,) = safe_prompts(model, 1, [total], steps, vocab, gen)
        if int(t0[2]) not in t0[:2].tolist():
            break
    else:
        raise AssertionError("no prompt with a fresh token at step 2")
    eos = int(t0[2])
    # A second prompt that never produces eos in `steps` tokens (its batch cannot stop early).
    for _ in range(50):
        (p1,), (t1,) = safe_prompts(model, 1, [5], steps, vocab, gen)
        if eos not in t1.tolist():
            break
    else:
        raise AssertionError("no prompt avoiding eos")
    padded = left_pad([p0, p1], total, vocab, gen)

    def body(m, x):
        stopped = m.generate(x[:1], [total], steps, eos_id=eos, stop_at_eos=True)
        no_stop = m.generate(x[:1], [total], steps, eos_id=eos)  # eos given, but not stop_at_eos
        batch = m.generate(x, [total, 5], steps, eos_id=eos, stop_at_eos=True)
        return reveal_ids(stopped), reveal_ids(no_stop), reveal_ids(batch)

    stopped, no_stop, batch = secure(model, padded, body)
    print(f"\neos {eos}: HF {t0.tolist()}; stopped {stopped.tolist()}; without stop {no_stop.tolist()}; "
          f"batch with a non-stopping prompt {batch.tolist()}")
    assert stopped.shape == (1, 3)  # the step that produced eos is the last
    assert torch.equal(stopped[0], t0[:3])
    assert torch.equal(no_stop[0], t0)
    assert batch.shape == (2, steps)
    assert torch.equal(batch, torch.stack([t0, t1]))
