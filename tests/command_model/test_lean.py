"""The lean command model's training side: its targets, its prompt with numbers as command-encoding tokens, the
conversion from a GPT-2 and the vocabulary extension, and the UAV building the same prompt."""

from __future__ import annotations

import shutil

import pytest
import torch

from command_model import DEFAULT_MODEL_DIR, lean
from command_model.lean_train import extend_for_numbers
from command_model.prompt_numbers import Zone, encode_prompts, split_numbers
from command_model.tokenizer import COMMAND_TOKEN, load_tokenizer
from uav_node.language import codec
from uav_node.language import commands as c


@pytest.fixture(scope="module")
def tok():
    return load_tokenizer(DEFAULT_MODEL_DIR)


def test_split_numbers_keeps_names_and_unencodable_numbers_as_text():
    got = split_numbers("NFZ-15 at (59,17,-30), z=-30; 14.95 m, 28.4%, M1 #4 09:25 -2°C 1200 m uav-3 -0.5")
    assert got == ["NFZ-", Zone(15), " at (", 590, ",", 170, ",", -300, "), z=", -300, "; 14.95 m, ", 284,
                   "%, M1 #4 ", 90, ":", 250, " ", -20, "°C 1200 m uav-3 ", -5]
    assert split_numbers("no numbers") == ["no numbers"]
    assert split_numbers("-6000 and 999.9 or 1000") == ["-6000 and ", 9999, " or 1000"]  # no tokens: text


def test_a_caption_number_is_the_commands_number_tokens(tok):
    (ids,) = encode_prompts(tok, ["Climb to 62.5 m"])
    base = len(tok)
    cmd = codec.encode(c.Climb(altitude_m=62.5))
    assert [t - base for t in ids if t >= base] == cmd[1:3]  # the caption's 62.5 is the command's 62.5
    text = [t for t in ids if t < base]
    assert tok.decode(text) == "Climb to  m" + COMMAND_TOKEN


def test_zone_names_are_the_reroutes_zone_token_and_other_names_stay_text(tok):
    got = split_numbers("into NFZ-24; NFZ-7. NFZ-100 xNFZ-3 NFZ-0 NFZ-5.5")
    assert got == ["into NFZ-", Zone(24), "; NFZ-", Zone(7), ". NFZ-100 xNFZ-3 NFZ-0 NFZ-5.5"]
    (ids,) = encode_prompts(tok, ["Reroute around no-fly zone NFZ-24 to (66, 97, -18)"])
    cmd = codec.encode(c.Reroute(zone="NFZ-24", x=66, y=97, z=-18))
    assert [t - len(tok) for t in ids if t >= len(tok)] == cmd[1:-1]  # zone and numbers: the command's tokens


def test_number_roles_give_a_low_part_its_own_id_and_the_extension_keeps_the_function(tok):
    from command_model.lean_train import extend_for_number_roles, with_copy_heads

    base, width = len(tok), codec.VOCAB_SIZE
    (shared,) = encode_prompts(tok, ["battery 13, ceiling 30.1"])
    (roles,) = encode_prompts(tok, ["battery 13, ceiling 30.1"], roles=True)
    assert [t - base for t in shared if t >= base] == codec.number_tokens(130) + codec.number_tokens(301)
    high_13, low_13 = codec.number_tokens(130)
    assert [t for t in roles if t >= base][:2] == [base + high_13, base + width + low_13]
    cfg = lean.config_for(base + width, 64, n_layer=1, n_embd=16, n_head=2, n_inner=32, prompt=lean.PROMPT_NUMBERS)
    torch.manual_seed(0)
    m = with_copy_heads(lean.LeanCommandModel(cfg), [lean.COPY, lean.INCREMENT], 8, tok)
    with torch.no_grad():
        m.copy_q.weight.normal_(0.0, 0.5)  # a live copy head, so that its map matters
        m.copy_q.weight[8:] = 0.0  # the increment head off: its new map leaves out the low parts on purpose
        m.copy_k.weight.normal_(0.0, 0.5)
    ext = extend_for_number_roles(m, tok)
    assert ext.cfg.prompt == lean.PROMPT_NUMBER_ROLES and ext.cfg.vocab_size == base + 2 * width
    assert dict(ext.cfg.copy_maps[0])[base + width + low_13] == low_13  # a low part copies itself
    assert base + width + low_13 not in dict(ext.cfg.copy_maps[1])  # only a high part is incremented
    captions = ["A building 52 m tall stands 24.9 m ahead", "Battery is at 13.5%. Heading 270 degrees."]
    a, la = lean.left_pad(lean.prompt_ids(m.cfg, tok, captions), tok.pad_token_id)
    b, lb = lean.left_pad(lean.prompt_ids(ext.cfg, tok, captions), tok.pad_token_id)
    with torch.no_grad():
        want, got = m(a, la), ext(b, lb)
    assert la == lb and not torch.equal(a, b)
    assert torch.allclose(got, want, atol=1e-5)
    with torch.no_grad():
        m.copy_q.weight.zero_()
        assert (want - m(a, la)).abs().max() > 0.1  # the copy head's share of the logits, which the roles kept


