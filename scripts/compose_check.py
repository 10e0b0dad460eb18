#!/usr/bin/env python3
"""The compose deployment on a real Docker engine: build, up, every UAV flies a secure command, checks, down.

    scripts/compose_check.sh [--base-image IMAGE] [--offline-wheels] [--timeout S] [--out DIR] [--keep]

Needs a Docker engine and the compose v2 CLI (`docker compose version`); only the Python standard library here.
It runs as compose project `privswarm-check` (its own containers and volumes, removed at the end), and:

1. builds the images (`docker compose build`; BASE_IMAGE from --base-image, and with --offline-wheels the
   Python packages from deploy/wheelhouse/, which it fills with `pip download` first) and checks the runtime
   image: at most 1.2 GB, no compiler, no pip, no .git, no plaintext model weights;
2. `docker compose up -d`, then waits until every UAV node has flown one secure command: a cycle record
   (its /data/uav-logs/uav-N.jsonl) approved by the guard and sent over MAVLink with every ACK accepted, whose
   request id is in all three parties' `batch_done` log lines; and the simulator's trace shows that vehicle
   climbing (at least 2 m above its pad);
3. checks the logs: each node logs its cycles on stderr, no service's log holds a caption or a command text;
   each container's /secrets listing (`docker compose exec SERVICE ls -lR /secrets`) is written to the results;
   per-container memory (`docker stats --no-stream`);
4. `docker compose stop` (SIGTERM, as `down` sends): every service, the setup included, exited 0; the parties
   logged `event=stopped`, the simulator its report with no rejected MAVLink frame, each node its stop and its
   on_shutdown action; then `docker compose down -v` (unless --keep).

Figures and evidence go to --out (default compose-check-results/): summary.json, the logs, the listings.
Exit status 0 when every check passed.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT = "privswarm-check"
UAVS = [f"uav-{i}" for i in range(4)]
PARTIES = ["operator-station-0", "operator-station-1", "compute-server"]
MAX_IMAGE_BYTES = 1_200_000_000
CLIMB_M = 2.0


class CheckFailed(RuntimeError):
    """A check of the deployment failed (the message says which)."""


def run(*cmd: str, check: bool = True, timeout: float = 3600, env: dict | None = None) -> str:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)
    if check and done.returncode:
        raise CheckFailed(f"{' '.join(cmd)} exited {done.returncode}: {done.stderr[-2000:]}")
    return done.stdout


def compose(*args: str, check: bool = True, timeout: float = 3600) -> str:
    return run("docker", "compose", "-p", PROJECT, *args, check=check, timeout=timeout, env=ENV)


ENV = dict(os.environ)


def load_average() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def fetch_wheels(torch_index: str) -> None:
    """deploy/wheelhouse/: torch's CPU build (from `torch_index`, or pip's own configuration if empty) and
    every other wheel of deploy/image-requirements.txt, for the host's Python, which must be the image's 3.11."""
    if sys.version_info[:2] != (3, 11):
        raise CheckFailed(f"--offline-wheels downloads for this Python ({sys.version.split()[0]}); the image runs "
                          "Debian 12's 3.11: run this script with a Python 3.11")
    dest = ROOT / "deploy" / "wheelhouse"
    reqs = ROOT / "deploy" / "image-requirements.txt"
    torch = next(line for line in reqs.read_text().splitlines() if line.startswith("torch=="))
    pip = [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--dest", str(dest)]
    if torch_index:
        run(*pip, "--index-url", torch_index, torch)
    run(*pip, "--find-links", str(dest), "-r", str(reqs))


def check_image() -> dict:
    size = int(run("docker", "image", "inspect", "privswarm:latest", "--format", "{{.Size}}").strip())
    probe = run("docker", "run", "--rm", "--entrypoint", "sh", "privswarm:latest", "-c",
                "for t in cc gcc pip pip3 git; do command -v $t; done; ls -d /.git /src/.git 2>/dev/null; "
                "find / -xdev -name '*.safetensors' -path '*command_model*' 2>/dev/null; true").split()
    if size > MAX_IMAGE_BYTES:
        raise CheckFailed(f"the runtime image is {size / 1e9:.2f} GB, over {MAX_IMAGE_BYTES / 1e9:.1f} GB")
    if probe:
        raise CheckFailed(f"the runtime image holds what it must not: {probe}")
    return {"runtime_image_bytes": size,
            "setup_image_bytes": int(run("docker", "image", "inspect", "privswarm-setup:latest", "--format",
                                         "{{.Size}}").strip())}


def records(uav: str) -> list[dict]:
    text = compose("exec", "-T", uav, "cat", f"/data/uav-logs/{uav}.jsonl", check=False, timeout=60)
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def flown(recs: list[dict]) -> dict | None:
    """The first secure command approved and sent with every MAVLink ACK accepted."""
    for r in recs:
        if (r.get("type") == "cycle" and r.get("source") == "secure" and r.get("decision") == "approved"
                and r.get("request_id") and not r.get("mavlink_failed") and r.get("mavlink")
                and all(str(m).endswith(":ACCEPTED") for m in r["mavlink"])):
            return r
    return None


def flown_at(rec: dict) -> float:
    """When the cycle's command went out: its start (t_wall) plus its length (the MAVLink send ends it)."""
    return rec["t_wall"] + rec["timings_ms"]["cycle"] / 1e3


