"""Training the MPC-lean command model: converted from a GPT-2 command model, then fine-tuned on codec targets.

Conversion (`from_gpt2`): the GPT-2's embeddings and block matrices are copied; each LayerNorm's gain and bias are
folded into the linear map after it, and the norm becomes one scalar, set on the lean model's own forward so that
each block's input starts at unit spread. Without that the residual stream grows by orders of magnitude per block
(see ../shared/design/rounds.md). The codec head starts from the GPT-2's embeddings of each codec token's text.
Fine-tuning is plain cross-entropy over the slots, with an AdamW schedule set by a wall-clock budget.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn

from command_model import lean
from command_model.data import read_jsonl
from command_model.lean import left_pad
from command_model.tokenizer import COMMAND_TOKEN
from parties import lean_model
from uav_node.language import codec

_CODEC_TEXT = {"takeoff": "Take off", "move": "Move to", "move_keep": "Move to keep formation", "formation": "Form",
               "hold": "Hold", "orbit": "Orbit", "inspect": "Inspect", "climb": "Climb", "detour": "Detour",
               "reroute": "Reroute", "slow": "Reduce speed", "rth": "Return to home", "land": "Land",
               "<pad>": "", "<end>": ""}


@dataclass
class LeanTrainConfig:
    datasets: list[str]
    val: str
    out: str
    init_from: str
    max_minutes: float = 50.0
    batch_size: int = 32
    lr: float = 5e-4
    min_lr_ratio: float = 0.05
    warmup_steps: int = 150
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    eval_every: int = 400
    val_limit: int = 600
    threads: int = 2
    seed: int = 0
    exclude: list[str] = field(default_factory=list)
    """Splits whose captions are removed from the training pool (the reported test and held-out files)."""
    prompt: str = lean.PROMPT_NUMBERS
    attention: str = "relu"
    mlp: str = "relu"
    """A GPT-2 conversion's attention and MLP functions (parties.lean_model.LeanConfig); a lean init keeps its own."""
    tokenizer: str | None = None
    """The BPE tokenizer's directory (default: init_from's)."""
    copy_heads: list[str] = field(default_factory=list)
    """Copy heads (command_model.lean.COPY_KINDS) to add to a model that has none; a model with some keeps its own."""
    copy_dim: int = 32
    copy_lr_scale: float = 5.0
    """The copy heads' learning rate relative to lr when they are new (the trunk is already trained)."""
    kind_weight: float = 1.0
    """The first slot's (the command's kind) weight in the loss, the others' being 1: the kind follows from the
    expert's threshold rules and priorities (battery < 15 %, height + 10 m <= ceiling, ...) and is what a
    converted model gets wrong most, while the slots after the end token are easy."""


def extend_for_numbers(model: lean.LeanCommandModel, tok) -> lean.LeanCommandModel:
    """The model with the command encoding's tokens added to its prompt vocabulary (command_model.prompt_numbers):
    a digit pair starts as the mean of its two digits' embeddings, a negative high part also with the minus sign's,
    the other tokens (never in a prompt) at zero."""
    base = len(tok)
    if model.cfg.prompt in (lean.PROMPT_NUMBERS, lean.PROMPT_NUMBER_ROLES):
        return model
    cfg = dataclasses.replace(model.cfg, vocab_size=base + codec.VOCAB_SIZE, prompt=lean.PROMPT_NUMBERS)
    out = lean.LeanCommandModel(cfg)
    state = {k: v for k, v in model.state_dict().items() if k != "wte.weight"}
    out.load_state_dict(state, strict=False)
    with torch.no_grad():
        old = model.wte.weight
        out.wte.weight.zero_()
        out.wte.weight[:base] = old[:base]
        for t, name in enumerate(codec.vocabulary()):
            chars = name.lstrip("-")
            if len(chars) == 2 and chars.isdigit():
                ids = [tok.convert_tokens_to_ids(ch) for ch in (["-"] if name.startswith("-") else []) + list(chars)]
                out.wte.weight[base + t] = old[ids].mean(0)
    return out


_NUMBER_PROMPTS = (lean.PROMPT_NUMBERS, lean.PROMPT_NUMBER_ROLES)


