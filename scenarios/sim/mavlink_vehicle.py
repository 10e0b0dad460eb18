"""MAVLink 2 endpoints for the simulated UAVs: each `Drone` of a `SwarmSim` speaks MAVLink over UDP like a PX4.

Why: the UAV node must drive the simulator exactly as it would drive a real autopilot, so the
flight link is real MAVLink 2 (pymavlink's common dialect, signed frames over UDP) and the
companion (`uav_node.links.mavlink_client`) or a ground station (MAVProxy, QGroundControl) cannot tell
the difference at the protocol level.  Everything runs in the simulator's thread: call
`MavlinkSwarm.service` (or pass the swarm itself as `SwarmSim.run(on_tick=...)`) every few
control ticks; it never blocks and a bad packet never raises (`uav_node.links.mavlink_link`).

Port scheme (`swarm-sim run --base-port`): vehicle i listens on ``HOST:BASE_PORT + i`` (HOST
127.0.0.1 by default, ``--bind`` to change it), system id ``1 + i``, component
MAV_COMP_ID_AUTOPILOT1 (1).  The default base port 14580 is PX4 SITL's: instance i's onboard
link listens on 14580 + i and uses MAV_SYS_ID i + 1.  Like a ``udpin`` endpoint the vehicle
sends nothing until it hears from someone; it then answers every peer that sent it an accepted
frame in the last 10 s (a companion and a ground station may share a vehicle).  Base port 0
gives every vehicle a free port (tests; see `MavlinkSwarm.addresses`).

Telemetry, in simulated time (real time with ``--realtime``), to every peer:

===================== ======= ==========================================================
HEARTBEAT             1 Hz    type QUADROTOR, autopilot PX4, PX4 custom mode (below)
SYS_STATUS            1 Hz    battery voltage / current / remaining; errors_comm = rejected frames;
                              GEOFENCE healthy unless inside a no-fly zone
BATTERY_STATUS        1 Hz    4S LiPo model: cell voltages, current, mAh and hJ used, time left
EXTENDED_SYS_STATE    1 Hz    landed state (on ground, takeoff, in air, landing)
LOCAL_POSITION_NED    10 Hz   NED position and velocity from the map origin
ATTITUDE              10 Hz   roll, pitch, yaw (from north, clockwise) and body rates
DISTANCE_SENSOR       5 Hz    one per rangefinder (9: eight horizontal, one down), id = ray index,
                              orientation = its MAV_SENSOR_ORIENTATION; nothing in range is
                              reported as max_distance + 1 cm
OBSTACLE_DISTANCE     5 Hz    the eight horizontal rays, body FRD, 45 degree sectors clockwise
                              from the front (UINT16_MAX for the unused slots)
===================== ======= ==========================================================

MAV_CMD_SET_MESSAGE_INTERVAL changes a rate (-1 stops a stream, 0 restores the default) and
MAV_CMD_REQUEST_MESSAGE sends one of these (or AUTOPILOT_VERSION) once.

Mode mapping (HEARTBEAT.custom_mode = main_mode << 16 | sub_mode << 24, as PX4 encodes it;
base_mode has CUSTOM_MODE_ENABLED, SAFETY_ARMED when armed and PX4's flags for the mode):

=========== ============================ =========================================
sim mode    PX4 mode (main, sub)         entered by
=========== ============================ =========================================
DISARMED    AUTO.LOITER (4, 3), disarmed COMPONENT_ARM_DISARM 0, land detector
IDLE        AUTO.LOITER (4, 3), armed    COMPONENT_ARM_DISARM 1
TAKEOFF     AUTO.TAKEOFF (4, 2)          NAV_TAKEOFF, DO_SET_MODE AUTO.TAKEOFF
POSITION    OFFBOARD (6, 0)              SET_POSITION_TARGET_LOCAL_NED position + DO_SET_MODE OFFBOARD
VELOCITY    OFFBOARD (6, 0)              SET_POSITION_TARGET_LOCAL_NED velocity + DO_SET_MODE OFFBOARD
HOLD        AUTO.LOITER (4, 3)           NAV_LOITER_UNLIM, DO_SET_MODE AUTO.LOITER, takeoff done, failsafe
ORBIT       POSCTL.ORBIT (3, 1)          DO_ORBIT
RTL         AUTO.RTL (4, 5)              NAV_RETURN_TO_LAUNCH, DO_SET_MODE AUTO.RTL, failsafe
LAND        AUTO.LAND (4, 6)             NAV_LAND, DO_SET_MODE AUTO.LAND, end of RTL
=========== ============================ =========================================

On the ground PX4 shows Hold (AUTO.LOITER), as here: tell DISARMED, IDLE and HOLD apart by the
SAFETY_ARMED flag and EXTENDED_SYS_STATE.landed_state.  POSITION and VELOCITY are both OFFBOARD.
HEARTBEAT.system_status: STANDBY disarmed, ACTIVE armed, CRITICAL in the link-loss failsafe,
FLIGHT_TERMINATION after the failure detector cut the motors.

Commands (COMMAND_LONG, or COMMAND_INT in MAV_FRAME_LOCAL_NED with x, y in metres x 1e4 and z
NED), each answered by one COMMAND_ACK to its sender with the Drone API's MAV_RESULT (ACCEPTED,
or DENIED when the state forbids it), UNSUPPORTED for anything else:

* COMPONENT_ARM_DISARM: param1 1 arm, 0 disarm (param2 21196 forces it in flight);
* NAV_TAKEOFF: param7 altitude above the local origin's ground, m (NaN: 2.5 m, PX4's
  MIS_TAKEOFF_ALT).  There is no global frame here, so param7 is not AMSL;
* NAV_LAND, NAV_RETURN_TO_LAUNCH, NAV_LOITER_UNLIM (hold);
* DO_SET_MODE: param1 base mode with CUSTOM_MODE_ENABLED, param2 PX4 main mode, param3 sub mode:
  AUTO.LOITER / RTL / LAND / TAKEOFF, and OFFBOARD, which PX4-like needs an offboard setpoint
  received in the last second (else DENIED);
* DO_ORBIT: param1 radius (m; negative: counter-clockwise), param2 speed (m/s, NaN: 2),
  param5 / param6 the centre's NED x / y (NaN: here), param7 altitude (NaN: current);
* DO_CHANGE_SPEED: param2 m/s, the default horizontal speed of later position setpoints;
* SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES.

Commands and setpoints are taken when addressed to this system (or to 0, broadcast) and to
component 1 (or 0); others are counted ``not_for_us`` and not answered.
A retransmission (confirmation > 0) of the command just executed, with the same parameters,
within 3 s, is answered with the same result without executing it again.

SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED only): position (x, y, z all used) or
velocity (vx, vy, vz all used) type masks, optional yaw.  As on PX4, a setpoint is applied at
once in OFFBOARD and otherwise kept for DO_SET_MODE OFFBOARD to engage (so a stream left running
cannot override a failsafe, an RTL or a landing).  With a position target, a velocity given too
is taken as the speed to fly there at (|vx, vy|, the sim's `goto` speed); otherwise the
DO_CHANGE_SPEED speed or the mission's cruise speed.  Acceleration / force targets, partial
masks and other frames are ignored and counted (``unsupported``).

Any accepted HEARTBEAT from another system or component is the companion's: it feeds
`Drone.heartbeat()` (the link-loss failsafe).  Counters: `MavlinkVehicle.counters`, the link's
rejection reasons plus the vehicle's own.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from protocol.pki.mavlink_keys import load_mavlink_key
from scenarios.sim.battery import CAPACITY_WH
from scenarios.sim.rangefinder import RANGEFINDER_MAX_M, RANGEFINDER_MIN_M, RAY_DIRECTIONS
from scenarios.sim.swarm_sim import Drone, DroneState, SwarmSim
from uav_node.links.mavlink_link import LinkCounters, MavlinkLink

log = logging.getLogger("privswarm.mavlink.vehicle")

DEFAULT_BASE_PORT = 14580  # PX4 SITL: instance i's onboard (offboard API) link listens on 14580 + i
DEFAULT_HOST = "127.0.0.1"
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
DEFAULT_TAKEOFF_ALT_M = 2.5  # PX4 MIS_TAKEOFF_ALT
DEFAULT_ORBIT_SPEED = 2.0  # m/s when DO_ORBIT's param2 is NaN
DEFAULT_ORBIT_RADIUS = 10.0  # m when DO_ORBIT's param1 is NaN
OFFBOARD_SETPOINT_MAX_AGE_S = 1.0  # wall clock: DO_SET_MODE OFFBOARD needs a setpoint this fresh (PX4 COM_OF_LOSS_T)
RETRANSMISSION_WINDOW_S = 3.0  # wall clock: a repeated command within this is a retransmission, not a new one
FORCE_DISARM_MAGIC = 21196  # COMPONENT_ARM_DISARM param2: disarm even in flight

# PX4 custom modes (px4_custom_mode.h)
PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 3, 4, 6
PX4_SUB_POSCTL_ORBIT = 1
PX4_SUB_AUTO_READY, PX4_SUB_AUTO_TAKEOFF, PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_MISSION = 1, 2, 3, 4
PX4_SUB_AUTO_RTL, PX4_SUB_AUTO_LAND = 5, 6
_AUTO_FLAGS = (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
               | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED)
_ORBIT_FLAGS = (mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED)
PX4_MODES: dict[str, tuple[int, int, int]] = {  # sim Mode name -> (PX4 main mode, sub mode, base_mode flags)
    "DISARMED": (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER, _AUTO_FLAGS),  # PX4 on the ground: Hold
    "IDLE": (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER, _AUTO_FLAGS),
    "TAKEOFF": (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF, _AUTO_FLAGS),
    "POSITION": (PX4_MAIN_OFFBOARD, 0, _AUTO_FLAGS),
    "VELOCITY": (PX4_MAIN_OFFBOARD, 0, _AUTO_FLAGS),
    "HOLD": (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER, _AUTO_FLAGS),
    "ORBIT": (PX4_MAIN_POSCTL, PX4_SUB_POSCTL_ORBIT, _ORBIT_FLAGS),
    "RTL": (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL, _AUTO_FLAGS),
    "LAND": (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND, _AUTO_FLAGS),
}
OFFBOARD_MODES = ("POSITION", "VELOCITY")


def px4_custom_mode(main: int, sub: int) -> int:
    return (main << 16) | (sub << 24)


# Telemetry streams: name -> (message id, default rate in Hz of simulated time)
STREAMS: dict[str, tuple[int, float]] = {
    "HEARTBEAT": (mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1.0),
    "SYS_STATUS": (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1.0),
    "BATTERY_STATUS": (mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, 1.0),
    "EXTENDED_SYS_STATE": (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1.0),
    "LOCAL_POSITION_NED": (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0),
    "ATTITUDE": (mavlink.MAVLINK_MSG_ID_ATTITUDE, 10.0),
    "DISTANCE_SENSOR": (mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR, 5.0),
    "OBSTACLE_DISTANCE": (mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, 5.0),
}
_STREAM_BY_ID = {msg_id: name for name, (msg_id, _) in STREAMS.items()}

# Battery presentation (telemetry only; the energy model is scenarios.sim.battery): a 4S LiPo.
BATTERY_CELLS = 4
NOMINAL_VOLTAGE = 3.7 * BATTERY_CELLS
# Resting cell voltage against state of charge, a typical LiPo discharge curve (percent, volts).
_CELL_CURVE = ((0, 3.27), (5, 3.61), (10, 3.69), (20, 3.73), (30, 3.77), (40, 3.79), (50, 3.82), (60, 3.87),
               (70, 3.93), (80, 4.00), (90, 4.08), (100, 4.20))
BATTERY_LOW_PCT, BATTERY_CRITICAL_PCT, BATTERY_EMERGENCY_PCT = 15.0, 7.0, 5.0  # PX4 BAT_LOW/CRIT/EMERGEN_THR
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
            | mavlink.MAV_SYS_STATUS_SENSOR_PROXIMITY | mavlink.MAV_SYS_STATUS_GEOFENCE)
_CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
_RANGE_MIN_CM = round(RANGEFINDER_MIN_M * 100)
_RANGE_MAX_CM = round(RANGEFINDER_MAX_M * 100)
_HORIZONTAL_RAYS = [r for r in RAY_DIRECTIONS if r.frd[2] == 0.0]
_UINT16_MAX = 65535

# SET_POSITION_TARGET_LOCAL_NED type_mask bits
_POS_BITS = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
             | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_VEL_BITS = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
             | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_YAW_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE


def cell_voltage(percent: float) -> float:
    """Resting voltage of one cell at a state of charge (piecewise linear on `_CELL_CURVE`)."""
    p = min(max(percent, 0.0), 100.0)
    for (p0, v0), (p1, v1) in zip(_CELL_CURVE, _CELL_CURVE[1:], strict=False):
        if p <= p1:
            return v0 + (v1 - v0) * (p - p0) / (p1 - p0)
    return _CELL_CURVE[-1][1]


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _u16(v: float) -> int:
    return int(min(max(round(v), 0), _UINT16_MAX - 1))


@dataclass
class VehicleCounters(LinkCounters):
    """The link's counters (datagrams, rejections by reason) plus what the vehicle did with accepted frames."""

    heartbeats: int = 0  # companion / ground station heartbeats (fed to the failsafe)
    commands: int = 0  # COMMAND_LONG / COMMAND_INT executed (retransmissions not included)
    retransmissions: int = 0  # repeated commands answered from the cache
    setpoints: int = 0  # SET_POSITION_TARGET_LOCAL_NED accepted (applied or kept for OFFBOARD)
    unsupported: int = 0  # setpoints with a frame or type mask we do not fly
    not_for_us: int = 0  # commands / setpoints addressed to another system or component
    ignored: int = 0  # other authentic messages we have no use for (PARAM_REQUEST_LIST, ...)
    errors: int = 0  # a handler raised (a bug); the frame is dropped, the loop goes on


