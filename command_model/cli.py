"""`privswarm train sft` and `privswarm eval`: train and evaluate the command model."""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer

from command_model import DEFAULT_MODEL_DIR

train_app = typer.Typer(help="Train the command model.", no_args_is_help=True)


@train_app.command("sft")
def sft(
    dataset: Path = typer.Option(Path("data/dataset"), help="directory with train.jsonl and val.jsonl"),
    out: Path = typer.Option(Path("runs/sft"), help="output directory (best model + checkpoint/)"),
    epochs: int = typer.Option(8),
    batch_size: int = typer.Option(32),
    lr: float = typer.Option(1e-3),
    dropout: float = typer.Option(0.1, help="residual, embedding and attention dropout"),
    eval_every: int = typer.Option(250, help="steps between validation passes and checkpoints"),
    patience: int = typer.Option(4, help="validation passes without improvement before early stopping"),
    max_minutes: float = typer.Option(None, help="stop (keeping the best model) after this long"),
    train_limit: int = typer.Option(None, help="use only the first N training rows"),
    exact: bool = typer.Option(False, "--exact", help="train with exact GELU/softmax instead of the MPC ones"),
    resume: bool = typer.Option(False, "--resume", help="continue from <out>/checkpoint"),
    init_from: Path = typer.Option(None, help="start from this saved model (weights and tokenizer), new optimizer"),
    threads: int = typer.Option(2, help="torch threads"),
    compile_kernels: bool = typer.Option(True, "--compile/--no-compile",
                                         help="torch.compile the MPC GELU/softmax (faster steps, minutes to compile)"),
    seed: int = typer.Option(0),
) -> None:
    """Supervised fine-tuning (AdamW, warm-up + linear decay, early stopping on validation loss)."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from command_model.train import TrainConfig, train

    cfg = TrainConfig(dataset=str(dataset), out=str(out), epochs=epochs, batch_size=batch_size, lr=lr, dropout=dropout,
                      eval_every=eval_every, patience=patience, max_minutes=max_minutes, train_limit=train_limit,
                      mpc_aware=not exact, threads=threads, seed=seed,
                      compile=compile_kernels, init_from=str(init_from) if init_from else None)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TimeRemainingColumn())
    with Progress(*columns) as progress:
        report = train(cfg, resume=resume, progress=progress)
    typer.echo(f"{report['stop_reason']}: {report['steps']} steps, best validation loss "
               f"{report['best_val_loss']:.4f}, {report['wall_minutes']} min; model in {out}")


@train_app.command("lean")
def lean_command(
    dataset: list[Path] = typer.Option(..., "--dataset", help="training JSONL file(s); repeat the option"),
    val: Path = typer.Option(Path("data/dataset/val.jsonl"), help="validation JSONL (its first --val-limit rows)"),
    exclude: list[Path] = typer.Option([], "--exclude", help="JSONL files whose captions never enter training "
                                       "(the reported splits)"),
    out: Path = typer.Option(Path("runs/lean"), help="output model directory (the best validation model)"),
    init_from: Path = typer.Option(DEFAULT_MODEL_DIR, help="a GPT-2 command model (converted) or a lean one"),
    tokenizer: Path = typer.Option(None, help="the BPE tokenizer's directory (default: --init-from's)"),
    max_minutes: float = typer.Option(50.0, help="wall-clock budget; the learning rate decays over it"),
    batch_size: int = typer.Option(32),
    lr: float = typer.Option(5e-4),
    warmup_steps: int = typer.Option(150),
    eval_every: int = typer.Option(400),
    val_limit: int = typer.Option(600),
    threads: int = typer.Option(2),
    seed: int = typer.Option(0),
) -> None:
    """Train the MPC-lean command model (command_model.lean_train): one pass writes the command's codec tokens."""
    from command_model.lean_train import LeanTrainConfig, train

    cfg = LeanTrainConfig(datasets=[str(d) for d in dataset], val=str(val), out=str(out), init_from=str(init_from),
                          tokenizer=str(tokenizer) if tokenizer else None, max_minutes=max_minutes,
                          batch_size=batch_size, lr=lr, warmup_steps=warmup_steps, eval_every=eval_every,
                          val_limit=val_limit, threads=threads, seed=seed, exclude=[str(e) for e in exclude])
    report = train(cfg)
    typer.echo(f"{report['steps']} steps, best validation exact match {100 * report['best_val_exact']:.1f} %, "
               f"{report['wall_minutes']} min; model in {out}")