def extend_for_number_roles(model: lean.LeanCommandModel, tok) -> lean.LeanCommandModel:
    """A PROMPT_NUMBERS model with its numbers' low parts given ids of their own (PROMPT_NUMBER_ROLES): each starts
    as the shared id's embedding, so the model computes what it did until training separates the roles. Copy heads
    are carried over by kind (their maps rebuilt for the new ids)."""
    if model.cfg.prompt == lean.PROMPT_NUMBER_ROLES:
        return model
    if model.cfg.prompt != lean.PROMPT_NUMBERS:
        raise ValueError(f"a {lean.PROMPT_NUMBERS} model is needed, this one reads {model.cfg.prompt}")
    base, width = len(tok), codec.VOCAB_SIZE
    kinds = []
    for m in model.cfg.copy_maps:
        kind = next((k for k in lean.COPY_KINDS if m == lean.copy_map(k, base)), None)
        if kind is None:
            raise ValueError("a copy head whose map is not one of " + ", ".join(lean.COPY_KINDS))
        kinds.append(kind)
    maps = tuple(lean.copy_map(k, base, roles=True) for k in kinds)
    cfg = dataclasses.replace(model.cfg, vocab_size=base + 2 * width, prompt=lean.PROMPT_NUMBER_ROLES, copy_maps=maps)
    out = lean.LeanCommandModel(cfg)
    out.load_state_dict({k: v for k, v in model.state_dict().items() if k != "wte.weight"}, strict=False)
    with torch.no_grad():
        old = model.wte.weight
        out.wte.weight[:base + width] = old
        out.wte.weight[base + width:] = old[base:base + width]
    return out


def with_copy_heads(model: lean.LeanCommandModel, kinds: list[str], copy_dim: int,
                    tok) -> lean.LeanCommandModel:
    """The model with new copy heads (parties.lean_model), its other weights kept; needs a numbers prompt."""
    if model.cfg.prompt not in _NUMBER_PROMPTS:
        raise ValueError(f"copy heads read number tokens: the model's prompt must be one of {_NUMBER_PROMPTS}")
    roles = model.cfg.prompt == lean.PROMPT_NUMBER_ROLES
    maps = tuple(lean.copy_map(k, len(tok), roles=roles) for k in kinds)
    cfg = dataclasses.replace(model.cfg, copy_maps=maps, copy_dim=copy_dim)
    out = lean.LeanCommandModel(cfg)
    missing, unexpected = out.load_state_dict(model.state_dict(), strict=False)
    if unexpected or any(not n.startswith("copy_") for n in missing):
        raise RuntimeError(f"weights not carried over: {unexpected} {missing}")
    return out


def from_gpt2(gpt2_dir: Path, calib_prompts: list[list[int]] | None, pad_id: int, attention: str = "relu",
              mlp: str = "relu") -> lean.LeanCommandModel:
    """A lean model initialised from a Hugging Face GPT-2 command model (see the module docstring)."""
    from transformers import GPT2LMHeadModel

    from command_model.tokenizer import load_tokenizer

    hf = GPT2LMHeadModel.from_pretrained(str(gpt2_dir)).eval()
    tok = load_tokenizer(gpt2_dir)
    c = hf.config
    cfg = lean.config_for(c.vocab_size, c.n_positions, n_layer=c.n_layer, n_embd=c.n_embd,
                          n_head=c.n_head, n_inner=c.n_inner or 4 * c.n_embd, attention=attention, mlp=mlp)
    model = lean.LeanCommandModel(cfg)
    t = hf.transformer
    with torch.no_grad():
        model.wte.weight.copy_(t.wte.weight)
        model.wpe.weight.copy_(t.wpe.weight)
        command = t.wte.weight[tok.convert_tokens_to_ids(COMMAND_TOKEN)]
        model.slots.copy_(command[None] + 0.02 * torch.randn(cfg.n_slots, cfg.n_embd))
        for blk, h in zip(model.blocks, t.h, strict=True):
            _fold(h.ln_1, h.attn.c_attn, blk.c_attn)
            blk.c_proj.weight.copy_(h.attn.c_proj.weight.t())
            blk.c_proj.bias.copy_(h.attn.c_proj.bias)
            _fold(h.ln_2, h.mlp.c_fc, blk.c_fc)
            blk.c_out.weight.copy_(h.mlp.c_proj.weight.t())
            blk.c_out.bias.copy_(h.mlp.c_proj.bias)
        rows = []
        for name in codec.vocabulary():
            text = _CODEC_TEXT.get(name, name)
            ids = tok(text, add_special_tokens=False)["input_ids"] if text else []
            rows.append(t.wte.weight[ids].mean(0) if ids else torch.zeros(cfg.n_embd))
        emb = torch.stack(rows)  # (n_out, d)
        model.head.weight.copy_(emb * t.ln_f.weight[None])
        model.head.bias.copy_(emb @ t.ln_f.bias)
    if calib_prompts is not None:
        calibrate(model, calib_prompts, pad_id)
    return model


