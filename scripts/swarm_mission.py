"""Fly a scenario's whole mission with real processes and print its figures.

One `swarm-sim run --idle` (signed MAVLink, real time) and one `uav-node run` per UAV, all with
the same command source (`expert`, or `plaintext` with the shipped model), keys from
`privswarm keys init`, exactly as tests/test_uav_node.py starts them.  When every node has
exited (each stops once it has landed after flying), or the wall-time budget runs out, the sim is
stopped and the figures are read back from the nodes' JSON Lines records and the sim's output:

- cycles, decisions (approved / refused by reason / continue / ...), agreement with the expert;
- collisions (the sim's MuJoCo contact count: UAV-building, UAV-obstacle, UAV-UAV, hard landing);
- no-fly-zone incursions: simulated seconds a UAV's status line says it is inside a zone;
- completion: every UAV landed after flying and its mission reached the last step (or went home
  on purpose: low battery), every tasking event investigated;
- wall time.

    .venv/bin/python scripts/swarm_mission.py --source expert
    .venv/bin/python scripts/swarm_mission.py --source plaintext --json bench-results/urban4-plaintext.json

Too slow for the test suite (minutes of real time); a benchmark that prints figures, never asserts.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from scenarios.demo import free_udp_base, script

REPO = Path(__file__).resolve().parents[1]
DEFAULT_WALL_S = 900.0  # four nodes of a 100 m block mission take ~4-6 min of real time; room for a slow model
SIM_EXTRA_S = 120.0  # the sim runs this much longer than the nodes' budget, so it never stops first
STOP_TIMEOUT_S = 20.0


def _env() -> dict[str, str]:
    return dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")


_script = script  # the demo's helpers: an installed console script, a free UDP port range
_free_udp_base = free_udp_base


def _stop(proc: subprocess.Popen, sig: int) -> int:
    if proc.poll() is None:
        try:
            proc.send_signal(sig)
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        except OSError:
            pass
    return proc.returncode


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


STATUS_RE = re.compile(r"^\s+uav(\d+)\b.*$")
TIME_RE = re.compile(r"^t=\s*([0-9.]+) s")


def nfz_seconds(sim_out: str) -> dict[int, dict[str, int]]:
    """Per UAV, per zone: status lines (one per simulated second) that say the UAV is inside the zone."""
    out: dict[int, collections.Counter] = collections.defaultdict(collections.Counter)
    for line in sim_out.splitlines():
        m = STATUS_RE.match(line)
        if m and " in NFZ-" in line:
            for z in line.rsplit(" in ", 1)[1].split(","):
                out[int(m.group(1))][z.strip()] += 1
    return {k: dict(v) for k, v in out.items()}


def collision_times(sim_out: str) -> list[dict]:
    """When (simulated s) and where each UAV's collision count went up, from the once-a-second status lines."""
    seen: dict[int, int] = {}
    out, t = [], None
    for line in sim_out.splitlines():
        tm = TIME_RE.match(line)
        if tm:
            t = float(tm.group(1))
            continue
        m = STATUS_RE.match(line)
        c = re.search(r"coll=(\d+)", line)
        if m and c:
            k, n = int(m.group(1)), int(c.group(1))
            if n > seen.get(k, 0):
                pos = re.search(r"pos=\(([^)]*)\)", line)
                out.append({"t_s": t, "uav": k, "count": n, "position": pos.group(1) if pos else None})
            seen[k] = n
    return out


def summarise(root: Path, n: int, wall_s: float) -> dict:
    sim_out = (root / "sim.out").read_text() if (root / "sim.out").exists() else ""
    coll = re.findall(r"collisions (\d+)", sim_out)
    per_uav = []
    totals: collections.Counter = collections.Counter()
    refused: collections.Counter = collections.Counter()
    agree = decided = 0
    for i in range(n):
        recs = _records(root / "logs" / f"uav-{i}.jsonl")
        cycles = [r for r in recs if r.get("type") == "cycle"]
        end = next((r for r in reversed(recs) if r.get("type") == "end"), {})
        dec = collections.Counter(r.get("decision") for r in cycles)
        ref = collections.Counter(r.get("refusal_reason") for r in cycles if r.get("decision") == "refused")
        with_cmd = [r for r in cycles if "command" in r]
        a = sum(1 for r in with_cmd if r.get("agrees_with_expert"))
        last = cycles[-1] if cycles else {}
        mission = end.get("mission") or {}
        events = mission.get("events") or last.get("events") or {}
        phases = []
        for r in cycles:
            if not phases or phases[-1] != r.get("phase"):
                phases.append(r.get("phase"))
        per_uav.append({
            "uav": i, "cycles": len(cycles), "decisions": dict(dec), "refused": dict(ref),
            "agreement_pct": round(100.0 * a / len(with_cmd), 1) if with_cmd else None,
            "end_reason": end.get("reason"), "exit_code": end.get("exit_code"),
            "mission_end": mission.get("end_reason"), "reached": mission.get("reached"),
            "steps": mission.get("steps"), "events": events, "phases": phases,
            "yields": end.get("yields"), "yield_cycles": sum(1 for r in cycles if r.get("yielding_to") is not None),
            "min_battery_pct": min((r["battery_pct"] for r in cycles if "battery_pct" in r), default=None),
            "last_position": last.get("position"),
        })
        totals.update(dec)
        refused.update(ref)
        agree += a
        decided += len(with_cmd)
    nfz = nfz_seconds(sim_out)
    tasks_done = all(all(s in ("done", "elsewhere", "expired") for s in u["events"].values()) for u in per_uav)
    landed = all(u["mission_end"] == "landed" for u in per_uav)
    return {
        "uavs": n, "wall_s": round(wall_s, 1),
        "cycles": sum(u["cycles"] for u in per_uav), "decisions": dict(totals), "refused": dict(refused),
        "approved": totals.get("approved", 0),
        "agreement_pct": round(100.0 * agree / decided, 1) if decided else None,
        "collisions": int(coll[-1]) if coll else None, "collision_times": collision_times(sim_out),
        "nfz_seconds": nfz,
        "nfz_incursions": sum(sum(v.values()) for v in nfz.values()),
        "all_landed": landed, "tasks_done": tasks_done, "completed": landed and tasks_done,
        "per_uav": per_uav,
    }


