"""The docker-compose topology without Docker: parties and UAV clients in Linux network namespaces.

`ComposeNetns` reads docker-compose.yml and runs, each in a network namespace of its own,

- the one-shot `setup` service's command (`privswarm deploy init ... --split-to /roles --owners`, its volumes in
  a temporary directory: each service's own files under work/roles/<service>, as in its `secrets-<service>`
  volume; run once, before the network exists, since it needs none),
- the three party services' commands exactly as the compose file gives them (`operator-station run --index i
  --config ...`, `compute-server run --config ...`) with deploy/compose/party.json (its volume paths moved to
  the temporary directory, and optionally a shorter op timeout), and
- for the first `uavs` uav-N services, either a UAV-side client (`python -m scenarios.testbed.netns uav`): it loads
  the service's deploy/compose/node.json with the node's own loader (uav_node.config.load_config), opens the
  zenoh session a secure node opens (its own certificate, the three party addresses of the config) and
  serves secure-generation requests (uav_node.links.mpc_client.generate) from its stdin; or, with `mission=True`,
  the service's own compose command (`uav-node run --uav-id i --config .../node.json`: caption, share at the
  source, reconstruct, guard, MAVLink) beside the `swarm-sim` service's compose command (`swarm-sim run
  --idle --bind 0.0.0.0 ...`) in a namespace of its own, both started and stopped through
  scenarios.testbed.supervisor.  MAVLink (node -> swarm-sim) and the swarm beacons (node <-> node) are UDP: they
  cross the bridge with the tbf rate but not the relay (which carries TCP), i.e. without the profile's
  delay; on a real deployment they are the vehicle's own radio links, not the parties' WAN.

Network: a "switch" namespace holds a Linux bridge on NET_PREFIX.0/24 and the relay; every service
namespace is joined to the bridge by a veth pair and gets NET_PREFIX.<FIRST_NODE_HOST + k>.  Service names
resolve through per-namespace hosts files (/etc/netns/<ns>/hosts, which `ip netns exec` bind-mounts on
/etc/hosts), so the configs keep the compose service names and the certificates from `deploy init` (their
SubjectAltName holds the role = the service name) verify as on the compose network.  In a dialler's
namespace the name of a service it dials resolves to that link's own relay address, so every dialled zenoh
link (party i -> party j < i, UAV -> each party) passes through scenarios.testbed.netem_relay, which adds the
profile's one-way delay, jitter and loss stalls; the rate is a `tbf` qdisc on both ends of every veth
(egress of the service's end: its upload; egress of the switch's end: its download), i.e. each service has
an access link of the profile's rate, shared by all its links.  See docs/deployment.md for what this models
and what it does not.

Everything is created by `start()` and removed by `close()` (also when start fails half-way); namespaces
left by a killed run (their owner pid gone) are removed by the next run.  `NetnsUnavailable` is raised
before anything is created where namespaces, veths or tbf are not permitted.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import yaml

REPO = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO / "docker-compose.yml"
NET_PREFIX = "10.77.0"
"""The harness's private /24 (RFC 1918 10.0.0.0/8); it exists only inside the harness's own namespaces."""
SWITCH_HOST = 1
FIRST_NODE_HOST = 10
FIRST_RELAY_HOST = 100
ZENOH_PORT = 7447
"""The parties' zenoh port: docker-compose.yml's `expose: ["7447"]` and deploy/compose/party.json's addresses."""
SETUP_VOLUME = "/setup"
ROLES_MOUNT = "/roles"
SECRETS_MOUNT = "/secrets"
DATA_VOLUME = "/data"
CONFIG_MOUNT = "/etc/privswarm"
MODEL_IN_IMAGE = "/opt/privswarm/model"
"""Where docker-compose.yml mounts the setup's state, the role volumes (at /roles/<role> in the setup, at /secrets
in the role's service), each service's data volume and ./deploy/compose, and where the setup image keeps the
model; moved to the work directory here (work/setup, work/roles/<service>, work/data/<service>,
work/etc/<service>; the model to share is the harness's model_dir, else the shipped one)."""
ABSENT_HOST = 254
"""NET_PREFIX.254: what the name of a compose service this run does not start resolves to (e.g. uav-2 in a
node's swarm peers when only uav-0 and uav-1 run).  No namespace has that address, so datagrams to it go
nowhere (as to a stopped container) and the name never falls through to a DNS lookup that could stall."""
TBF_BURST_S = 0.002
TBF_MIN_BURST_BYTES = 128 * 1024
"""tbf bucket: 2 ms at the rate, at least 128 KiB (two 64 KiB GSO packets of a veth, which a smaller bucket
would hold up or drop)."""
TBF_LATENCY_MS = 100
"""tbf queue: packets waiting longer than this at the rate are dropped (the sender's TCP then backs off)."""
STARTUP_TIMEOUT_S = 120.0
"""Seconds for a daemon to log event=started and for a client to see the three parties (torch import and
model loading on a loaded 2-core machine)."""
NETNS_DIR = Path("/var/run/netns")
ETC_NETNS = Path("/etc/netns")
_OWNED = re.compile(r"^psw(\d+)-")
_INSTANCES = itertools.count()