def _fold(ln: nn.LayerNorm, conv, linear: nn.Linear) -> None:
    """linear(x) = conv(ln's gain * x + ln's bias): the HF Conv1D weight is (in, out)."""
    w = conv.weight * ln.weight[:, None]
    linear.weight.copy_(w.t())
    linear.bias.copy_(conv.bias + ln.bias @ conv.weight)


@torch.no_grad()
def calibrate(model: lean.LeanCommandModel, prompts: list[list[int]], pad_id: int) -> None:
    """Set every scale so that the input it multiplies has unit RMS over the real positions."""
    ids, lengths = left_pad(prompts, pad_id)
    positions, mask, inv_len = lean_model.layout(lengths, ids.shape[1], model.cfg.n_slots)
    real = mask.any(-1)  # (B, S)
    x = model.embed(ids, positions)

    def spread(z: torch.Tensor) -> torch.Tensor:
        return z[real].pow(2).mean().sqrt().clamp(min=1e-6)

    for blk in model.blocks:
        blk.scale_1.fill_(1.0 / float(spread(x)))
        x = blk.attend(x, mask, inv_len)
        blk.scale_2.fill_(1.0 / float(spread(x)))
        x = blk.mlp(x)
    model.scale_f.fill_(1.0 / float(spread(x)))


def _batches(n: int, batch: int, lengths: list[int], rng: random.Random) -> list[list[int]]:
    order = list(range(n))
    rng.shuffle(order)
    chunk = batch * 50
    out: list[list[int]] = []
    for s in range(0, n, chunk):
        window = sorted(order[s:s + chunk], key=lambda i: lengths[i])
        out += [window[k:k + batch] for k in range(0, len(window), batch)]
    rng.shuffle(out)
    return out


def slot_loss(logits: torch.Tensor, y: torch.Tensor, kind_weight: float = 1.0) -> torch.Tensor:
    """Cross-entropy per slot (B, n_slots), the first slot weighted by kind_weight, as one weighted mean."""
    per = nn.functional.cross_entropy(logits.flatten(0, 1), y.flatten(), reduction="none").view_as(y)
    weights = torch.ones(y.shape[1], dtype=per.dtype)
    weights[0] = kind_weight
    return (per * weights).sum() / (weights.sum() * y.shape[0])


@torch.no_grad()
def exact_match(model: lean.LeanCommandModel, prompts: list[list[int]], targets: list[list[int]], pad_id: int,
                batch: int = 64) -> tuple[float, float]:
    """Share of rows whose decoded sentence equals the target's, and the mean cross-entropy."""
    model.eval()
    right, loss_sum = 0, 0.0
    for s in range(0, len(prompts), batch):
        ids, lengths = left_pad(prompts[s:s + batch], pad_id)
        y = torch.tensor(targets[s:s + batch])
        logits = model(ids, lengths)
        loss_sum += float(nn.functional.cross_entropy(logits.flatten(0, 1), y.flatten(), reduction="sum"))
        pred = logits.argmax(-1)
        right += int((pred == y).all(-1).sum())
    model.train()
    return right / len(prompts), loss_sum / (len(prompts) * model.cfg.n_slots)


