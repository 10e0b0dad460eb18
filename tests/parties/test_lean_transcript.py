"""What a party sees does not depend on the command: the shipped lean command model, a Land caption against a move
caption of the same token length, gives every party the same transcript.

The transcript is every frame each party receives on each of its links, in order: op label, dtype, shape and byte
count (the
header fields of protocol.mpc.framing, payloads aside, which are uniformly random shares), and the rounds of each
party's meter. A decode that stopped at the end token would differ here at once (Land is 2 of the encoding's tokens,
a move 10), as would a data-dependent reveal. The payloads' independence from the secret is the statistical view test
(tests/protocol/test_privacy.py) on the primitives the model is built from.
"""

from __future__ import annotations

import pytest
import torch

from command_model import DEFAULT_MODEL_DIR, lean
from command_model.generate import lean_prompts, load_model
from parties.lean import SecureLean
from parties.weights import public_weights
from protocol.mpc import framing, io
from protocol.mpc.runner import run_local
from protocol.mpc.transport import InMemoryHub
from scenarios.dataset.generator import generate
from uav_node.language.codec import END_ID, decode_text

pytestmark = pytest.mark.timeout(600)


def _pair():
    """A Land caption and a MoveTo caption (by the expert) whose prompts have the same length, and the model's
    commands for them."""
    model, tok = load_model(DEFAULT_MODEL_DIR)
    rows = generate(600, seed=11)
    by_kind: dict[str, dict[int, tuple[str, list[int]]]] = {"Land": {}, "Move to": {}}
    for r in rows:
        kind = "Land" if r["command"].startswith("Land") else "Move to" if r["command"].startswith("Move to") else None
        if kind is None:
            continue
        (ids,) = lean_prompts(model, tok, [r["caption"]])
        by_kind[kind].setdefault(len(ids), (r["caption"], ids))
    common = sorted(set(by_kind["Land"]) & set(by_kind["Move to"]))
    assert common, "no Land and Move to captions of the same token length in the sample"
    n = common[0]
    return model, by_kind["Land"][n][1], by_kind["Move to"][n][1]


def _transcript(model, weights, ids: list[int]):
    hub = InMemoryHub()
    frames: list[tuple[int, int, tuple]] = []

    def tap(frm, to, frame):
        h = framing.HEADER.unpack_from(frame, 0)
        label = h[9].rstrip(b"\0").decode()
        frames.append((frm, to, (label, h[2], tuple(h[10:10 + h[3]]), len(frame))))

    hub.taps.append(tap)

    def prog(p):
        torch.set_num_threads(1)
        shared = {k: io.share_from_party(p, 0, v, v.shape) for k, v in weights.items()}
        onehot = torch.nn.functional.one_hot(torch.tensor([ids]), model.cfg.vocab_size).to(torch.int64)
        prompt = io.share_from_party(p, 1, onehot, onehot.shape, frac=0)
        before = p.meter.total.rounds
        tokens = SecureLean(p, model.cfg, shared).generate(prompt, [len(ids)])
        rounds = p.meter.total.rounds - before
        return rounds, io.reveal(tokens)[0].tolist()  # revealed after the transcript's last command frame

    results = run_local(prog, hub=hub, timeout_s=600)
    # per link (sender -> receiver) in order: how the two links of a party interleave is thread timing
    views = {party: {frm: [f for s, to, f in frames if to == party and s == frm] for frm in range(3)}
             for party in range(3)}
    return views, [r[0] for r in results], results[0][1]