class NetnsUnavailable(RuntimeError):
    """Network namespaces, veth pairs or tbf cannot be used here (the reason says which)."""


@dataclass(frozen=True)
class NetProfile:
    """A network profile of issue 8: each service's access-link rate, and each link's one-way delay,
    jitter (an extra uniform 0..jitter per chunk, order kept) and loss (as retransmission stalls)."""

    name: str
    rate_mbit: float
    delay_ms: float
    jitter_ms: float = 0.0
    loss: float = 0.0

    def shape(self) -> dict[str, float]:
        return {"delay_ms": self.delay_ms, "jitter_ms": self.jitter_ms, "loss": self.loss}

    def tbf_args(self) -> list[str]:
        rate_bytes = self.rate_mbit * 1e6 / 8
        burst = max(TBF_MIN_BURST_BYTES, int(rate_bytes * TBF_BURST_S))
        return ["tbf", "rate", f"{self.rate_mbit:g}mbit", "burst", str(burst), "latency", f"{TBF_LATENCY_MS}ms"]


PROFILES: dict[str, NetProfile] = {
    # issue 8: lan 1 Gbit/s, 0.5 ms; wan 100 Mbit/s, 20 ms; lossy 1 % loss, 50 ms jitter (on the wan link:
    # the issue gives no rate or delay for it).
    "lan": NetProfile("lan", 1000, 0.5),
    "wan": NetProfile("wan", 100, 20.0),
    "lossy": NetProfile("lossy", 100, 20.0, jitter_ms=50.0, loss=0.01),
}


@dataclass(frozen=True)
class Service:
    """One compose service this harness runs: a party (index 0..2) or a UAV (its id)."""

    name: str
    command: tuple[str, ...]
    kind: str  # "party", "uav" or "sim"
    index: int


def _option(command: list[str], flag: str) -> str | None:
    return command[command.index(flag) + 1] if flag in command else None


