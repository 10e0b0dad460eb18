"""`privswarm demo`: the end-to-end secure swarm mission on one machine, and its report.

One mission run (`run_mission`):
1. a deployment in a work directory: the PKI and MAVLink keys (`privswarm keys init`), the
   shipped model's weight shares (`privswarm model share`), and what a UAV gets of the model
   (tokenizer and config, never the weights);
2. the three party daemons (`operator-station run --index 0|1`, `compute-server run`, mutual TLS),
   the simulator (`swarm-sim run --idle --trace`) and one `uav-node run` per UAV with the secure
   source, each a separate process (`scenarios.testbed.supervisor`);
3. a live progress display until every node has ended its mission (or a limit is hit); if a party
   or the simulator dies, the demo says which and stops everything; Ctrl-C stops it too;
4. the run directory keeps every process's log, the nodes' per-cycle records (`uav-N.jsonl`:
   the only place caption and command texts are written) and the simulator's trace.

`scenarios.demo.metrics` turns the run directories into metrics and `scenarios.demo.report`
into the report (metrics.json, plots, report.md).
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from parties.deployment import DeploymentError, prepare_deployment
from protocol.bench.processes import free_addresses
from protocol.pki.deployment import PARTY_ROLES
from scenarios.demo.progress import Progress
from scenarios.testbed.supervisor import StartupError, Supervisor, read_new_lines, wait_for_text

PARTY_SCRIPTS = {0: "operator-station", 1: "operator-station", 2: "compute-server"}
PARTY_NAMES = dict(enumerate(PARTY_ROLES))  # each party process is named after its role (its certificate's)
STARTUP_TIMEOUT_S = 120.0  # parties load and check their weight shares; on 2 busy cores this took up to ~20 s
BATCH_WINDOW_S = 0.5
"""How long the leader holds a ready request for the other UAVs' to join its batch, counted from when it
became ready or the last session ended (parties.schedule): nodes served by one session ask again within
~0.1 s of its results (reconstruct, guard, MAVLink, the next caption), and one batch costs the same rounds
as one request (parties.generation.run_batched)."""
SIM_DURATION_S = 3600.0  # the simulator's own limit; the nodes end the mission well before it
GENERATION_TIMEOUT_S = 600.0  # per secure call (uav_node.config PartySettings.timeout_s)
OP_TIMEOUT_S = 60.0  # parties' per-op peer timeout: a dead party fails its batch within this
POLL_S = 0.5
UAV_NODE_NICE = 10
"""How much lower the UAV nodes' CPU priority is than the parties' and the simulator's (nice).  Onboard, each
node has a computer of its own; on this one-machine demo the nodes share the cores with the three parties, and
at 16 UAVs their background work (checking every peer's signed beacon at 4 Hz, MAVLink telemetry) took about
0.7 of a core (/proc CPU times of urban-16 at f8f8c84: 4.6 % per node, 3.1 % of it the beacon link), which
slowed the MPC, the decision cycle's critical path.  At nice 10 a node still gets the CPU whenever the parties
wait on the network; the simulator keeps the default priority, since it must keep up with real time.  Measured
over urban-16's first ~600 s wall: decision cycle median 156.9 s at nice 0, 70.0 s at nice 10."""


class DemoError(RuntimeError):
    """The demo could not run or was cut short (the message says which process and why)."""


@dataclass
class DemoSettings:
    scenario: str = "urban-4-compact"
    model_dir: Path | None = None  # default: command_model.DEFAULT_MODEL_DIR
    source: str = "secure"  # the nodes' command source: secure (the parties), plaintext, expert
    period_s: float = 1.0
    survey_dwell_s: float = 10.0
    max_cycles: int | None = None  # per node
    max_wall_s: float | None = None  # per mission
    mission_duration_s: float | None = None  # mission seconds after which the swarm returns home
    seed: int = 0
    batch_window_s: float = BATCH_WINDOW_S
    progress: bool = True
    realtime_rate: float = 1.0


@dataclass
class MissionRun:
    """What one mission run left behind: its directory, the processes' costs, how it ended."""

    run_dir: Path
    scenario: str
    n_uavs: int
    seed: int
    wall_s: float
    ended: str  # "completed" (every node ended its mission), "limit", "interrupted", "failed"
    message: str
    processes: dict[str, dict] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"run_dir": str(self.run_dir), "scenario": self.scenario, "n_uavs": self.n_uavs, "seed": self.seed,
                "wall_s": round(self.wall_s, 2), "ended": self.ended, "message": self.message,
                "processes": self.processes}