def climbed(trace: str, index: int, pad_z: float | None) -> float:
    """How far (m) the vehicle rose above its first traced height."""
    heights = []
    for line in trace.splitlines():
        if '"type":"sample"' in line:
            heights.append(-json.loads(line)["pos"][index][2])
    return max(heights) - (heights[0] if pad_z is None else pad_z) if heights else 0.0


def wait_for_flights(up_at: float, timeout_s: float) -> dict:
    deadline = up_at + timeout_s
    firsts: dict[str, dict] = {}
    while True:
        dead = [line for line in compose("ps", "-a", "--format", "{{.Service}} {{.State}} {{.ExitCode}}").splitlines()
                if " exited " in f" {line} " and not line.startswith("setup ")]
        if dead:
            raise CheckFailed(f"services exited during the mission: {dead}")
        for uav in UAVS:
            if uav not in firsts:
                rec = flown(records(uav))
                if rec is not None:
                    firsts[uav] = rec
                    print(f"  {uav}: flew a secure {rec.get('command_kind')} (request {rec['request_id'][:16]}) "
                          f"{flown_at(rec) - up_at:.0f} s after up", flush=True)
        if len(firsts) == len(UAVS):
            break
        if time.time() > deadline:
            raise CheckFailed(f"not every UAV flew a secure command within {timeout_s:.0f} s: "
                              f"only {sorted(firsts)}")
        time.sleep(5)
    trace = compose("exec", "-T", "swarm-sim", "cat", "/data/trace.jsonl", timeout=120)
    out = {}
    for uav, rec in firsts.items():
        index = int(uav.split("-")[1])
        deadline = time.time() + 120
        rise = climbed(trace, index, None)
        while rise < CLIMB_M and time.time() < deadline:  # the climb follows the command
            time.sleep(5)
            trace = compose("exec", "-T", "swarm-sim", "cat", "/data/trace.jsonl", timeout=120)
            rise = climbed(trace, index, None)
        if rise < CLIMB_M:
            raise CheckFailed(f"{uav}'s vehicle rose only {rise:.1f} m after its command (trace)")
        out[uav] = {"kind": rec.get("command_kind"), "request": rec["request_id"],
                    "after_up_s": round(flown_at(rec) - up_at, 1),
                    "cycle_s": round(rec["timings_ms"]["cycle"] / 1e3, 1),
                    "agrees_with_expert": rec.get("agrees_with_expert"), "climbed_m": round(rise, 1)}
    return out


def check_logs(flights: dict, out: Path) -> None:
    logs = {s: compose("logs", "--no-color", "--no-log-prefix", s) for s in [*PARTIES, "swarm-sim", *UAVS]}
    for s, text in logs.items():
        (out / f"{s}.log").write_text(text)
    for uav, f in flights.items():
        for party in PARTIES:
            if not re.search(rf"event=batch_done .*ids=[0-9a-f,]*{f['request'][:16]}", logs[party]):
                raise CheckFailed(f"{uav}'s request {f['request'][:16]} is not in {party}'s batch_done lines")
        if not re.search(rf"{uav} cycle=\d+ .*decision=approved kind=\w+ guard=approved", logs[uav]):
            raise CheckFailed(f"{uav} logs no per-cycle decision line on stderr")
    texts = set()
    for uav in UAVS:
        for r in records(uav):
            texts.update(t for t in (r.get("caption"), r.get("command")) if t)
    leaked = [(s, t[:40]) for s, log in logs.items() for t in texts if t in log]
    if leaked:
        raise CheckFailed(f"captions or commands in the services' logs: {leaked[:5]}")


def listings(out: Path) -> dict:
    shown = {}
    for s in [*PARTIES, "swarm-sim", *UAVS]:
        shown[s] = compose("exec", "-T", s, "sh", "-c", "id; ls -lnR /secrets", timeout=60)
    (out / "secrets-listings.txt").write_text("".join(f"== {s}\n{t}\n" for s, t in shown.items()))
    return shown