@dataclass
class _Setpoint:
    kind: str  # "position" or "velocity"
    values: tuple[float, float, float]
    speed: float | None
    yaw: float | None
    received: float  # time.monotonic()


class MavlinkVehicle:
    """The MAVLink 2 endpoint of one simulated drone; call `service()` from the simulator's thread."""

    def __init__(self, drone: Drone, link: MavlinkLink) -> None:
        self.drone = drone
        self.link = link
        self.counters: VehicleCounters = link.counters  # type: ignore[assignment]
        self.system_id = link.system_id
        self._intervals: dict[str, float | None] = {name: 1.0 / hz for name, (_, hz) in STREAMS.items()}
        self._next_due: dict[str, float] = {name: 0.0 for name in STREAMS}
        self._pending: _Setpoint | None = None
        self._speed: float | None = None  # DO_CHANGE_SPEED
        self._last_command: tuple[tuple[int, int, int], tuple[float, ...], int, float] | None = None
        self._error_logged = False

    @classmethod
    def open(cls, drone: Drone, *, host: str = DEFAULT_HOST, port: int = DEFAULT_BASE_PORT,
             key: bytes | None) -> MavlinkVehicle:
        """Bind the vehicle's UDP port (0: a free one) with system id 1 + the drone's index."""
        link = MavlinkLink.udp(host, port, system_id=1 + drone.index, component_id=COMPONENT_ID, key=key,
                               link_id=0, counters=VehicleCounters())
        return cls(drone, link)

    @property
    def address(self) -> tuple[str, int]:
        return self.link.address

    def close(self) -> None:
        self.link.close()

    # ---------------------------------------------------------------- the loop
    def service(self) -> None:
        """Handle every waiting frame, then send the telemetry that is due (never blocks, never raises on input)."""
        for msg, addr in self.link.receive():
            try:
                self._handle(msg, addr)
            except Exception:
                self.counters.errors += 1
                if not self._error_logged:
                    self._error_logged = True
                    log.exception("%s: handler failed on %s (further failures only counted)",
                                  self.drone.name, msg.get_type())
        self._send_telemetry()

    def _send_telemetry(self) -> None:
        if not self.link.peers():
            return
        now = self.drone.sim.time
        due = []
        for name, interval in self._intervals.items():
            if interval is None or now < self._next_due[name]:
                continue
            nxt = self._next_due[name] + interval
            self._next_due[name] = nxt if nxt > now else now + interval
            due.append(name)
        if due:
            state = self.drone.state()
            for name in due:
                self._send_stream(name, state)

    def _send_stream(self, name: str, state: DroneState, to: tuple[str, int] | None = None) -> None:
        for msg in getattr(self, "_msg_" + name.lower())(state):
            self.link.send(msg, to)

    # ---------------------------------------------------------------- telemetry messages
    def _msg_heartbeat(self, s: DroneState) -> list[mavlink.MAVLink_message]:
        main, sub, flags = PX4_MODES[s.mode]
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | flags
        if s.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if s.crashed:
            status = mavlink.MAV_STATE_FLIGHT_TERMINATION
        elif s.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        elif s.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        return [mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                                  px4_custom_mode(main, sub), status, 3)]

    def _battery(self, s: DroneState) -> tuple[float, float]:
        volts = BATTERY_CELLS * cell_voltage(s.battery_pct)
        return volts, s.power_w / volts

    def _msg_sys_status(self, s: DroneState) -> list[mavlink.MAVLink_message]:
        volts, amps = self._battery(s)
        health = 0 if s.crashed else _SENSORS & ~(mavlink.MAV_SYS_STATUS_GEOFENCE if s.no_fly_zones else 0)
        return [mavlink.MAVLink_sys_status_message(
            _SENSORS, _SENSORS, health, 0, _u16(volts * 1000), min(round(amps * 100), 32767),
            int(s.battery_pct), 0, _u16(self.counters.rejected), 0, 0, 0, 0)]

    def _msg_battery_status(self, s: DroneState) -> list[mavlink.MAVLink_message]:
        volts, amps = self._battery(s)
        used_wh = max(CAPACITY_WH - s.battery_wh, 0.0)
        cell_mv = _u16(volts / BATTERY_CELLS * 1000)
        if s.battery_pct <= 0.0:
            charge = mavlink.MAV_BATTERY_CHARGE_STATE_FAILED
        elif s.battery_pct < BATTERY_EMERGENCY_PCT:
            charge = mavlink.MAV_BATTERY_CHARGE_STATE_EMERGENCY
        elif s.battery_pct < BATTERY_CRITICAL_PCT:
            charge = mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif s.battery_pct < BATTERY_LOW_PCT:
            charge = mavlink.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge = mavlink.MAV_BATTERY_CHARGE_STATE_OK
        time_left = int(min(s.battery_wh / s.power_w * 3600, 2**31 - 1)) if s.power_w > 0 else 0
        return [mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
            [cell_mv] * BATTERY_CELLS + [_UINT16_MAX] * (10 - BATTERY_CELLS), min(round(amps * 100), 32767),
            round(used_wh / NOMINAL_VOLTAGE * 1000), round(used_wh * 36), int(s.battery_pct), time_left, charge,
            [0, 0, 0, 0], 0, 0)]

    def _msg_extended_sys_state(self, s: DroneState) -> list[mavlink.MAVLink_message]:
        landed = {"TAKEOFF": mavlink.MAV_LANDED_STATE_TAKEOFF, "LAND": mavlink.MAV_LANDED_STATE_LANDING}.get(
            s.mode, mavlink.MAV_LANDED_STATE_ON_GROUND if s.landed else mavlink.MAV_LANDED_STATE_IN_AIR)
        return [mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)]

    @staticmethod
    def _boot_ms(s: DroneState) -> int:
        return int(s.time_s * 1000) & 0xFFFFFFFF

    def _msg_local_position_ned(self, s: DroneState) -> list[mavlink.MAVLink_message]:
        return [mavlink.MAVLink_local_position_ned_message(self._boot_ms(s), *s.position, *s.velocity)]

    def _msg_attitude(self, s: DroneState) -> list[mavlink.MAVLink_message]:
        return [mavlink.MAVLink_attitude_message(self._boot_ms(s), *s.euler, *s.angular_velocity)]

    @staticmethod
    def _range_cm(d: float) -> int:
        return _RANGE_MAX_CM + 1 if not math.isfinite(d) else min(max(round(d * 100), _RANGE_MIN_CM), _RANGE_MAX_CM)

    def _msg_distance_sensor(self, s: DroneState) -> list[mavlink.MAVLink_message]:
        boot = self._boot_ms(s)
        return [mavlink.MAVLink_distance_sensor_message(
            boot, _RANGE_MIN_CM, _RANGE_MAX_CM, self._range_cm(s.obstacle_distances[r.name]),
            mavlink.MAV_DISTANCE_SENSOR_LASER, k, r.mavlink_orientation, 255, 0.0, 0.0, [0.0] * 4, 0)
            for k, r in enumerate(RAY_DIRECTIONS)]

    def _msg_obstacle_distance(self, s: DroneState) -> list[mavlink.MAVLink_message]:
        sector = 360.0 / len(_HORIZONTAL_RAYS)
        distances = [self._range_cm(s.obstacle_distances[r.name]) for r in _HORIZONTAL_RAYS]
        distances += [_UINT16_MAX] * (72 - len(distances))
        return [mavlink.MAVLink_obstacle_distance_message(
            int(s.time_s * 1e6), mavlink.MAV_DISTANCE_SENSOR_LASER, distances, round(sector), _RANGE_MIN_CM,
            _RANGE_MAX_CM, sector, 0.0, mavlink.MAV_FRAME_BODY_FRD)]

    def _autopilot_version(self) -> mavlink.MAVLink_message:
        return mavlink.MAVLink_autopilot_version_message(
            _CAPABILITIES, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.system_id)

    # ---------------------------------------------------------------- incoming
    def _for_us(self, target_system: int, target_component: int) -> bool:
        if target_system in (0, self.system_id) and target_component in (0, COMPONENT_ID):
            return True
        self.counters.not_for_us += 1
        return False

    def _handle(self, msg: mavlink.MAVLink_message, addr: tuple[str, int]) -> None:
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.system_id, COMPONENT_ID):  # our own id: the link drops these first (counters.own), so
            # they never make a telemetry peer either; kept here so a command never comes from our own id
            self.counters.ignored += 1
        elif kind == "HEARTBEAT":
            self.counters.heartbeats += 1
            self.drone.heartbeat()
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_us(msg.target_system, msg.target_component):
                self._command(msg, addr)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(msg.target_system, msg.target_component):
                self._setpoint(msg)
        else:
            self.counters.ignored += 1

    def _command(self, msg: mavlink.MAVLink_message, addr: tuple[str, int]) -> None:
        if msg.get_type() == "COMMAND_INT":
            if msg.frame == mavlink.MAV_FRAME_LOCAL_NED:
                # x, y: metres x 1e4; z: NED (down), so the altitude is -z.
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e4, msg.y / 1e4, -msg.z)
            elif msg.frame == mavlink.MAV_FRAME_MISSION:  # not positional: the params as they are
                params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            else:
                self._ack(msg, addr, mavlink.MAV_RESULT_UNSUPPORTED)  # global frames: no GNSS here
                return
        else:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.command)
        now = time.monotonic()
        last = self._last_command
        confirmation = getattr(msg, "confirmation", 0)
        if (confirmation > 0 and last is not None and last[0] == key and _same(last[1], params)
                and now - last[3] <= RETRANSMISSION_WINDOW_S):
            self.counters.retransmissions += 1
            self._ack(msg, addr, last[2])
            return
        self.counters.commands += 1
        result = self._execute(msg.command, params, addr)
        self._last_command = (key, params, result, now)
        self._ack(msg, addr, result)

    def _ack(self, msg: mavlink.MAVLink_message, addr: tuple[str, int], result: int) -> None:
        self.link.send(mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                           msg.get_srcComponent()), addr)

    def _execute(self, command: int, p: tuple[float, ...], addr: tuple[str, int]) -> int:
        d = self.drone
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1:
                return d.arm().value
            if p[0] == 0:
                return d.disarm(force=round(p[1]) == FORCE_DISARM_MAGIC if _finite(p[1]) else False).value
            return mavlink.MAV_RESULT_DENIED
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6])
        if command == mavlink.MAV_CMD_NAV_LAND:
            self._pending = None
            return d.land().value
        if command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._pending = None
            return d.rtl().value
        if command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            return d.hold().value
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            return self._set_mode(p)
        if command == mavlink.MAV_CMD_DO_ORBIT:
            return self._orbit(p)
        if command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if _finite(p[1]) and p[1] > 0:
                self._speed = p[1]
            elif p[1] == -1 or math.isnan(p[1]):
                self._speed = None
            else:
                return mavlink.MAV_RESULT_DENIED
            pending = self._pending
            if pending is not None and pending.kind == "position" and d.state().mode == "POSITION":
                return d.goto(*pending.values, speed=self._speed, yaw=pending.yaw).value
            return mavlink.MAV_RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = _STREAM_BY_ID.get(int(p[0])) if _finite(p[0]) else None
            if name is None or not _finite(p[1]):
                return mavlink.MAV_RESULT_UNSUPPORTED
            if p[1] < 0:
                self._intervals[name] = None
            elif p[1] == 0:
                self._intervals[name] = 1.0 / STREAMS[name][1]
            else:
                self._intervals[name] = p[1] / 1e6
            self._next_due[name] = d.sim.time
            return mavlink.MAV_RESULT_ACCEPTED
        if command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION if command != mavlink.MAV_CMD_REQUEST_MESSAGE else (
                int(p[0]) if _finite(p[0]) else -1)
            if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self.link.send(self._autopilot_version(), addr)
                return mavlink.MAV_RESULT_ACCEPTED
            if msg_id in _STREAM_BY_ID:
                self._send_stream(_STREAM_BY_ID[msg_id], d.state(), addr)
                return mavlink.MAV_RESULT_ACCEPTED
            return mavlink.MAV_RESULT_UNSUPPORTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _takeoff(self, altitude: float) -> int:
        self._pending = None
        if math.isnan(altitude):
            altitude = DEFAULT_TAKEOFF_ALT_M
        if not _finite(altitude):
            return mavlink.MAV_RESULT_DENIED
        return self.drone.takeoff(altitude).value

    def _set_mode(self, p: tuple[float, ...]) -> int:
        if not _finite(p[0], p[1], p[2]) or not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        main, sub = int(p[1]), int(p[2])
        d = self.drone
        if main == PX4_MAIN_AUTO:
            if sub == PX4_SUB_AUTO_LOITER:
                return d.hold().value
            if sub == PX4_SUB_AUTO_RTL:
                self._pending = None
                return d.rtl().value
            if sub == PX4_SUB_AUTO_LAND:
                self._pending = None
                return d.land().value
            if sub == PX4_SUB_AUTO_TAKEOFF:
                return self._takeoff(math.nan)
            return mavlink.MAV_RESULT_UNSUPPORTED
        if main == PX4_MAIN_OFFBOARD:
            sp = self._pending
            if sp is None or time.monotonic() - sp.received > OFFBOARD_SETPOINT_MAX_AGE_S:
                return mavlink.MAV_RESULT_DENIED  # PX4: no offboard signal, no OFFBOARD
            return self._apply(sp)
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _orbit(self, p: tuple[float, ...]) -> int:
        radius = DEFAULT_ORBIT_RADIUS if math.isnan(p[0]) else p[0]
        speed = DEFAULT_ORBIT_SPEED if math.isnan(p[1]) else abs(p[1])
        if not _finite(radius, speed) or radius == 0:
            return mavlink.MAV_RESULT_DENIED
        s = self.drone.state()
        cx = s.position[0] if math.isnan(p[4]) else p[4]
        cy = s.position[1] if math.isnan(p[5]) else p[5]
        altitude = None if math.isnan(p[6]) else p[6]
        if not _finite(cx, cy) or (altitude is not None and not _finite(altitude)):
            return mavlink.MAV_RESULT_DENIED
        self._pending = None
        return self.drone.orbit(cx, cy, abs(radius), math.copysign(speed, radius), altitude).value

    def _setpoint(self, msg: mavlink.MAVLink_message) -> None:
        mask = msg.type_mask
        pos, vel = mask & _POS_BITS, mask & _VEL_BITS
        yaw = None if mask & _YAW_IGNORE or not _finite(msg.yaw) else msg.yaw
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED or pos not in (0, _POS_BITS) or vel not in (
                0, _VEL_BITS) or (pos and vel):
            self.counters.unsupported += 1
            return
        now = time.monotonic()
        if not pos:
            if not _finite(msg.x, msg.y, msg.z):
                self.counters.unsupported += 1
                return
            speed = self._speed
            if not vel and _finite(msg.vx, msg.vy) and math.hypot(msg.vx, msg.vy) > 0.05:
                speed = math.hypot(msg.vx, msg.vy)
            sp = _Setpoint("position", (msg.x, msg.y, msg.z), speed, yaw, now)
        else:
            if not _finite(msg.vx, msg.vy, msg.vz):
                self.counters.unsupported += 1
                return
            sp = _Setpoint("velocity", (msg.vx, msg.vy, msg.vz), None, yaw, now)
        self.counters.setpoints += 1
        self._pending = sp
        if self.drone.state().mode in OFFBOARD_MODES:
            self._apply(sp)

    def _apply(self, sp: _Setpoint) -> int:
        if sp.kind == "position":
            return self.drone.goto(*sp.values, speed=sp.speed, yaw=sp.yaw).value
        return self.drone.velocity(*sp.values, yaw=sp.yaw).value


