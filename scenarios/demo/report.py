"""The demo's report: metrics.json, cycles.json, PNG plots and a one-page report.md.

Tables follow the seed paper's evaluation: Table II (computation, communication, energy and memory
per swarm size) and Table III (accuracy and latency, secure beside plaintext, from the same run).
Every figure comes from `scenarios.demo.metrics` (measured in the run); nothing is copied from
the paper.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.demo.metrics import LATENCY_PARTS, MPC_PHASES, read_jsonl

PLOTS = ("trajectories_3d.png", "formation_spacing.png", "latency_breakdown.png", "communication.png")
DEFAULT_COMPARISON = Path("bench-results/compare/comparison.json")
"""Where `privswarm compare` writes its figures: Table III's other approaches, when present."""


def _fmt(v: Any, digits: int = 1, unit: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}{unit}"
    return f"{v}{unit}"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectories(run_dir: Path, scenario, out: Path) -> None:
    plt = _plt()
    trace = [s for s in read_jsonl(run_dir / "trace.jsonl") if s.get("type") == "sample"]
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(projection="3d")
    for b in scenario.buildings:  # footprint outlines at roof height, with corner posts
        x0, x1 = b.x - b.size_x / 2, b.x + b.size_x / 2
        y0, y1 = b.y - b.size_y / 2, b.y + b.size_y / 2
        ax.bar3d(y0, x0, 0, y1 - y0, x1 - x0, b.height, color="0.7", alpha=0.25, shade=False, edgecolor="0.5")
    for z in scenario.no_fly_zones:
        v = np.asarray(z.vertices(), dtype=float)
        v = np.vstack([v, v[:1]])
        for alt in (z.min_altitude, min(z.max_altitude, 60.0)):
            ax.plot(v[:, 1], v[:, 0], np.full(len(v), alt), color="red", lw=1)
        ax.text(v[0, 1], v[0, 0], min(z.max_altitude, 60.0), z.name, color="red", fontsize=7)
    if trace:
        pos = np.array([s["pos"] for s in trace], dtype=float)  # (T, n, 3) NED
        for u in range(pos.shape[1]):
            ax.plot(pos[:, u, 1], pos[:, u, 0], -pos[:, u, 2], lw=1.2, label=f"uav-{u}")
        obst = [s.get("obstacles", []) for s in trace]
        if obst and obst[0]:
            o = np.array(obst, dtype=float)
            for k, o_ in enumerate(scenario.dynamic_obstacles):
                ax.plot(o[:, k, 1], o[:, k, 0], -o[:, k, 2], ls=":", lw=0.8, color="k",
                        label=o_.name if k == 0 else None)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("up (m)")
    ax.set_title("Flown trajectories (simulator truth), buildings, no-fly zones (red), moving obstacles (dotted)")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_formation(run_dir: Path, spacing: float | None, out: Path) -> None:
    plt = _plt()
    trace = [s for s in read_jsonl(run_dir / "trace.jsonl") if s.get("type") == "sample"]
    fig, ax = plt.subplots(figsize=(9, 3.5))
    if trace:
        t = np.array([s["t"] for s in trace])
        pos = np.array([s["pos"] for s in trace], dtype=float)
        landed = np.array([s["landed"] for s in trace], dtype=bool)
        if pos.shape[1] > 1:
            d = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
            idx = np.arange(pos.shape[1])
            d[:, idx, idx] = np.inf
            nn = d.min(axis=2)
            nn[landed] = np.nan
            for u in range(pos.shape[1]):
                ax.plot(t, nn[:, u], lw=1, label=f"uav-{u}")
    if spacing is not None:
        ax.axhline(spacing, color="k", ls="--", lw=0.8, label=f"formation spacing {spacing:g} m")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("nearest UAV (m)")
    ax.set_title("Formation spacing: each airborne UAV's distance to its nearest neighbour")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _stacked_bars(ax, x, series: dict[str, list[float]], **bar) -> None:
    """One bar per x, stacked from the series in order, each series labelled for the legend."""
    bottom = np.zeros(len(x))
    for label, values in series.items():
        v = np.asarray(values, dtype=float)
        ax.bar(x, v, bottom=bottom, label=label, **bar)
        bottom += v