def test_copy_maps_send_number_tokens_to_themselves_and_high_pairs_to_the_next(tok):
    base = len(tok)
    copy, inc = dict(lean.copy_map(lean.COPY, base)), dict(lean.copy_map(lean.INCREMENT, base))
    (ids,) = encode_prompts(tok, ["A building 52 m tall stands 24.9 m ahead"])
    numbers = [t for t in ids if t >= base]
    assert [copy[t] for t in numbers] == codec.number_tokens(520) + codec.number_tokens(249)
    assert inc[numbers[0]] == codec.number_tokens(620)[0]  # 52 m + 10 m: "05" -> "06", the low pair copied
    assert all(a >= base for a in copy) and set(copy.values()) <= set(range(codec.VOCAB_SIZE))
    assert codec.vocabulary()[inc[base + codec.vocabulary().index("99") - 1]] == "99"


def test_targets_pad_every_command_to_the_slots():
    for cmd in (c.Land(), c.Orbit(x=-12.5, y=40, radius_m=20, altitude_m=50)):
        t = lean.targets(c.render(cmd))
        assert len(t) == codec.MAX_COMMAND_TOKENS and codec.decode(t) == cmd
        assert t[len(codec.encode(cmd)):] == [codec.PAD_ID] * (len(t) - len(codec.encode(cmd)))


def test_vocabulary_extension_keeps_the_bpe_and_starts_pairs_from_their_digits(tok):
    cfg = lean.config_for(len(tok), 64, n_layer=1, n_embd=16, n_head=2, n_inner=32)
    torch.manual_seed(0)
    m = lean.LeanCommandModel(cfg)
    ext = extend_for_numbers(m, tok)
    assert ext.cfg.prompt == lean.PROMPT_NUMBERS and ext.cfg.vocab_size == len(tok) + codec.VOCAB_SIZE
    assert torch.equal(ext.wte.weight[: len(tok)], m.wte.weight)
    pair = codec.vocabulary().index("35")
    digits = [tok.convert_tokens_to_ids(ch) for ch in "35"]
    assert torch.allclose(ext.wte.weight[len(tok) + pair], m.wte.weight[digits].mean(0))
    assert torch.equal(ext.head.weight, m.head.weight)


def test_the_uav_builds_the_prompt_the_model_was_trained_on(tmp_path, tok):
    from uav_node.command_source import PlaintextSource

    cfg = lean.config_for(len(tok) + codec.VOCAB_SIZE, 64, n_layer=1, n_embd=16, n_head=2, n_inner=32,
                          prompt=lean.PROMPT_NUMBERS)
    lean.save(lean.LeanCommandModel(cfg), tmp_path)
    for f in DEFAULT_MODEL_DIR.iterdir():
        if f.name.startswith("tokenizer"):
            shutil.copy(f, tmp_path / f.name)
    caption = "Battery is at 54%. " * 12 + "Movement was detected at (59, 10.0)."
    src = PlaintextSource(tmp_path)
    ids, truncated = src._prompt(caption)
    assert [ids] == lean.prompt_ids(cfg, tok, [caption]) and truncated
    assert len(ids) == cfg.n_positions - cfg.n_slots
    result = src.command(caption)
    assert result.generated_tokens == cfg.n_slots  # every slot, whatever the command


def test_the_kind_weight_scales_the_first_slots_share_of_the_loss():
    from command_model.lean_train import slot_loss

    g = torch.Generator().manual_seed(3)
    logits = torch.randn(4, codec.MAX_COMMAND_TOKENS, codec.VOCAB_SIZE, generator=g)
    y = torch.randint(0, codec.VOCAB_SIZE, (4, codec.MAX_COMMAND_TOKENS), generator=g)
    per = torch.nn.functional.cross_entropy(logits.flatten(0, 1), y.flatten(), reduction="none").view_as(y)
    assert torch.allclose(slot_loss(logits, y), per.mean())
    n = codec.MAX_COMMAND_TOKENS
    assert torch.allclose(slot_loss(logits, y, 4.0), (4 * per[:, 0].sum() + per[:, 1:].sum()) / (4 * (n + 3)))