def read_compose(path: Path = COMPOSE_FILE) -> tuple[dict[str, Any], list[Service]]:
    """(the compose document, its party and UAV services in party order, then UAV order)."""
    doc = yaml.safe_load(Path(path).read_text())
    services = []
    for name, svc in doc["services"].items():
        cmd = [str(c) for c in svc.get("command", [])]
        if cmd[:2] == ["operator-station", "run"]:
            services.append(Service(name, tuple(cmd), "party", int(_option(cmd, "--index") or 0)))
        elif cmd[:2] == ["compute-server", "run"]:
            services.append(Service(name, tuple(cmd), "party", 2))
        elif cmd[:2] == ["uav-node", "run"]:
            services.append(Service(name, tuple(cmd), "uav", int(_option(cmd, "--uav-id") or 0)))
        elif cmd[:2] == ["swarm-sim", "run"]:
            services.append(Service(name, tuple(cmd), "sim", 0))
    parties = sorted((s for s in services if s.kind == "party"), key=lambda s: s.index)
    if [s.index for s in parties] != [0, 1, 2]:
        raise ValueError(f"{path}: expected three party services with indices 0, 1, 2, got {parties}")
    return doc, (parties + sorted((s for s in services if s.kind == "uav"), key=lambda s: s.index)
                 + [s for s in services if s.kind == "sim"])


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _run(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run(list(cmd), capture_output=True, text=True, timeout=30)
    if check and out.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed ({out.returncode}): {out.stderr.strip()}")
    return out


def _script(name: str) -> str:
    here = Path(sys.executable).parent / name
    found = str(here) if here.exists() else shutil.which(name)
    if found is None:
        raise RuntimeError(f"console script {name!r} is not installed (pip install -e .)")
    return found


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _delete_netns(name: str) -> None:
    _run("ip", "netns", "del", name, check=False)
    shutil.rmtree(ETC_NETNS / name, ignore_errors=True)


def remove_stale() -> list[str]:
    """Delete the namespaces of harness runs whose process is gone (a run killed before its cleanup)."""
    removed = []
    names = [p.name for p in NETNS_DIR.iterdir()] if NETNS_DIR.is_dir() else []
    for name in names:
        m = _OWNED.match(name)
        if m and not _pid_alive(int(m.group(1))):
            _delete_netns(name)
            removed.append(name)
    if ETC_NETNS.is_dir():
        for d in ETC_NETNS.iterdir():
            m = _OWNED.match(d.name)
            if m and not _pid_alive(int(m.group(1))):
                shutil.rmtree(d, ignore_errors=True)
    return removed


def check_permitted() -> None:
    """Raise NetnsUnavailable unless this process can create a namespace, run in it, and add a tbf qdisc."""
    if shutil.which("ip") is None or shutil.which("tc") is None:
        raise NetnsUnavailable("iproute2 (ip, tc) is not installed")
    if os.geteuid() != 0:
        raise NetnsUnavailable("network namespaces need root (CAP_SYS_ADMIN and CAP_NET_ADMIN)")
    probe = f"psw{os.getpid()}-probe"
    try:
        for cmd in (["ip", "netns", "add", probe], ["ip", "netns", "exec", probe, "ip", "link", "set", "lo", "up"],
                    ["ip", "-n", probe, "link", "add", "p0", "type", "veth", "peer", "name", "p1"],
                    ["ip", "netns", "exec", probe, "tc", "qdisc", "add", "dev", "p0", "root",
                     *PROFILES["wan"].tbf_args()]):
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
            if out.returncode:
                raise NetnsUnavailable(f"`{' '.join(cmd)}` failed: {out.stderr.strip() or out.returncode}")
    finally:
        _delete_netns(probe)


class _Lines:
    """A child's stdout, line by line, on a queue (so reads can time out)."""

    def __init__(self, stream: TextIO) -> None:
        self.lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: TextIO) -> None:
        for line in stream:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def next(self, timeout_s: float) -> str | None:
        """The next line; None at EOF; TimeoutError if none came in time."""
        try:
            return self.lines.get(timeout=timeout_s)
        except queue.Empty:
            raise TimeoutError(f"no output within {timeout_s:.0f} s") from None


class UavClient:
    """The parent's handle on a UAV-side client process (`python -m scenarios.testbed.netns uav`)."""

    def __init__(self, service: Service, proc: subprocess.Popen, log_path: Path) -> None:
        self.service = service
        self.proc = proc
        self.log_path = log_path
        self._out = _Lines(proc.stdout)

    def _reply(self, timeout_s: float) -> dict:
        line = self._out.next(timeout_s)
        while line is not None and not line.startswith("{"):
            line = self._out.next(timeout_s)
        if line is None:
            raise RuntimeError(f"{self.service.name} client exited ({self.proc.poll()}); log:\n{self.log()[-3000:]}")
        return json.loads(line)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def wait_ready(self, timeout_s: float) -> dict:
        reply = self._reply(timeout_s)
        if not reply.get("ready"):
            raise RuntimeError(f"{self.service.name} client did not come up: {reply}; log:\n{self.log()[-3000:]}")
        return reply

    def submit(self, token_ids: list[int], vocab_size: int, new_tokens: int) -> None:
        """Start one secure generation; `result()` waits for its reply."""
        self.proc.stdin.write(json.dumps({"op": "generate", "ids": token_ids, "vocab": vocab_size,
                                          "new_tokens": new_tokens}) + "\n")
        self.proc.stdin.flush()

    def wait_for_parties(self, timeout_s: float) -> dict:
        self.proc.stdin.write(json.dumps({"op": "wait", "timeout_s": timeout_s}) + "\n")
        self.proc.stdin.flush()
        return self._reply(timeout_s + 10)

    def result(self, timeout_s: float) -> dict:
        """{"ok": true, "tokens", "seconds", "upload_bytes", "result_bytes"} or {"ok": false, "error", ...}."""
        return self._reply(timeout_s)

    def generate(self, token_ids: list[int], vocab_size: int, new_tokens: int, timeout_s: float) -> dict:
        self.submit(token_ids, vocab_size, new_tokens)
        return self.result(timeout_s)