def plot_latency(rows: list[dict], out: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 3.5))
    rows = [r for r in rows if r["decision"] != "source_error"]
    _stacked_bars(ax, np.arange(len(rows)),
                  {part: [r["latency_ms"].get(part, 0.0) for r in rows] for part in LATENCY_PARTS}, width=1.0)
    ax.set_xlabel("decision cycle (all UAVs, in order)")
    ax.set_ylabel("ms")
    ax.set_title("Decision-cycle latency by phase (caption to command sent)")
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_communication(m: dict, out: Path) -> None:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    comm = m["communication_bytes"]
    parties = [k for k in sorted(comm) if k.startswith("party") and "->" not in k]
    _stacked_bars(a1, parties, {ph: [comm[p].get(ph, 0) / 1e6 for p in parties] for ph in MPC_PHASES})
    up = [comm.get(f"uav->party{p}", {}).get("upload", 0) / 1e6 for p in range(3)]
    a1.bar([f"uav->party{p}" for p in range(3)], up, color="0.4", label="UAV upload")
    a1.set_ylabel("MB sent over the mission")
    a1.set_title("By phase and sender")
    a1.legend(fontsize=7)
    a1.tick_params(axis="x", labelsize=7)
    pairs = m["communication_by_pair_bytes"]
    a2.bar(list(pairs), np.array(list(pairs.values()), dtype=float) / 1e6)
    a2.set_title("By party pair (sender->receiver)")
    a2.set_ylabel("MB")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def table2_row(m: dict) -> str:
    lat = m["latency_ms"]
    mpc = (lat["mpc_prefill"].get("median") or 0) + (lat["mpc_decode"].get("median") or 0)
    mb = sum(v.get("total", 0) for k, v in m["communication_bytes"].items() if k.startswith("party")
             and "->" not in k) / max(1, m["cycles"]) / 1e6
    up = sum(v.get("upload", 0) for k, v in m["communication_bytes"].items() if k.startswith("uav->")) / max(
        1, m["cycles"]) / 1e3
    mem = max((v for k, v in m["memory_peak_mb"].items() if not k.startswith(("uav-", "swarm")) and v), default=None)
    e = m["energy"]
    return (f"| {m['run']['n_uavs']} | {_fmt(m['decision_ms'].get('median'), 0)} | {_fmt(mpc, 0)} | "
            f"{_fmt(m['rounds_per_batch'].get('median'), 0)} | {_fmt(mb, 2)} | {_fmt(up, 1)} | "
            f"{_fmt(e['compute_j_per_command'], 1)} | {_fmt(e['rotor_j_total'] / 3600.0, 2)} | {_fmt(mem, 0)} |")


TABLE2_HEAD = ("| UAVs | decision cycle median (ms) | MPC prefill + decode median (ms) | rounds / batch | "
               "party-to-party MB / command | UAV upload kB / command | compute J / command | rotor energy (Wh, "
               "swarm) | peak party RSS (MB) |\n|---|---|---|---|---|---|---|---|---|")


def _table3(m: dict) -> str:
    pc = m.get("plaintext_check")
    lines = ["| path | agreement with the expert (ground truth) | command validity | generation latency median "
             "(ms) |", "|---|---|---|---|"]
    label = {"secure": "secure (3 parties, MPC)", "plaintext": "plaintext node (local model)",
             "expert": "expert rules"}.get(m.get("source", "secure"), "secure")
    lines.append(f"| {label} | {_fmt(m['agreement_with_expert'], 3)} | "
                 f"{_fmt(m['command_validity'], 3)} | "
                 f"{_fmt((m['latency_ms']['share'].get('median') or 0) + (m['latency_ms']['mpc_prefill'].get('median') or 0) + (m['latency_ms']['mpc_decode'].get('median') or 0), 0)} |")  # noqa: E501
    if pc:
        lines.append(f"| plaintext (same model, MPC-aware functions, local) | "
                     f"{_fmt(pc['plaintext_agrees_with_expert'], 3)} | - | "
                     f"{_fmt(pc['plaintext_generate_ms'].get('median'), 1)} |")
        lines.append("")
        lines.append(f"Secure and plaintext paths produced the same command on {pc['same_command']} of "
                     f"{pc['cycles']} cycles ({_fmt(100 * (pc['agreement'] or 0), 2)} %).")
    return "\n".join(lines)