def script(name: str) -> str:
    """An installed console script: next to this interpreter (the venv), else on PATH."""
    here = Path(sys.executable).parent / name
    if here.exists():
        return str(here)
    found = shutil.which(name)
    if found is None:
        raise DemoError(f"console script {name!r} is not installed (pip install -e .)")
    return found


def scenario_argument(scenario: str) -> str:
    """What to hand a child for `--scenario`: a shipped name as it is, a scenario file as an absolute path."""
    if scenario.lower().endswith((".yaml", ".yml", ".json")):
        return str(Path(scenario).resolve())
    return scenario


def free_udp_base(n: int, host: str = "127.0.0.1") -> int:
    """A port p with p .. p + n - 1 free for UDP now (the simulator and nodes bind them right after)."""
    rng = random.Random()
    for _ in range(500):
        base = rng.randrange(20000, 60000 - n)
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise DemoError("no free UDP port range on 127.0.0.1")


def _party_command(i: int, addresses: list[str], keys: Path, shares: Path, config: Path) -> list[str]:
    cmd = [script(PARTY_SCRIPTS[i]), "run"]
    if i < 2:
        cmd += ["--index", str(i)]
    return cmd + ["--config", str(config), "--addresses", ",".join(addresses), "--keys-dir", str(keys),
                  "--model-shares", str(shares), "--log-level", "INFO"]