class ComposeNetns:
    """The compose topology's parties and `uavs` UAV clients in namespaces; see the module docstring."""

    def __init__(self, work: Path, *, uavs: int = 2, profile: str = "lan", model_dir: Path | None = None,
                 op_timeout_s: float | None = None, compose: Path = COMPOSE_FILE, seed: int = 0,
                 mission: bool = False) -> None:
        if profile not in PROFILES:
            raise ValueError(f"unknown network profile {profile!r} (choose from {', '.join(PROFILES)})")
        self.work = Path(work).resolve()
        self.compose_path = Path(compose)
        self.compose, services = read_compose(self.compose_path)
        self.parties = [s for s in services if s.kind == "party"]
        uav_services = [s for s in services if s.kind == "uav"]
        if not 1 <= uavs <= len(uav_services):
            raise ValueError(f"uavs must be 1..{len(uav_services)} (the compose file's uav services)")
        self.uav_services = uav_services[:uavs]
        self.mission = mission
        sims = [s for s in services if s.kind == "sim"]
        if mission and len(sims) != 1:
            raise ValueError(f"{self.compose_path}: a mission needs one swarm-sim service, found {len(sims)}")
        self.sim = sims[0] if mission else None
        self.services = self.parties + self.uav_services + ([self.sim] if mission else [])
        self.absent = [s.name for s in services if s not in self.services]
        self.profile = PROFILES[profile]
        self.model_dir = model_dir
        self.op_timeout_s = op_timeout_s
        self.seed = seed
        self.tag = f"psw{os.getpid()}-{next(_INSTANCES)}"  # unique per run and per harness in this process
        self.switch = f"{self.tag}-switch"
        self.ns = {s.name: f"{self.tag}-{s.name}" for s in self.services}
        self.ip = {s.name: f"{NET_PREFIX}.{FIRST_NODE_HOST + k}" for k, s in enumerate(self.services)}
        self.veth = {s.name: f"sw{k}" for k, s in enumerate(self.services)}  # the switch's end (in its namespace)
        self.links = self._links()
        self.deploy = self.work / "setup"
        self.logs = self.work / "logs"
        self.procs: dict[str, subprocess.Popen] = {}
        self.clients: dict[str, UavClient] = {}
        self.sup = None  # testbed.supervisor.Supervisor of swarm-sim and the uav-node processes (mission=True)
        self.relay: subprocess.Popen | None = None
        self._relay_out: _Lines | None = None
        self._created: list[str] = []
        self._created_etc_netns = False
        self._marks: dict[str, int] = {}

    # -- topology ---------------------------------------------------------------------
    def _links(self) -> list[dict]:
        """Every dialled link: party i -> party j < i (protocol.net.zenoh_config.party_mesh), UAV -> each party
        (the simulator dials no party)."""
        out = []
        for src in self.services:
            targets = [p for p in self.parties if src.kind == "uav" or (src.kind == "party" and p.index < src.index)]
            for dst in targets:
                out.append({"name": f"{src.name}->{dst.name}", "src": src.name, "dst": dst.name,
                            "listen": [f"{NET_PREFIX}.{FIRST_RELAY_HOST + len(out)}", ZENOH_PORT],
                            "target": [self.ip[dst.name], ZENOH_PORT]})
        return out

    def hosts_file(self, service: str) -> str:
        """What `service` resolves: its own name to its address, a dialled service to that link's relay."""
        lines = ["127.0.0.1 localhost", f"{self.ip[service]} {service}"]
        via = {link["dst"]: link["listen"][0] for link in self.links if link["src"] == service}
        for s in self.services:
            if s.name != service:
                lines.append(f"{via.get(s.name, self.ip[s.name])} {s.name}")
        lines += [f"{NET_PREFIX}.{ABSENT_HOST} {name}" for name in self.absent]
        return "\n".join(lines) + "\n"

    # -- set-up -------------------------------------------------------------------------
    def start(self) -> ComposeNetns:
        check_permitted()
        remove_stale()
        self.logs.mkdir(parents=True, exist_ok=True)
        try:
            self._run_setup()
            self._write_configs()
            self._make_network()
            self._start_relay()
            self._start_parties()
            if self.mission:
                self._start_mission()
            else:
                self._start_clients()
        except BaseException:
            self.close()
            raise
        return self

    def _compose_command(self, service: str) -> list[str]:
        return [str(c) for c in self.compose["services"][service]["command"]]

    def _run_setup(self) -> None:
        """The compose `setup` service's command, its volumes in the work directory (the model: model_dir, else
        the shipped one)."""
        from command_model import DEFAULT_MODEL_DIR

        model = str(self.model_dir if self.model_dir is not None else DEFAULT_MODEL_DIR)
        cmd = [model if c == MODEL_IN_IMAGE else str(self.work / "roles") if c == ROLES_MOUNT else
               str(self.deploy) if c == SETUP_VOLUME else c for c in self._compose_command("setup")]
        count = int(_option(cmd, "--uavs") or 0)
        if count < len(self.uav_services):
            raise ValueError(f"the setup service issues keys for {count} UAVs, fewer than {len(self.uav_services)}")
        if "--model" not in cmd:
            cmd += ["--model", model]
        out = subprocess.run([_script(cmd[0]), *cmd[1:]], capture_output=True, text=True, timeout=600,
                             env=self._env())
        (self.logs / "setup.log").write_text(out.stdout + out.stderr)
        if out.returncode:
            raise RuntimeError(f"setup ({' '.join(cmd)}) failed: {out.stderr[-2000:]}")

    def _env(self) -> dict[str, str]:
        return dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")

    def _moved(self, value: Any, service: str) -> Any:
        """A path as `service` sees it in its container, moved to the work directory: /secrets... (its role's
        volume), /data... (its own), /etc/privswarm/... ."""
        if isinstance(value, str):
            for mount, to in ((SECRETS_MOUNT, self.work / "roles" / service),
                              (DATA_VOLUME, self.work / "data" / service), (CONFIG_MOUNT, self.work / "etc" / service)):
                if value == mount or value.startswith(mount + "/"):
                    return str(to) + value[len(mount):]
            return value
        if isinstance(value, dict):
            return {k: self._moved(v, service) for k, v in value.items()}
        return value

    def config_path(self, service: str, name: str) -> Path:
        return self.work / "etc" / service / name

    def _write_configs(self) -> None:
        """deploy/compose/{party,node}.json with each service's volume paths moved (and the op timeout, if given):
        one copy per service, since each mounts its own volumes."""
        src = self.compose_path.parent / "deploy" / "compose"
        for s in self.services:
            name = {"party": "party.json", "uav": "node.json"}.get(s.kind)
            (self.work / "data" / s.name).mkdir(parents=True, exist_ok=True)
            if name is None:
                continue
            cfg = self._moved(json.loads((src / name).read_text()), s.name)
            if s.kind == "party" and self.op_timeout_s is not None:
                cfg["op_timeout_s"] = self.op_timeout_s
            self.config_path(s.name, name).parent.mkdir(parents=True, exist_ok=True)
            self.config_path(s.name, name).write_text(json.dumps(cfg, indent=2))

    def _ns(self, ns: str, *cmd: str) -> None:
        _run("ip", "netns", "exec", ns, *cmd)

    def _make_network(self) -> None:
        sw = self.switch
        _run("ip", "netns", "add", sw)
        self._created.append(sw)
        self._ns(sw, "ip", "link", "set", "lo", "up")
        self._ns(sw, "ip", "link", "add", "br0", "type", "bridge")
        self._ns(sw, "ip", "addr", "add", f"{NET_PREFIX}.{SWITCH_HOST}/24", "dev", "br0")
        for link in self.links:
            self._ns(sw, "ip", "addr", "add", f"{link['listen'][0]}/32", "dev", "br0")
        self._ns(sw, "ip", "link", "set", "br0", "up")
        if not ETC_NETNS.exists():
            ETC_NETNS.mkdir()
            self._created_etc_netns = True
        for s in self.services:
            ns, veth = self.ns[s.name], self.veth[s.name]
            _run("ip", "netns", "add", ns)
            self._created.append(ns)
            (ETC_NETNS / ns).mkdir(exist_ok=True)
            (ETC_NETNS / ns / "hosts").write_text(self.hosts_file(s.name))
            self._ns(ns, "ip", "link", "set", "lo", "up")
            self._ns(sw, "ip", "link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", ns)
            self._ns(sw, "ip", "link", "set", veth, "master", "br0", "up")
            self._ns(ns, "ip", "addr", "add", f"{self.ip[s.name]}/24", "dev", "eth0")
            self._ns(ns, "ip", "link", "set", "eth0", "up")
        self._apply_rate(self.profile)

    def _apply_rate(self, profile: NetProfile) -> None:
        for s in self.services:
            self._ns(self.ns[s.name], "tc", "qdisc", "replace", "dev", "eth0", "root", *profile.tbf_args())
            self._ns(self.switch, "tc", "qdisc", "replace", "dev", self.veth[s.name], "root", *profile.tbf_args())

    def _start_relay(self) -> None:
        cfg = self.work / "relay.json"
        cfg.write_text(json.dumps({"links": [{k: link[k] for k in ("name", "listen", "target")}
                                             for link in self.links],
                                   "shape": self.profile.shape(), "seed": self.seed}, indent=2))
        with open(self.logs / "relay.log", "ab") as log:
            self.relay = subprocess.Popen(
                ["ip", "netns", "exec", self.switch, sys.executable, "-m", "scenarios.testbed.netem_relay", str(cfg)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True, env=self._env(),
                preexec_fn=_die_with_parent)
        self._relay_out = _Lines(self.relay.stdout)
        line = self._relay_out.next(STARTUP_TIMEOUT_S)
        if line != "relay ready":
            raise RuntimeError(f"relay did not start ({line!r}); log:\n{(self.logs / 'relay.log').read_text()}")

    def _service_command(self, service: Service) -> list[str]:
        """The compose command, its config file (mounted at /etc/privswarm) at work/etc/<service> and its volume
        paths (/secrets, /data) in the work directory."""
        cmd = [self._moved(c, service.name) for c in service.command]
        return [_script(cmd[0]), *cmd[1:]]

    def log_path(self, service: str) -> Path:
        return self.logs / f"{service}.log"

    def log(self, service: str, since: int = 0) -> str:
        try:
            with open(self.log_path(service), "rb") as f:
                f.seek(since)
                return f.read().decode(errors="replace")
        except FileNotFoundError:
            return ""

    def mark(self, service: str) -> int:
        p = self.log_path(service)
        return p.stat().st_size if p.exists() else 0

    def _start_parties(self) -> None:
        for s in self.parties:
            self._marks[s.name] = self.mark(s.name)
            with open(self.log_path(s.name), "ab") as log:
                self.procs[s.name] = subprocess.Popen(
                    ["ip", "netns", "exec", self.ns[s.name], *self._service_command(s)], stdin=subprocess.DEVNULL,
                    stdout=log, stderr=log, cwd=self.work, env=self._env(), preexec_fn=_die_with_parent)
        for s in self.parties:
            self.wait_log(s.name, r"event=started", STARTUP_TIMEOUT_S, since=self._marks[s.name])

    def wait_log(self, service: str, pattern: str, timeout_s: float, since: int = 0) -> re.Match:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while True:
            m = rx.search(self.log(service, since))
            if m:
                return m
            proc = self.procs.get(service)
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"{service} exited with {proc.returncode}; log:\n{self.log(service)[-3000:]}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{service} did not log {pattern!r} in {timeout_s:.0f} s; log:\n"
                                   f"{self.log(service, since)[-3000:]}")
            time.sleep(0.05)

    def _start_clients(self) -> None:
        for s in self.uav_services:
            with open(self.log_path(s.name), "ab") as log:
                proc = subprocess.Popen(
                    ["ip", "netns", "exec", self.ns[s.name], sys.executable, "-m", "scenarios.testbed.netns", "uav",
                     "--config", str(self.config_path(s.name, "node.json")), "--uav-id", str(s.index)],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True, cwd=self.work,
                    env=self._env(), preexec_fn=_die_with_parent)
            self.procs[s.name] = proc
            self.clients[s.name] = UavClient(s, proc, self.log_path(s.name))
        for client in self.clients.values():
            client.wait_ready(STARTUP_TIMEOUT_S)

    def _start_mission(self) -> None:
        """swarm-sim's compose command, then each uav-N service's, in their namespaces (testbed.supervisor)."""
        from scenarios.testbed.supervisor import StartupError, Supervisor, wait_for_text

        self.sup = Supervisor(env=self._env(), pid_file=self.work / "processes.json")
        for s in self.uav_services:
            self.uav_records(s.index).parent.mkdir(parents=True, exist_ok=True)
        last = max(s.index for s in read_compose(self.compose_path)[1] if s.kind == "uav")
        try:
            sim = self.sup.start(self.sim.name, ["ip", "netns", "exec", self.ns[self.sim.name],
                                                 *self._service_command(self.sim)], self.log_path(self.sim.name),
                                 cwd=self.work)
            # the simulator serves every compose UAV's vehicle (the scenario's swarm), started or not
            wait_for_text(self.sup, sim, rf"MAVLink uav-{last}: udp", STARTUP_TIMEOUT_S)
        except StartupError as exc:
            raise RuntimeError(str(exc)) from None
        for s in self.uav_services:
            self.sup.start(s.name, ["ip", "netns", "exec", self.ns[s.name], *self._service_command(s)],
                           self.log_path(s.name), cwd=self.work)

    def uav_records(self, uav: int) -> Path:
        """Where node uav-N writes uav-N.jsonl (node.json's log_dir, /data/uav-logs, in its own data volume)."""
        service = f"uav-{uav}"
        log_dir = json.loads(self.config_path(service, "node.json").read_text())["log_dir"]
        return Path(log_dir) / f"{service}.jsonl"

    @property
    def trace_path(self) -> Path:
        """The simulator's trace (its compose command's --trace, moved)."""
        return Path(self._moved(_option(list(self.sim.command), "--trace"), self.sim.name))

    def dead_processes(self) -> list[str]:
        """The mission processes (swarm-sim, nodes) and parties that are no longer running, with their exits."""
        out = [f"{n} exited with {p.returncode}" for n, p in self.procs.items()
               if n in {s.name for s in self.parties} and p.poll() is not None]
        if self.sup is not None:
            self.sup.poll()
            out += [f"{c.name} {c.describe_exit()}" for c in self.sup.children.values() if not c.running]
        return out

    def stop_mission(self) -> None:
        """Stop the nodes (SIGTERM: each applies on_shutdown and writes its end record), then the simulator."""
        if self.sup is not None:
            self.sup.stop([s.name for s in self.uav_services])
            self.sup.stop([self.sim.name])

    # -- while running ----------------------------------------------------------------------
    def set_profile(self, name: str) -> None:
        """Switch every link to another profile (tbf replaced, the relay told), without restarting anything."""
        profile = PROFILES[name]
        self._apply_rate(profile)
        self.relay.stdin.write(json.dumps(profile.shape()) + "\n")
        self.relay.stdin.flush()
        line = self._relay_out.next(10.0)
        if not (line or "").startswith("profile "):
            raise RuntimeError(f"relay refused profile {name}: {line}")
        self.profile = profile

    def cut(self, service: str) -> None:
        """Take `service`'s namespace off the network (its veth down: nothing in or out, no reset sent)."""
        self._ns(self.switch, "ip", "link", "set", self.veth[service], "down")

    def reconnect(self, service: str) -> None:
        self._ns(self.switch, "ip", "link", "set", self.veth[service], "up")

    def batch_stats(self, service: str, since: int = 0) -> list[dict]:
        """The public per-session stats of every `batch_done` line a party logged after `since`."""
        out = []
        for m in re.finditer(r"event=batch_done .*?ms=([0-9.]+) .*?stats=(\{.*\})$", self.log(service, since), re.M):
            out.append({"ms": float(m.group(1)), **json.loads(m.group(2))})
        return out

    def log_tails(self, lines: int = 30) -> str:
        """The last lines of every service's and the relay's log, for a failure report."""
        out = []
        for name in [s.name for s in self.services] + ["relay"]:
            tail = self.log(name).splitlines()[-lines:]
            out.append(f"--- {name} ({self.log_path(name)}) ---\n" + "\n".join(tail))
        return "\n".join(out)

    # -- teardown --------------------------------------------------------------------------
    def close(self) -> None:
        """Stop every process started here, then delete every namespace and hosts file created here."""
        if self.sup is not None:
            with contextlib.suppress(Exception):
                self.sup.close()  # nodes first, then the simulator (newest first)
        for proc in [c.proc for c in self.clients.values()] + ([self.relay] if self.relay is not None else []):
            with contextlib.suppress(Exception):
                proc.stdin.close()  # the UAV clients and the relay exit at EOF
        procs = list(self.procs.values()) + ([self.relay] if self.relay is not None else [])
        for proc in procs:
            if proc.poll() is None:
                with contextlib.suppress(OSError):
                    proc.terminate()
        deadline = time.monotonic() + 15
        for proc in procs:
            try:
                proc.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                proc.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(10)
        for ns in reversed(self._created):
            _delete_netns(ns)
        self._created.clear()
        if self._created_etc_netns:
            with contextlib.suppress(OSError):
                ETC_NETNS.rmdir()
            self._created_etc_netns = False

    def __enter__(self) -> ComposeNetns:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- the UAV-side client process ------------------------------------------------------------