def end_of_run_lines(m: dict) -> list[str]:
    """The three lines a user wants at the end of one mission: completed or not (and why), the median
    decision cycle, and whether the secure path gave the plaintext model's commands."""
    run, mission = m["run"], m["mission"]
    if mission["completed"]:
        done = f"mission completed: every UAV flew all {mission['steps']} steps and landed ({run['wall_s']:.0f} s wall)"
    else:
        unfinished = [f"uav-{u} {e['phase'] or 'no record'}" for u, e in sorted(mission["per_uav"].items(),
                                                                                 key=lambda kv: int(kv[0]))
                      if not e["ended"]]
        short = [f"uav-{u} {e['reached']}/{e['steps']}" for u, e in sorted(mission["per_uav"].items(),
                                                                          key=lambda kv: int(kv[0]))
                 if e["ended"] and e.get("reached", e["steps"]) < e["steps"]]
        why = run["message"] + (f"; not ended: {', '.join(unfinished)}" if unfinished else "") + \
            (f"; steps flown before the end: {', '.join(short)}" if short else "")
        # run["ended"] "completed" says only that every node ended; the plan may still not have been flown
        done = f"mission not completed: {why}" if run["ended"] == "completed" else \
            f"mission not completed ({run['ended']}): {why}"
    d = m["decision_ms"]
    cycle = ("decision cycle: no cycle sent a command" if not d.get("n") else
             f"decision cycle: median {d['median'] / 1000:.2f} s, p95 {d['p95'] / 1000:.2f} s over {d['n']} cycles")
    pc = m.get("plaintext_check")
    if m.get("source") != "secure":
        agree = f"secure = plaintext: not checked ({m.get('source')} source)"
    elif not pc:
        agree = "secure = plaintext: not checked (--no-plaintext-check)"
    else:
        agree = (f"secure = plaintext: {pc['same_command']} of {pc['cycles']} cycles"
                 + (f" ({100 * pc['agreement']:.1f} %)" if pc["cycles"] else ""))
    return [done, cycle, agree]


def comparison_section(path: Path | None) -> list[str]:
    """Table III's other approaches (plaintext, DP, DP-SGD, FedAvg, MPC) from `privswarm compare`, if it has run:
    measured in that run on test captions, not on this mission's, and said so."""
    if path is None or not Path(path).exists():
        return []
    from scenarios.compare.table import footnote, table3

    comparison = json.loads(Path(path).read_text())
    return ["", f"Table III, every approach (`privswarm compare`, {path}: its own run on "
            f"{comparison['captions']} test captions, not this mission's):", "", table3(comparison), "",
            footnote(comparison), ""]


