"""The companion's MAVLink 2 client for one vehicle: signed UDP link, heartbeats, telemetry, acknowledged commands.

It speaks only MAVLink (pymavlink's common dialect over `uav_node.links.mavlink_link`), so it drives
the simulator's vehicles (`scenarios.sim.mavlink_vehicle`) and a PX4 autopilot alike; it never
touches the simulator's Python objects.

    client = MavlinkClient.from_key_dir(("127.0.0.1", 14580), "keys", uav=0)
    with client:
        client.wait_heartbeat()
        client.arm(); client.takeoff(10.0)
        client.wait_for(lambda t: t.mode == "AUTO.LOITER")
        client.goto(20.0, 0.0, -10.0, speed=4.0)
        client.land()

A background thread receives (only frames that pass `MavlinkLink`'s checks: signed with the
vehicle's key, fresh timestamps), keeps a `Telemetry` snapshot of the target system, sends our
HEARTBEAT at `heartbeat_hz` (1 Hz, what the vehicle's link-loss failsafe expects) and streams
the current offboard setpoint at `setpoint_hz`.

Commands follow the MAVLink command protocol (https://mavlink.io/en/services/command.html):
one COMMAND_LONG / COMMAND_INT in flight at a time, resent with confirmation + 1 after
`ack_timeout_s` without a COMMAND_ACK, up to `retries` times; IN_PROGRESS extends the wait.
Every command method returns the ACK's `MavResult`, or raises `MavlinkTimeout`.

`goto` and `velocity` are offboard setpoints, which have no ACK of their own: the client starts
streaming SET_POSITION_TARGET_LOCAL_NED, then sends DO_SET_MODE OFFBOARD and returns that
command's result (on PX4, as here, OFFBOARD engages only with a live setpoint stream).  Every
other command stops the stream first, so it cannot fight a hold, an RTL or a landing.
`goto(speed=)` sends a velocity feed-forward of that magnitude towards the target (tapering
within `speed` metres); the simulated vehicle takes its magnitude as the speed limit.
`move_setpoint` moves the streamed position setpoint without a new mode change (a trajectory
streamed to a vehicle already in OFFBOARD; `uav_node.tracking`).

Frame conventions: positions are local NED metres (z down).  `takeoff(altitude)` puts the
altitude in NAV_TAKEOFF's param7, which the simulated vehicle reads as metres above the local
origin's ground; PX4 reads it as AMSL, so a PX4 caller adds its home altitude.  `orbit` sends
DO_ORBIT as COMMAND_INT in MAV_FRAME_LOCAL_NED.
"""

from __future__ import annotations

import ipaddress
import math
import select
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from enum import IntEnum
from pathlib import Path
from types import MappingProxyType

from pymavlink.dialects.v20 import common as mavlink

from protocol.pki.mavlink_keys import load_mavlink_key
from uav_node.links.mavlink_link import LinkCounters, MavlinkLink

DEFAULT_ACK_TIMEOUT_S = 1.0
DEFAULT_RETRIES = 3
IN_PROGRESS_TIMEOUT_S = 10.0  # after an IN_PROGRESS ack, wait this long for the next one
HEARTBEAT_LOST_S = 3.0  # no vehicle heartbeat for this long: `Telemetry.connected` is False
RECEIVE_POLL_S = 0.02

PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 3, 4, 6
PX4_SUB_AUTO_LOITER = 3
_PX4_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED",
                   8: "RATTITUDE"}
_PX4_AUTO_NAMES = {1: "AUTO.READY", 2: "AUTO.TAKEOFF", 3: "AUTO.LOITER", 4: "AUTO.MISSION", 5: "AUTO.RTL",
                   6: "AUTO.LAND", 8: "AUTO.FOLLOW_TARGET", 9: "AUTO.PRECLAND"}
_POS_ONLY = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
             | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_ACC_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
               | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
_VEL_ONLY = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
             | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)