def _same(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b, strict=True))


class MavlinkSwarm:
    """One `MavlinkVehicle` per drone of a sim; callable as `SwarmSim.run`'s ``on_tick``."""

    def __init__(self, sim: SwarmSim, *, base_port: int = DEFAULT_BASE_PORT, host: str = DEFAULT_HOST,
                 key_dir: Path | str | None = None, insecure: bool = False) -> None:
        if not insecure and key_dir is None:
            raise ValueError("MAVLink signing needs a key directory (key_dir); insecure=True turns signing off")
        keys = [None] * sim.n if insecure else [load_mavlink_key(key_dir, i) for i in range(sim.n)]  # type: ignore[arg-type]
        self.sim = sim
        self.signed = not insecure
        self.vehicles: list[MavlinkVehicle] = []
        try:
            for i in range(sim.n):
                port = base_port + i if base_port else 0
                self.vehicles.append(MavlinkVehicle.open(sim.drone(i), host=host, port=port, key=keys[i]))
        except OSError:
            self.close()
            raise

    @property
    def addresses(self) -> list[tuple[str, int]]:
        return [v.address for v in self.vehicles]

    def service(self) -> None:
        for v in self.vehicles:
            v.service()

    def __call__(self, sim: SwarmSim) -> None:
        self.service()

    def close(self) -> None:
        for v in self.vehicles:
            v.close()

    def __enter__(self) -> MavlinkSwarm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