def write_report(report_dir: Path, metrics: dict, comparison: Path | None = DEFAULT_COMPARISON) -> Path:
    """Write metrics.json, cycles.json, the plots of the first mission and report.md; returns report.md's path.

    `comparison` is a `privswarm compare` comparison.json whose Table III rows are appended when it exists."""
    from uav_node.world.scenario import load_scenario

    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    rows = {k: m.pop("cycle_rows", []) for k, m in enumerate(metrics["missions"])}
    (report_dir / "cycles.json").write_text(json.dumps(rows, indent=0))
    (report_dir / "metrics.json").write_text(json.dumps(metrics, indent=1, default=str))
    for k, m in enumerate(metrics["missions"]):
        m["cycle_rows"] = rows[k]
    lines = [f"# PrivLLMSwarm demo: {metrics['scenario']}, {metrics['source']} commands", ""]
    mc = metrics["machine"]
    lines.append(f"Measured on {mc['cpu']}, {mc['cores']} cores, Python {mc['python']}. "
                 "Definitions: scenarios/demo/metrics.py. All figures from this run.")
    for k, m in enumerate(metrics["missions"]):
        run = m["run"]
        run_dir = Path(run["run_dir"])
        scenario = load_scenario(run["scenario"])
        plots = []
        if m["cycles"] or (run_dir / "trace.jsonl").exists():
            prefix = f"mission-{k}-" if len(metrics["missions"]) > 1 else ""
            plot_trajectories(run_dir, scenario, report_dir / f"{prefix}{PLOTS[0]}")
            formation = scenario.mission.formation
            plot_formation(run_dir, None if formation is None else float(formation.spacing),
                           report_dir / f"{prefix}{PLOTS[1]}")
            plot_latency(m["cycle_rows"], report_dir / f"{prefix}{PLOTS[2]}")
            plot_communication(m, report_dir / f"{prefix}{PLOTS[3]}")
            plots = [f"{prefix}{p}" for p in PLOTS]
        tr, fm = m["trajectory"]["error_m"], m["formation"]
        lines += ["", f"## Mission {k} (seed {run['seed']}): {run['ended']}", "", run["message"], "",
                  "| metric | value |", "|---|---|",
                  f"| decision cycles | {m['cycles']} ({', '.join(f'{a} {b}' for a, b in m['decisions'].items())}) |",
                  f"| refusals by reason | {m['refusals'] or '-'} |",
                  f"| failsafes (cycle and timer) | {m.get('failsafes') or '-'} |",
                  f"| mission completed | {m['mission']['completed']} ({m['mission']['sim_seconds']} s simulated, "
                  f"{run['wall_s']} s wall) |",
                  f"| collisions (MuJoCo contacts) | {m['collisions']['count']} {m['collisions']['by_other'] or ''} |",
                  f"| no-fly-zone incursions | {m['no_fly_zones']['incursions']} |",
                  f"| obstacle encounters avoided | {m['obstacles']['avoided']} of {m['obstacles']['encounters']} |",
                  f"| trajectory error mean / p95 | {_fmt(tr.get('mean'), 2)} / {_fmt(tr.get('p95'), 2)} m |",
                  f"| formation spacing error (mean abs) / std | {_fmt(fm['spacing_error_mean_abs_m'], 2)} / "
                  f"{_fmt(fm['spacing_std_m'], 2)} m ({fm['pair_samples']} pair samples) |",
                  f"| minimum separation | {_fmt(fm['min_separation_m'], 2)} m |",
                  f"| command validity / agreement with expert | {_fmt(m['command_validity'], 3)} / "
                  f"{_fmt(m['agreement_with_expert'], 3)} |",
                  f"| rotor energy (swarm) / compute energy | {_fmt(m['energy']['rotor_j_total'] / 3600, 2)} Wh / "
                  f"{_fmt(m['energy']['compute_j_total'], 0)} J at {m['energy']['cpu_watts_per_core']} W/core |",
                  "", "Latency by phase (ms, median / p95 over cycles):", "",
                  "| " + " | ".join(LATENCY_PARTS) + " | decision cycle |",
                  "|" + "---|" * (len(LATENCY_PARTS) + 1),
                  "| " + " | ".join(f"{_fmt(m['latency_ms'][p].get('median'), 1)} / "
                                    f"{_fmt(m['latency_ms'][p].get('p95'), 1)}" for p in LATENCY_PARTS)
                  + f" | {_fmt(m['decision_ms'].get('median'), 0)} / {_fmt(m['decision_ms'].get('p95'), 0)} |",
                  "", "Table II (this swarm size):", "", TABLE2_HEAD, table2_row(m), "",
                  "Table III (same run):", "", _table3(m), ""]
        lines += [f"![{p}]({p})" for p in plots]
    lines += comparison_section(comparison)
    path = report_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def plot_scaling(rows: list[dict], out: Path) -> None:
    """Decision latency and communication per command against swarm size (`privswarm scale`)."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.6))
    n = [r["uavs"] for r in rows]
    a1.plot(n, [r["decision_ms_median"] or 0 for r in rows], "o-", label="decision cycle (median)")
    a1.plot(n, [r["mpc_ms_median"] or 0 for r in rows], "s--", label="MPC prefill + decode (median)")
    a1.set_xlabel("UAVs")
    a1.set_ylabel("ms")
    a1.legend(fontsize=7)
    a1.set_title("Latency per command")
    a2.plot(n, [r["party_bytes_per_command"] / 1e6 for r in rows], "o-", label="per command")
    a2.plot(n, [r["party_bytes_total"] / 1e6 / max(1, r["cycles"]) * r["uavs"] for r in rows], "s--",
            label="per swarm decision round")
    a2.set_xlabel("UAVs")
    a2.set_ylabel("party-to-party MB")
    a2.legend(fontsize=7)
    a2.set_title("Communication")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
