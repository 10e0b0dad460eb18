"""The command model's training side: MPC-aware forward, tokenizer, SFT loop, evaluation metrics."""

from __future__ import annotations

import json
from collections import Counter

import pytest
import torch

from command_model import data, evaluate
from command_model.generate import generate_commands, load_model
from command_model.tokenizer import COMMAND_TOKEN, EOS_TOKEN, train_tokenizer, wrap
from command_model.train import MIN_VAL_IMPROVEMENT, TrainConfig, record_validation, train
from parties import mpc_aware
from protocol.mpc import approx
from tests.parties.test_gpt2 import WIDE_INIT, hf_model, left_pad, reveal_real, secure
from uav_node.language import commands as cl


# -- the MPC-aware forward ---------------------------------------------------------------
def test_kernels_equal_the_engine_mirrors():
    x = torch.linspace(-8, 8, 20001, dtype=torch.float64)
    assert torch.allclose(mpc_aware.gelu_accurate(x), approx.gelu_plain(x, "accurate"), atol=1e-12)
    z = -torch.linspace(0, 40, 20001, dtype=torch.float64)
    assert torch.allclose(mpc_aware.exp_secure(z), approx.exp_plain(z), atol=1e-12)
    s = torch.randn(3, 7, dtype=torch.float64) * 5
    keep = torch.ones(3, 7, dtype=torch.bool).tril()
    assert torch.allclose(mpc_aware.softmax_secure(s, keep), approx.softmax_plain(s, mask=keep), atol=1e-12)


def test_gradients_are_finite_through_masked_attention():
    model = hf_model(2, 32, 2, 64, 32, seed=3).float()
    mpc_aware.install(model)
    model.train()
    ids = torch.randint(0, 64, (3, 20))
    mask = torch.ones(3, 20, dtype=torch.long)
    mask[0, 15:] = 0
    model(ids, attention_mask=mask, labels=ids).loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_mpc_aware_plaintext_predicts_the_secure_logits():
    """The point of MPC-aware training: plaintext with the engine's functions is what the parties compute."""
    model = hf_model(2, 64, 4, 96, 32, seed=11, initializer_range=WIDE_INIT)
    gen = torch.Generator().manual_seed(11)
    lengths = [12, 7]
    prompts = [torch.randint(0, 96, (n,), generator=gen) for n in lengths]
    padded = left_pad(prompts, 12, 96, gen)
    got = secure(model, padded, lambda m, x: reveal_real(m.forward_logits(x, lengths)))
    err_exact = err_mpc = 0.0
    with torch.no_grad():
        exact = [model(p[None]).logits[0] for p in prompts]
        mpc_aware.install(model)
        mpc = [model(p[None]).logits[0] for p in prompts]
    for i, p in enumerate(prompts):
        sec = got[i, 12 - len(p):]
        err_exact = max(err_exact, float((sec - exact[i]).abs().max()))
        err_mpc = max(err_mpc, float((sec - mpc[i]).abs().max()))
    print(f"\nsecure vs exact plaintext {err_exact:.4g}, secure vs MPC-aware plaintext {err_mpc:.4g}")
    assert err_mpc < err_exact / 3
    assert err_mpc < 0.02


