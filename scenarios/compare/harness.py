"""`privswarm compare`: every Table III approach on the same test captions, in one run.

Rows: the plaintext model on a server; DP at inference (the UAV privatises its caption, `dp_text`) over an epsilon
sweep, with and without noise on numbers; DP-SGD and FedAvg fine-tunes (`dp_sgd`, `federated`, trained here or
reused when a saved model's recorded config is the one asked for); the MPC path (`secure_row`) on the first
`secure_captions` of the same captions. Accuracy is measured on the first `captions` rows of the test split, which
no model here was tuned on (the fine-tunes' rows are a separately seeded dataset with the evaluation captions
removed). Latency is per command, one caption at a time, on the first `latency_captions` captions, and is given
beside the plaintext model's in the same run as a ratio.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from command_model import DEFAULT_MODEL_DIR

PRIVATE_SEED = 1
"""The fine-tunes' private rows: the dataset generator at another seed than the shipped model's (0)."""
PRIVATE_N = 6000
"""Rows of that dataset (80 % train: 4,800, what the DP-SGD and FedAvg fine-tunes use)."""
EPSILONS = (1.0, 2.0, 4.0, 8.0, 16.0)
"""The DP-at-inference sweep: per-word (and per-number-unit) epsilon (the issue's 1, 2, 4, 8, 16)."""


@dataclass
class CompareConfig:
    captions: int = 200
    dataset: str = "data/dataset"
    private_dir: str = "data/private"
    model: str = str(DEFAULT_MODEL_DIR)
    out: str = "bench-results/compare"
    train_dir: str = "runs/compare"
    epsilons: tuple[float, ...] = EPSILONS
    secure_captions: int = 4
    latency_captions: int = 20
    train_minutes: float = 10.0
    retrain: bool = False
    seed: int = 0
    skip: list[str] = field(default_factory=list)  # rows not to run: "dp-sgd", "fedavg", "mpc"


def _log(msg: str) -> None:
    print(f"[compare {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def ensure_private_rows(cfg: CompareConfig) -> Path:
    """The fine-tunes' rows (generated once, seeded)."""
    path = Path(cfg.private_dir) / "train.jsonl"
    if not path.exists():
        from scenarios.dataset.generator import write_dataset

        _log(f"generating the private rows in {cfg.private_dir} (seed {PRIVATE_SEED})")
        write_dataset(cfg.private_dir, n=PRIVATE_N, seed=PRIVATE_SEED, heldout=0)
    return path


def _evaluation_files(cfg: CompareConfig) -> list[str]:
    d = Path(cfg.dataset)
    return [str(d / f"{s}.jsonl") for s in ("test", "val", "heldout") if (d / f"{s}.jsonl").exists()]


def ensure_trained(kind: str, cfg: CompareConfig) -> tuple[Path, dict, bool]:
    """The DP-SGD or FedAvg model dir, its training record, and whether it was reused from an earlier run."""
    import json

    from command_model.baselines import dp_sgd, federated

    out = Path(cfg.train_dir) / kind
    rows = str(ensure_private_rows(cfg))
    common = {"rows": rows, "out": str(out), "exclude": _evaluation_files(cfg), "init_from": cfg.model,
              "max_minutes": cfg.train_minutes, "seed": cfg.seed}
    tcfg = dp_sgd.DpSgdConfig(**common) if kind == "dp-sgd" else federated.FedConfig(**common)
    saved = out / "training.json"
    if saved.exists() and not cfg.retrain:
        record = json.loads(saved.read_text())
        if record.get("config") == asdict(tcfg):
            _log(f"{kind}: reusing {out} (same config, trained in {record['wall_s']} s)")
            return out, record, True
    _log(f"{kind}: training into {out} (at most {cfg.train_minutes} min)")
    record = dp_sgd.train_dp_sgd(tcfg) if kind == "dp-sgd" else federated.train_federated(tcfg)
    return out, record, False


def per_command_ms(model, tokenizer, captions: list[str]) -> list[float]:
    """Wall ms of generating each caption's command alone (batch 1), as a server or a UAV serves one request."""
    from command_model.generate import generate_commands

    generate_commands(model, tokenizer, captions[:2], batch_size=1)  # warm-up: first calls pay for lazy set-up
    times = []
    for c in captions:
        t0 = time.perf_counter()
        generate_commands(model, tokenizer, [c], batch_size=1)
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def score(preds: list[str], refs: list[str], embedder) -> dict:
    from command_model import evaluate

    m = evaluate.command_metrics(preds, refs)
    sim = evaluate.similarity_metrics(preds, refs, embedder)
    return {"n": m["n"], "exact_match": m["exact_match"], "parse_rate": m["parse_rate"],
            "cosine": sim["cosine"]["mean"], "bertscore_f1": sim["bertscore_f1"]["mean"]}


def text_bytes(captions: list[str], commands: list[str]) -> float:
    """Mean UTF-8 bytes of a caption up and its command down (the payload, without transport framing)."""
    return float(np.mean([len(c.encode()) + len(k.encode()) for c, k in zip(captions, commands, strict=True)]))


def _median(v: list[float]) -> float:
    return float(np.median(v)) if v else float("nan")


def run_compare(cfg: CompareConfig) -> dict:
    """Every row on the same captions; returns the comparison (also what comparison.json holds)."""
    import torch

    from command_model import data
    from command_model import text_metrics as tm
    from command_model.baselines import dp_text
    from command_model.generate import generate_commands, load_model
    from command_model.train import machine_facts

    torch.set_num_threads(1)  # the machine is shared; every latency here is single-threaded
    load_start, started = os.getloadavg(), time.monotonic()
    ds = Path(cfg.dataset)
    rows = data.read_jsonl(ds / "test.jsonl", cfg.captions)
    captions, refs = [r["caption"] for r in rows], [r["command"] for r in rows]
    lat_caps = captions[: cfg.latency_captions]
    embedder = tm.default_embedder()
    out: dict = {"config": asdict(cfg), "captions": len(captions), "rows": {}, "dp_inference_sweep": {}}

    _log(f"plaintext model on {len(captions)} test captions")
    model, tok = load_model(Path(cfg.model), "mpc")
    plain = generate_commands(model, tok, captions)
    plain_ms = per_command_ms(model, tok, lat_caps)
    base_ms = _median(plain_ms)
    out["rows"]["plaintext"] = score(plain, refs, embedder) | {
        "latency_ms": base_ms, "latency_ratio": 1.0, "bytes_per_command": text_bytes(captions, plain)}

    _log("DP at inference: building the word groups over the training captions' vocabulary")
    train_caps = [r["caption"] for r in data.read_jsonl(ds / "train.jsonl")]
    priv = dp_text.build_privatizer(train_caps, embedder)
    out["dp_inference_groups"] = {"vocabulary": len(priv.groups.words), "groups": len(priv.groups.members),
                                  "group_size": dp_text.GROUP_SIZE, "number_unit": dp_text.NUMBER_UNIT}
    for mode, numbers in (("words+numbers", True), ("words only", False)):
        curve = []
        for eps in cfg.epsilons:
            rng = np.random.default_rng(cfg.seed)
            t0 = time.perf_counter()
            released = [priv.privatize(c, eps, eps if numbers else None, rng) for c in captions]
            priv_ms = (time.perf_counter() - t0) * 1e3 / len(captions)
            texts = [t for t, _ in released]
            preds = generate_commands(model, tok, texts)
            server_ms = _median(per_command_ms(model, tok, texts[: cfg.latency_captions]))
            eps_cap = [a.eps_caption for _, a in released]
            point = score(preds, refs, embedder) | {
                "eps_word": eps, "eps_number": eps if numbers else None,
                # None: numbers in the clear, so no finite epsilon covers the caption
                "eps_caption_mean": float(np.mean(eps_cap)) if numbers else None,
                "eps_caption_max": float(np.max(eps_cap)) if numbers else None,
                "words_changed": float(np.mean([sum(a != b for a, b in zip(dp_text.caption_words(t),
                                                                             dp_text.caption_words(c), strict=False))
                                                / max(1, len(dp_text.caption_words(c)))
                                                for t, c in zip(texts, captions, strict=True)])),
                "privatize_ms": priv_ms, "latency_ms": priv_ms + server_ms,
                "latency_ratio": (priv_ms + server_ms) / base_ms, "bytes_per_command": text_bytes(texts, preds),
                "example": texts[0]}
            curve.append(point)
            _log(f"DP at inference ({mode}) eps {eps:g}: exact match {point['exact_match']:.3f}")
        out["dp_inference_sweep"][mode] = curve

    for kind in ("dp-sgd", "fedavg"):
        if kind in cfg.skip:
            continue
        mdir, record, reused = ensure_trained(kind, cfg)
        net, ntok = load_model(mdir, "mpc")
        preds = generate_commands(net, ntok, captions)
        ms = _median(per_command_ms(net, ntok, lat_caps))
        row = score(preds, refs, embedder) | {"latency_ms": ms, "latency_ratio": ms / base_ms,
                                              "training": record, "training_reused": reused, "model_dir": str(mdir)}
        if kind == "dp-sgd":
            row["bytes_per_command"] = text_bytes(captions, preds)
        else:  # onboard inference: nothing leaves the UAV per command; training traffic is per client
            row["bytes_per_command"] = 0.0
        out["rows"][kind] = row
        _log(f"{kind}: exact match {row['exact_match']:.3f}")

    if "mpc" not in cfg.skip and cfg.secure_captions > 0:
        from command_model.baselines.secure_row import secure_commands

        k = min(cfg.secure_captions, len(captions))
        _log(f"MPC: {k} captions under 3-party secret sharing in batches of 4, every decode step (slow)")
        sec = secure_commands(Path(cfg.model), captions[:k])
        agree = sum(a == b for a, b in zip(sec["commands"], plain[:k], strict=True))
        out["rows"]["mpc"] = score(sec["commands"], refs[:k], embedder) | {
            "latency_ms": sec["wall_s"] * 1e3, "latency_ratio": sec["wall_s"] * 1e3 / base_ms,
            "bytes_per_command": sec["party_bytes_per_command"] + sec["uav_upload_bytes_per_command"]
            + sec["uav_download_bytes_per_command"],
            "agreement_with_plaintext": agree, "agreement_of": k,
            "plaintext_mirror_exact_match_all": out["rows"]["plaintext"]["exact_match"],
            "secure": {key: v for key, v in sec.items() if key != "commands"}}
        _log(f"MPC: {agree}/{k} equal to plaintext, median batch wall {sec['wall_s']:.1f} s")

    out["load_average"] = {"start": load_start, "end": os.getloadavg()}
    out["wall_s"] = round(time.monotonic() - started, 1)
    out["machine"] = machine_facts()
    out["measured_at"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    return out
