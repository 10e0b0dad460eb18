"""`privswarm demo` and `privswarm scale`: the end-to-end secure mission and its scaling sweep."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from scenarios.demo.metrics import CPU_WATTS_PER_CORE


def demo_command(
    scenario: Annotated[str, typer.Option("--scenario", help="A shipped scenario (urban-4-compact, the default "
                                          "short mission; urban-2 ... urban-16) or a YAML/JSON file.")
                        ] = "urban-4-compact",
    missions: Annotated[int, typer.Option("--missions", min=1, help="Missions to fly, one after another "
                                          "(seeds SEED, SEED+1, ...).")] = 1,
    report: Annotated[Path, typer.Option("--report", help="Report directory (created): metrics.json, "
                                         "cycles.json, plots, report.md and each mission's run directory with "
                                         "every process's log.")] = Path("demo-report"),
    deployment: Annotated[Path | None, typer.Option("--deployment", help="Deployment directory to use or "
                                                    "create (keys, weight shares); default: a new temporary "
                                                    "one, removed at the end.")] = None,
    source: Annotated[str, typer.Option("--source", help="The nodes' command source: secure (the three parties), "
                                        "plaintext (local model) or expert (rules).")] = "secure",
    model: Annotated[Path | None, typer.Option("--model", help="Command model directory (default: the shipped "
                                               "command_model/default).", file_okay=False)] = None,
    period: Annotated[float, typer.Option("--period", min=0.1, help="Decision period per UAV, s (a longer cycle "
                                          "starts the next at once).")] = 1.0,
    max_cycles: Annotated[int | None, typer.Option("--max-cycles", min=1, help="Stop each node after this many "
                                                   "cycles.")] = None,
    max_wall: Annotated[float, typer.Option("--max-wall", min=0.0, help="Stop each mission after this many wall "
                                            "seconds (the UAVs land where they are); 0: no limit.")] = 1800.0,
    mission_duration: Annotated[float | None, typer.Option("--mission-duration", min=1.0, help="Mission seconds "
                                                           "after which the swarm returns home.")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the first mission's gusts.")] = 0,
    plaintext_check: Annotated[bool, typer.Option("--plaintext-check/--no-plaintext-check", help="Re-run the "
                                                  "plaintext model on every secure cycle's caption (Table III)."
                                                  )] = True,
    cpu_watts: Annotated[float, typer.Option("--cpu-watts", min=0.0, help="Watts per busy core for the compute "
                                             "energy estimate.")] = CPU_WATTS_PER_CORE,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Live progress display.")] = True,
) -> None:
    """Fly a swarm mission with every command generated under MPC, then write the report."""
    from scenarios.demo.run import DemoSettings, run_demo

    if source not in ("secure", "plaintext", "expert"):
        raise typer.BadParameter("--source must be secure, plaintext or expert")
    settings = DemoSettings(scenario=scenario, model_dir=model, source=source, period_s=period,
                            max_cycles=max_cycles, max_wall_s=max_wall or None, mission_duration_s=mission_duration,
                            seed=seed, progress=progress)
    from scenarios.demo.run import DemoError
    from uav_node.world.scenario import ScenarioError

    try:
        metrics = run_demo(settings, report, missions=missions, deployment_dir=deployment,
                           plaintext_check=plaintext_check, cpu_watts=cpu_watts, echo=typer.echo)
    except (DemoError, ScenarioError) as exc:
        typer.echo(f"privswarm demo: {exc}", err=True)
        raise typer.Exit(code=2) from exc
    if not finish(metrics, report, "privswarm demo") or any(
            m["run"]["ended"] in ("failed", "interrupted") for m in metrics["missions"]):
        raise typer.Exit(code=1)


def finish(metrics: dict, report: Path, command: str) -> bool:
    """Print each mission's end-of-run lines and the report's path; say what is missing from the records.

    Returns False when the report is incomplete (a node's records missing, or fewer than the parties served)."""
    from scenarios.demo.metrics import coverage_problems
    from scenarios.demo.report import end_of_run_lines

    problems = []
    for k, m in enumerate(metrics["missions"]):
        prefix = f"mission {k + 1}: " if len(metrics["missions"]) > 1 else ""
        for line in end_of_run_lines(m):
            typer.echo(prefix + line)
        problems += [prefix + p for p in coverage_problems(m)]
    report = report.resolve()
    typer.echo(f"report: {report / 'report.md'} (metrics: {report / 'metrics.json'})")
    for p in problems:
        typer.echo(f"{command}: the report is incomplete: {p}", err=True)
    return not problems


def scale_command(
    sizes: Annotated[str, typer.Option("--sizes", help="Comma-separated swarm sizes; size N flies the shipped "
                                       "scenario urban-N.")] = "2,3,4,8,16",
    report: Annotated[Path, typer.Option("--report", help="Report directory (one sub-report per size, plus "
                                         "scaling.json and scaling.png).")] = Path("scale-report"),
    max_cycles: Annotated[int, typer.Option("--max-cycles", min=1, help="Decision cycles per node and "
                                            "size.")] = 5,
    source: Annotated[str, typer.Option("--source", help="secure, plaintext or expert.")] = "secure",
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Live progress display.")] = True,
) -> None:
    """Fly the same mission per swarm size and plot latency and communication against the size."""
    from scenarios.demo.metrics import coverage_problems
    from scenarios.demo.report import TABLE2_HEAD, plot_scaling, table2_row
    from scenarios.demo.run import DemoSettings, run_demo

    rows, table, incomplete = [], [], []
    for n in [int(x) for x in sizes.split(",") if x.strip()]:
        settings = DemoSettings(scenario=f"urban-{n}", source=source, max_cycles=max_cycles, progress=progress)
        metrics = run_demo(settings, report / f"size-{n}", plaintext_check=False, echo=typer.echo)
        m = metrics["missions"][0]
        rows.append(_scale_row(n, m))
        table.append(table2_row(m))
        typer.echo(json.dumps(rows[-1]))
        incomplete += [f"size {n}: {p}" for p in coverage_problems(m)]
        if m["run"]["ended"] in ("failed", "interrupted"):
            break
    report.mkdir(parents=True, exist_ok=True)
    (report / "scaling.json").write_text(json.dumps(rows, indent=1))
    plot_scaling(rows, report / "scaling.png")
    (report / "report.md").write_text(
        f"# Scaling: {source} commands, {max_cycles} decision cycles per UAV\n\n"
        "Table II (per swarm size; definitions in scenarios/demo/metrics.py):\n\n"
        + TABLE2_HEAD + "\n" + "\n".join(table) + "\n\n![scaling](scaling.png)\n")
    typer.echo(f"scaling: {report / 'report.md'}, {report / 'scaling.json'}, {report / 'scaling.png'}")
    for p in incomplete:
        typer.echo(f"privswarm scale: the report is incomplete: {p}", err=True)
    if incomplete or any(r["ended"] in ("failed", "interrupted") for r in rows):
        raise typer.Exit(code=1)


def _scale_row(n: int, m: dict) -> dict:
    lat = m["latency_ms"]
    party_bytes = sum(v.get("total", 0) for k, v in m["communication_bytes"].items()
                      if k.startswith("party") and "->" not in k)
    return {"uavs": n, "ended": m["run"]["ended"], "cycles": m["cycles"],
            "decision_ms_median": m["decision_ms"].get("median"),
            "mpc_ms_median": (lat["mpc_prefill"].get("median") or 0) + (lat["mpc_decode"].get("median") or 0),
            "batch_size_median": m["batch_size"].get("median"),
            "party_bytes_per_command": party_bytes / max(1, m["cycles"]),
            "party_bytes_total": party_bytes, "wall_s": m["run"]["wall_s"]}


def report_command(
    report: Annotated[Path, typer.Argument(help="A report directory written by privswarm demo.", file_okay=False)],
    plaintext_check: Annotated[bool, typer.Option("--plaintext-check/--no-plaintext-check", help="Re-run the "
                                                  "plaintext model on every secure cycle's caption.")] = True,
    cpu_watts: Annotated[float, typer.Option("--cpu-watts", min=0.0, help="Watts per busy core for the compute "
                                             "energy estimate.")] = CPU_WATTS_PER_CORE,
) -> None:
    """Recompute a demo's metrics and report from its run directories (logs, records, trace)."""
    from scenarios.demo.run import DemoError, rebuild_report

    try:
        metrics = rebuild_report(report, plaintext_check=plaintext_check, cpu_watts=cpu_watts)
    except DemoError as exc:
        typer.echo(f"privswarm report: {exc}", err=True)
        raise typer.Exit(code=2) from exc
    if not finish(metrics, report, "privswarm report"):
        raise typer.Exit(code=1)