def run(args: argparse.Namespace) -> dict:
    root = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="swarm-mission-"))
    root.mkdir(parents=True, exist_ok=True)
    from scenarios.scenario import load_scenario

    n = load_scenario(args.scenario).swarm.size
    subprocess.run([_script("privswarm"), "keys", "init", str(root / "keys"), "--uavs", str(n)], check=True,
                   capture_output=True, env=_env(), timeout=120)
    mav, swarm = _free_udp_base(n), _free_udp_base(n)
    scenario = str(Path(args.scenario).resolve()) if Path(args.scenario).exists() else args.scenario
    config = {"scenario": scenario, "key_dir": "keys", "source": args.source, "period_s": args.period,
              "log_dir": "logs", "mavlink": {"base_port": mav}, "swarm": {"base_port": swarm},
              "stop": {"max_wall_s": args.wall}}
    if args.source == "plaintext":
        config["model_dir"] = str(Path(args.model).resolve())
    (root / "node.json").write_text(json.dumps(config))
    procs: list[subprocess.Popen] = []
    started = time.monotonic()
    try:
        sim = subprocess.Popen([_script("swarm-sim"), "run", "--scenario", scenario, "--idle", "--keys-dir",
                                str(root / "keys"), "--base-port", str(mav), "--duration",
                                str(args.wall + SIM_EXTRA_S), "--seed", str(args.seed)],
                               cwd=root, env=_env(), stdout=open(root / "sim.out", "w"),  # noqa: SIM115
                               stderr=subprocess.STDOUT)
        procs.append(sim)
        ready = f"MAVLink uav-{n - 1}: udp"
        deadline = time.monotonic() + 60
        while ready not in (root / "sim.out").read_text():
            if sim.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("swarm-sim did not start:\n" + (root / "sim.out").read_text())
            time.sleep(0.2)
        nodes = [subprocess.Popen([_script("uav-node"), "run", "--uav-id", str(i), "--config", str(root / "node.json")],
                                  cwd=root, env=_env(), stdout=open(root / f"node-{i}.out", "w"),  # noqa: SIM115
                                  stderr=subprocess.STDOUT) for i in range(n)]
        procs += nodes
        last_print = 0.0
        while any(p.poll() is None for p in nodes) and time.monotonic() - started < args.wall + 60:
            time.sleep(1.0)
            if args.progress and time.monotonic() - last_print > 30:
                last_print = time.monotonic()
                lines = []
                for i in range(n):
                    recs = _records(root / "logs" / f"uav-{i}.jsonl")
                    cyc = [r for r in recs if r.get("type") == "cycle"]
                    if cyc:
                        r = cyc[-1]
                        lines.append(f"uav{i} c{r['cycle']} {r.get('phase')} step {r.get('step')} "
                                     f"{r.get('decision')} {r.get('refusal_reason') or ''}")
                print(f"[{time.monotonic() - started:6.0f} s] " + " | ".join(lines), flush=True)
        wall = time.monotonic() - started
    finally:
        for p in reversed(procs):
            _stop(p, signal.SIGINT if p is procs[0] else signal.SIGTERM)
    out = summarise(root, n, wall)
    out.update(scenario=args.scenario, source=args.source, workdir=str(root), seed=args.seed)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="urban-4")
    p.add_argument("--source", choices=("expert", "plaintext"), default="expert")
    p.add_argument("--model", default=str(REPO / "command_model" / "default"))
    p.add_argument("--period", type=float, default=1.0, help="decision period, s")
    p.add_argument("--wall", type=float, default=DEFAULT_WALL_S, help="nodes' wall-time budget, s")
    p.add_argument("--seed", type=int, default=0, help="the sim's gust seed")
    p.add_argument("--workdir", default=None, help="keep keys, logs and outputs here (default: a temp dir)")
    p.add_argument("--json", default=None, help="also write the figures here")
    p.add_argument("--progress", action="store_true", help="print each UAV's state every 30 s")
    args = p.parse_args()
    out = run(args)
    short = {k: v for k, v in out.items() if k != "per_uav"}
    print(json.dumps(short, indent=1))
    for u in out["per_uav"]:
        print(json.dumps(u))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
