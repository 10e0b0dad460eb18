"""The secure MPC-lean model (parties/lean.py) against its float mirror (parties/lean_model.py) on the same weights.

Models are small and randomly initialised (seeded), wide enough that the slots' argmax is not a near-tie; prompts of
different lengths run as one left-padded batch whose padding is random tokens, which must not change anything.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from parties.lean import SecureLean
from parties.lean_model import LeanCommandModel, LeanConfig, layout, length_scale
from protocol.mpc import io
from protocol.mpc.ring import decode
from protocol.mpc.runner import run_local

torch.set_num_threads(1)

TIMEOUT_S = 300.0
LOGIT_REL_BOUND = 1e-4
"""Fixed-point error of the slots' logits relative to the largest |logit| (18 fractional bits: each truncation is
within one ulp, 3.8e-6, and these weights are wide, so the errors grow through the blocks); measured 2e-5."""


def tiny(seed: int = 0, **kw) -> LeanCommandModel:
    cfg = LeanConfig(**{"vocab_size": 40, "n_positions": 32, "n_layer": 2, "n_embd": 32, "n_head": 2, "n_inner": 64,
                        "n_slots": 4, "n_out": 12, **kw})
    torch.manual_seed(seed)
    m = LeanCommandModel(cfg)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0.0, 0.3)
        for blk in m.blocks:
            blk.scale_1.fill_(1.0)
            blk.scale_2.fill_(0.5)
        m.scale_f.fill_(1.0)
    return m.double().eval()


COPY_MAPS = (tuple((20 + t, t) for t in range(12)), tuple((28 + t, t + 1) for t in range(11)))
"""Two copy heads for tiny(): prompt ids 20..31 written as outputs 0..11, and 28..38 as the next output."""


def padded_prompts(lengths: list[int], vocab: int, seed: int) -> tuple[torch.Tensor, list[int]]:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, vocab, (len(lengths), max(lengths)), generator=g), lengths


def plain_logits(model: LeanCommandModel, ids: torch.Tensor, lengths: list[int]) -> torch.Tensor:
    """Each prompt alone, unpadded: padding must not matter to the secure batch."""
    rows = []
    for i, n in enumerate(lengths):
        rows.append(model(ids[i:i + 1, ids.shape[1] - n:], [n])[0])
    return torch.stack(rows)


def secure_run(model: LeanCommandModel, ids: torch.Tensor, lengths: list[int], body):
    state = {k: v.double() for k, v in model.export_state().items()}
    vocab = model.cfg.vocab_size

    def prog(p):
        w = {k: io.share_from_party(p, 0, v, v.shape) for k, v in state.items()}
        onehot = F.one_hot(ids, vocab).to(torch.int64)
        x = io.share_from_party(p, 1, onehot, onehot.shape, frac=0)
        return body(SecureLean(p, model.cfg, w), x, p)

    return run_local(prog, timeout_s=TIMEOUT_S)


def test_length_scale_is_the_quantised_reciprocal():
    lengths = torch.arange(1, 200)
    got = length_scale(lengths)
    assert torch.all((got - 1.0 / lengths).abs() <= 2.0**-13)
    assert float(got[0]) == 1.0 and float(got[3]) == 0.25


def test_layout_counts_only_real_keys():
    positions, mask, inv_len = layout([3, 1], 3, 2)
    assert positions[1].tolist() == [0, 0, 0, 1, 2]
    assert mask[1].sum(-1).tolist() == [1, 1, 1, 2, 3]  # padded queries see themselves only
    assert mask[0].sum(-1).tolist() == [1, 2, 3, 4, 5]
    assert float(inv_len[0, 4]) == pytest.approx(0.2, abs=2**-13)


def test_export_round_trips_the_float_model():
    m = tiny(1)
    ids, lengths = padded_prompts([5, 3], m.cfg.vocab_size, 1)
    before = m(ids, lengths)
    clone = LeanCommandModel(m.cfg).double()
    clone.load_exported({k: v.double() for k, v in m.export_state().items()})
    assert torch.allclose(clone(ids, lengths), before, atol=1e-4)


def logit_error(m: LeanCommandModel, lengths: list[int], seed: int) -> tuple[float, float]:
    """The secure logits' max abs error against the float model on one batch, and the largest |logit|."""
    ids, lengths = padded_prompts(lengths, m.cfg.vocab_size, seed)
    with torch.no_grad():
        want = plain_logits(m, ids, lengths)

    def body(sm, x, p):
        return decode(io.reveal(sm.logits(x, lengths)), sm.frac)

    got = secure_run(m, ids, lengths, body)[0]
    err, top = float((got - want).abs().max()), float(want.abs().max())
    print(f"{m.cfg.attention}/{m.cfg.mlp}: max abs logit error {err:.2e} (|logit| up to {top:.2f})")
    return err, top


