"""Supervised fine-tuning of the command model (`privswarm train sft`).

The seed's recipe (GPT-2, AdamW, learning rate with warm-up and linear decay, early
stopping on validation loss) scaled to a 4-layer, 256-wide GPT-2 trained from scratch on
two CPU cores.  The forward is the MPC-aware one by default (parties.mpc_aware), so
the trained model behaves in plaintext as it will under secret sharing.

Checkpoints (`<out>/checkpoint/`) hold the model, optimizer, scheduler, RNG and loop state;
`--resume` continues from there.  The best model by validation loss is written to `<out>/`
(config.json, model.safetensors, tokenizer files, training.json with the run's figures).
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from command_model import data
from command_model.tokenizer import (
    COMMAND_TOKEN,
    EOS_TOKEN,
    VOCAB_SIZE,
    load_tokenizer,
    save_tokenizer,
    train_tokenizer,
)
from parties import mpc_aware

# Default shape: the issue's (and bench gpt2's `small`): 4 layers, 256 wide, 4 heads, 128 positions.
N_LAYER, N_EMBD, N_HEAD, N_POSITIONS = 4, 256, 4, 128
# The gain over the best validation loss that counts as progress for early stopping: about 1 % of the
# shipped model's loss (0.011-0.013 on seed 0's val split), the size of the wobble between passes.
MIN_VAL_IMPROVEMENT = 1e-4


@dataclass
class TrainConfig:
    dataset: str = "data/dataset"
    out: str = "runs/sft"
    epochs: int = 8
    batch_size: int = 32
    lr: float = 1e-3  # from-scratch small GPT-2; the seed's 5e-5 is for fine-tuning pretrained weights
    min_lr_ratio: float = 0.0  # linear decay to this fraction of lr
    warmup_ratio: float = 0.03
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    dropout: float = 0.1  # GPT-2's own default (resid, embd, attn); synthetic captions are easy to overfit
    eval_every: int = 250  # steps between validation passes (and checkpoints)
    patience: int = 4  # validation passes without improvement before stopping
    val_limit: int = 1000  # validation rows used for the loss (the whole split is slow on 2 cores)
    train_limit: int | None = None
    max_minutes: float | None = None
    seed: int = 0
    mpc_aware: bool = True
    compile: bool = False  # torch.compile the MPC kernels (see mpc_aware.compile_kernels)
    init_from: str | None = None  # start from this saved model's weights and tokenizer (a fresh optimizer)
    threads: int = 2
    n_layer: int = N_LAYER
    n_embd: int = N_EMBD
    n_head: int = N_HEAD
    n_positions: int = N_POSITIONS
    extra: dict = field(default_factory=dict)


def build_model(cfg: TrainConfig, vocab_size: int, eos_id: int):
    from transformers import GPT2Config, GPT2LMHeadModel

    config = GPT2Config(vocab_size=vocab_size, n_positions=cfg.n_positions, n_embd=cfg.n_embd, n_layer=cfg.n_layer,
                        n_head=cfg.n_head, resid_pdrop=cfg.dropout, embd_pdrop=cfg.dropout, attn_pdrop=cfg.dropout,
                        bos_token_id=eos_id, eos_token_id=eos_id, pad_token_id=eos_id,
                        activation_function="gelu_new", attn_implementation="eager")
    torch.manual_seed(cfg.seed)
    return GPT2LMHeadModel(config)


def _lr_lambda(total: int, warmup: int, min_ratio: float):
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        frac = min((step - warmup) / max(total - warmup, 1), 1.0)
        return max(1.0 - frac, min_ratio)
    return f


def record_validation(state: dict, val: float) -> bool:
    """Update the best loss and the patience count for a validation pass; True when it is the best so far.

    The lowest loss is always the model kept. Only a gain of MIN_VAL_IMPROVEMENT resets the patience count,
    so a run creeping down by noise-sized steps still stops. (Before stage 19 a smaller gain kept the older
    weights: stage 15 kept step 500's although steps 1000 and 1144 were lower.)
    """
    if val >= state["best_val"]:
        state["bad_evals"] += 1
        return False
    state["bad_evals"] = 0 if val < state["best_val"] - MIN_VAL_IMPROVEMENT else state["bad_evals"] + 1
    state["best_val"] = val
    return True


@torch.no_grad()
def validation_loss(model, batches: list[dict]) -> float:
    model.eval()
    total, count = 0.0, 0
    for b in batches:
        out = model(**b)
        n = int((b["labels"][:, 1:] != data.IGNORE_INDEX).sum())
        total += float(out.loss) * n
        count += n
    model.train()
    return total / max(count, 1)


def machine_facts() -> dict:
    from protocol.bench.machine import cpu_model

    return {"cpu": cpu_model(), "cores": os.cpu_count(),
            "python": platform.python_version(), "torch": torch.__version__, "threads": torch.get_num_threads()}


def train(cfg: TrainConfig, resume: bool = False, progress=None) -> dict:
    """Run SFT; returns the figures written to training.json."""
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()  # one bar per checkpoint write would drown ours
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    ckpt = out / "checkpoint"
    ds = Path(cfg.dataset)
    train_rows = data.read_jsonl(ds / "train.jsonl", cfg.train_limit)
    val_rows = data.read_jsonl(ds / "val.jsonl", cfg.val_limit)

    out.mkdir(parents=True, exist_ok=True)
    if resume and (ckpt / "tokenizer.json").exists():
        tokenizer = load_tokenizer(ckpt)
    elif cfg.init_from is not None:
        tokenizer = load_tokenizer(Path(cfg.init_from))
        ckpt.mkdir(parents=True, exist_ok=True)
        tokenizer.save_pretrained(str(ckpt))
    else:
        tok = train_tokenizer((t for r in train_rows for t in (r["caption"], r["command"])), VOCAB_SIZE)
        ckpt.mkdir(parents=True, exist_ok=True)
        save_tokenizer(tok, ckpt)
        tokenizer = load_tokenizer(ckpt)
    eos_id = tokenizer.convert_tokens_to_ids(EOS_TOKEN)
    assert tokenizer.convert_tokens_to_ids(COMMAND_TOKEN) != tokenizer.unk_token_id

    train_ex, dropped_train = data.encode_examples(tokenizer, train_rows, cfg.n_positions)
    val_ex, dropped_val = data.encode_examples(tokenizer, val_rows, cfg.n_positions)
    val_batches = [data.collate(val_ex[i:i + 64], eos_id) for i in range(0, len(val_ex), 64)]

    model = build_model(cfg, len(tokenizer), eos_id)
    if cfg.init_from is not None and not (resume and (ckpt / "state.pt").exists()):
        from safetensors.torch import load_file

        missing, unexpected = model.load_state_dict(load_file(str(Path(cfg.init_from) / "model.safetensors")),
                                                    strict=False)
        if unexpected or any(not k.endswith(("attn.bias", "attn.masked_bias", "lm_head.weight")) for k in missing):
            raise ValueError(f"--init-from {cfg.init_from}: not a model of this shape")
        model.tie_weights()
    # Recorded in config.json so that every loader knows which functions the model was trained with.
    model.config.privswarm_mpc_aware = cfg.mpc_aware
    if cfg.mpc_aware:
        if cfg.compile:
            mpc_aware.compile_kernels()
        mpc_aware.install(model)
    decay = [p for n, p in model.named_parameters() if p.dim() >= 2]
    no_decay = [p for n, p in model.named_parameters() if p.dim() < 2]
    optim = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                               {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.98))
    steps_per_epoch = math.ceil(len(train_ex) / cfg.batch_size)
    total_steps = steps_per_epoch * cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(optim, _lr_lambda(total_steps, int(cfg.warmup_ratio * total_steps),
                                                                 cfg.min_lr_ratio))
    state = {"step": 0, "epoch": 0, "batch_in_epoch": 0, "best_val": float("inf"), "bad_evals": 0,
             "history": [], "elapsed_s": 0.0}
    gen = torch.Generator().manual_seed(cfg.seed)
    if resume and (ckpt / "state.pt").exists():
        saved = torch.load(ckpt / "state.pt", weights_only=True)
        from safetensors.torch import load_file

        model.load_state_dict(load_file(str(ckpt / "model.safetensors")), strict=False)
        model.tie_weights()
        optim.load_state_dict(saved["optim"])
        sched.load_state_dict(saved["sched"])
        gen.set_state(saved["gen"])
        state = json.loads(saved["loop"])

    def save_checkpoint(batch_order_state: torch.Tensor) -> None:
        model.save_pretrained(str(ckpt), safe_serialization=True)
        torch.save({"optim": optim.state_dict(), "sched": sched.state_dict(), "gen": batch_order_state,
                    "loop": json.dumps(state)}, ckpt / "state.pt")

    def save_best() -> None:
        model.config._attn_implementation = "eager"  # what a loader gets; mpc_aware.install re-applies ours
        model.save_pretrained(str(out), safe_serialization=True)
        if cfg.mpc_aware:
            model.config._attn_implementation = mpc_aware.ATTENTION_NAME
        tokenizer.save_pretrained(str(out))

    started = time.monotonic() - state["elapsed_s"]
    stop_reason = "epochs done"
    task = progress.add_task("sft", total=total_steps, completed=state["step"]) if progress else None
    model.train()
    stopped = False
    while state["epoch"] < cfg.epochs and not stopped:
        epoch_gen_state = gen.get_state()
        batches = data.length_batches(train_ex, cfg.batch_size, gen)
        for bi in range(state["batch_in_epoch"], len(batches)):
            batch = data.collate([train_ex[i] for i in batches[bi]], eos_id)
            loss_t = model(**batch).loss
            loss_t.backward()
            loss = loss_t.item()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optim.step()
            sched.step()
            optim.zero_grad(set_to_none=True)
            state["step"] += 1
            state["batch_in_epoch"] = bi + 1
            if progress:
                progress.update(task, advance=1, description=f"sft epoch {state['epoch'] + 1} loss {loss:.3f}")
            if state["step"] % cfg.eval_every == 0 or bi == len(batches) - 1:
                val = validation_loss(model, val_batches)
                state["elapsed_s"] = time.monotonic() - started
                state["history"].append({"step": state["step"], "train_loss": loss, "val_loss": val,
                                         "elapsed_s": round(state["elapsed_s"], 1)})
                if record_validation(state, val):
                    save_best()
                save_checkpoint(epoch_gen_state)
                if state["bad_evals"] >= cfg.patience:
                    stop_reason, stopped = "early stopping on validation loss", True
                    break
                if cfg.max_minutes is not None and state["elapsed_s"] > cfg.max_minutes * 60:
                    stop_reason, stopped = "time limit", True
                    break
        if not stopped:
            state["epoch"] += 1
            state["batch_in_epoch"] = 0
    state["elapsed_s"] = time.monotonic() - started
    save_checkpoint(gen.get_state())
    report = {"config": asdict(cfg), "stop_reason": stop_reason, "steps": state["step"],
              "epochs_completed": state["epoch"], "best_val_loss": state["best_val"],
              "train_examples": len(train_ex), "dropped_too_long": {"train": dropped_train, "val": dropped_val},
              "wall_minutes": round(state["elapsed_s"] / 60, 2), "history": state["history"],
              "machine": machine_facts()}
    (out / "training.json").write_text(json.dumps(report, indent=2))
    return report