def train(cfg: LeanTrainConfig) -> dict:
    from command_model.tokenizer import load_tokenizer
    from command_model.train import machine_facts

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = random.Random(cfg.seed)
    tok = load_tokenizer(Path(cfg.tokenizer or cfg.init_from))
    pad_id = tok.pad_token_id
    warm = lean.is_lean_dir(Path(cfg.init_from))
    model = lean.load(Path(cfg.init_from)).train() if warm else \
        from_gpt2(Path(cfg.init_from), None, pad_id, attention=cfg.attention, mlp=cfg.mlp)
    if cfg.prompt in _NUMBER_PROMPTS:
        model = extend_for_numbers(model, tok)
    if cfg.prompt == lean.PROMPT_NUMBER_ROLES:
        model = extend_for_number_roles(model, tok)
    new_copy = bool(cfg.copy_heads) and not model.cfg.n_copy
    if new_copy:
        model = with_copy_heads(model, cfg.copy_heads, cfg.copy_dim, tok).train()
    excluded = {r["caption"] for split in cfg.exclude for r in read_jsonl(Path(split))}
    val_rows = read_jsonl(Path(cfg.val), cfg.val_limit)
    excluded |= {r["caption"] for r in val_rows}
    rows, seen = [], set()
    for path in cfg.datasets:
        for r in read_jsonl(Path(path)):
            if r["caption"] not in excluded and r["caption"] not in seen:
                seen.add(r["caption"])
                rows.append(r)
    limit = model.cfg.n_positions - model.cfg.n_slots  # the prompt and the slots share the positions
    prompts = lean.prompt_ids(dataclasses.replace(model.cfg, n_slots=0), tok, [r["caption"] for r in rows])
    keep = [i for i, p in enumerate(prompts) if len(p) <= limit]
    dropped = len(rows) - len(keep)
    rows, prompts = [rows[i] for i in keep], [prompts[i] for i in keep]
    ys = [lean.targets(r["command"]) for r in rows]
    val_prompts = lean.prompt_ids(model.cfg, tok, [r["caption"] for r in val_rows])
    val_ys = [lean.targets(r["command"]) for r in val_rows]
    if not warm:
        calibrate(model, prompts[:256], pad_id)
    start_exact, start_loss = exact_match(model, val_prompts, val_ys, pad_id)
    decay, no_decay, copy = [], [], []
    for name, p in model.named_parameters():
        if new_copy and name.startswith("copy_"):
            copy.append(p)
        else:
            (no_decay if p.dim() < 2 or "scale" in name else decay).append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay, "lr_scale": 1.0},
              {"params": no_decay, "weight_decay": 0.0, "lr_scale": 1.0}]
    if copy:
        groups.append({"params": copy, "weight_decay": 0.0, "lr_scale": cfg.copy_lr_scale})
    opt = torch.optim.AdamW(groups, lr=cfg.lr)
    budget = cfg.max_minutes * 60.0
    started = time.perf_counter()
    history = [{"step": 0, "val_exact": start_exact, "val_loss": start_loss, "elapsed_s": 0.0}]
    best = (start_exact, -start_loss)
    out = Path(cfg.out)
    lean.save(model, out)
    step, epoch, stop = 0, 0, False
    lengths = [len(p) for p in prompts]
    while not stop:
        for idx in _batches(len(prompts), cfg.batch_size, lengths, rng):
            elapsed = time.perf_counter() - started
            if elapsed >= budget:
                stop = True
                break
            frac = elapsed / budget
            warm = min(1.0, (step + 1) / cfg.warmup_steps)
            lr = cfg.lr * warm * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * frac)))
            for g in opt.param_groups:
                g["lr"] = lr * g["lr_scale"]
            ids, lens = left_pad([prompts[i] for i in idx], pad_id)
            y = torch.tensor([ys[i] for i in idx])
            logits = model(ids, lens)
            loss = slot_loss(logits, y, cfg.kind_weight)
            if not torch.isfinite(loss):
                raise RuntimeError(f"non-finite loss at step {step}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            if step % cfg.eval_every == 0:
                ex, vl = exact_match(model, val_prompts, val_ys, pad_id)
                history.append({"step": step, "train_loss": float(loss.detach()), "val_exact": ex, "val_loss": vl,
                                "lr": lr, "elapsed_s": round(time.perf_counter() - started, 1)})
                print(json.dumps(history[-1]), flush=True)
                if (ex, -vl) > best:
                    best = (ex, -vl)
                    lean.save(model, out)
        else:
            epoch += 1
    ex, vl = exact_match(model, val_prompts, val_ys, pad_id)
    history.append({"step": step, "val_exact": ex, "val_loss": vl,
                    "elapsed_s": round(time.perf_counter() - started, 1)})
    if (ex, -vl) > best:
        best = (ex, -vl)
        lean.save(model, out)
    tok.save_pretrained(str(out))
    report = {"config": asdict(cfg), "steps": step, "epochs_completed": epoch, "train_examples": len(rows),
              "dropped_too_long": dropped,
              "best_val_exact": best[0], "best_val_loss": -best[1], "history": history,
              "wall_minutes": round((time.perf_counter() - started) / 60, 2), "machine": machine_facts()}
    (out / "training.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
