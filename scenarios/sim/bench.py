"""Simulator throughput: simulated seconds per wall-clock second for a scenario's whole swarm, on one core.

The workload is the scripted mission flight (`scenarios.sim.demo_flight`): take-off, the
waypoints, the way home, so the number covers flight with collisions, rangefinders, wind and
moving obstacles all live, not an idle swarm on the ground.  Everything runs in one thread
(MuJoCo's step is single-threaded; numpy's small-array work does not use BLAS threads), and
the process is pinned to one CPU when the OS allows.  The JSON records the machine, its load
average, and both wall-clock and process-CPU rates: on a shared machine the CPU figure is the
one another process does not distort.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Annotated

import typer

DEFAULT_SECONDS = 60.0  # covers take-off and most of the mission legs of the shipped scenarios
TARGET_SPEEDUP = 20.0  # the goal for 16 UAVs on one core


def machine_facts() -> dict[str, object]:
    import mujoco
    import numpy

    from protocol.bench.machine import cpu_model

    cpu = cpu_model()
    return {
        "cpu_model": cpu, "cpu_count": os.cpu_count(), "python": platform.python_version(),
        "mujoco": mujoco.__version__, "numpy": numpy.__version__, "platform": platform.platform(),
        "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
    }


def _pin_to_one_cpu() -> int | None:
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[-1]})
    return cpus[-1]


def run_bench(scenario: str, seconds: float = DEFAULT_SECONDS, seed: int = 0, pin: bool = True,
              json_path: Path | None = None) -> dict[str, object]:
    """Build the scenario, fly the scripted mission for `seconds`, and report the simulation rate."""
    from scenarios.sim.demo_flight import DemoFlight
    from scenarios.sim.swarm_sim import SwarmSim

    cpu = _pin_to_one_cpu() if pin else None
    facts = machine_facts()
    t0 = time.perf_counter()
    sim = SwarmSim(scenario, seed=seed)
    build_s = time.perf_counter() - t0
    flight = DemoFlight(sim)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    stats = sim.run(seconds, on_tick=flight, tick_s=1.0)
    wall, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
    result: dict[str, object] = {
        "benchmark": "sim", "scenario": sim.scenario.name, "uavs": sim.n, "seed": seed,
        "sim_seconds": round(stats.sim_seconds, 3), "wall_seconds": round(wall, 3), "cpu_seconds": round(cpu_s, 3),
        "speedup_wall": round(stats.sim_seconds / wall, 2), "speedup_cpu": round(stats.sim_seconds / cpu_s, 2),
        "target_speedup": TARGET_SPEEDUP, "build_seconds": round(build_s, 3),
        "physics_timestep_s": sim.model.opt.timestep, "control_hz": round(1.0 / sim.control_dt),
        "airborne_at_end": int(sim.autopilot.armed.sum()), "collisions": int(sim.collisions.sum()),
        "pinned_cpu": cpu, "machine": facts,
    }
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return result


def bench_sim(
    scenario: Annotated[str, typer.Option("--scenario", help="A shipped scenario or a YAML/JSON file.")] = "urban-16",
    seconds: Annotated[float, typer.Option("--seconds", min=1.0, help="Simulated seconds to run.")] = DEFAULT_SECONDS,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    pin: Annotated[bool, typer.Option("--pin/--no-pin", help="Pin the process to one CPU.")] = True,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the results here; default "
                                                   "bench-results/sim-SCENARIO.json.", dir_okay=False)] = None,
) -> None:
    """Simulated seconds per wall second for the scenario's swarm on one core (MuJoCo + autopilots)."""
    path = json_path if json_path is not None else Path(f"bench-results/sim-{Path(scenario).stem}.json")
    r = run_bench(scenario, seconds, seed, pin, path)
    m = r["machine"]
    assert isinstance(m, dict)
    typer.echo(f"machine: {m['cpu_model']}, {m['cpu_count']} cores (pinned to cpu {r['pinned_cpu']}), "
               f"python {m['python']}, mujoco {m['mujoco']}, numpy {m['numpy']}, load average {m['load_average_1m']}")
    typer.echo(f"{r['scenario']}: {r['uavs']} UAVs, {r['sim_seconds']} simulated s in {r['wall_seconds']} wall s "
               f"({r['cpu_seconds']} CPU s): {r['speedup_wall']}x real time wall-clock, {r['speedup_cpu']}x per "
               f"CPU second (target {TARGET_SPEEDUP:g}x); physics {r['physics_timestep_s']} s, control "
               f"{r['control_hz']} Hz; collisions {r['collisions']}")
    typer.echo(f"wrote {path}")