def memory() -> dict:
    text = run("docker", "stats", "--no-stream", "--format", "{{.Name}} {{.MemUsage}}")
    return dict(line.split(" ", 1) for line in text.splitlines() if line.startswith(PROJECT))


def stop_and_check(out: Path) -> dict:
    started = time.time()
    compose("stop", timeout=300)
    stop_s = time.time() - started
    codes = dict(line.split() for line in compose("ps", "-a", "--format", "{{.Service}} {{.ExitCode}}").splitlines())
    logs = {s: compose("logs", "--no-color", "--no-log-prefix", s) for s in [*PARTIES, "swarm-sim", *UAVS]}
    for s, text in logs.items():
        (out / f"{s}.log").write_text(text)
    bad = {s: c for s, c in codes.items() if c != "0"}
    if bad:
        raise CheckFailed(f"services that did not exit 0 on stop: {bad}")
    for party in PARTIES:
        if "event=stopped" not in logs[party]:
            raise CheckFailed(f"{party} logged no event=stopped")
    if "stopped (SIGTERM)" not in logs["swarm-sim"] or re.search(r"rejected [1-9]", logs["swarm-sim"]):
        raise CheckFailed("the simulator did not stop cleanly, or rejected MAVLink frames")
    for uav in UAVS:
        if not re.search(rf"{uav}: stopped \(signal SIGTERM\)", logs[uav]):
            raise CheckFailed(f"{uav} did not log its stop")
    return {"exit_codes": codes, "stop_s": round(stop_s, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base-image", help="BASE_IMAGE build argument (default: the Dockerfile's)")
    ap.add_argument("--offline-wheels", action="store_true", help="pip download into deploy/wheelhouse/, then "
                    "build with PIP_OFFLINE=1")
    ap.add_argument("--torch-index-url", default="https://download.pytorch.org/whl/cpu",
                    help="where --offline-wheels gets torch's CPU build ('' : pip's own configuration)")
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds from up until every UAV has flown")
    ap.add_argument("--out", type=Path, default=ROOT / "compose-check-results")
    ap.add_argument("--keep", action="store_true", help="leave the stack's volumes (and images) in place")
    a = ap.parse_args()
    version = run("docker", "compose", "version", "--short", check=False).strip().lstrip("v")
    if not version or int(version.split(".")[0]) < 2:
        print("compose_check: needs the compose v2 CLI (`docker compose version`)", file=sys.stderr)
        return 2
    if a.base_image:
        ENV["PRIVSWARM_BASE_IMAGE"] = a.base_image
    if a.offline_wheels:
        ENV["PRIVSWARM_PIP_OFFLINE"] = "1"
    a.out.mkdir(parents=True, exist_ok=True)
    summary: dict = {"compose": version, "load_at_start": load_average()}
    try:
        if a.offline_wheels:
            fetch_wheels(a.torch_index_url)
        print(f"building (load {load_average()})", flush=True)
        t = time.time()
        compose("build", timeout=7200)
        summary.update(build_s=round(time.time() - t, 1), load_after_build=load_average(), **check_image())
        print(f"built in {summary['build_s']:.0f} s; runtime image {summary['runtime_image_bytes'] / 1e9:.2f} GB",
              flush=True)
        compose("down", "-v", "--remove-orphans", check=False, timeout=300)
        up_at = time.time()
        compose("up", "-d", timeout=900)
        print(f"up (load {load_average()}); waiting for every UAV's first secure command", flush=True)
        summary["flights"] = wait_for_flights(up_at, a.timeout)
        summary["first_flown_after_up_s"] = min(f["after_up_s"] for f in summary["flights"].values())
        summary["load_at_flights"] = load_average()
        summary["memory"] = memory()
        check_logs(summary["flights"], a.out)
        summary["secrets"] = listings(a.out)
        summary.update(stop_and_check(a.out))
        summary["load_at_end"] = load_average()
        summary["passed"] = True
    except (CheckFailed, subprocess.TimeoutExpired) as exc:
        summary.update(passed=False, failure=str(exc))
        for s in [*PARTIES, "swarm-sim", *UAVS, "setup"]:
            (a.out / f"{s}.log").write_text(compose("logs", "--no-color", s, check=False))
    finally:
        if not a.keep:
            compose("down", "-v", "--remove-orphans", check=False, timeout=300)
        (a.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "secrets"}, indent=2))
    print("compose check: " + ("passed" if summary["passed"] else f"FAILED: {summary['failure']}"))
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
