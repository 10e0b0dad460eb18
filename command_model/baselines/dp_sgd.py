"""Differential privacy in training: DP-SGD fine-tuning of the command model with Opacus.

DP-SGD (Abadi et al., CCS 2016): each step samples every private row independently with probability q (Poisson
sampling), clips each row's gradient to `MAX_GRAD_NORM`, adds Gaussian noise of std sigma * MAX_GRAD_NORM to the
sum, and the RDP accountant (Mironov 2017) composes the steps into (epsilon, delta). Opacus supplies the per-example
gradients (`GradSampleModule`; its functorch fallback covers GPT-2's Conv1D), the clipping and noise
(`DPOptimizer`), the accountant and the noise calibration (`get_noise_multiplier`); the Poisson sampler is ours
because the batches are variable-length token sequences.

What the guarantee covers: the rows of this fine-tune only. The base model (the shipped one by default) was
trained without DP on data/dataset/train.jsonl, so those rows are not protected. The embeddings (tied to the output
head) stay frozen: Opacus does not support the tied parameter, and the blocks hold most of what is tuned.
Inference is plaintext on a server that holds the weights: the captions are not protected at all.
"""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from command_model import DEFAULT_MODEL_DIR

TARGET_EPSILON = 8.0
"""The (epsilon, delta) the noise is calibrated to: epsilon 8, the larger of the two budgets Li et al. ("Large
Language Models Can Be Strong Differentially Private Learners", ICLR 2022) fine-tune language models at (3 and 8)."""
TARGET_DELTA = 1e-5
"""Below 1 / n for the private set (4,800 rows: 2.1e-4), the usual requirement that delta be o(1/n)."""
MAX_GRAD_NORM = 1.0
"""Per-example clipping norm C: Opacus' tutorials' default."""
EXPECTED_BATCH = 16
"""Expected Poisson batch (q = EXPECTED_BATCH / n): what fits a few hundred steps into ~10 min on one core."""
STEPS = 120
"""Steps the noise is calibrated for (the accountant reports what the steps actually run spent)."""
LEARNING_RATE = 1e-4
"""AdamW's rate: a fine-tune of a trained model (the SFT rate, 1e-3, is for training from scratch)."""


@dataclass
class DpSgdConfig:
    rows: str  # JSONL of the private rows
    out: str
    exclude: list[str] = field(default_factory=list)  # JSONL files whose captions are dropped from `rows`
    init_from: str = str(DEFAULT_MODEL_DIR)
    target_epsilon: float = TARGET_EPSILON
    target_delta: float = TARGET_DELTA
    max_grad_norm: float = MAX_GRAD_NORM
    expected_batch: int = EXPECTED_BATCH
    steps: int = STEPS
    lr: float = LEARNING_RATE
    max_minutes: float = 10.0
    limit: int | None = None
    seed: int = 0


def poisson_batches(n: int, sample_rate: float, steps: int, generator: torch.Generator) -> list[list[int]]:
    """Per step, the rows drawn: each row independently with probability sample_rate (what the accountant assumes)."""
    return [torch.nonzero(torch.rand(n, generator=generator) < sample_rate).flatten().tolist() for _ in range(steps)]


def train_dp_sgd(cfg: DpSgdConfig) -> dict:
    """Fine-tune with DP-SGD; saves the model to cfg.out and returns the training record."""
    from opacus import GradSampleModule
    from opacus.accountants import RDPAccountant
    from opacus.accountants.utils import get_noise_multiplier
    from opacus.optimizers import DPOptimizer

    from command_model.baselines import finetune

    model, tokenizer = finetune.load_base(Path(cfg.init_from))
    rows, dropped = finetune.read_rows(Path(cfg.rows), cfg.exclude, cfg.limit)
    examples = finetune.encode(tokenizer, rows, model.config.n_positions)
    n = len(examples)
    if cfg.target_delta >= 1.0 / n:
        raise ValueError(f"delta {cfg.target_delta} is not below 1/n = {1.0 / n:.2e}")
    q = cfg.expected_batch / n
    sigma = get_noise_multiplier(target_epsilon=cfg.target_epsilon, target_delta=cfg.target_delta, sample_rate=q,
                                 steps=cfg.steps, accountant="rdp")
    for name, p in model.named_parameters():
        p.requires_grad = not name.startswith(("transformer.wte", "transformer.wpe"))
    trainable = [p for p in model.parameters() if p.requires_grad]
    gsm = GradSampleModule(model, loss_reduction="mean")
    optim = DPOptimizer(torch.optim.AdamW(trainable, lr=cfg.lr, weight_decay=0.0), noise_multiplier=sigma,
                        max_grad_norm=cfg.max_grad_norm, expected_batch_size=cfg.expected_batch, loss_reduction="mean")
    accountant = RDPAccountant()
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)  # the noise comes from torch's global generator (Opacus' secure_mode is off)
    started = time.monotonic()
    steps_done, losses, stop = 0, [], "steps done"
    for idx in poisson_batches(n, q, cfg.steps, gen):
        if time.monotonic() - started > cfg.max_minutes * 60:
            stop = "time limit"
            break
        accountant.step(noise_multiplier=sigma, sample_rate=q)
        steps_done += 1
        if not idx:  # an empty Poisson batch still counts as a step; there is nothing to release
            continue
        loss = finetune.per_example_loss(gsm, finetune.batch(tokenizer, [examples[i] for i in idx])).mean()
        loss.backward()
        optim.step()
        optim.zero_grad(set_to_none=True)
        losses.append(round(loss.item(), 5))
    wall = time.monotonic() - started
    gsm._close()  # removes Opacus' hooks and per-example gradients: the plain model is what is saved
    model.eval()
    record = {"method": "DP-SGD (Opacus DPOptimizer + GradSampleModule, RDP accountant)",
              "config": asdict(cfg), "private_rows": n, "dropped_as_evaluation_captions": dropped,
              "sample_rate": q, "noise_multiplier": sigma,
              "steps": steps_done, "stop_reason": stop,
              "epsilon": accountant.get_epsilon(delta=cfg.target_delta), "delta": cfg.target_delta,
              "trainable_parameters": sum(p.numel() for p in trainable),
              "frozen": ["transformer.wte (tied to lm_head)", "transformer.wpe"],
              "loss_first_last": [losses[:5], losses[-5:]], "wall_s": round(wall, 1),
              "threads": torch.get_num_threads(), "python": platform.python_version()}
    finetune.save(model, tokenizer, Path(cfg.out), record)
    return record