@pytest.mark.parametrize("copy_maps", [(), (tuple((30 + t, t) for t in range(20)),)], ids=["no-copy", "copy-head"])
def test_two_prompts_of_one_length_give_every_party_the_same_transcript(copy_maps):
    """Any lean model: the transcript depends on the prompt's length only, whatever the tokens say (a copy head
    included: the prompt ids it maps are secret, its map is public)."""
    from parties import lean_model

    cfg = lean_model.LeanConfig(vocab_size=50, n_positions=40, n_layer=2, n_embd=32, n_head=2, n_inner=64,
                                n_slots=6, n_out=20, copy_maps=copy_maps, copy_dim=8)
    torch.manual_seed(1)
    model = lean_model.LeanCommandModel(cfg)
    with torch.no_grad():  # wide weights, the prompt's embeddings dominant: the output follows the prompt
        for p in model.parameters():
            p.normal_(0.0, 1.0)
        model.head.bias.zero_()
        model.slots.mul_(0.1)
        model.wte.weight.mul_(3.0)
    weights = {k: v.double() for k, v in model.export_state().items()}
    g = torch.Generator().manual_seed(2)
    a = torch.randint(0, 50, (11,), generator=g).tolist()
    want = model.predict(torch.tensor([a]), [11])
    # another output, from the first slot on (the command's kind in a real model), for a prompt of the same length
    b = next(c for c in (torch.randint(0, 50, (11,), generator=g).tolist() for _ in range(200))
             if int(model.predict(torch.tensor([c]), [11])[0, 0]) != int(want[0, 0]))
    view_a, rounds_a, tokens_a = _transcript(model, weights, a)
    view_b, rounds_b, tokens_b = _transcript(model, weights, b)
    assert tokens_a != tokens_b and rounds_a == rounds_b
    for party in range(3):
        assert view_a[party] == view_b[party], f"party {party} sees a different transcript"


@pytest.mark.skipif(not lean.is_lean_dir(DEFAULT_MODEL_DIR), reason="the shipped model is a GPT-2, not lean")
def test_land_and_move_give_every_party_the_same_transcript():
    model, land, move = _pair()
    weights = public_weights(DEFAULT_MODEL_DIR)
    view_land, rounds_land, tokens_land = _transcript(model, weights, land)
    view_move, rounds_move, tokens_move = _transcript(model, weights, move)
    # the two commands differ in kind and in length (tokens before the end token)
    assert decode_text(tokens_land).startswith("Land") and decode_text(tokens_move).startswith("Move to")
    assert tokens_land.index(END_ID) != tokens_move.index(END_ID)
    assert rounds_land == rounds_move
    for party in range(3):
        assert view_land[party] == view_move[party], f"party {party} sees a different transcript"


def test_a_gpt2_without_the_end_token_stop_gives_the_same_transcript_for_any_prompt():
    """The shipped GPT-2's deployed path (all max_new_tokens steps, no eos_id): the transcript is the prompt
    length's; with the stop it would not be (the test checks that the stop is caught)."""
    from transformers import GPT2Config, GPT2LMHeadModel

    from parties.gpt2 import GPT2Shape, SecureGPT2

    torch.manual_seed(4)
    hf = GPT2LMHeadModel(GPT2Config(n_layer=1, n_embd=32, n_head=2, vocab_size=40, n_positions=32,
                                    initializer_range=0.2)).eval()
    weights = {k: v.detach().double() for k, v in hf.state_dict().items() if not k.endswith((".attn.bias",
                                                                                            ".attn.masked_bias"))}
    shape = GPT2Shape.from_hf(hf.config)

    def run(ids: list[int], eos: int | None):
        hub = InMemoryHub()
        frames: list[tuple[int, int, tuple]] = []
        hub.taps.append(lambda frm, to, frame: frames.append((frm, to, _header(frame))))

        def prog(p):
            torch.set_num_threads(1)
            shared = {k: io.share_from_party(p, 0, v, v.shape) for k, v in weights.items()}
            onehot = torch.nn.functional.one_hot(torch.tensor([ids]), 40).to(torch.int64)
            x = io.share_from_party(p, 1, onehot, onehot.shape, frac=0)
            out = SecureGPT2(p, shape, shared).generate(x, [len(ids)], 5, eos_id=eos, stop_at_eos=eos is not None)
            return io.reveal(out)[0].tolist()

        tokens = run_local(prog, hub=hub, timeout_s=600)[0]
        return {to: {frm: [f for s, t, f in frames if t == to and s == frm] for frm in range(3)} for to in range(3)}, \
            tokens

    a, b = [3, 9, 27, 1, 5], [30, 2, 2, 17, 8]
    view_a, tokens_a = run(a, None)
    view_b, tokens_b = run(b, None)
    assert tokens_a != tokens_b and view_a == view_b
    # the end-token stop makes the transcript depend on the output: stop at a's second token
    stop_a, _ = run(a, tokens_a[1])
    stop_b, tokens_stop_b = run(b, tokens_a[1])
    assert tokens_a[1] not in tokens_b[:2] and stop_a != stop_b


def _header(frame: bytes) -> tuple:
    h = framing.HEADER.unpack_from(frame, 0)
    return h[9].rstrip(b"\0").decode(), h[2], tuple(h[10:10 + h[3]]), len(frame)