def run_mission(settings: DemoSettings, run_dir: Path, work: Path, *, seed: int = 0) -> MissionRun:
    """Fly one mission through the real processes; see the module docstring."""
    from command_model import DEFAULT_MODEL_DIR
    from uav_node.world.scenario import load_scenario

    scenario = load_scenario(settings.scenario)
    n = scenario.swarm.size
    scenario_arg = scenario_argument(settings.scenario)
    model_dir = Path(settings.model_dir or DEFAULT_MODEL_DIR).resolve()
    # Children get absolute paths only: a node resolves a relative path in its config against the config
    # file's folder (the temporary deployment), not against the directory the user ran the demo from.
    run_dir, work = Path(run_dir).resolve(), Path(work).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    files = prepare_deployment(work, n, model_dir)
    logs = run_dir / "logs"
    uav_logs = run_dir / "uav-logs"
    for d in (logs, uav_logs):
        d.mkdir(parents=True, exist_ok=True)
    env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    sup = Supervisor(env={**os.environ, **env}, pid_file=run_dir / "processes.json")
    started = time.monotonic()
    ended, message = "failed", ""
    interrupted = False

    def on_signal(signum, frame):  # noqa: ARG001
        nonlocal interrupted
        interrupted = True

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    secure = settings.source == "secure"
    try:
        addresses = free_addresses(3)
        if secure:
            party_cfg = {"deployment": "demo", "party": 0, "addresses": addresses,
                         "batch_window_s": settings.batch_window_s, "op_timeout_s": OP_TIMEOUT_S,
                         "max_batch": max(8, n)}
            for i in range(3):
                cfg_path = work / f"party-{i}.json"
                cfg_path.write_text(json.dumps({**party_cfg, "party": i}))
                sup.start(PARTY_NAMES[i], _party_command(i, addresses, files["keys"], files["shares"], cfg_path),
                          logs / f"{PARTY_NAMES[i]}.log")
            for i in range(3):
                wait_for_text(sup, sup.children[PARTY_NAMES[i]], r"event=started", STARTUP_TIMEOUT_S)
        mav = free_udp_base(n)
        sim = sup.start("swarm-sim", [script("swarm-sim"), "run", "--scenario", scenario_arg, "--idle",
                                      "--keys-dir", str(files["keys"]), "--base-port", str(mav), "--duration",
                                      str(SIM_DURATION_S), "--seed", str(seed), "--trace",
                                      str(run_dir / "trace.jsonl"), "--quiet"], logs / "swarm-sim.log")
        wait_for_text(sup, sim, rf"MAVLink uav-{n - 1}: udp", STARTUP_TIMEOUT_S)
        node_cfg = {
            "scenario": scenario_arg, "key_dir": str(files["keys"]), "source": settings.source,
            "model_dir": str(files["uav_model"] if secure else model_dir), "period_s": settings.period_s,
            "log_dir": str(uav_logs), "mavlink": {"base_port": mav}, "swarm": {"base_port": free_udp_base(n)},
            "mission": {"survey_dwell_s": settings.survey_dwell_s, "duration_s": settings.mission_duration_s},
            "stop": {"on_mission_end": True, "max_cycles": settings.max_cycles, "max_wall_s": settings.max_wall_s},
            # a node stopped before its mission ended (--max-cycles, --max-wall, Ctrl-C) holds where it is: a
            # shutdown landing is not the guard's, and at urban-16's 600 s limit three UAVs holding in formation
            # over building1 landed on its roof and fell off it (6 contacts)
            "on_shutdown": "hold",
        }
        if secure:
            node_cfg["parties"] = {"deployment": "demo", "addresses": addresses, "timeout_s": GENERATION_TIMEOUT_S,
                                   "wait_s": STARTUP_TIMEOUT_S}
        (work / "node.json").write_text(json.dumps(node_cfg))
        nodes = [f"uav-{i}" for i in range(n)]
        for i in range(n):
            sup.start(nodes[i], [script("uav-node"), "run", "--uav-id", str(i), "--config", str(work / "node.json")],
                      logs / f"uav-node-{i}.log", nice=UAV_NODE_NICE)
        offsets = dict.fromkeys(range(n), 0)
        title = f"{scenario.name}: {n} UAVs, {settings.source} commands (seed {seed})"
        with Progress(n, title, settings.progress) as progress:
            while True:
                for i in range(n):
                    recs, offsets[i] = read_new_lines(uav_logs / f"uav-{i}.jsonl", offsets[i])
                    for r in recs:
                        progress.update(i, r)
                sup.poll()
                elapsed = time.monotonic() - started
                progress.refresh(f"{elapsed:.0f} s wall")
                if interrupted:
                    ended, message = "interrupted", "interrupted (Ctrl-C or SIGTERM): stopping every process"
                    break
                dead = [c for name, c in sup.children.items() if name not in nodes and not c.running]
                if dead:
                    c = dead[0]
                    ended, message = "failed", (f"{c.name} died ({c.describe_exit()}); stopping the demo. "
                                                f"Its log: {c.log_path}")
                    break
                failed = [sup.children[x] for x in nodes if not sup.children[x].running
                          and sup.children[x].returncode != 0]
                if failed:
                    c = failed[0]
                    ended, message = "failed", (f"{c.name} failed ({c.describe_exit()}); stopping the demo. "
                                                f"Its log: {c.log_path}")
                    break
                if all(not sup.children[x].running for x in nodes):
                    ended, message = "completed", "every UAV node ended its mission"
                    break
                if settings.max_wall_s is not None and elapsed > settings.max_wall_s + 60:
                    ended, message = "limit", f"wall-time limit {settings.max_wall_s:g} s (+60 s grace) reached"
                    break
                time.sleep(POLL_S)
        if ended == "completed":  # read what the nodes wrote last
            for i in range(n):
                read_new_lines(uav_logs / f"uav-{i}.jsonl", offsets[i])
    except (DemoError, DeploymentError, StartupError) as exc:
        ended, message = "failed", str(exc)
    finally:
        nodes_running = [x for x in sup.children if x.startswith("uav-") and sup.children[x].running]
        sup.stop(nodes_running)
        sup.stop(["swarm-sim"])
        sup.stop([PARTY_NAMES[i] for i in range(3)])
        sup.close()
        for s, h in previous.items():
            signal.signal(s, h)
    if ended == "completed":
        ended = "completed" if _all_missions_ended(uav_logs, n) else "limit"
        if ended == "limit":
            message = "every node stopped, but not every mission ended (a cycle or wall limit)"
    procs = {name: {"pid": c.proc.pid, "exit": c.describe_exit(), "returncode": c.returncode, "cpu_s": c.cpu_s,
                    "peak_rss_mb": None if c.peak_rss_mb is None else round(c.peak_rss_mb, 1),
                    "wall_s": None if c.wall_s is None else round(c.wall_s, 2), "stopped_by_demo": c.stopped_by_us,
                    "nice": c.nice}
             for name, c in sup.children.items()}
    run = MissionRun(run_dir, settings.scenario, n, seed, time.monotonic() - started, ended, message, procs)
    (run_dir / "run.json").write_text(json.dumps(run.as_dict(), indent=1))
    return run