def _uav_client(config: Path, uav_id: int) -> None:
    """Load the node config, open the secure node's zenoh session, then serve requests from stdin."""
    import torch
    import zenoh

    from protocol.net import zenoh_config as zc
    from uav_node.config import load_config
    from uav_node.links.mpc_client import MpcClient, generate

    torch.set_num_threads(1)
    cfg = load_config(config)
    p = cfg.parties
    role = f"uav-{uav_id}"
    kd = Path(cfg.key_dir)
    tls = zc.TlsFiles.single(kd / "ca.pem", kd / role / "cert.pem", kd / role / "key.pem")
    session = zenoh.open(zc.build_config(zc.NodeSettings(listen=(), connect=tuple(p.addresses), tls=tls,
                                                         name=role)))
    client = MpcClient(session, p.deployment, role)

    def say(**fields: Any) -> None:
        print(json.dumps(fields), flush=True)

    try:
        client.wait_for_parties(p.wait_s)
        say(ready=True, role=role, addresses=p.addresses)
        for line in sys.stdin:
            req = json.loads(line)
            started = time.perf_counter()
            try:
                if req["op"] == "wait":
                    client.wait_for_parties(float(req["timeout_s"]))
                    say(ok=True, seconds=time.perf_counter() - started)
                    continue
                tokens = generate(client, req["ids"], req["vocab"], req["new_tokens"], timeout_s=p.timeout_s)
                last = client.last
                say(ok=True, tokens=tokens, seconds=time.perf_counter() - started, request_id=last.request_id,
                    upload_bytes=last.upload_bytes, result_bytes=last.result_bytes)
            except Exception as exc:  # noqa: BLE001  reported to the harness, which judges it
                say(ok=False, error=str(exc), type=type(exc).__name__, seconds=time.perf_counter() - started)
    finally:
        client.close()
        session.close()


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m scenarios.testbed.netns", description="netns harness child processes")
    sub = ap.add_subparsers(dest="what", required=True)
    uav = sub.add_parser("uav", help="a UAV-side client serving generate requests from stdin (JSON lines)")
    uav.add_argument("--config", type=Path, required=True)
    uav.add_argument("--uav-id", type=int, required=True)
    args = ap.parse_args(argv)
    if args.what == "uav":
        _uav_client(args.config, args.uav_id)


if __name__ == "__main__":
    main()