def eval_command(
    model: Path = typer.Option(DEFAULT_MODEL_DIR, help="model directory (default: the shipped model)"),
    dataset: Path = typer.Option(Path("data/dataset")),
    splits: str = typer.Option("test,heldout", help="comma-separated splits to evaluate"),
    limit: int = typer.Option(None, help="evaluate only the first N rows of each split"),
    functions: str = typer.Option("mpc", help="'mpc' (plaintext with the secure runtime's GELU/softmax), 'exact', "
                                  "or 'secure' (three in-process parties under secret sharing: slow, use --limit)"),
    baselines: bool = typer.Option(True, help="also score the untuned model and the expert's own text"),
    out: Path = typer.Option(Path("bench-results/eval.json"), help="JSON report"),
    threads: int = typer.Option(2),
) -> None:
    """Evaluate a command model on dataset splits; prints a table and writes JSON."""
    import torch

    from command_model import data, evaluate
    from command_model.generate import generate_commands, load_model
    from command_model.train import TrainConfig, build_model, machine_facts

    torch.set_num_threads(threads)
    net, tokenizer = load_model(model, "exact" if functions == "exact" else "mpc")
    results: dict[str, dict] = {}
    timings: dict[str, float] = {}
    for split in [s.strip() for s in splits.split(",") if s.strip()]:
        path = dataset / f"{split}.jsonl"
        if not path.exists():
            typer.echo(f"skipping split '{split}': {path} not found")
            continue
        rows = data.read_jsonl(path, limit)
        captions, refs = [r["caption"] for r in rows], [r["command"] for r in rows]
        started = time.perf_counter()
        if functions == "secure":
            from command_model.secure_eval import secure_generate_commands

            preds = secure_generate_commands(model, captions)
        else:
            preds = generate_commands(net, tokenizer, captions)
        timings[split] = time.perf_counter() - started
        results[f"model ({functions}) / {split}"] = evaluate.evaluate_texts(preds, refs)
        rules = _expert_rules(rows)
        if rules is not None:
            results[f"model ({functions}) / {split}"]["exact_match_by_rule"] = evaluate.exact_match_by_rule(
                preds, refs, rules)
        if functions == "secure":  # does plaintext with the same functions predict the secure output?
            plain = generate_commands(net, tokenizer, captions)
            agree = sum(a == b for a, b in zip(plain, preds, strict=True)) / max(len(preds), 1)
            results[f"model (mpc plaintext) / {split}"] = evaluate.evaluate_texts(plain, refs)
            results[f"model (mpc plaintext) / {split}"]["agreement_with_secure"] = agree
        if baselines and functions != "secure":
            untuned = _untuned(net, build_model, TrainConfig)
            results[f"untuned same shape / {split}"] = evaluate.evaluate_texts(
                generate_commands(untuned, tokenizer, captions), refs)
            results[f"expert text (upper bound) / {split}"] = evaluate.evaluate_texts(list(refs), refs)
    report = {"model": str(model), "functions": functions, "results": results,
              "generation_seconds": timings, "machine": machine_facts()}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    typer.echo(evaluate.table(results))
    for name, r in results.items():
        if "exact_match_by_rule" in r:
            typer.echo(f"\n{name}, by expert rule:\n{evaluate.rule_table(r['exact_match_by_rule'])}")
    typer.echo(f"report: {out}")


def _untuned(net, build_model, train_config):
    """A model of the same shape with its initial random weights (the floor any training must clear)."""
    from command_model import lean

    if isinstance(net, lean.LeanCommandModel):
        import torch

        torch.manual_seed(0)
        return lean.LeanCommandModel(net.cfg).eval()
    c = net.config
    return build_model(train_config(n_layer=c.n_layer, n_embd=c.n_embd, n_head=c.n_head, n_positions=c.n_positions),
                       c.vocab_size, c.eos_token_id).eval()


def _expert_rules(rows: list[dict]) -> list[str] | None:
    """The expert rule that decides each row's state, or None when a row has no state (a foreign dataset)."""
    if not all("state" in r for r in rows):
        return None
    from uav_node.language.expert import decide
    from uav_node.language.mission_state import MissionState

    return [decide(MissionState.model_validate(r["state"])).rule for r in rows]


@train_app.command("card")
def card(
    model_dir: Path = typer.Option(DEFAULT_MODEL_DIR, help="model directory with training.json"),
    eval_json: list[Path] = typer.Option(..., "--eval-json", help="report(s) written by privswarm eval"),
    train_command: str = typer.Option(..., help="the command line that trained the model"),
    eval_command: list[str] = typer.Option([], "--eval-command", help="the command lines that evaluated it"),
    previous_json: list[Path] = typer.Option([], "--previous-json",
                                             help="report(s) of the model this one replaces, on the same splits "
                                             "(a table in the history README)"),
    history_dir: Path = typer.Option(None, help="the model's history (dataset.json, training_stageN.json, eval "
                                     "records); its README.md is rewritten below its preface. Default: "
                                     "docs/model-history for the shipped model in a repository checkout"),
) -> None:
    """Write the model card (README.md) from the run's figures, and the history README when there is a history."""
    from command_model.card import HISTORY_DIR, write_card

    if history_dir is None and model_dir.resolve() == DEFAULT_MODEL_DIR.resolve() and HISTORY_DIR.is_dir():
        history_dir = HISTORY_DIR
    if previous_json and history_dir is None:
        raise typer.BadParameter("--previous-json needs --history-dir (the replaced model's table goes there)")
    card = write_card(model_dir, eval_json, train_command, eval_command, previous_json, history_dir)
    typer.echo(f"wrote {card}" + (f" and {history_dir / 'README.md'}" if history_dir is not None else ""))
