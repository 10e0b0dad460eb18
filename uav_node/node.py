"""The UAV node: one vehicle's decision loop, from telemetry to a flown (or refused) command, and `uav-node run`.

Every `period_s` (wall clock; a cycle that takes longer starts the next one at once):

1. telemetry (`MavlinkClient.telemetry`) and the peers' beacons (`uav_node.links.swarm_link`) ->
   the mission layer (`uav_node.mission`: completions, phase machine, events) -> an `Observation`;
2. caption (`TelemetryCaptioner`), and the MissionState the expert decides on (the ground truth
   recorded beside any source's command);
3. the command source (`uav_node.command_source`: secure, plaintext or expert);
4. parse (`uav_node.language.commands.parse`; a parse error is a refusal, UNPARSABLE);
5. the safety guard (`uav_node.guard.SafetyGuard`) -> a Plan, or a Refusal (the vehicle holds);
6. execution over MAVLink (`uav_node.executor.Executor`, which says how each kind of plan is flown).

The configuration (`uav-node run --config FILE`) is `uav_node.config.NodeConfig`.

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
cycle).  The full field list is in docs/uav-node.md.  Text log: ``LOG_DIR/uav-<N>.log`` and stderr, with one
line per cycle that names no caption or command (`uav_node.cycle_log`).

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
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from uav_node.camera_feed import CameraFeed, label_front_hit
from uav_node.captioner import AHEAD_RAY, HIT_MATCH_M, ObservationError, TelemetryCaptioner, observation_state
from uav_node.command_source import ExpertSource, LinkMonitor, PlaintextSource, SecureSource, SourceError
from uav_node.config import NodeConfig, _address
from uav_node.cycle_log import cycle_line
from uav_node.executor import Executor
from uav_node.failsafe import DEFAULT_TICK_FRACTION, FailsafeTimer
from uav_node.failsafe import Action as FailsafeAction
from uav_node.guard import (
    RETURN_RESERVE_PCT,
    GuardContext,
    MissionLimits,
    ObstacleEstimate,
    Plan,
    Reason,
    SafetyGuard,
    VehicleState,
    traffic_lanes,
)
from uav_node.language import commands as cmds
from uav_node.language.expert import decide
from uav_node.language.mission_state import ObstacleKind
from uav_node.links.camera_link import centre_class
from uav_node.links.mavlink_client import MavlinkClient
from uav_node.links.swarm_link import SwarmLink
from uav_node.mission import Mission, VehicleSnapshot
from uav_node.world import geometry as geo
from uav_node.world.scenario import DEFAULT_OBSTACLE_SIZE_M, load_scenario
from uav_node.world.scenario import ObstacleKind as ScenarioObstacleKind

log = logging.getLogger("privswarm.uav")

STARTUP_TIMEOUT_S = 30.0


def _r(v: float, n: int = 3) -> float:
    return round(float(v), n)


def _ms_since(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def _with_timings(rec: dict, timings: dict[str, float], t_cycle: float | None = None) -> dict:
    """The record with its `timings_ms` (and the whole cycle's, from `t_cycle`, when given)."""
    if t_cycle is not None:
        timings["cycle"] = _ms_since(t_cycle)
    rec["timings_ms"] = {k: _r(x) for k, x in timings.items()}
    return rec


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
        # The failsafe timer (uav_node.failsafe) acts from its own thread while the cycle waits for a command;
        # _act_lock keeps its actions and the cycle's (judge, fly, fail over) from interleaving.
        self._act_lock = threading.RLock()
        self._write_lock = threading.Lock()
        self._call_started: float | None = None
        self._sent_home_in_call = False  # the failsafe timer sent the UAV home during the current call
        lost_cycles = config.lost_link_cycles
        self.failsafe = FailsafeTimer(
            return_after_s=float("inf") if lost_cycles is None else lost_cycles * config.period_s,
            reserve_pct=RETURN_RESERVE_PCT)
        self._watchdog: threading.Thread | None = None
        self.source_failures = 0  # consecutive cycles without a command from the source

    # -- setup
    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
        self.stop_event.set()

    def _setup_logging(self) -> None:
        """The text log to LOG_DIR/uav-<N>.log and to stderr (where docker compose logs and a supervisor look);
        neither gets a caption or a command's text, which only the JSONL records hold."""
        d = Path(self.config.log_dir)
        d.mkdir(parents=True, exist_ok=True)
        fmt = logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s")
        handlers: list[logging.Handler] = [logging.FileHandler(d / f"uav-{self.uav_id}.log"),
                                           logging.StreamHandler(sys.stderr)]
        root = logging.getLogger("privswarm")
        for handler in handlers:
            handler.setFormatter(fmt)
            root.addHandler(handler)
        root.setLevel(logging.INFO)
        self._log_handlers = handlers
        self._records = open(d / f"uav-{self.uav_id}.jsonl", "a", encoding="utf-8")  # noqa: SIM115

    def write(self, record: dict) -> None:
        with self._write_lock:  # the cycle and the failsafe timer both write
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
        cfg = self.config
        if cfg.source == "expert":
            return ExpertSource()
        if cfg.source == "plaintext":
            return PlaintextSource(cfg.model_dir)
        import zenoh

        from protocol.net import zenoh_config as zc
        from uav_node.links.mpc_client import MpcClient, uav_session_settings

        p = cfg.parties
        role = f"uav-{self.uav_id}"
        if p.insecure:
            settings = uav_session_settings(p.addresses, insecure=True, name=role)
        else:
            kd = Path(cfg.key_dir)
            tls = zc.TlsFiles.single(kd / "ca.pem", kd / role / "cert.pem", kd / role / "key.pem")
            settings = uav_session_settings(p.addresses, tls=tls, name=role)
        self._session = zenoh.open(zc.build_config(settings))
        client = MpcClient(self._session, p.deployment, role)
        client.wait_for_parties(p.wait_s)
        return SecureSource(client, cfg.model_dir, n_positions=cfg.model_positions, timeout_s=p.timeout_s)

    def setup(self) -> None:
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
            self.camera = CameraFeed(cfg.camera_address, self.uav_id)
        self.source = self._build_source()
        peers = (lambda: self.swarm.peer_states()) if self.swarm is not None else None
        self.executor = Executor(self.client, self.clock, self.snapshot, peers=peers, index=self.uav_id)
        self.executor.start_thread()
        self._watchdog = threading.Thread(target=self._watchdog_loop, name="failsafe-timer", daemon=True)
        self._watchdog.start()

    # -- one cycle
    def _guard_context(self, v, peers, obs):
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
                kind = (ScenarioObstacleKind.GROUND_VEHICLE if hit.kind is ObstacleKind.GROUND_VEHICLE
                        else ScenarioObstacleKind.CROSSING_AIRCRAFT)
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
        self._sent_home_in_call = False
        self._call_started = time.monotonic()
        try:
            t.start()
            while t.is_alive():
                t.join(0.05)
                if self.stop_event.is_set():
                    return None, RuntimeError("stopped while waiting for the command source")
        finally:
            self._call_started = None
        return box.get("result"), box.get("error")

    # -- the failsafe timer (uav_node.failsafe): acts while the cycle waits for a command
    def _watchdog_loop(self) -> None:
        tick = self.config.period_s * DEFAULT_TICK_FRACTION
        while not self.stop_event.wait(tick):
            try:
                self.failsafe_tick()
            except Exception:  # noqa: BLE001 (logged; the timer keeps running, the cycle is unaffected)
                log.exception("uav-%d: failsafe timer tick failed", self.uav_id)

    def _failsafe_act(self, action: FailsafeAction, v, peers, obs, missing: set[str], rec: dict) -> None:
        """Carry out a failsafe timer's action (recorded in `rec`): hold, or home through the guard."""
        rec.update(trigger=action.value, missing_parties=sorted(missing), t_action=_r(time.time(), 3))
        if action is FailsafeAction.HOLD:
            rec.update(failsafe="mpc_lost_hold", mavlink=self.executor.hold(v.airborne, self.cycle))
            return
        if obs is None:
            try:
                obs = self._observation(v, peers)
            except (ObservationError, ValidationError, ValueError) as exc:
                rec.update(failsafe=f"{action.value}_hold", error=str(exc)[:500],
                           mavlink=self.executor.hold(v.airborne, self.cycle))
                return
        if action is FailsafeAction.LOW_BATTERY_RETURN:
            self._failsafe_return(v, peers, obs, rec, "low_battery")
        else:
            self._lost_link_return(v, peers, obs, rec)

    def _missing_parties(self) -> set[str]:
        """The MPC parties the source's presence tracker does not see (none for a local source)."""
        missing = getattr(self.source, "missing_parties", None)
        return set(missing()) if callable(missing) else set()

    def failsafe_tick(self, now: float | None = None) -> dict | None:
        """One tick of the failsafe timer: its action (if any) executed and recorded ("type": "failsafe")."""
        now = time.monotonic() if now is None else now
        with self._act_lock:
            v = self.snapshot()
            if v is None:
                return None
            missing = self._missing_parties()
            started = self._call_started
            action = self.failsafe.decide(now, in_call=started is not None, airborne=v.airborne,
                                          going_home=self.mission.going_home or self.mission.ended,
                                          battery_pct=v.battery_pct, service_lost=bool(missing))
            if action is FailsafeAction.NONE:
                return None
            rec: dict[str, Any] = {"type": "failsafe", "uav": self.uav_id, "cycle": self.cycle,
                                   "t_wall": _r(time.time()), "in_call_s": _r(now - started, 2) if started else None,
                                   "battery_pct": v.battery_pct, "position": [_r(x, 2) for x in v.position]}
            peers = self.swarm.peer_states() if self.swarm is not None else {}
            self._failsafe_act(action, v, peers, None, missing, rec)
            if action is not FailsafeAction.HOLD and started is not None:
                self._sent_home_in_call = True
            log.warning("uav-%d: failsafe %s during a source call (%s)", self.uav_id, rec["failsafe"],
                        f"parties missing: {', '.join(sorted(missing))}" if missing else
                        f"battery {v.battery_pct:g}%")
            if self._records is not None:
                self.write(rec)
            return rec

    def run_cycle(self) -> dict:
        """One cycle (see the module docstring), as its record: the mission updated, the situation captioned, the
        source asked, and its command carried on, or judged and flown (or the vehicle held, or a failsafe)."""
        self.cycle += 1
        timings: dict[str, float] = {}
        t_cycle = time.perf_counter()
        rec: dict[str, Any] = {"type": "cycle", "uav": self.uav_id, "cycle": self.cycle, "t_wall": _r(time.time()),
                               "source": self.config.source}
        t_observe = time.perf_counter()
        v, peers = self._update_mission(rec)
        if self.mission.ended:
            timings["observe"] = _ms_since(t_observe)
            rec["decision"] = "mission_ended"
            return _with_timings(rec, timings)
        seen = self._observe_and_caption(v, peers, rec, timings, t_observe)
        if seen is None:  # an observation_error: the vehicle holds
            return _with_timings(rec, timings)
        obs, caption, state = seen
        result, error = self._call_source(caption, state)
        with self._act_lock:
            if result is not None and self._sent_home_in_call and not _goes_home(result.text):
                # Captioned before the failsafe sent the UAV home: flying it would undo the return (a stale
                # "Hold" would stop the RTL below the reserve; a stale move would leave the way home).
                self.link.record(True)
                rec.update(decision="superseded_by_failsafe", command=result.text, request_id=result.request_id,
                           kept=cmds.render(cmds.ReturnToHome()))
                timings.update(result.timings_ms)
                return _with_timings(rec, timings, t_cycle)
            if error is not None or result is None:
                if self.stop_event.is_set() and result is None:
                    rec["decision"] = "stopped"
                    return _with_timings(rec, timings)
                self._source_failed(error, v, peers, obs, rec, timings)
            else:
                self._command_received(result, v, peers, rec, timings)
        return _with_timings(rec, timings, t_cycle)

    def _update_mission(self, rec: dict) -> tuple[Any, dict]:
        """This vehicle's telemetry and the others' beacons now; the mission told of a completed plan and of the
        new state (its notes recorded and logged), and the state recorded."""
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
        return v, peers

    def _observe_and_caption(self, v, peers, rec: dict, timings: dict, t_observe: float):
        """(observation, caption, MissionState), the expert's command on that state recorded as the ground truth;
        None when the observation cannot be built (recorded as an observation_error: the vehicle holds)."""
        try:
            obs = self._observation(v, peers, rec)
            timings["observe"] = _ms_since(t_observe)
            t = time.perf_counter()
            caption = self.captioner.caption(obs)
            timings["caption"] = _ms_since(t)
            t = time.perf_counter()
            state = observation_state(obs)
            timings["state"] = _ms_since(t)
        except (ObservationError, ValidationError, ValueError) as exc:
            rec.update(decision="observation_error", error=str(exc)[:500],
                       mavlink=self.executor.hold(v.airborne, self.cycle))
            return None
        truth = decide(state)
        rec.update(caption=caption, caption_chars=len(caption), expert=cmds.render(truth.command),
                   expert_rule=truth.rule)
        return obs, caption, state

    def _source_failed(self, error: BaseException | None, v, peers, obs, rec: dict, timings: dict) -> None:
        """No command from the source this cycle: with a party missing, the failsafe timer's hold, then return home
        (uav_node.failsafe); otherwise after `lost_link_cycles` such cycles in a row an airborne UAV returns home
        (the lost-link failsafe), and until then the last approved plan (if any) carries on."""
        self.link.record(False)
        self.source_failures += 1
        rec.update(decision="source_error", error=str(error)[:500] if error else "no result",
                   error_type=type(error).__name__ if error else None, source_failures=self.source_failures)
        if not isinstance(error, SourceError):
            log.warning("uav-%d cycle %d: command source failed: %r", self.uav_id, self.cycle, error)
        t = time.perf_counter()
        n = self.config.lost_link_cycles
        missing = self._missing_parties()
        action = FailsafeAction.NONE
        lost_link = n is not None and self.source_failures >= n
        if missing or lost_link:  # decide and act from where the vehicle is now, not at the caption (a call
            # can take tens of seconds): as _judge_and_fly does
            v, peers, fresh, _ = self._fresh_state(v, peers, {})
            obs = fresh  # None: _failsafe_act builds it or holds
        if missing:  # the MPC service is lost: hold, then home (the failsafe timer's rules, uav_node.failsafe)
            action = self.failsafe.decide(time.monotonic(), in_call=True, airborne=v.airborne,
                                          going_home=self.mission.going_home or self.mission.ended,
                                          battery_pct=v.battery_pct, service_lost=True)
        if action is not FailsafeAction.NONE:
            self._failsafe_act(action, v, peers, obs, missing, rec)
        elif lost_link and v.airborne and not self.mission.going_home:
            if obs is None:
                rec.update(failsafe="lost_link_hold", mavlink=self.executor.hold(v.airborne, self.cycle))
            else:
                self._lost_link_return(v, peers, obs, rec)
        else:  # no new command: the last approved plan (if any) carries on, or the failsafe's hold
            active = self.executor.active
            rec["kept"] = None if active is None or active.complete else active.text
        timings["mavlink_send"] = _ms_since(t)

    def _lost_link_return(self, v, peers, obs, rec: dict) -> None:
        """The lost-link failsafe: home through the guard, or hold where the guard refuses the way home."""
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

    def _command_received(self, result, v, peers, rec: dict, timings: dict) -> None:
        """The source's command, recorded and parsed: the one still being flown carries on ("continue"), any other
        is judged and flown."""
        self.link.record(True)
        self.source_failures = 0
        timings.update(result.timings_ms)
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
        timings["parse"] = _ms_since(t)
        rec.update(parsed=cmd is not None, parse_error=None if parse_error is None else str(parse_error),
                   command_kind=None if cmd is None else cmd.kind)
        going = self.executor.continuing(result.text) if cmd is not None else None
        if going is not None:
            rec.update(decision="continue", since_cycle=going.cycle, stage=going.stage, waypoint=going.index,
                       yielding_to=going.yielding_to)
        else:
            self._judge_and_fly(cmd, parse_error, result.text, v, peers, rec, timings)

    def _judge_and_fly(self, cmd, parse_error, text: str, v, peers, rec: dict, timings: dict) -> None:
        """The guard's verdict on a command (a parse error is refused) as of now; an approved plan is flown, a
        refusal holds the vehicle (or, below the return reserve or over a road, sends it home)."""
        t = time.perf_counter()
        # Judge and fly from where the vehicle and the others are now, not where they were at the caption: a
        # secure command takes tens of seconds, and a plan laid from the old position sent a UAV back along
        # an unchecked path (urban-4, secure demo: from its inspection point into the mast M1).
        judged: dict[str, Any] = {}
        v, peers, obs, obs_error = self._fresh_state(v, peers, judged)
        rec["judged_at"] = {"t_vehicle": _r(v.t, 3), "position": [_r(x, 2) for x in v.position], **judged}
        if obs is None:  # not judged from the caption's stale view either: hold, as at the caption
            rec.update(decision="observation_error", error=f"when the command arrived: {obs_error}"[:500],
                       mavlink=self.executor.hold(v.airborne, self.cycle))
            return
        verdict = self.guard.check(parse_error if cmd is None else cmd, self._guard_context(v, peers, obs))
        timings["guard"] = _ms_since(t)
        t = time.perf_counter()
        if isinstance(verdict, Plan):
            ex = self.executor.execute(verdict, text, self.cycle, v)
            timings["mavlink_send"] = _ms_since(t)
            self._plan_started(verdict, ex, cmd, v, rec)
        else:
            rec.update(decision="refused", refusal_reason=verdict.reason.value, refusal_detail=verdict.detail)
            if verdict.reason in (Reason.LOW_BATTERY, Reason.UNSAFE_LANDING) and v.airborne:
                self._failsafe_return(v, peers, obs, rec, verdict.reason.value)
            else:
                rec["mavlink"] = self.executor.hold(v.airborne, self.cycle)
            timings["mavlink_send"] = _ms_since(t)

    def _plan_started(self, plan, ex, cmd, v, rec: dict) -> None:
        """An approved plan sent: recorded, a SetFormation's layout in force, and the mission told (unless its
        first MAVLink command failed)."""
        rec.update(decision="approved", action=plan.action.value, plan_waypoints=_waypoints(plan),
                   mavlink=ex.results, mavlink_failed=ex.failed)
        if isinstance(cmd, cmds.SetFormation):
            self.formation_in_force = geo.FormationLayout.of(cmd)
        started = self.mission.command_started(cmd, v.airborne) if ex.failed is None else []
        for n in started:
            rec.setdefault("mission_notes", []).append(n)
            log.info("uav-%d cycle %d: %s", self.uav_id, self.cycle, n)

    def _observation(self, v, peers, rec: dict | None = None):
        """The mission's observation, the forward hit labelled by the camera when one is configured and fresh
        (recorded in `rec` as the frame's time, the class at its centre and its centre depth)."""
        obs = self.mission.observation(v, peers, link_pct=self.link.pct)
        if self.camera is None:
            return obs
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
        now = self.snapshot()
        now = v if now is None else now
        fresh_peers = self.swarm.peer_states() if self.swarm is not None else peers
        try:
            return now, fresh_peers, self._observation(now, fresh_peers, judged), None
        except (ObservationError, ValidationError, ValueError) as exc:
            return now, fresh_peers, None, str(exc)

    def _failsafe_return(self, v, peers, obs, rec: dict, why: str) -> None:
        """A command refused below the return reserve, or a landing refused over a road: the vehicle goes home on
        its own, through the guard (PX4's battery failsafe, COM_LOW_BAT_ACT = Return at BAT_LOW_THR; its home pad
        is clear of traffic). A model that keeps missing the low-battery rule would otherwise hold the UAV in the
        air until the pack is flat; one that keeps asking to land would hover over the road."""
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
                log.info("uav-%d %s", self.uav_id, cycle_line(rec))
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
        self.stop_event.set()  # the failsafe timer ends before the records it writes to are closed
        if self._watchdog is not None:
            self._watchdog.join(timeout=2.0)
        with self._act_lock:  # a failsafe action still running finishes before the shutdown's own
            self._shutdown_locked(code)

    def _shutdown_locked(self, code: int) -> None:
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
        log.info("uav-%d: stopped (%s)%s", self.uav_id, self.stop_reason,
                 f", on shutdown {', '.join(shutdown_results)}" if shutdown_results else "")
        for handler in getattr(self, "_log_handlers", []):
            logging.getLogger("privswarm").removeHandler(handler)
            handler.close()


def _goes_home(text: str) -> bool:
    """A command that agrees with a failsafe's return: return home, or land."""
    try:
        return isinstance(cmds.parse(text), (cmds.ReturnToHome, cmds.Land))
    except cmds.CommandParseError:
        return False


def install_signal_handlers(node: UavNode) -> None:
    def handle(signum, frame):  # noqa: ARG001
        node.request_stop(f"signal {signal.Signals(signum).name}")

    signal.signal(signal.SIGTERM, handle)
    signal.signal(signal.SIGINT, handle)