def test_kv_cache_generation_matches_full_recompute_with_mpc_functions():
    model = hf_model(2, 32, 2, 64, 40, seed=5, initializer_range=WIDE_INIT).float()
    mpc_aware.install(model)
    ids = torch.randint(0, 64, (2, 9), generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        first = model(ids, use_cache=True)
        nxt = first.logits[:, -1].argmax(-1, keepdim=True)
        step = model(nxt, cache=first.cache, position_ids=torch.full((2, 1), 9), use_cache=True).logits[:, -1]
        full = model(torch.cat([ids, nxt], 1)).logits[:, -1]
    assert torch.allclose(step, full, atol=1e-4)


# -- tokenizer --------------------------------------------------------------------------
def test_tokenizer_splits_digits_and_round_trips():
    texts = ["movement detected at coordinates (10, 10), visibility 85%", "Move to position (12, 305, -25) at 5 m/s"]
    tok = wrap(train_tokenizer(texts * 20, vocab_size=300))
    ids = tok(texts[1], add_special_tokens=False)["input_ids"]
    pieces = tok.convert_ids_to_tokens(ids)
    digits = [p.lstrip("Ġ-") for p in pieces if any(ch.isdigit() for ch in p)]
    assert all(len(d) == 1 for d in digits), pieces  # one token per digit: numbers are copied digit by digit
    assert tok.decode(ids) == texts[1]
    special = tok(COMMAND_TOKEN + EOS_TOKEN, add_special_tokens=False)["input_ids"]
    assert len(special) == 2


# -- training --------------------------------------------------------------------------
def _write_dataset(root, n_train=400, seed=0):
    import random

    rng = random.Random(seed)

    def row(i):
        x, y, alt = rng.randint(0, 99), rng.randint(0, 99), rng.randint(10, 60)
        if i % 2:
            return {"caption": f"movement at ({x}, {y}), inspect from {alt} m",
                    "command": cl.render(cl.Inspect(x=x, y=y, altitude_m=alt))}
        return {"caption": f"battery {rng.randint(5, 9)}%", "command": "Land"}

    for name, n in (("train", n_train), ("val", 60), ("test", 40)):
        with open(root / f"{name}.jsonl", "w") as f:
            for i in range(n):
                f.write(json.dumps(row(i)) + "\n")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("sft")
    _write_dataset(root)
    cfg = TrainConfig(dataset=str(root), out=str(root / "run"), epochs=4, batch_size=16, eval_every=10, patience=50,
                      n_layer=1, n_embd=64, n_head=2, n_positions=64, lr=1e-2, warmup_ratio=0.1, threads=1)
    return root, cfg, train(cfg)


def test_training_lowers_validation_loss_and_writes_a_loadable_model(tiny_run):
    root, cfg, report = tiny_run
    losses = [h["val_loss"] for h in report["history"]]
    assert losses[-1] < 0.6 * losses[0], losses
    assert report["best_val_loss"] == min(losses)
    model, tok = load_model(root / "run")
    assert model.config.privswarm_mpc_aware is True
    rows = data.read_jsonl(root / "test.jsonl")
    preds = generate_commands(model, tok, [r["caption"] for r in rows])
    metrics = evaluate.command_metrics(preds, [r["command"] for r in rows])
    assert metrics["exact_match_by_type"]["land"] == 1.0  # the easy half is learnt in four epochs


def test_resume_continues_from_the_checkpoint(tiny_run):
    root, cfg, report = tiny_run
    cfg.epochs += 1
    more = train(cfg, resume=True)
    assert more["steps"] > report["steps"]
    assert more["history"][: len(report["history"])] == report["history"]  # the old run's log is kept, not redone


def test_card_is_short_and_the_history_holds_the_stages_data_note_and_replaced_model(tiny_run, tmp_path):
    from command_model.card import HISTORY_MARKER, write_card

    root, _, _ = tiny_run
    run = root / "run"
    rows = data.read_jsonl(root / "test.jsonl")
    refs = [r["command"] for r in rows]
    preds = generate_commands(*load_model(run), [r["caption"] for r in rows])
    machine = {"cpu": "x", "cores": 1}
    new = {"model (mpc) / test": evaluate.command_metrics(preds, refs),
           "model (mpc) / heldout": evaluate.command_metrics(["Land"] * len(refs), refs)}
    new["model (mpc) / test"]["exact_match_by_rule"] = {"hold": {"n": 3, "exact_match": 2 / 3}}
    old = {"model (mpc) / test": evaluate.command_metrics(["Land"] * len(refs), refs)}
    for m in (*new.values(), *old.values()):
        m["cosine"] = m["bertscore_f1"] = {"mean": 0.5}
    history = tmp_path / "history"
    history.mkdir()
    (history / "stage2-eval-mpc.json").write_text(json.dumps({"model": "runs/b", "functions": "mpc",
                                                              "results": new, "machine": machine}))
    (history / "stage1-eval-mpc.json").write_text(json.dumps({"model": "runs/a", "functions": "mpc",
                                                              "results": old, "machine": machine}))
    (history / "dataset.json").write_text(json.dumps({"note": "two seeds, shuffled"}))
    stages = {9: {"stage": 9, "command": "train 9", "stopped": "done", "steps": 5, "dropout": 0.1, "lr": 1e-4,
                  "history": [{"elapsed_s": 60.0, "val_loss": 0.5}]},
              10: {"stage": 10, "command": "average 9 and 9b", "stopped": "shipped before", "averaged_from":
                   ["stage 9", "stage 9b"]}}
    for n, st in stages.items():
        (history / f"training_stage{n}.json").write_text(json.dumps(st))
    with pytest.raises(ValueError):  # the replaced model's table belongs to the history
        write_card(run, [history / "stage2-eval-mpc.json"], "train it", [], [history / "stage1-eval-mpc.json"])
    (run / "averaged.json").write_text(json.dumps({"models": [{"model": "runs/a"}, {"model": "runs/b"}]}))
    before = {p.name for p in run.iterdir()} - {"README.md"}
    try:
        card = write_card(run, [history / "stage2-eval-mpc.json"], "train it", ["eval it"],
                          previous_jsons=[history / "stage1-eval-mpc.json"], history_dir=history).read_text()
        assert {p.name for p in run.iterdir()} - {"README.md"} == before  # nothing but the card beside the weights
        (history / "README.md").write_text((history / "README.md").read_text().replace("# Model history",
                                                                                       "# Hand-written notes"))
        write_card(run, [history / "stage2-eval-mpc.json"], "train it", ["eval it"],
                   previous_jsons=[history / "stage1-eval-mpc.json"], history_dir=history)
    finally:
        (run / "averaged.json").unlink()
    em_new, em_old = new["model (mpc) / test"]["exact_match"], old["model (mpc) / test"]["exact_match"]
    assert f"| model (mpc) / test | {len(refs)} | {100 * em_new:.2f} % |" in card
    assert "| hold | 3 | 66.7 % |" in card
    assert "not evaluated under secret sharing" in card
    assert "- `eval it`" in card
    assert "The weights are the element-wise mean of 2 models' weights (runs/a, runs/b;" in card
    assert "It continued 2 recorded earlier stages (stage 9 to stage 10" in card
    assert f"`{history}/README.md` in the repository" in card
    heldout = 100 * new["model (mpc) / heldout"]["exact_match"]
    assert f"on the held-out caption family the exact match is only {heldout:.2f} % (n = {len(refs)}" in card
    for elsewhere in ("two seeds, shuffled", "train 9", "previous model"):  # history only
        assert elsewhere not in card
    hist = (history / "README.md").read_text()
    assert hist.startswith("# Hand-written notes") and hist.count(HISTORY_MARKER) == 1  # the preface is kept
    assert "two seeds, shuffled" in hist
    stage9, stage10 = hist.index("- Stage 9: `train 9`"), hist.index(
        "- Stage 10: `average 9 and 9b`: the element-wise mean of the weights of stage 9, stage 9b, no training")
    assert stage9 < stage10 < hist.index("- The shipped weights (")
    assert hist.index("- `stage1-eval-mpc.json` (`runs/a`") < hist.index("- `stage2-eval-mpc.json` (`runs/b`")
    assert f"| previous model (mpc) / test | {len(refs)} | {100 * em_old:.2f} % |" in hist


# -- evaluation metrics ------------------------------------------------------------------
def test_command_metrics_on_a_hand_checked_set():
    refs = ["Move to position (10, 10, -25) at 5 m/s", "Land",
            "Form a V formation with 5 m spacing, heading 90 degrees", "Inspect point (40, 62) from 20 m altitude"]
    preds = ["Move to position (10.4, 10, -25) at 5 m/s",  # 0.4 m off: wrong text, right coordinates
             "Land", "Form a line formation with 5 m spacing, heading 90 degrees", "Inspect the point"]
    m = evaluate.command_metrics(preds, refs)
    assert m["exact_match"] == 0.25
    assert m["parse_rate"] == 0.75
    assert m["field_accuracy"]["type"] == 0.75
    assert m["field_counts"]["coordinates"] == 2 and m["field_accuracy"]["coordinates"] == 0.5
    assert m["field_accuracy"]["speed"] == 1.0
    assert m["field_accuracy"]["formation"] == 0.0
    far = evaluate.command_metrics(["Move to position (10.6, 10, -25) at 5 m/s"], refs[:1])
    assert far["field_accuracy"]["coordinates"] == 0.0
    with pytest.raises(ValueError):
        evaluate.command_metrics(preds, refs[:2])


def test_exact_match_by_expert_rule_on_a_hand_checked_set(tmp_path):
    from command_model.cli import _expert_rules
    from scenarios.dataset.generator import write_dataset

    refs = ["Return to home", "Return to home", "Land", "Return to home"]
    preds = ["Return to home", "Reduce speed to 4 m/s due to low visibility", "Land", "Land"]
    by_rule = evaluate.exact_match_by_rule(preds, refs, ["mission_end", "mission_end", "at_home", "lost_link"])
    assert by_rule == {"mission_end": {"n": 2, "exact_match": 0.5}, "at_home": {"n": 1, "exact_match": 1.0},
                       "lost_link": {"n": 1, "exact_match": 0.0}}
    assert list(by_rule) == ["mission_end", "at_home", "lost_link"]  # most rows first
    assert "| mission_end | 2 | 50.0 % |" in evaluate.rule_table(by_rule)
    with pytest.raises(ValueError):
        evaluate.exact_match_by_rule(preds, refs, ["hold"])
    manifest = write_dataset(tmp_path, n=200, seed=4, heldout=0)
    rows = [json.loads(line) for line in (tmp_path / "test.jsonl").read_text().splitlines()]
    # the generator counted the rule that labelled each row: the rules read back from the states agree
    assert dict(Counter(_expert_rules(rows))) == manifest["splits"]["test"]["expert_rules"]
    assert _expert_rules([{"caption": "x", "command": "Land"}]) is None


def test_secure_generation_agrees_with_mpc_aware_plaintext(tiny_run):
    """Three in-process parties generate, from secret shares, what the MPC-aware plaintext model writes."""
    from command_model.secure_eval import secure_generate_commands

    root, _, _ = tiny_run
    model, tok = load_model(root / "run")
    captions = [r["caption"] for r in data.read_jsonl(root / "test.jsonl", limit=4)]
    plain = generate_commands(model, tok, captions)
    assert secure_generate_commands(root / "run", captions, batch_size=4) == plain


def test_the_lowest_validation_loss_is_kept_but_only_a_real_gain_resets_the_patience():
    state = {"best_val": float("inf"), "bad_evals": 0}
    assert record_validation(state, 0.0130) and state["bad_evals"] == 0
    assert not record_validation(state, 0.0131) and state["bad_evals"] == 1
    assert record_validation(state, 0.0130 - MIN_VAL_IMPROVEMENT / 2)  # lower, kept, but no real gain
    assert state["best_val"] == 0.0130 - MIN_VAL_IMPROVEMENT / 2 and state["bad_evals"] == 2
    assert record_validation(state, 0.0120) and state["bad_evals"] == 0