def _all_missions_ended(uav_logs: Path, n: int) -> bool:
    for i in range(n):
        recs, _ = read_new_lines(uav_logs / f"uav-{i}.jsonl", 0)
        if not any(r.get("type") == "cycle" and r.get("decision") == "mission_ended" for r in recs):
            return False
    return True


def run_demo(settings: DemoSettings, report_dir: Path, missions: int = 1, deployment_dir: Path | None = None,
             plaintext_check: bool = True, cpu_watts: float | None = None, echo=print) -> dict:
    """Fly `missions` missions (seeds seed, seed+1, ...) and write the report; returns the metrics."""
    from scenarios.demo.metrics import CPU_WATTS_PER_CORE, mission_metrics
    from scenarios.demo.report import write_report

    report_dir = Path(report_dir).resolve()
    report_dir.mkdir(parents=True, exist_ok=True)
    temp = None
    if deployment_dir is None:
        temp = Path(tempfile.mkdtemp(prefix="privswarm-demo-"))  # mode 0700: keys and shares, removed at the end
        work = temp
    else:
        work = Path(deployment_dir).resolve()
        work.mkdir(parents=True, exist_ok=True)
    runs: list[MissionRun] = []
    try:
        for k in range(missions):
            run_dir = report_dir / (f"mission-{k}" if missions > 1 else "mission")
            if run_dir.exists():
                shutil.rmtree(run_dir)
            echo(f"mission {k + 1}/{missions}: {settings.scenario}, seed {settings.seed + k}, run directory {run_dir}")
            run = run_mission(settings, run_dir, work, seed=settings.seed + k)
            runs.append(run)
            echo(f"mission {k + 1}/{missions}: {run.ended}: {run.message} ({run.wall_s:.0f} s)")
            if run.ended in ("failed", "interrupted"):
                break
    finally:
        if temp is not None:
            shutil.rmtree(temp, ignore_errors=True)
    if not runs:
        raise DemoError("no mission was flown")
    metrics = mission_metrics(runs, settings, plaintext_check=plaintext_check, model_dir=settings.model_dir,
                              cpu_watts=CPU_WATTS_PER_CORE if cpu_watts is None else cpu_watts)
    write_report(report_dir, metrics)
    return metrics


def rebuild_report(report_dir: Path, plaintext_check: bool = True, cpu_watts: float | None = None) -> dict:
    """Recompute metrics and report from the mission run directories a demo left in `report_dir`."""
    from scenarios.demo.metrics import CPU_WATTS_PER_CORE, mission_metrics
    from scenarios.demo.report import write_report

    report_dir = Path(report_dir).resolve()
    runs = []
    for path in sorted(report_dir.glob("mission*/run.json")):
        d = json.loads(path.read_text())
        # the run directory is where run.json is now: a report directory may have been moved or copied
        runs.append(MissionRun(path.parent, d["scenario"], d["n_uavs"], d["seed"], d["wall_s"], d["ended"],
                               d["message"], d["processes"]))
    if not runs:
        raise DemoError(f"no mission run (mission*/run.json) in {report_dir}")
    previous = json.loads((report_dir / "metrics.json").read_text()) if (report_dir / "metrics.json").exists() else {}
    settings = DemoSettings(scenario=runs[0].scenario, source=previous.get("source", "secure"),
                            period_s=previous.get("period_s", 1.0))
    metrics = mission_metrics(runs, settings, plaintext_check=plaintext_check,
                              cpu_watts=CPU_WATTS_PER_CORE if cpu_watts is None else cpu_watts)
    write_report(report_dir, metrics)
    return metrics