@pytest.mark.parametrize("copy_maps", [(), COPY_MAPS], ids=["no-copy", "copy-heads"])
def test_secure_logits_match_the_float_mirror(copy_maps):
    err, top = logit_error(tiny(2, copy_maps=copy_maps, copy_dim=8), [7, 4, 1], 2)
    assert err <= LOGIT_REL_BOUND * top


def test_copy_heads_write_the_pointed_at_token_through_their_map():
    """With constant queries and keys every real prompt position scores copy_dim in every head, so the copy logits
    are copy_dim times the count of each output id over the mapped prompt tokens, and padding adds nothing."""
    m = tiny(7, copy_maps=COPY_MAPS, copy_dim=8)
    ids, lengths = padded_prompts([6], m.cfg.vocab_size, 7)
    ids = torch.cat([torch.full((1, 3), 30), ids], dim=1)  # three padding positions holding a mapped token
    ids[0, 5], ids[0, 7] = 25, 30  # head 0 maps 25 -> 5 and 30 -> 10; head 1 maps 30 -> 3
    with torch.no_grad():
        for lin in (m.copy_q, m.copy_k):
            lin.weight.zero_()
            lin.bias.fill_(1.0)
        got = m(ids, lengths) - m.head(m.scale_f * _slot_out(m, ids, lengths))
    want = torch.zeros(m.cfg.n_out, dtype=torch.float64)
    for tok in ids[0, 3:].tolist():
        for head in COPY_MAPS:
            want[[b for a, b in head if a == tok]] += m.cfg.copy_dim
    assert want[10] >= 8 and want[3] >= 8  # the planted tokens are counted
    assert torch.allclose(got[0], want.expand_as(got[0]))


def _slot_out(m: LeanCommandModel, ids: torch.Tensor, lengths: list[int]) -> torch.Tensor:
    positions, mask, inv_len = layout(lengths, ids.shape[1], m.cfg.n_slots)
    x = m.embed(ids, positions)
    for i, blk in enumerate(m.blocks):
        x = blk(x, mask, inv_len, m.cfg.n_slots if i == len(m.blocks) - 1 else None)
    return x


@pytest.mark.parametrize("copy_maps", [(), COPY_MAPS], ids=["no-copy", "copy-heads"])
def test_secure_tokens_equal_plaintext_argmax_and_rounds_do_not_depend_on_the_prompt(copy_maps):
    m = tiny(3, copy_maps=copy_maps, copy_dim=8)
    ids, lengths = padded_prompts([6, 6], m.cfg.vocab_size, 3)
    other, _ = padded_prompts([6, 6], m.cfg.vocab_size, 33)
    want = plain_logits(m, ids, lengths).argmax(-1)

    def body(sm, x, p):
        before = p.meter.total.rounds
        tokens = io.reveal(sm.generate(x, lengths))
        return tokens, p.meter.total.rounds - before

    results = secure_run(m, ids, lengths, body)
    tokens, rounds = results[0]
    assert torch.equal(tokens, want)
    assert rounds == secure_run(m, other, lengths, body)[0][1]
    print(f"rounds for {m.cfg.n_layer} blocks: {rounds}")


@pytest.mark.parametrize("copy_maps", [(), COPY_MAPS], ids=["no-copy", "copy-heads"])
def test_share_model_splits_a_lean_directory_and_the_parties_rebuild_it(tmp_path, copy_maps):
    from parties import lean_model
    from parties.weights import load_party_shares, read_manifest, share_model
    from protocol.mpc.ring import encode

    m = tiny(4, copy_maps=copy_maps, copy_dim=8).float()
    lean_model.save(m, tmp_path / "model")
    manifest = share_model(tmp_path / "model", tmp_path / "shares")
    assert manifest.config.is_lean and read_manifest(tmp_path / "shares").config.lean_config() == m.cfg
    parts = [load_party_shares(tmp_path / "shares", i)[1] for i in range(3)]
    for name, w in m.export_state().items():
        # party i holds components i and i+1: components 0, 1 (party 0) and 2 (party 1's second) sum to the weight
        total = parts[0][name][0] + parts[0][name][1] + parts[1][name][1]
        assert torch.equal(total, encode(w.double()))