class MavResult(IntEnum):
    """MAV_RESULT, the outcome in a COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    COMMAND_LONG_ONLY = 7
    COMMAND_INT_ONLY = 8
    COMMAND_UNSUPPORTED_MAV_FRAME = 9


class MavlinkTimeout(TimeoutError):
    """No COMMAND_ACK after every retry, or a `wait_*` condition not met in time."""


def px4_mode_name(custom_mode: int) -> str:
    """PX4's name of a HEARTBEAT custom_mode (main mode in bits 16-23, sub mode in bits 24-31)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == PX4_MAIN_AUTO:
        return _PX4_AUTO_NAMES.get(sub, f"AUTO.{sub}")
    if main == PX4_MAIN_POSCTL and sub == 1:
        return "POSCTL.ORBIT"
    return _PX4_MAIN_NAMES.get(main, f"PX4:{main}.{sub}")


@dataclass(frozen=True)
class Telemetry:
    """What the client last heard from its vehicle (None: not heard yet).  Times are `time.monotonic()`."""

    system_id: int
    last_heartbeat: float | None = None
    autopilot: int | None = None
    vehicle_type: int | None = None
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int | None = None
    armed: bool = False
    mode: str = "UNKNOWN"  # e.g. "AUTO.LOITER", "OFFBOARD" (PX4 names)
    landed_state: int | None = None  # MAV_LANDED_STATE
    time_boot_ms: int | None = None  # of the latest LOCAL_POSITION_NED
    position: tuple[float, float, float] | None = None  # NED, m
    velocity: tuple[float, float, float] | None = None  # NED, m/s
    attitude: tuple[float, float, float] | None = None  # roll, pitch, yaw, rad
    angular_velocity: tuple[float, float, float] | None = None  # body, rad/s
    battery_pct: float | None = None
    battery_voltage: float | None = None  # V
    battery_current: float | None = None  # A
    distances: Mapping[int, float] = field(default_factory=lambda: MappingProxyType({}))
    """DISTANCE_SENSOR by orientation (MAV_SENSOR_ORIENTATION) -> m; inf when nothing is in range."""
    messages: int = 0  # accepted messages from the vehicle so far

    @property
    def connected(self) -> bool:
        return self.last_heartbeat is not None and time.monotonic() - self.last_heartbeat < HEARTBEAT_LOST_S

    @property
    def altitude(self) -> float | None:
        return None if self.position is None else -self.position[2]


@dataclass
class _Offboard:
    kind: str  # "position" or "velocity"
    target: tuple[float, float, float]
    speed: float | None
    yaw: float | None


def default_bind(vehicle_host: str) -> tuple[str, int]:
    """Where the client's socket binds (port 0: a free one): 127.0.0.1 for a vehicle on loopback; else the
    wildcard, so the kernel sends from the interface that routes to the vehicle.  A socket bound to 127.0.0.1
    cannot reach another host: the docker-compose node (vehicle `swarm-sim`, another container) never got a
    heartbeat through it (found by tests/system/test_netns_mission.py, the compose services in network namespaces)."""
    try:
        infos = socket.getaddrinfo(vehicle_host, None, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror:
        infos = []
    loopback = bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)
    return ("127.0.0.1" if loopback else "0.0.0.0", 0)


