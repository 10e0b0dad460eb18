"""`privswarm demo`: the end-to-end secure swarm mission on one machine, and its report.

One mission run (`run_mission`):
1. a deployment in a work directory: the PKI and MAVLink keys (`privswarm keys init`), the
   shipped model's weight shares (`privswarm model share`), and what a UAV gets of the model
   (tokenizer and config, never the weights);
2. the three party daemons (`operator-station run --index 0|1`, `compute-server run`, mutual TLS),
   the simulator (`swarm-sim run --idle --trace`) and one `uav-node run` per UAV with the secure
   source, each a separate process (`scenarios.supervisor`);
3. a live progress display until every node has ended its mission (or a limit is hit); if a party
   or the simulator dies, the demo says which and stops everything; Ctrl-C stops it too;
4. the run directory keeps every process's log, the nodes' per-cycle records (`uav-N.jsonl`:
   the only place caption and command texts are written) and the simulator's trace.

`scenarios.mission_metrics` turns the run directories into metrics and `scenarios.demo_report`
into the report (metrics.json, plots, report.md).
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from protocol.bench_processes import free_addresses
from scenarios.supervisor import Child, Supervisor

PARTY_SCRIPTS = {0: "operator-station", 1: "operator-station", 2: "compute-server"}
PARTY_NAMES = {0: "operator-station-0", 1: "operator-station-1", 2: "compute-server"}
STARTUP_TIMEOUT_S = 120.0  # parties load and check their weight shares; on 2 busy cores this took up to ~20 s
BATCH_WINDOW_S = 0.5
"""How long the leader holds a ready request for the other UAVs' to join its batch, counted from when it
became ready or the last session ended (parties.schedule): nodes served by one session ask again within
~0.1 s of its results (reconstruct, guard, MAVLink, the next caption), and one batch costs the same rounds
as one request (parties.generation.run_batched)."""
SIM_DURATION_S = 3600.0  # the simulator's own limit; the nodes end the mission well before it
GENERATION_TIMEOUT_S = 600.0  # per secure call (uav_node.node PartySettings.timeout_s)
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
    scenario: str = "urban-4"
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


def prepare_deployment(work: Path, n_uavs: int, model_dir: Path,
                       hosts: dict[str, list[str]] | None = None) -> dict[str, Path]:
    """Keys, weight shares and the UAVs' model files (tokenizer + config only) under `work`; what exists is kept.

    `privswarm deploy init` (docker compose's setup service) and the demo both use this."""
    from parties.weights import share_model
    from protocol.mavlink_keys import create_mavlink_keys
    from protocol.pki import init_deployment

    keys = work / "keys"
    if not (keys / "ca.pem").exists():
        init_deployment(keys, n_uavs, hosts=hosts)
        create_mavlink_keys(keys, n_uavs)
    missing = [i for i in range(n_uavs) if not (keys / f"uav-{i}" / "cert.pem").exists()
               or not (keys / "mavlink" / f"uav-{i}.key").exists()]
    if missing:
        raise DemoError(f"deployment {work} has no keys for UAV(s) {missing}: give a new --deployment directory "
                        f"(or none) for a swarm of {n_uavs}")
    shares = work / "shares"
    if not (shares / "manifest.json").exists():
        share_model(model_dir, shares)
    uav_model = work / "uav-model"
    uav_model.mkdir(parents=True, exist_ok=True)
    for f in Path(model_dir).iterdir():
        if f.is_file() and (f.name.startswith(("tokenizer", "special_tokens")) or f.name == "config.json"):
            shutil.copy(f, uav_model / f.name)
    return {"keys": keys, "shares": shares, "uav_model": uav_model}


def _read_new_lines(path: Path, offset: int) -> tuple[list[dict], int]:
    """Whole JSON lines appended to `path` since byte `offset` (a partial last line waits for next time)."""
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read()
    except FileNotFoundError:
        return [], offset
    end = data.rfind(b"\n")
    if end < 0:
        return [], offset
    out = []
    for line in data[: end + 1].splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out, offset + end + 1


def _wait_for_text(sup: Supervisor, child: Child, pattern: str, timeout_s: float) -> None:
    rx = re.compile(pattern)
    deadline = time.monotonic() + timeout_s
    while True:
        text = child.log_path.read_text(errors="replace") if child.log_path.exists() else ""
        if rx.search(text):
            return
        sup.poll()
        if not child.running:
            raise DemoError(f"{child.name} exited during start-up ({child.describe_exit()}); its log "
                            f"{child.log_path} ends:\n{_tail(text)}")
        if time.monotonic() > deadline:
            raise DemoError(f"{child.name} did not start within {timeout_s:.0f} s; its log {child.log_path} "
                            f"ends:\n{_tail(text)}")
        time.sleep(0.1)


def _tail(text: str, lines: int = 15) -> str:
    return "\n".join(text.splitlines()[-lines:])


class Progress:
    """The live view (rich): mission time, and per UAV its phase, position, battery, last decision and latency."""

    def __init__(self, n: int, title: str, enabled: bool) -> None:
        self.n, self.title, self.enabled = n, title, enabled
        self.last: dict[int, dict] = {}
        self.cycles = dict.fromkeys(range(n), 0)
        self.live = None
        if enabled:
            from rich.live import Live

            self.live = Live(self._table(), refresh_per_second=2, transient=False)

    def __enter__(self) -> Progress:
        if self.live is not None:
            self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.live is not None:
            self.live.__exit__(*exc)

    def update(self, uav: int, record: dict) -> None:
        if record.get("type") == "cycle":
            self.cycles[uav] += 1
            self.last[uav] = record
        elif record.get("type") == "end":
            self.last[uav] = {**self.last.get(uav, {}), "ended": record.get("reason")}

    def refresh(self, status: str) -> None:
        if self.live is not None:
            self.live.update(self._table(status))

    def _table(self, status: str = "starting"):
        from rich.table import Table

        t = Table(title=f"{self.title} - {status}", expand=False)
        for col in ("UAV", "mission t", "phase", "position (N, E, up)", "battery", "cycles", "last decision",
                    "command", "cycle ms"):
            t.add_column(col)
        for i in range(self.n):
            r = self.last.get(i, {})
            pos = r.get("position")
            t.add_row(
                f"uav-{i}", f"{r['t_mission']:.0f} s" if "t_mission" in r else "-", str(r.get("phase", "-")),
                f"{pos[0]:6.1f} {pos[1]:6.1f} {-pos[2]:5.1f}" if pos else "-",
                f"{r['battery_pct']:.0f} %" if "battery_pct" in r else "-", str(self.cycles[i]),
                str(r.get("ended") or r.get("decision", "-")) + (f" ({r['refusal_reason']})"
                                                                 if r.get("refusal_reason") else ""),
                str(r.get("command_kind") or "-"),
                f"{r['timings_ms']['cycle']:.0f}" if "cycle" in r.get("timings_ms", {}) else "-")
        return t


def _party_command(i: int, addresses: list[str], keys: Path, shares: Path, config: Path) -> list[str]:
    cmd = [script(PARTY_SCRIPTS[i]), "run"]
    if i < 2:
        cmd += ["--index", str(i)]
    return cmd + ["--config", str(config), "--addresses", ",".join(addresses), "--keys-dir", str(keys),
                  "--model-shares", str(shares), "--log-level", "INFO"]


def run_mission(settings: DemoSettings, run_dir: Path, work: Path, *, seed: int = 0) -> MissionRun:
    """Fly one mission through the real processes; see the module docstring."""
    from command_model import DEFAULT_MODEL_DIR
    from scenarios.scenario import load_scenario

    scenario = load_scenario(settings.scenario)
    n = scenario.swarm.size
    model_dir = Path(settings.model_dir or DEFAULT_MODEL_DIR)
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
                _wait_for_text(sup, sup.children[PARTY_NAMES[i]], r"event=started", STARTUP_TIMEOUT_S)
        mav = free_udp_base(n)
        sim = sup.start("swarm-sim", [script("swarm-sim"), "run", "--scenario", settings.scenario, "--idle",
                                      "--keys-dir", str(files["keys"]), "--base-port", str(mav), "--duration",
                                      str(SIM_DURATION_S), "--seed", str(seed), "--trace",
                                      str(run_dir / "trace.jsonl"), "--quiet"], logs / "swarm-sim.log")
        _wait_for_text(sup, sim, rf"MAVLink uav-{n - 1}: udp", STARTUP_TIMEOUT_S)
        node_cfg = {
            "scenario": settings.scenario, "key_dir": str(files["keys"]), "source": settings.source,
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
                    recs, offsets[i] = _read_new_lines(uav_logs / f"uav-{i}.jsonl", offsets[i])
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
                _read_new_lines(uav_logs / f"uav-{i}.jsonl", offsets[i])
    except DemoError as exc:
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
        recs, _ = _read_new_lines(uav_logs / f"uav-{i}.jsonl", 0)
        if not any(r.get("type") == "cycle" and r.get("decision") == "mission_ended" for r in recs):
            return False
    return True


def run_demo(settings: DemoSettings, report_dir: Path, missions: int = 1, deployment_dir: Path | None = None,
             plaintext_check: bool = True, cpu_watts: float | None = None, echo=print) -> dict:
    """Fly `missions` missions (seeds seed, seed+1, ...) and write the report; returns the metrics."""
    from scenarios.demo_report import write_report
    from scenarios.mission_metrics import CPU_WATTS_PER_CORE, mission_metrics

    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    temp = None
    if deployment_dir is None:
        temp = Path(tempfile.mkdtemp(prefix="privswarm-demo-"))  # mode 0700: keys and shares, removed at the end
        work = temp
    else:
        work = Path(deployment_dir)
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
    from scenarios.demo_report import write_report
    from scenarios.mission_metrics import CPU_WATTS_PER_CORE, mission_metrics

    report_dir = Path(report_dir)
    runs = []
    for path in sorted(report_dir.glob("mission*/run.json")):
        d = json.loads(path.read_text())
        runs.append(MissionRun(Path(d["run_dir"]), d["scenario"], d["n_uavs"], d["seed"], d["wall_s"], d["ended"],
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
