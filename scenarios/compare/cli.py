"""`privswarm compare`: run every Table III approach on the same test captions; write JSON, PNG and the table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from command_model import DEFAULT_MODEL_DIR
from scenarios.compare.harness import EPSILONS


def compare_command(
    captions: Annotated[int, typer.Option("--captions", min=1, help="Test captions every row is measured on "
                                          "(the first N of test.jsonl).")] = 200,
    dataset: Annotated[Path, typer.Option("--dataset", help="The dataset (test.jsonl evaluated; train.jsonl's "
                                          "vocabulary for the DP word groups).", file_okay=False)] = Path(
                                              "data/dataset"),
    model: Annotated[Path, typer.Option("--model", help="The plaintext/MPC model and the fine-tunes' base.",
                                        file_okay=False)] = DEFAULT_MODEL_DIR,
    private_dir: Annotated[Path, typer.Option("--private-dir", help="The fine-tunes' rows (generated at seed 1 "
                                              "if missing).", file_okay=False)] = Path("data/private"),
    out: Annotated[Path, typer.Option("--out", help="Directory for comparison.json, comparison.png, "
                                      "table3.md.", file_okay=False)] = Path("bench-results/compare"),
    train_dir: Annotated[Path, typer.Option("--train-dir", help="Where the DP-SGD and FedAvg models are trained "
                                            "(reused when their recorded config matches).",
                                            file_okay=False)] = Path("runs/compare"),
    epsilons: Annotated[str, typer.Option("--epsilons", help="DP-at-inference sweep, per word and per number "
                                          "unit.")] = ",".join(f"{e:g}" for e in EPSILONS),
    secure_captions: Annotated[int, typer.Option("--secure-captions", min=0, help="Captions run under MPC (one "
                                                 "batch, all decode steps; 0 skips the row).")] = 4,
    latency_captions: Annotated[int, typer.Option("--latency-captions", min=1, help="Captions timed one at a "
                                                  "time per row.")] = 20,
    train_minutes: Annotated[float, typer.Option("--train-minutes", min=0.5, help="Wall budget of each "
                                                 "fine-tune.")] = 10.0,
    retrain: Annotated[bool, typer.Option("--retrain", help="Train the fine-tunes even if saved ones match.")] = False,
    skip: Annotated[list[str] | None, typer.Option("--skip", help="Rows to leave out: dp-sgd, fedavg, mpc "
                                                   "(repeatable).")] = None,
) -> None:
    """Table III measured: plaintext, DP at inference (eps sweep), DP-SGD, FedAvg and MPC on the same captions."""
    from scenarios.compare.harness import CompareConfig, run_compare
    from scenarios.compare.plot import plot_comparison
    from scenarios.compare.table import footnote, table3

    bad = set(skip or []) - {"dp-sgd", "fedavg", "mpc"}
    if bad:
        raise typer.BadParameter(f"unknown rows {sorted(bad)}", param_hint="--skip")
    if not (dataset / "test.jsonl").exists():
        typer.echo(f"privswarm compare: {dataset / 'test.jsonl'} not found (privswarm dataset generate --out "
                   f"{dataset})", err=True)
        raise typer.Exit(code=2)
    cfg = CompareConfig(captions=captions, dataset=str(dataset), private_dir=str(private_dir), model=str(model),
                        out=str(out), train_dir=str(train_dir),
                        epsilons=tuple(float(e) for e in epsilons.split(",") if e.strip()),
                        secure_captions=secure_captions, latency_captions=latency_captions,
                        train_minutes=train_minutes, retrain=retrain, skip=list(skip or []))
    comparison = run_compare(cfg)
    out.mkdir(parents=True, exist_ok=True)
    (out / "comparison.json").write_text(json.dumps(comparison, indent=1, default=str))
    plot_comparison(comparison, out / "comparison.png")
    text = "Table III (measured, one run)\n\n" + table3(comparison) + "\n\n" + footnote(comparison) + "\n"
    (out / "table3.md").write_text(text)
    typer.echo(text)
    typer.echo(f"wrote {out / 'comparison.json'}, {out / 'comparison.png'}, {out / 'table3.md'}")