def test_a_lean_model_directory_with_other_weights_is_refused(tmp_path):
    from safetensors.torch import load_file, save_file

    from parties import lean_model
    from parties.weights import WeightError, share_model

    lean_model.save(tiny(5).float(), tmp_path / "model")
    state = load_file(str(tmp_path / "model" / lean_model.WEIGHTS_FILE))
    state["extra"] = torch.zeros(3)
    save_file(state, str(tmp_path / "model" / lean_model.WEIGHTS_FILE))
    with pytest.raises(WeightError, match="do not match"):
        share_model(tmp_path / "model", tmp_path / "shares")


def test_command_benchmark_reports_the_issue_keys_and_matches_plaintext(tmp_path):
    from parties import lean_model
    from parties.bench.command import run_command_benchmark

    lean_model.save(tiny(6).float(), tmp_path / "model")
    report = run_command_benchmark(tmp_path / "model", prompt_len=9, batch=2, parties="inprocess",
                                   json_path=tmp_path / "gpt2.json")
    for key in ("rounds_prefill", "rounds_per_decode_step", "decode_steps", "rounds_per_command",
                "bytes_per_command", "wall_s_per_command", "machine"):
        assert key in report
    assert report["tokens_match_plaintext"]
    assert report["decode_steps"] == 0 and report["rounds_per_command"] == report["rounds_prefill"] > 0
    assert (tmp_path / "gpt2.json").is_file()


def test_relu_attention_then_the_scaled_projection_is_within_its_bound_of_float64():
    """The lean attention on shares: ReLU(q k^T) v, then times the public round(2^K / L) and the projection, whose
    truncation drops the 2^K. Large first-token scores (L = 1, times 2^12) are where folding 1/L into the scores'
    truncation wrapped; here they must not."""
    from parties.lean import _scaled_linear, relu_attention_unscaled
    from parties.lean_model import ATTN_SCALE_BITS
    from protocol.mpc.ring import FRAC_BITS

    g = torch.Generator().manual_seed(9)
    q = torch.randn(2, 3, 5, 16, generator=g, dtype=torch.float64) * 2
    k = torch.randn(2, 3, 7, 16, generator=g, dtype=torch.float64) * 2
    q[:, :, 0], k[:, :, 0] = 60.0, 60.0  # a first position scoring 57,600 against itself: 2^29.8 with 2^12 folded in
    v = torch.randn(2, 3, 7, 4, generator=g, dtype=torch.float64)
    w = torch.randn(12, 6, generator=g, dtype=torch.float64) * 0.01
    bias = torch.randn(6, generator=g, dtype=torch.float64)
    lengths = torch.randint(1, 120, (2, 5), generator=g)
    lengths[:, 0] = 1
    mult = torch.round(2.0**ATTN_SCALE_BITS / lengths).to(torch.int64)
    mask = torch.rand(2, 1, 5, 7, generator=g) > 0.3
    mask[:, :, 0, 0] = True
    ctx = torch.relu(q @ k.transpose(-1, -2)) * mask @ v  # (2, 3, 5, 4)
    ctx = ctx.permute(0, 2, 1, 3).reshape(2, 5, 12) * (mult / 2.0**ATTN_SCALE_BITS)[..., None]
    want = ctx @ w + bias

    def prog(p):
        qs, ks = io.share_from_party(p, 0, q, q.shape), io.share_from_party(p, 1, k, k.shape)
        vs, ws, bs = (io.share_from_party(p, 2, t, t.shape) for t in (v, w, bias))
        out = relu_attention_unscaled(qs, ks, vs, mask).permute(0, 2, 1, 3).reshape(2, 5, 12)
        return decode(io.reveal(_scaled_linear(out, mult, ws, bs)), FRAC_BITS)

    got = run_local(prog)[0]
    assert float(want.abs().max()) > 50  # the large first-token score is in the result
    # each product's truncation is within an ulp; the encodings (half an ulp per entry of q, k, v and w) dominate:
    # |q| + |k| half-ulps on a score, carried through v; half an ulp of v times the row's ReLU weights; half an ulp of
    # w times the scaled context
    ulp = 2.0**-FRAC_BITS
    weights = torch.relu(q @ k.transpose(-1, -2)) * mask
    score_err = 0.5 * ulp * float((q.abs().sum(-1, keepdim=True) + k.abs().sum(-1)[..., None, :]).max()) + ulp
    ctx_err = score_err * float(v.abs().sum(-2).max()) + 0.5 * ulp * float(weights.sum(-1).max()) + ulp
    bound = ctx_err * float(w.abs().sum(0).max()) + 0.5 * ulp * float(ctx.abs().sum(-1).max()) + 4 * ulp
    assert bound < 1e-3 * float(want.abs().max())  # tight enough to matter: a wrap is off by about 2^46 ulps
    assert float((got - want).abs().max()) <= bound
