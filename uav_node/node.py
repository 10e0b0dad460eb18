"""The UAV node: one vehicle's decision loop, from telemetry to a flown (or refused) command, and `uav-node run`.

Every `period_s` (wall clock; a cycle that takes longer starts the next one at once):

1. telemetry (`MavlinkClient.telemetry`) and the peers' beacons (`uav_node.swarm_link`) ->
   the mission layer (`uav_node.mission`: completions, phase machine, events) -> an `Observation`;
2. caption (`TelemetryCaptioner`), and the MissionState the expert decides on (the ground truth
   recorded beside any source's command);
3. the command source (`uav_node.command_source`: secure, plaintext or expert);
4. parse (`uav_node.commands.parse`; a parse error is a refusal, UNPARSABLE);
5. the safety guard (`uav_node.guard.SafetyGuard`) -> a Plan, or a Refusal (the vehicle holds);
6. execution over MAVLink (`Executor`): take-off (arming first), the plan's waypoints as
   offboard position setpoints one after the other (formation slots, detour and reroute
   waypoints come from the guard's Plan; a formation's reroute is flown as a trajectory in time,
   `uav_node.tracking`), orbit (approach leg, then DO_ORBIT), hold, return
   (the autopilot's RTL when the guard's return path is the direct one, else the guard's
   waypoints and a landing over the pad), land.

A command whose text equals the one still being flown is not judged or sent again ("continue"):
the model re-states the current leg every cycle while it is flown, and a take-off in progress is
re-stated as a take-off (the caption says on the ground until the mission altitude is reached),
which the guard would refuse in the air.  A completed command that comes back is judged and flown
anew (e.g. the MoveTo to the waypoint the swarm is waiting at).

Per-cycle record (JSON Lines, ``LOG_DIR/uav-<N>.jsonl``, the UAV's own log; the caption and the
command text are only ever written there): the mission state after the update, telemetry, the
peers heard, the caption and its length, the expert's command on the same state (ground truth),
the source's text with prompt / generated token counts, the parse result, the decision (approved,
refused with the guard's reason, continue, source_error, observation_error, mission_ended), the
guard's plan and every MAVLink command's ACK, and `timings_ms` per stage (observe, caption, state,
tokenize, share_wait / generate / decide, reconstruct_detokenize, parse, guard, mavlink_send,
cycle).  The full field list is in docs/uav-node.md.  Text log: ``LOG_DIR/uav-<N>.log``.

SIGTERM / SIGINT stop the loop after the current stage (a secure call in flight is abandoned),
apply `on_shutdown` (hold, by default, if airborne), write an ``end`` record and close the links.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from command_model import DEFAULT_MODEL_DIR
from uav_node import geometry as geo
from uav_node import tracking
from uav_node.guard import MIN_SEPARATION_M

log = logging.getLogger("privswarm.uav")

ARRIVE_TOLERANCE_M = 1.0  # the end of a plan is reached within this (3-D); half the captioner's formation tolerance
PASS_TOLERANCE_M = 1.5  # an intermediate waypoint is passed within this (scenarios.demo_flight's WAYPOINT_REACHED_M)
TAKEOFF_DONE_M = 0.5  # uav_node.mission.TAKEOFF_TOLERANCE_M
EXECUTOR_HZ = 10.0  # waypoint sequencing rate: the LOCAL_POSITION_NED rate
LINK_WINDOW = 10  # link quality = share of the last LINK_WINDOW source calls that returned
STARTUP_TIMEOUT_S = 30.0
# Right of way in flight (the guard judges a plan once, against where the others are then; formation members fly
# their own paths, not synchronised): a UAV flying a leg stops while another is ahead of it (within YIELD_CONE_DEG
# of its way) closer than YIELD_RADIUS_M, and carries on once it is clear.  Head-on (the other coming towards it
# faster than YIELD_HEAD_ON_MS), only the higher index stops; so does a higher index converging on a lower one
# within YIELD_RADIUS_M from any side.  Four-node urban-4 runs had a follower overtake its leader in a formation
# reroute (the leader started late) and two followers cross to their slots while forming up: both collided.
YIELD_RADIUS_M = 5.0  # 2.5 x the guard's MIN_SEPARATION_M: from 5 m/s an X2 stops in ~2 m, plus a 4 Hz beacon's age
YIELD_CONE_DEG = 45.0  # narrower than the 53 degrees at which a path round a UAV (guard.PEER_PLAN_MARGIN_M) sees it
YIELD_HEAD_ON_MS = 0.3  # slower than this the other is hovering, not coming
# A formation member on the same leg (guard.Plan.formation_gaps: every member flies it the same way, slot to
# slot) is stopped for only inside FORMATION_YIELD_FRACTION of the two slots' planned distance, unless it closes
# faster than FORMATION_CLOSING_MS: a grid at 5 m spacing hovers with its rows 4.6-5.0 m apart (a secure urban-8
# demo), inside YIELD_RADIUS_M, so at each leg's start every rear member stopped for the one ahead and the grid
# broke by up to 16 m.  From 1 m/s an X2 stops in ~0.2 m, plus a beacon's age at 4 Hz: 3.5 m of a 5 m gap leaves
# 1 m above the guard's MIN_SEPARATION_M.
FORMATION_YIELD_FRACTION = 0.7
FORMATION_CLOSING_MS = 1.0  # closing faster, the member is not keeping its slot (say it started late): full radius
YIELD_TIMEOUT_S = 10.0  # stopped this long for the same UAV: the plan fails and the next cycle judges anew
YIELD_LOG_MAX = 500  # stops kept for the end record (when, where, for whom, until when): a mission has tens


# ------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------

class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Port = Annotated[int, Field(ge=1, le=65535)]


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected host:port, got {text!r}")
    return host, int(port)


class MavlinkSettings(_Cfg):
    host: str = "127.0.0.1"
    base_port: Port = 14580  # UAV N's vehicle listens on host:base_port + N (swarm-sim run, PX4 SITL)
    endpoint: str | None = None  # "host:port": this vehicle's endpoint, overriding host / base_port
    insecure: bool = False  # unsigned MAVLink (a vehicle run with --insecure-mavlink); tests only
    ack_timeout_s: Annotated[float, Field(gt=0, le=30)] = 1.0

    def address(self, uav: int) -> tuple[str, int]:
        if self.endpoint is not None:
            return _address(self.endpoint)
        if self.base_port + uav > 65535:
            raise ValueError(f"base_port {self.base_port} + UAV {uav} is not a port")
        return self.host, self.base_port + uav

    @model_validator(mode="after")
    def _check(self) -> MavlinkSettings:
        if self.endpoint is not None:
            _address(self.endpoint)
        return self


class PartySettings(_Cfg):
    """The MPC deployment, as the party daemons were started (`--deployment`, `--addresses`)."""

    deployment: Annotated[str, Field(pattern=r"^[a-z0-9][a-z0-9-]{0,62}$")] = "default"
    addresses: Annotated[list[str], Field(min_length=3, max_length=3)]
    insecure: bool = False  # plain TCP to daemons run with --insecure; tests only
    wait_s: Annotated[float, Field(gt=0, le=600)] = 30.0  # for the three parties at start-up
    timeout_s: Annotated[float, Field(gt=0, le=3600)] = 600.0  # one secure generation

    @model_validator(mode="after")
    def _check(self) -> PartySettings:
        for a in self.addresses:
            _address(a.split("/", 1)[-1])
        return self


class SwarmSettings(_Cfg):
    """Position beacons between the UAV nodes (uav_node.swarm_link)."""

    enabled: bool = True
    host: str = "127.0.0.1"
    base_port: Port = 15580  # UAV j's node listens on host:base_port + j
    peers: dict[int, str] | None = None  # explicit "host:port" per UAV index (default: host:base_port + j)
    bind: str | None = None  # this node's "host:port" (default: its entry)
    insecure: bool = False  # unsigned beacons; tests only
    rate_hz: Annotated[float, Field(gt=0, le=50)] = 4.0

    def address(self, uav: int) -> tuple[str, int]:
        if self.peers is not None and uav in self.peers:
            return _address(self.peers[uav])
        return self.host, self.base_port + uav


class MissionSettings(_Cfg):
    survey_dwell_s: Annotated[float, Field(gt=0, le=600)] = 10.0
    duration_s: Annotated[float, Field(gt=0)] | None = None  # mission time after which the swarm returns home
    ceiling_m: Annotated[float, Field(gt=0, le=120)] = 120.0
    clock: Literal["vehicle", "wall"] = "vehicle"  # vehicle: its boot time (simulated time under swarm-sim)


class StopSettings(_Cfg):
    on_mission_end: bool = True  # exit once the mission has ended (landed after flying, or stood down)
    max_cycles: Annotated[int, Field(ge=1)] | None = None
    max_wall_s: Annotated[float, Field(gt=0)] | None = None


class NodeConfig(_Cfg):
    """`uav-node run --config FILE`: a JSON object with these fields (relative paths: from the file's folder)."""

    scenario: str  # a shipped scenario name (urban-2 ...) or a YAML / JSON file
    key_dir: Path  # the deployment key directory (privswarm keys init): mavlink/uav-N.key, uav-N/, ca.pem
    source: Literal["secure", "plaintext", "expert"]
    model_dir: Path = DEFAULT_MODEL_DIR  # secure: only its tokenizer files (and config.json) are read
    model_positions: Annotated[int, Field(ge=8)] | None = None  # secure, when model_dir has no config.json
    period_s: Annotated[float, Field(gt=0, le=600)] = 1.0
    log_dir: Path = Path("uav-logs")
    mavlink: MavlinkSettings = MavlinkSettings()
    parties: PartySettings | None = None  # required for source "secure"
    swarm: SwarmSettings = SwarmSettings()
    mission: MissionSettings = MissionSettings()
    stop: StopSettings = StopSettings()
    on_shutdown: Literal["none", "hold", "land", "rtl"] = "hold"  # what an airborne vehicle is told at exit
    # After this many consecutive cycles without a command from the source (parties unreachable, refusing,
    # timing out), an airborne UAV returns home on its own, through the guard (the standard lost-link
    # procedure, as the expert's rule 5 would decide); null: keep flying the last approved plan, then hover.
    lost_link_cycles: Annotated[int, Field(ge=1)] | None = 5
    # The simulator's camera link (swarm-sim --camera-listen), host:port: the forward camera's segmentation names
    # what the forward rangefinder hit when the map cannot (uav_node.camera_feed); null: no camera.
    camera_address: str | None = None

    @field_validator("camera_address")
    @classmethod
    def _camera_host_port(cls, value: str | None) -> str | None:
        if value is not None:
            from protocol.zenoh_config import NodeSettings

            NodeSettings(insecure=True, name="camera link").endpoint(value)  # ValueError: expected host:port
        return value

    @model_validator(mode="after")
    def _check(self) -> NodeConfig:
        if self.source == "secure" and self.parties is None:
            raise ValueError("source 'secure' needs 'parties' (deployment and the three party addresses)")
        return self


class ConfigError(ValueError):
    """The node's configuration file does not load or validate; the message names the field."""


def _format_errors(exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<top level>"
        lines.append(f"{loc}: {err['msg']}")
    return "; ".join(lines)


def load_config(path: Path | str) -> NodeConfig:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"config {path}: cannot read: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"config {path}: not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config {path}: must hold a JSON object")
    base = path.resolve().parent
    for key in ("key_dir", "model_dir", "log_dir"):
        if isinstance(data.get(key), str) and not Path(data[key]).is_absolute():
            data[key] = str(base / data[key])
    scen = data.get("scenario")
    if isinstance(scen, str) and scen.lower().endswith((".yaml", ".yml", ".json")) and not Path(scen).is_absolute():
        data["scenario"] = str(base / scen)
    try:
        return NodeConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"config {path}: {_format_errors(exc)}") from None


def missing_files(cfg: NodeConfig, uav: int) -> list[str]:
    """What the configuration needs on disk for UAV `uav` and is not there (empty: all present)."""
    kd, role = Path(cfg.key_dir), f"uav-{uav}"
    need: list[tuple[Path, str]] = []
    if not cfg.mavlink.insecure:
        need.append((kd / "mavlink" / f"{role}.key", "MAVLink signing key (privswarm keys init)"))
    if (cfg.swarm.enabled and not cfg.swarm.insecure) or (cfg.source == "secure" and not cfg.parties.insecure):
        need += [(kd / "ca.pem", "deployment CA certificate"), (kd / role / "cert.pem", f"{role} certificate"),
                 (kd / role / "key.pem", f"{role} private key")]
    if cfg.source in ("secure", "plaintext"):
        need.append((Path(cfg.model_dir) / "tokenizer.json", "the command model's tokenizer"))
    if cfg.source == "plaintext":
        need.append((Path(cfg.model_dir) / "model.safetensors", "the command model's weights (plaintext source)"))
    out = [f"{what}: {path} does not exist" for path, what in need if not path.is_file()]
    if any("tokenizer" in m or "weights" in m for m in out) and Path(cfg.model_dir) == DEFAULT_MODEL_DIR:
        out.append("the shipped default model (command_model/default) is not there: give model_dir, or train one "
                   "(privswarm train sft)")
    return out


# ------------------------------------------------------------------------------------------------
# Execution of approved plans
# ------------------------------------------------------------------------------------------------

@dataclass
class Execution:
    """An approved plan being flown."""

    cycle: int
    text: str
    plan: Any  # guard.Plan
    started_at: float
    stage: str = "start"
    index: int = 0  # the waypoint flown to
    last_leg: int = 0  # index of the last waypoint flown as a setpoint (RTL over waypoints: before the pad)
    finish: str = "arrive"  # what ends the legs: "arrive", "land" (then wait for touchdown), "orbit"
    complete: bool = False
    failed: str | None = None
    completed_at: float | None = None
    orbit_started: float | None = None
    reported: bool = False
    results: list[str] = field(default_factory=list)
    yielding_to: int | None = None  # stopped on a leg for this UAV (see YIELD_RADIUS_M)
    yield_since: float | None = None
    track: tracking.PathTrack | None = None  # a formation body's leg, flown in time


def _dist(a, b) -> float:
    return math.dist(tuple(a)[:3], tuple(b)[:3])


def _xy_close(a, b, tol: float = 0.5) -> bool:
    return math.hypot(a[0] - b[0], a[1] - b[1]) <= tol


class Executor:
    """Flies approved plans over MAVLink; a thread sequences the waypoints and notices completion."""

    def __init__(self, client, clock: Callable[[], float], snapshot: Callable[[], Any],
                 peers: Callable[[], dict] | None = None, index: int = 0) -> None:
        self.client, self.clock, self.snapshot = client, clock, snapshot
        self.peers, self.index = peers, index  # the swarm's beacons (uav_node.swarm_link) and this UAV's index
        self.yields = 0
        self.yield_log: deque[dict] = deque(maxlen=YIELD_LOG_MAX)  # each stop to give way, for the end record
        self.active: Execution | None = None
        self.speed_cap: float | None = None  # from an approved ReduceSpeed: caps every later leg
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors = 0
        # A plan that completed while the cycle waited for its command, replaced (by a hold on a refusal, or a new
        # plan) before take_completed() told the mission: kept for the next take_completed().  Lost, a take-off
        # completed that way left the mission on the ground, refusing the re-stated take-off in the air for ever.
        self._finished: Execution | None = None

    def start_thread(self) -> None:
        self._thread = threading.Thread(target=self._run, name="executor", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)

    # -- MAVLink calls, with their results recorded
    def _call(self, ex: Execution, what: str, fn: Callable[[], Any]) -> bool:
        from uav_node.mavlink_client import MavlinkTimeout, MavResult

        try:
            result = fn()
        except MavlinkTimeout:
            ex.results.append(f"{what}:TIMEOUT")
            ex.failed = f"{what}: no COMMAND_ACK"
            return False
        except ValueError as exc:
            ex.results.append(f"{what}:ERROR")
            ex.failed = f"{what}: {exc}"
            return False
        ex.results.append(f"{what}:{result.name}")
        if result != MavResult.ACCEPTED:
            ex.failed = f"{what}: {result.name}"
            return False
        return True

    def _speed(self, speed: float | None) -> float | None:
        if self.speed_cap is None:
            return speed
        return self.speed_cap if speed is None else min(speed, self.speed_cap)

    def _goto(self, ex: Execution, k: int) -> bool:
        w = ex.plan.waypoints[k]
        ex.index = k
        return self._call(ex, f"goto[{k}]", lambda: self.client.goto(w.x, w.y, w.z, speed=self._speed(w.speed_ms)))

    def continuing(self, text: str) -> Execution | None:
        with self._lock:
            ex = self.active
            if ex is not None and ex.text == text and not ex.complete and ex.failed is None:
                return ex
            return None

    def hold(self, airborne: bool, cycle: int) -> list[str]:
        """A refusal (or no command): stop whatever is flown and hold, if airborne."""
        with self._lock:
            self._replace(None)
            if not airborne:
                return []
            ex = Execution(cycle, "", None, self.clock())
            self._call(ex, "hold", self.client.hold)
            return ex.results

    def execute(self, plan, text: str, cycle: int, v) -> Execution:
        """Start flying an approved plan (the first MAVLink commands are sent here, synchronously)."""
        from uav_node.guard import Action

        with self._lock:
            now = self.clock()
            ex = Execution(cycle, text, plan, now)
            a = plan.action
            wps = plan.waypoints
            if a is Action.SET_SPEED:
                self.speed_cap = plan.speed_ms
                ex.stage, ex.complete, ex.completed_at = "done", True, now
                cur = self.active
                if (cur is not None and cur.plan is not None and cur.stage == "legs" and not cur.complete
                        and cur.failed is None):
                    if cur.track is None:  # a tracked leg takes the cap at its next tick
                        w = cur.plan.waypoints[cur.index]  # re-send the leg being flown, at the capped speed
                        self._call(ex, f"goto[{cur.index}]",
                                   lambda: self.client.goto(w.x, w.y, w.z, speed=self._speed(w.speed_ms)))
                    ex.reported = True  # the leg carries on as the active execution
                    return ex
                self._replace(ex)
                return ex
            self._replace(ex)
            if a is Action.TAKEOFF:
                if not v.armed and not self._call(ex, "arm", self.client.arm):
                    return ex
                self._call(ex, "takeoff", lambda: self.client.takeoff(-wps[0].z))
                ex.stage = "takeoff"
            elif a is Action.GOTO:
                ex.stage, ex.last_leg = "legs", len(wps) - 1
                points = [(w.x, w.y, w.z) for w in wps]
                if plan.formation_body and tracking.trackable(v.position, points):
                    ex.track = tracking.PathTrack.start(v.position, points, v.t)
                    self._track(ex, v, engage=True)
                else:
                    self._goto(ex, 0)
            elif a is Action.ORBIT:
                o = plan.orbit
                entry = next((k for k, w in enumerate(wps) if abs(math.hypot(w.x - o.x, w.y - o.y) - o.radius_m) < 0.05
                              and abs(w.z + o.altitude_m) < 0.05), 0)
                ex.stage, ex.last_leg, ex.finish = "legs", entry, "orbit"
                self._goto(ex, 0)
            elif a is Action.RTL:
                home = wps[-1]
                start = v.position
                direct = all(_xy_close((w.x, w.y), start) or _xy_close((w.x, w.y), (home.x, home.y)) for w in wps)
                if direct:  # the autopilot's RTL flies exactly this: climb to the return altitude, home, land
                    self._call(ex, "rtl", self.client.rtl)
                    ex.stage = "landing"
                else:
                    ex.stage, ex.last_leg, ex.finish = "legs", len(wps) - 2, "land"
                    self._goto(ex, 0)
            elif a is Action.LAND:
                self._call(ex, "land", self.client.land)
                ex.stage = "landing"
            elif a is Action.HOLD:
                if not v.landed:
                    self._call(ex, "hold", self.client.hold)
                ex.stage = "hold"
            else:
                ex.failed = f"unknown action {a}"
            return ex

    def _replace(self, ex: Execution | None) -> None:
        cur = self.active
        if cur is not None and cur.complete and not cur.reported and cur.plan is not None:
            self._finished = cur
        self.active = ex

    def take_completed(self) -> Execution | None:
        """The active execution if it has completed and the mission was not told yet (or one replaced since)."""
        with self._lock:
            ex = self.active
            if ex is not None and ex.complete and not ex.reported:
                ex.reported = True
                return ex
            ex, self._finished = self._finished, None
            if ex is not None:
                ex.reported = True
            return ex

    def _blocker(self, ex: Execution, v) -> int | None:
        """The UAV this one must stop for on its current leg (see YIELD_RADIUS_M), or None."""
        if self.peers is None:
            return None
        w = ex.plan.waypoints[ex.index]
        p = np.asarray(v.position, dtype=float)
        target = np.array([w.x, w.y, w.z])
        d = target - p
        to_go = float(np.linalg.norm(d))
        if to_go < PASS_TOLERANCE_M:
            return self._occupant(target, to_go, ex.yielding_to)
        way = d / to_go
        gaps = dict(ex.plan.formation_gaps)
        for k, peer in sorted(self.peers().items()):
            rel = np.asarray(peer.position, dtype=float) - p
            dist = float(np.linalg.norm(rel))
            if k == self.index or dist > YIELD_RADIUS_M or dist < 1e-6:
                continue
            closing = -float(rel @ (np.asarray(peer.velocity, dtype=float) - np.asarray(v.velocity, dtype=float)))
            if k in gaps and closing / dist <= FORMATION_CLOSING_MS and dist > FORMATION_YIELD_FRACTION * gaps[k]:
                continue  # a formation member keeping its slot on the same leg
            if k < self.index and closing / dist > YIELD_HEAD_ON_MS:
                return k  # converging on a UAV with the right of way (from any side): stop, let it pass
            if float(rel @ way) / dist < math.cos(math.radians(YIELD_CONE_DEG)):
                continue  # behind or beside
            towards = float(np.asarray(peer.velocity, dtype=float) @ (-rel / dist))
            if towards > YIELD_HEAD_ON_MS and self.index < k:
                continue  # head-on: the higher index stops
            return k
        return None

    def _occupant(self, target: np.ndarray, own_distance: float, stopped_for: int | None) -> int | None:
        """Within PASS_TOLERANCE_M of its waypoint, the one UAV to stop for: another on the waypoint itself, nearer
        to it than MIN_SEPARATION_M and than this UAV is (the one already stopped for, while it is nearer than
        MIN_SEPARATION_M, so that drifting while stopped does not resume).  In a secure urban-8 demo a member's grid
        slot was 1.1 m from where a neighbour hovered after its take-off; inside the tolerance the member flew on
        into the slot and hovered 0.9-1.3 m from it for 60 s."""
        for k, peer in sorted(self.peers().items()):
            gap = float(np.linalg.norm(np.asarray(peer.position, dtype=float) - target))
            if k != self.index and gap < MIN_SEPARATION_M and (gap < own_distance or k == stopped_for):
                return k
        return None

    def _give_way(self, ex: Execution, v) -> bool:
        """Stop for a UAV ahead, or resume the leg once clear; True while stopped."""
        k = self._blocker(ex, v)
        if k is not None:
            if ex.yielding_to != k:
                if ex.yielding_to is None:
                    self.yields += 1
                    self._call(ex, f"yield[{k}]", self.client.hold)
                    self.yield_log.append({"t": _r(v.t, 2), "for": k, "cycle": ex.cycle, "waypoint": ex.index,
                                           "position": [_r(q, 2) for q in v.position], "resumed_t": None})
                ex.yielding_to, ex.yield_since = k, v.t
            elif v.t - ex.yield_since >= YIELD_TIMEOUT_S:
                ex.failed = f"stopped {YIELD_TIMEOUT_S:g} s for UAV {k} ahead"
            return True
        if ex.yielding_to is not None:
            if self.yield_log:
                self.yield_log[-1]["resumed_t"] = _r(v.t, 2)
            ex.yielding_to = ex.yield_since = None
            if ex.track is not None:  # clear: carry on with the leg (a tracked one from its reference)
                self._track(ex, v, engage=True)
            else:
                self._goto(ex, ex.index)
        return False

    def _track(self, ex: Execution, v, engage: bool = False) -> bool:
        """Fly a formation body's leg in time (uav_node.tracking): move the reference on, stream the setpoint
        leading it (`goto` to engage OFFBOARD first, or again after a stop); True once the end is reached."""
        w = ex.plan.waypoints[-1]
        speed = self._speed(w.speed_ms if w.speed_ms is not None else ex.plan.speed_ms)
        speed = speed if speed is not None else tracking.DEFAULT_SPEED_MS
        tr = ex.track
        tr.advance(v.t, speed)
        point, ahead, at_end = tr.setpoint(v.position)
        ex.index = ahead
        x, y, z = (float(q) for q in point)
        limit = speed * tracking.CATCH_UP
        if engage or not self.client.move_setpoint(x, y, z, speed=limit):
            if not self._call(ex, f"goto[{ahead}]", lambda: self.client.goto(x, y, z, speed=limit)):
                return False
        return at_end and _dist(v.position, (w.x, w.y, w.z)) <= ARRIVE_TOLERANCE_M

    # -- the sequencing thread
    def tick(self) -> None:
        with self._lock:
            ex = self.active
            if ex is None or ex.complete or ex.failed is not None or ex.plan is None:
                return
            v = self.snapshot()
            if v is None:
                return
            now = v.t
            p = v.position
            wps = ex.plan.waypoints

            def done() -> None:
                ex.complete, ex.completed_at, ex.stage = True, now, "done"

            if ex.stage == "takeoff":
                if not v.landed and abs(v.altitude_m + wps[0].z) <= TAKEOFF_DONE_M:
                    done()
            elif ex.stage == "legs":
                if self._give_way(ex, v):
                    return
                if ex.track is not None:
                    if self._track(ex, v):
                        done()
                    return
                w = wps[ex.index]
                last = ex.index >= ex.last_leg
                if _dist(p, (w.x, w.y, w.z)) <= (ARRIVE_TOLERANCE_M if last else PASS_TOLERANCE_M):
                    if not last:
                        self._goto(ex, ex.index + 1)
                    elif ex.finish == "arrive":
                        done()
                    elif ex.finish == "land":
                        self._call(ex, "land", self.client.land)
                        ex.stage = "landing"
                    elif ex.finish == "orbit":
                        o = ex.plan.orbit
                        if self._call(ex, "orbit", lambda: self.client.orbit(o.x, o.y, o.radius_m, o.speed_ms,
                                                                             o.altitude_m)):
                            ex.stage, ex.orbit_started = "orbiting", now
            elif ex.stage == "orbiting":
                o = ex.plan.orbit
                if now - ex.orbit_started >= 2 * math.pi * o.radius_m / max(abs(o.speed_ms), 0.1):
                    done()  # one revolution: the point has been watched from every side; the orbit goes on
            elif ex.stage == "landing":
                if v.landed:
                    done()
            elif ex.stage == "hold":
                if now - ex.started_at >= (ex.plan.hold_s or 0.0):
                    done()

    def _run(self) -> None:
        while not self._stop.wait(1.0 / EXECUTOR_HZ):
            try:
                self.tick()
            except Exception:  # noqa: BLE001 (the sequencer must survive a bad frame or a closed link)
                self.errors += 1
                log.exception("executor tick failed")


# ------------------------------------------------------------------------------------------------
# The node
# ------------------------------------------------------------------------------------------------

class LinkMonitor:
    """Link quality to the parties as the captions state it: share of recent source calls that returned."""

    def __init__(self, window: int = LINK_WINDOW) -> None:
        self.outcomes: deque[bool] = deque(maxlen=window)

    def record(self, ok: bool) -> None:
        self.outcomes.append(ok)

    @property
    def pct(self) -> float:
        return 100.0 if not self.outcomes else round(100.0 * sum(self.outcomes) / len(self.outcomes), 1)


def _r(v: float, n: int = 3) -> float:
    return round(float(v), n)


def _waypoints(plan) -> list[list[float]]:
    """A guard plan's waypoints as the cycle record keeps them (the trajectory metric's reference)."""
    return [[_r(w.x, 2), _r(w.y, 2), _r(w.z, 2)] for w in plan.waypoints]


class UavNode:
    """One UAV's node (see the module docstring); `run()` returns the process exit code."""

    def __init__(self, config: NodeConfig, uav_id: int) -> None:
        self.config, self.uav_id = config, uav_id
        self.stop_event = threading.Event()
        self.stop_reason: str | None = None
        self.client = None
        self.swarm = None
        self.source = None
        self.executor: Executor | None = None
        self._session = None
        self.camera = None
        self._records = None
        self._clock_base: float | None = None
        self._snap = None
        self._snap_lock = threading.Lock()
        self.link = LinkMonitor()
        self.formation_in_force = None  # the layout of the last approved SetFormation
        self.cycle = 0
        self.source_failures = 0  # consecutive cycles without a command from the source

    # -- setup
    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
        self.stop_event.set()

    def _setup_logging(self) -> None:
        d = Path(self.config.log_dir)
        d.mkdir(parents=True, exist_ok=True)
        handler = logging.FileHandler(d / f"uav-{self.uav_id}.log")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
        root = logging.getLogger("privswarm")
        root.addHandler(handler)
        root.setLevel(logging.INFO)
        self._log_handler = handler
        self._records = open(d / f"uav-{self.uav_id}.jsonl", "a", encoding="utf-8")  # noqa: SIM115

    def write(self, record: dict) -> None:
        self._records.write(json.dumps(record, default=str) + "\n")
        self._records.flush()

    def clock(self, tel=None) -> float:
        """Mission clock: the vehicle's boot time (LOCAL_POSITION_NED time_boot_ms) or the wall clock."""
        if self.config.mission.clock == "vehicle":
            tel = tel or self.client.telemetry()
            if tel.time_boot_ms is not None:
                return tel.time_boot_ms / 1000.0
        return time.monotonic()

    def snapshot(self):
        from uav_node.mission import VehicleSnapshot

        tel = self.client.telemetry()
        if tel.position is None:
            return None
        v = VehicleSnapshot.from_telemetry(tel, self.clock(tel))
        with self._snap_lock:
            self._snap = v
        return v

    def _beacon_state(self) -> dict | None:
        with self._snap_lock:
            v = self._snap
        return None if v is None else self.mission.beacon_state(v)

    def _build_source(self):
        from uav_node.command_source import ExpertSource, PlaintextSource, SecureSource

        cfg = self.config
        if cfg.source == "expert":
            return ExpertSource()
        if cfg.source == "plaintext":
            return PlaintextSource(cfg.model_dir)
        import zenoh

        from protocol import zenoh_config as zc
        from uav_node.mpc_client import MpcClient

        p = cfg.parties
        role = f"uav-{self.uav_id}"
        if p.insecure:
            settings = zc.NodeSettings(listen=(), connect=tuple(p.addresses), insecure=True, name=role)
        else:
            kd = Path(cfg.key_dir)
            tls = zc.TlsFiles.single(kd / "ca.pem", kd / role / "cert.pem", kd / role / "key.pem")
            settings = zc.NodeSettings(listen=(), connect=tuple(p.addresses), tls=tls, name=role)
        self._session = zenoh.open(zc.build_config(settings))
        client = MpcClient(self._session, p.deployment, role)
        client.wait_for_parties(p.wait_s)
        return SecureSource(client, cfg.model_dir, n_positions=cfg.model_positions, timeout_s=p.timeout_s)

    def setup(self) -> None:
        from scenarios.scenario import load_scenario
        from uav_node.captioner import TelemetryCaptioner
        from uav_node.guard import MissionLimits, SafetyGuard
        from uav_node.mavlink_client import MavlinkClient
        from uav_node.mission import Mission
        from uav_node.swarm_link import SwarmLink

        cfg = self.config
        self.scenario = load_scenario(cfg.scenario)
        self.mission = Mission(self.scenario, self.uav_id, survey_dwell_s=cfg.mission.survey_dwell_s,
                               duration_s=cfg.mission.duration_s, ceiling_m=cfg.mission.ceiling_m)
        self.limits = MissionLimits.from_scenario(self.scenario, ceiling_m=cfg.mission.ceiling_m)
        self.captioner = TelemetryCaptioner()
        self.guard = SafetyGuard()
        vehicle = cfg.mavlink.address(self.uav_id)
        kw = {"ack_timeout_s": cfg.mavlink.ack_timeout_s}
        if cfg.mavlink.insecure:
            self.client = MavlinkClient(vehicle, key=None, target_system=1 + self.uav_id, **kw)
        else:
            self.client = MavlinkClient.from_key_dir(vehicle, cfg.key_dir, self.uav_id, **kw)
        self.client.start()
        log.info("uav-%d: MAVLink vehicle %s:%d (%s)", self.uav_id, *vehicle,
                 "UNSIGNED" if cfg.mavlink.insecure else "signed")
        self.client.wait_for(lambda t: t.last_heartbeat is not None and t.position is not None
                             and t.battery_pct is not None, STARTUP_TIMEOUT_S, "vehicle heartbeat, position, battery")
        self.snapshot()
        if cfg.swarm.enabled and self.scenario.swarm.size > 1:
            s = cfg.swarm
            peers = {j: s.address(j) for j in range(self.scenario.swarm.size) if j != self.uav_id}
            bind = _address(s.bind) if s.bind else s.address(self.uav_id)
            self.swarm = SwarmLink(self.uav_id, self.scenario.swarm.size, bind, peers, self._beacon_state,
                                   key_dir=None if s.insecure else Path(cfg.key_dir), insecure=s.insecure,
                                   rate_hz=s.rate_hz).start()
        if cfg.camera_address is not None:
            from uav_node.camera_feed import CameraFeed

            self.camera = CameraFeed(cfg.camera_address, self.uav_id)
        self.source = self._build_source()
        peers = (lambda: self.swarm.peer_states()) if self.swarm is not None else None
        self.executor = Executor(self.client, self.clock, self.snapshot, peers=peers, index=self.uav_id)
        self.executor.start_thread()

    # -- one cycle
    def _guard_context(self, v, peers, obs):
        from scenarios.mission_state import ObstacleKind
        from scenarios.scenario import DEFAULT_OBSTACLE_SIZE_M
        from scenarios.scenario import ObstacleKind as ScKind
        from uav_node.captioner import AHEAD_RAY, HIT_MATCH_M
        from uav_node.guard import GuardContext, ObstacleEstimate, VehicleState, traffic_lanes

        vs = VehicleState(index=self.uav_id, position=v.position, velocity=v.velocity, battery_pct=v.battery_pct,
                          home=self.mission.home, yaw_deg=v.yaw_deg, landed=v.landed)
        obstacle = None
        hit = obs.obstacles.get(AHEAD_RAY)
        if hit is not None:
            if hit.kind is ObstacleKind.BUILDING:  # the map's box: identify_hits matched the hit point to it
                fwd, _ = geo.heading_vectors(v.yaw_deg)
                pt = np.asarray(v.position[:2]) + hit.distance_m * fwd
                b = next((b for b in self.scenario.buildings if b.contains_xy(pt[0], pt[1], margin=HIT_MATCH_M)),
                         None)
                if b is not None:
                    obstacle = ObstacleEstimate.from_building(b)
            if obstacle is None:  # a mover or an unidentified hit: its type's bounding box beyond the hit
                kind = ScKind.GROUND_VEHICLE if hit.kind is ObstacleKind.GROUND_VEHICLE else ScKind.CROSSING_AIRCRAFT
                sx, sy, _ = DEFAULT_OBSTACLE_SIZE_M[kind]
                obstacle = ObstacleEstimate.from_range(v.position, vs.track_deg, hit.distance_m, math.hypot(sx, sy) / 2)
        # Going home the formation is dissolved (each UAV to its own pad): no slots for a reroute home.
        formation = None if self.mission.going_home else (self.formation_in_force or self.mission.formation)
        return GuardContext(vs, self.limits, tuple(self.scenario.no_fly_zones), tuple(self.scenario.buildings),
                            {k: tuple(p.position) for k, p in peers.items()}, self.scenario.swarm.size, formation,
                            obstacle, traffic_lanes(self.scenario))

    def _call_source(self, caption: str, state):
        """Run the source in a worker thread, so a stop signal is not held up by a long secure call."""
        box: dict[str, Any] = {}

        def work() -> None:
            try:
                box["result"] = self.source.command(caption, state)
            except Exception as exc:  # noqa: BLE001 (recorded as a source error; the vehicle holds)
                box["error"] = exc

        t = threading.Thread(target=work, name="command-source", daemon=True)
        t.start()
        while t.is_alive():
            t.join(0.05)
            if self.stop_event.is_set():
                return None, RuntimeError("stopped while waiting for the command source")
        return box.get("result"), box.get("error")

    def run_cycle(self) -> dict:
        from pydantic import ValidationError as PydanticError

        from uav_node import commands as cmds
        from uav_node.captioner import ObservationError, observation_state
        from uav_node.command_source import SourceError
        from uav_node.geometry import FormationLayout
        from uav_node.guard import Plan, Reason

        self.cycle += 1
        timings: dict[str, float] = {}
        t_cycle = time.perf_counter()
        rec: dict[str, Any] = {"type": "cycle", "uav": self.uav_id, "cycle": self.cycle, "t_wall": _r(time.time()),
                               "source": self.config.source}
        t = time.perf_counter()
        v = self.snapshot()
        peers = self.swarm.peer_states() if self.swarm is not None else {}
        notes: list[str] = []
        done = self.executor.take_completed()
        if done is not None and done.plan is not None:
            notes += self.mission.command_completed(done.plan.command)
            rec["completed"] = {"cycle": done.cycle, "command": done.text,
                                "after_s": _r(done.completed_at - done.started_at, 2)}
        notes += self.mission.update(v, peers)
        rec.update({"t_mission": _r(self.mission.mission_time, 2), "t_vehicle": _r(v.t, 3), **self.mission.status(),
                    "position": [_r(x, 2) for x in v.position], "velocity": [_r(x, 2) for x in v.velocity],
                    "battery_pct": v.battery_pct, "landed": v.landed, "armed": v.armed,
                    "peers": {k: {"position": [_r(x, 2) for x in p.position], "reached": p.reached,
                                  "age_s": _r(p.age_s, 2)} for k, p in sorted(peers.items())},
                    "link_pct": self.link.pct})
        if notes:
            rec["mission_notes"] = notes
            for n in notes:
                log.info("uav-%d cycle %d: %s", self.uav_id, self.cycle, n)
        if self.mission.ended:
            timings["observe"] = (time.perf_counter() - t) * 1e3
            rec.update(decision="mission_ended", timings_ms={k: _r(x) for k, x in timings.items()})
            return rec
        try:
            obs = self._observation(v, peers, rec)
            timings["observe"] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            caption = self.captioner.caption(obs)
            timings["caption"] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            state = observation_state(obs)
            timings["state"] = (time.perf_counter() - t) * 1e3
        except (ObservationError, PydanticError, ValueError) as exc:
            rec.update(decision="observation_error", error=str(exc)[:500],
                       mavlink=self.executor.hold(v.airborne, self.cycle))
            rec["timings_ms"] = {k: _r(x) for k, x in timings.items()}
            return rec
        from scenarios.expert import decide

        truth = decide(state)
        rec.update(caption=caption, caption_chars=len(caption), expert=cmds.render(truth.command),
                   expert_rule=truth.rule)
        result, error = self._call_source(caption, state)
        if error is not None or result is None:
            if self.stop_event.is_set() and result is None:
                rec.update(decision="stopped")
                rec["timings_ms"] = {k: _r(x) for k, x in timings.items()}
                return rec
            self.link.record(False)
            self.source_failures += 1
            rec.update(decision="source_error", error=str(error)[:500] if error else "no result",
                       error_type=type(error).__name__ if error else None, source_failures=self.source_failures)
            if not isinstance(error, SourceError):
                log.warning("uav-%d cycle %d: command source failed: %r", self.uav_id, self.cycle, error)
            t = time.perf_counter()
            n = self.config.lost_link_cycles
            if n is not None and self.source_failures >= n and v.airborne and not self.mission.going_home:
                home = cmds.ReturnToHome()
                verdict = self.guard.check(home, self._guard_context(v, peers, obs))
                if isinstance(verdict, Plan):
                    ex = self.executor.execute(verdict, cmds.render(home), self.cycle, v)
                    rec.update(failsafe="lost_link_return", action=verdict.action.value, mavlink=ex.results,
                               mavlink_failed=ex.failed, plan_waypoints=_waypoints(verdict))
                    for note in (self.mission.command_started(home, v.airborne) if ex.failed is None else []):
                        rec.setdefault("mission_notes", []).append(note)
                else:
                    rec.update(failsafe="lost_link_hold", refusal_reason=verdict.reason.value,
                               refusal_detail=verdict.detail, mavlink=self.executor.hold(v.airborne, self.cycle))
            else:  # no new command: the last approved plan (if any) carries on; it was judged when approved
                active = self.executor.active
                rec["kept"] = None if active is None or active.complete else active.text
            timings["mavlink_send"] = (time.perf_counter() - t) * 1e3
            timings["cycle"] = (time.perf_counter() - t_cycle) * 1e3
            rec["timings_ms"] = {k: _r(x) for k, x in timings.items()}
            return rec
        self.link.record(True)
        self.source_failures = 0
        for k, x in result.timings_ms.items():
            timings[k] = x
        rec.update(command=result.text, prompt_tokens=result.prompt_tokens, generated_tokens=result.generated_tokens,
                   truncated_prompt=result.truncated_prompt, upload_bytes=result.upload_bytes,
                   result_bytes=result.result_bytes, request_id=result.request_id,
                   agrees_with_expert=result.text == rec["expert"])
        t = time.perf_counter()
        try:
            cmd = cmds.parse(result.text)
            parse_error = None
        except cmds.CommandParseError as exc:
            cmd, parse_error = None, exc
        timings["parse"] = (time.perf_counter() - t) * 1e3
        rec.update(parsed=cmd is not None, parse_error=None if parse_error is None else str(parse_error),
                   command_kind=None if cmd is None else cmd.kind)
        going = self.executor.continuing(result.text) if cmd is not None else None
        if going is not None:
            rec.update(decision="continue", since_cycle=going.cycle, stage=going.stage, waypoint=going.index,
                       yielding_to=going.yielding_to)
        else:
            t = time.perf_counter()
            # Judge and fly from where the vehicle and the others are now, not where they were at the caption: a
            # secure command takes tens of seconds, and a plan laid from the old position sent a UAV back along
            # an unchecked path (urban-4, secure demo: from its inspection point into the mast M1).
            judged: dict[str, Any] = {}
            v, peers, fresh_obs, obs_error = self._fresh_state(v, peers, judged)
            rec["judged_at"] = {"t_vehicle": _r(v.t, 3), "position": [_r(x, 2) for x in v.position], **judged}
            if fresh_obs is None:  # not judged from the caption's stale view either: hold, as at the caption
                rec.update(decision="observation_error", error=f"when the command arrived: {obs_error}"[:500],
                           mavlink=self.executor.hold(v.airborne, self.cycle))
                timings["cycle"] = (time.perf_counter() - t_cycle) * 1e3
                rec["timings_ms"] = {k: _r(x) for k, x in timings.items()}
                return rec
            obs = fresh_obs
            verdict = self.guard.check(parse_error if cmd is None else cmd, self._guard_context(v, peers, obs))
            timings["guard"] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            if isinstance(verdict, Plan):
                ex = self.executor.execute(verdict, result.text, self.cycle, v)
                timings["mavlink_send"] = (time.perf_counter() - t) * 1e3
                rec.update(decision="approved", action=verdict.action.value, plan_waypoints=_waypoints(verdict),
                           mavlink=ex.results, mavlink_failed=ex.failed)
                if isinstance(cmd, cmds.SetFormation):
                    self.formation_in_force = FormationLayout.of(cmd)
                started = self.mission.command_started(cmd, v.airborne) if ex.failed is None else []
                for n in started:
                    rec.setdefault("mission_notes", []).append(n)
                    log.info("uav-%d cycle %d: %s", self.uav_id, self.cycle, n)
            else:
                rec.update(decision="refused", refusal_reason=verdict.reason.value, refusal_detail=verdict.detail)
                if verdict.reason in (Reason.LOW_BATTERY, Reason.UNSAFE_LANDING) and v.airborne:
                    self._failsafe_return(v, peers, obs, rec, verdict.reason.value)
                else:
                    rec["mavlink"] = self.executor.hold(v.airborne, self.cycle)
                timings["mavlink_send"] = (time.perf_counter() - t) * 1e3
        timings["cycle"] = (time.perf_counter() - t_cycle) * 1e3
        rec["timings_ms"] = {k: _r(x) for k, x in timings.items()}
        return rec

    def _observation(self, v, peers, rec: dict | None = None):
        """The mission's observation, the forward hit labelled by the camera when one is configured and fresh
        (recorded in `rec` as the frame's time, the class at its centre and its centre depth)."""
        obs = self.mission.observation(v, peers, link_pct=self.link.pct)
        if self.camera is None:
            return obs
        from scenarios.camera import centre_class
        from uav_node.camera_feed import label_front_hit

        frame = self.camera.latest(v.t if self.config.mission.clock == "vehicle" else None)
        if rec is not None:
            rec["camera"] = None if frame is None else {
                "t_sim": _r(frame.t_sim, 2), "centre": centre_class(frame.seg).name.lower(),
                "centre_depth_m": _r(frame.centre_depth_m, 2) if math.isfinite(frame.centre_depth_m) else None}
        return dataclasses.replace(obs, obstacles=label_front_hit(obs.obstacles, frame))

    def _fresh_state(self, v, peers, judged: dict):
        """This vehicle's telemetry (the cycle's own if none is newer), the others' beacons and the observation
        built from them (rangefinder hits, the obstacle ahead, the camera's label, recorded in `judged`) as of now;
        the observation is None, with the error, when it cannot be built.

        They go together: an obstacle estimate is the vehicle's position plus the hit's range, so a stale range
        from a fresh position would put the obstacle as far beyond where it is as the vehicle flew meanwhile."""
        from pydantic import ValidationError as PydanticError

        from uav_node.captioner import ObservationError

        now = self.snapshot()
        now = v if now is None else now
        fresh_peers = self.swarm.peer_states() if self.swarm is not None else peers
        try:
            return now, fresh_peers, self._observation(now, fresh_peers, judged), None
        except (ObservationError, PydanticError, ValueError) as exc:
            return now, fresh_peers, None, str(exc)

    def _failsafe_return(self, v, peers, obs, rec: dict, why: str) -> None:
        """A command refused below the return reserve, or a landing refused over a road: the vehicle goes home on
        its own, through the guard (PX4's battery failsafe, COM_LOW_BAT_ACT = Return at BAT_LOW_THR; its home pad
        is clear of traffic). A model that keeps missing the low-battery rule would otherwise hold the UAV in the
        air until the pack is flat; one that keeps asking to land would hover over the road."""
        from uav_node import commands as cmds
        from uav_node.guard import Plan

        home = cmds.ReturnToHome()
        text = cmds.render(home)
        going = self.executor.continuing(text)
        if going is not None:  # already on its way home: carry on
            rec.update(failsafe=f"{why}_return", kept=text, mavlink=[])
            return
        verdict = self.guard.check(home, self._guard_context(v, peers, obs))
        if not isinstance(verdict, Plan):
            rec.update(failsafe=f"{why}_hold", failsafe_refusal=verdict.reason.value,
                       mavlink=self.executor.hold(v.airborne, self.cycle))
            return
        ex = self.executor.execute(verdict, text, self.cycle, v)
        rec.update(failsafe=f"{why}_return", action=verdict.action.value, mavlink=ex.results,
                   mavlink_failed=ex.failed, plan_waypoints=_waypoints(verdict))
        for note in (self.mission.command_started(home, v.airborne) if ex.failed is None else []):
            rec.setdefault("mission_notes", []).append(note)

    # -- the loop
    def run(self) -> int:
        cfg = self.config
        self._setup_logging()
        started = time.monotonic()
        code = 0
        try:
            self.write({"type": "start", "uav": self.uav_id, "t_wall": _r(time.time()), "source": cfg.source,
                        "scenario": cfg.scenario, "period_s": cfg.period_s,
                        "mavlink": "{}:{}".format(*cfg.mavlink.address(self.uav_id))})
            self.setup()
            log.info("uav-%d: running, source %s, period %g s", self.uav_id, cfg.source, cfg.period_s)
            next_at = time.monotonic()
            while not self.stop_event.is_set():
                rec = self.run_cycle()
                self.write(rec)
                if rec.get("decision") == "mission_ended" and cfg.stop.on_mission_end:
                    self.request_stop(f"mission ended ({self.mission.end_reason})")
                    break
                if cfg.stop.max_cycles is not None and self.cycle >= cfg.stop.max_cycles:
                    self.request_stop(f"{self.cycle} cycles done")
                    break
                if cfg.stop.max_wall_s is not None and time.monotonic() - started >= cfg.stop.max_wall_s:
                    self.request_stop(f"{cfg.stop.max_wall_s:g} s wall time")
                    break
                next_at = max(next_at + cfg.period_s, time.monotonic())
                self.stop_event.wait(max(0.0, next_at - time.monotonic()))
        except Exception as exc:  # noqa: BLE001 (logged and recorded; the process exits non-zero)
            log.exception("uav-%d: node failed", self.uav_id)
            self.request_stop(f"error: {exc}")
            code = 1
        finally:
            self.shutdown(code)
        return code

    def shutdown(self, code: int) -> None:
        shutdown_results: list[str] = []
        if self.executor is not None:
            self.executor.close()
        if self.client is not None:
            with contextlib.suppress(Exception):
                v = self.snapshot()
                action = self.config.on_shutdown
                if v is not None and v.airborne and action != "none" and not (self.mission.ended):
                    fn = {"hold": self.client.hold, "land": self.client.land, "rtl": self.client.rtl}[action]
                    shutdown_results.append(f"{action}:{fn().name}")
        stats = {}
        if self.swarm is not None:
            stats["beacons"] = self.swarm.counters.as_dict()
            self.swarm.close()
        if self.source is not None:
            with contextlib.suppress(Exception):
                self.source.close()
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
        if self.camera is not None:
            stats["camera"] = {"received": self.camera.received, "rejected": self.camera.rejected}
            with contextlib.suppress(Exception):
                self.camera.close()
        if self.client is not None:
            stats["mavlink"] = self.client.counters.as_dict() if hasattr(self.client.counters, "as_dict") else {}
            self.client.close()
        if self._records is not None:
            guard = self.guard.stats.as_dict() if hasattr(self, "guard") else {}
            self.write({"type": "end", "uav": self.uav_id, "t_wall": _r(time.time()), "cycles": self.cycle,
                        "reason": self.stop_reason, "exit_code": code, "on_shutdown": shutdown_results,
                        "guard": guard, "mission": self.mission.status() if hasattr(self, "mission") else None,
                        "yields": self.executor.yields if self.executor is not None else 0,
                        "yield_events": list(self.executor.yield_log) if self.executor is not None else [],
                        **stats})
            self._records.close()
        log.info("uav-%d: stopped (%s)", self.uav_id, self.stop_reason)
        logging.getLogger("privswarm").removeHandler(getattr(self, "_log_handler", logging.NullHandler()))


def install_signal_handlers(node: UavNode) -> None:
    def handle(signum, frame):  # noqa: ARG001
        node.request_stop(f"signal {signal.Signals(signum).name}")

    signal.signal(signal.SIGTERM, handle)
    signal.signal(signal.SIGINT, handle)

