"""`privswarm dataset ...`: generate the synthetic caption -> command dataset."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(help="The synthetic caption -> command dataset (generated, not committed).", no_args_is_help=True)


@app.command("generate")
def generate(
    out: Annotated[Path, typer.Option("--out", help="Directory for train/val/test/heldout .jsonl and manifest.json "
                                      "(created if missing; existing files are overwritten).",
                                      file_okay=False)] = Path("data/dataset"),
    n: Annotated[int, typer.Option("--n", min=10, help="Samples in train + val + test (split 80/10/10).")] = 30000,
    seed: Annotated[int, typer.Option("--seed", help="Seed: the same seed writes byte-identical files.")] = 0,
    heldout: Annotated[int, typer.Option("--heldout", min=0, help="Samples in heldout.jsonl, written in the "
                                         "held-out style family only.")] = 1000,
) -> None:
    """Generate the dataset with the rule-based expert's labels and print its counts."""
    from scenarios.dataset.generator import write_dataset

    console = Console()
    start = time.perf_counter()
    with Progress(TextColumn("generating"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as bar:
        task = bar.add_task("samples", total=n + heldout)
        manifest = write_dataset(out, n=n, seed=seed, heldout=heldout,
                                 progress=lambda done, total: bar.update(task, completed=done))
    elapsed = time.perf_counter() - start
    counts = manifest["counts"]
    console.print(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in counts.items())
                  + f" (seed {seed}, generator v{manifest['generator_version']}, {elapsed:.1f} s)")
    table = Table("command type", "train+val+test", "heldout")
    pool, held = manifest["pool"]["command_types"], manifest["heldout"]["command_types"]
    for kind in sorted(set(pool) | set(held)):
        table.add_row(kind, str(pool.get(kind, 0)), str(held.get(kind, 0)))
    console.print(table)
    levels = manifest["pool"]["levels"]
    console.print("levels: " + ", ".join(f"{k}: {v}" for k, v in levels.items()))