class MavlinkClient:
    """MAVLink 2 client of one vehicle endpoint; see the module docstring."""

    def __init__(self, vehicle: tuple[str, int], *, key: bytes | None, target_system: int = 1,
                 target_component: int = mavlink.MAV_COMP_ID_AUTOPILOT1, source_system: int | None = None,
                 source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, link_id: int = 1,
                 bind: tuple[str, int] | None = None, heartbeat_hz: float = 1.0, setpoint_hz: float = 4.0,
                 ack_timeout_s: float = DEFAULT_ACK_TIMEOUT_S, retries: int = DEFAULT_RETRIES) -> None:
        """`key` None: unsigned (for an insecure vehicle).  The default source is a companion on the vehicle:
        the vehicle's system id with MAV_COMP_ID_ONBOARD_COMPUTER.  `bind` None: a free port on loopback when
        the vehicle is on loopback, else on every interface (`default_bind`)."""
        self.vehicle = (vehicle[0], int(vehicle[1]))
        if bind is None:
            bind = default_bind(self.vehicle[0])
        self.target_system, self.target_component = target_system, target_component
        self.heartbeat_hz, self.setpoint_hz = heartbeat_hz, setpoint_hz
        self.ack_timeout_s, self.retries = ack_timeout_s, retries
        self.link = MavlinkLink.udp(bind[0], bind[1], system_id=source_system or target_system,
                                    component_id=source_component, key=key, link_id=link_id, peer=self.vehicle)
        self._telemetry = Telemetry(system_id=target_system)
        self._distances: dict[int, float] = {}
        self._lock = threading.Lock()  # telemetry, offboard state, ack slot
        self._send_lock = threading.Lock()  # the link's encoder (sequence numbers, signing timestamp)
        self._command_lock = threading.Lock()  # one command in flight
        self._ack_cond = threading.Condition(self._lock)
        self._awaited: int | None = None
        self._acks: list[mavlink.MAVLink_message] = []
        self._offboard: _Offboard | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def from_key_dir(cls, vehicle: tuple[str, int], key_dir: Path | str, uav: int, **kwargs: object) -> MavlinkClient:
        """A client signing with UAV `uav`'s key from the deployment key directory, target system 1 + uav."""
        kwargs.setdefault("target_system", 1 + uav)
        return cls(vehicle, key=load_mavlink_key(key_dir, uav), **kwargs)  # type: ignore[arg-type]

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> MavlinkClient:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"mavlink-client-{self.target_system}",
                                            daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.link.close()

    def __enter__(self) -> MavlinkClient:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def counters(self) -> LinkCounters:
        return self.link.counters

    # ---------------------------------------------------------------- telemetry
    def telemetry(self) -> Telemetry:
        with self._lock:
            return self._telemetry

    def wait_for(self, predicate: Callable[[Telemetry], bool], timeout: float = 30.0, what: str = "condition"
                 ) -> Telemetry:
        """Poll the telemetry until `predicate` holds (a TypeError counts as not yet, for fields still None);
        `MavlinkTimeout` after `timeout` seconds."""
        deadline = time.monotonic() + timeout
        while True:
            t = self.telemetry()
            try:
                if predicate(t):
                    return t
            except TypeError:  # e.g. `t.altitude > 3` before the first position: not yet
                pass
            if time.monotonic() > deadline:
                raise MavlinkTimeout(f"{what} not reached within {timeout:g} s (mode {t.mode}, position {t.position})")
            time.sleep(0.02)

    def wait_heartbeat(self, timeout: float = 10.0) -> Telemetry:
        return self.wait_for(lambda t: t.last_heartbeat is not None, timeout, "vehicle heartbeat")

    # ---------------------------------------------------------------- commands
    def arm(self) -> MavResult:
        return self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def disarm(self, force: bool = False) -> MavResult:
        return self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 if force else 0)

    def takeoff(self, altitude: float) -> MavResult:
        """NAV_TAKEOFF to `altitude` m (see the module docstring for PX4's AMSL reading of param7)."""
        return self.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan,
                                 altitude)

    def goto(self, x: float, y: float, z: float, speed: float | None = None, yaw: float | None = None) -> MavResult:
        """Fly to NED (x, y, z) in OFFBOARD at up to `speed` m/s horizontally (vehicle default if None)."""
        return self._engage_offboard(_Offboard("position", (x, y, z), speed, yaw))

    def move_setpoint(self, x: float, y: float, z: float, speed: float | None = None) -> bool:
        """Move the streamed OFFBOARD position setpoint (sent at once, no mode change, no ACK: PX4's offboard
        trajectory streaming).  False when no position setpoint is being streamed (a hold, an RTL or a landing
        stopped it): then `goto` engages OFFBOARD again."""
        values = (x, y, z) + ((speed,) if speed is not None else ())
        if not all(math.isfinite(v) for v in values):
            raise ValueError("setpoint values must be finite")
        with self._lock:
            sp = self._offboard
            if sp is None or sp.kind != "position":
                return False
            self._offboard = _Offboard("position", (x, y, z), speed, sp.yaw)
        self._send_setpoint()
        return True

    def velocity(self, vx: float, vy: float, vz: float, yaw: float | None = None) -> MavResult:
        """Fly at a NED velocity in OFFBOARD until told otherwise."""
        return self._engage_offboard(_Offboard("velocity", (vx, vy, vz), None, yaw))

    def hold(self) -> MavResult:
        """DO_SET_MODE AUTO.LOITER: hold the current position."""
        return self.set_px4_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)

    def orbit(self, cx: float, cy: float, radius: float, speed: float, altitude: float | None = None) -> MavResult:
        """DO_ORBIT around NED (cx, cy); `speed` > 0 clockwise seen from above; altitude None: the current one."""
        z = math.nan if altitude is None else -altitude
        return self.command_int(mavlink.MAV_CMD_DO_ORBIT, mavlink.MAV_FRAME_LOCAL_NED,
                                math.copysign(abs(radius), speed), abs(speed), math.nan, 0.0,
                                round(cx * 1e4), round(cy * 1e4), z)

    def rtl(self) -> MavResult:
        return self.command_long(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    def land(self) -> MavResult:
        return self.command_long(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

    def set_px4_mode(self, main: int, sub: int = 0) -> MavResult:
        return self.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def command_long(self, command: int, *params: float, stop_offboard: bool = True) -> MavResult:
        """Send a COMMAND_LONG (params 1-7, missing ones 0) and return the COMMAND_ACK result."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError("COMMAND_LONG has seven parameters")

        def build(confirmation: int) -> mavlink.MAVLink_message:
            return mavlink.MAVLink_command_long_message(self.target_system, self.target_component, command,
                                                        confirmation, *p)
        return self._transact(command, build, stop_offboard)

    def command_int(self, command: int, frame: int, p1: float = 0, p2: float = 0, p3: float = 0, p4: float = 0,
                    x: int = 0, y: int = 0, z: float = 0, *, stop_offboard: bool = True) -> MavResult:
        """Send a COMMAND_INT (COMMAND_INT has no confirmation field: retries are plain resends)."""
        def build(confirmation: int) -> mavlink.MAVLink_message:
            return mavlink.MAVLink_command_int_message(self.target_system, self.target_component, frame, command,
                                                       0, 0, p1, p2, p3, p4, int(x), int(y), z)
        return self._transact(command, build, stop_offboard)

    def _transact(self, command: int, build: Callable[[int], mavlink.MAVLink_message], stop_offboard: bool
                  ) -> MavResult:
        with self._command_lock:
            if stop_offboard:
                with self._lock:
                    self._offboard = None
            with self._lock:
                self._awaited, self._acks = command, []
            try:
                for attempt in range(self.retries + 1):
                    self._send(build(min(attempt, 255)))
                    deadline = time.monotonic() + self.ack_timeout_s
                    while True:
                        with self._ack_cond:
                            remaining = deadline - time.monotonic()
                            if not self._acks and remaining > 0:
                                self._ack_cond.wait(remaining)
                            ack = self._acks.pop(0) if self._acks else None
                        if ack is None:
                            if time.monotonic() >= deadline:
                                break  # resend
                            continue
                        if ack.result == MavResult.IN_PROGRESS:
                            deadline = time.monotonic() + IN_PROGRESS_TIMEOUT_S
                            continue
                        try:
                            return MavResult(ack.result)
                        except ValueError:
                            return MavResult.FAILED
                raise MavlinkTimeout(f"no COMMAND_ACK for command {command} after {self.retries + 1} attempts")
            finally:
                with self._lock:
                    self._awaited = None

    def _engage_offboard(self, sp: _Offboard) -> MavResult:
        values = sp.target + ((sp.speed,) if sp.speed is not None else ()) + ((sp.yaw,) if sp.yaw is not None else ())
        if not all(math.isfinite(v) for v in values):
            raise ValueError("setpoint values must be finite")
        with self._command_lock:
            with self._lock:
                self._offboard = sp
        self._send_setpoint()
        return self.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                 PX4_MAIN_OFFBOARD, 0, stop_offboard=False)

    # ---------------------------------------------------------------- the background thread
    def _send(self, msg: mavlink.MAVLink_message) -> None:
        with self._send_lock:
            self.link.send(msg)

    def _send_heartbeat(self) -> None:
        self._send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                     mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    def _send_setpoint(self) -> None:
        with self._lock:
            sp, t = self._offboard, self._telemetry
        if sp is None:
            return
        yaw = sp.yaw if sp.yaw is not None else 0.0
        yaw_mask = 0 if sp.yaw is not None else mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        vx = vy = vz = 0.0
        if sp.kind == "velocity":
            mask = _VEL_ONLY | _ACC_IGNORE | yaw_mask
            vx, vy, vz = sp.target
            x = y = z = 0.0
        else:
            x, y, z = sp.target
            mask = _POS_ONLY | _ACC_IGNORE | yaw_mask
            if sp.speed is not None and t.position is not None:
                dx, dy = x - t.position[0], y - t.position[1]
                dist = math.hypot(dx, dy)
                if dist > 0.05:
                    v = min(sp.speed, max(dist, 0.1))  # taper in the last `speed` metres (no overshoot on PX4)
                    vx, vy = v * dx / dist, v * dy / dist
                    mask = _ACC_IGNORE | yaw_mask
        boot = t.time_boot_ms or 0
        self._send(mavlink.MAVLink_set_position_target_local_ned_message(
            boot, self.target_system, self.target_component, mavlink.MAV_FRAME_LOCAL_NED, mask,
            x, y, z, vx, vy, vz, 0.0, 0.0, 0.0, yaw, 0.0))

    def _run(self) -> None:
        next_hb = next_sp = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.heartbeat_hz > 0 and now >= next_hb:
                self._send_heartbeat()
                next_hb = now + 1.0 / self.heartbeat_hz
            if self.setpoint_hz > 0 and now >= next_sp:
                self._send_setpoint()
                next_sp = now + 1.0 / self.setpoint_hz
            wait = min(RECEIVE_POLL_S, max(0.0, min(next_hb, next_sp) - time.monotonic()))
            try:
                ready, _, _ = select.select([self.link.sock], [], [], wait)
            except (OSError, ValueError):  # socket closed under us
                return
            if ready:
                try:
                    received = self.link.receive()
                except OSError:
                    return
                for msg, _addr in received:
                    self._on_message(msg)

    def _on_message(self, msg: mavlink.MAVLink_message) -> None:
        if msg.get_srcSystem() != self.target_system:
            return
        kind = msg.get_type()
        with self._lock:
            t = self._telemetry
            if kind == "COMMAND_ACK":
                if (msg.command == self._awaited and msg.get_srcComponent() == self.target_component
                        and getattr(msg, "target_system", 0) in (0, self.link.system_id)
                        and getattr(msg, "target_component", 0) in (0, self.link.component_id)):
                    self._acks.append(msg)
                    self._ack_cond.notify_all()
                t = replace(t, messages=t.messages + 1)
            elif kind == "HEARTBEAT":
                if msg.get_srcComponent() != self.target_component:
                    return
                if msg.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                    mode = px4_mode_name(msg.custom_mode)
                else:
                    mode = f"custom:{msg.custom_mode}"
                t = replace(t, last_heartbeat=time.monotonic(), autopilot=msg.autopilot, vehicle_type=msg.type,
                            base_mode=msg.base_mode, custom_mode=msg.custom_mode, system_status=msg.system_status,
                            armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), mode=mode,
                            messages=t.messages + 1)
            elif kind == "LOCAL_POSITION_NED":
                t = replace(t, time_boot_ms=msg.time_boot_ms, position=(msg.x, msg.y, msg.z),
                            velocity=(msg.vx, msg.vy, msg.vz), messages=t.messages + 1)
            elif kind == "ATTITUDE":
                t = replace(t, attitude=(msg.roll, msg.pitch, msg.yaw),
                            angular_velocity=(msg.rollspeed, msg.pitchspeed, msg.yawspeed), messages=t.messages + 1)
            elif kind == "SYS_STATUS":
                t = replace(t, battery_voltage=msg.voltage_battery / 1000 if msg.voltage_battery != 65535 else None,
                            battery_current=msg.current_battery / 100 if msg.current_battery >= 0 else None,
                            battery_pct=float(msg.battery_remaining) if msg.battery_remaining >= 0 else None,
                            messages=t.messages + 1)
            elif kind == "BATTERY_STATUS":
                if msg.battery_remaining >= 0:
                    t = replace(t, battery_pct=float(msg.battery_remaining))
                t = replace(t, messages=t.messages + 1)
            elif kind == "EXTENDED_SYS_STATE":
                t = replace(t, landed_state=msg.landed_state, messages=t.messages + 1)
            elif kind == "DISTANCE_SENSOR":
                d = math.inf if msg.current_distance > msg.max_distance else msg.current_distance / 100
                self._distances[msg.orientation] = d
                t = replace(t, distances=MappingProxyType(dict(self._distances)), messages=t.messages + 1)
            else:
                t = replace(t, messages=t.messages + 1)
            self._telemetry = t
