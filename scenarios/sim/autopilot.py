"""A PX4-style multicopter autopilot for every UAV of the swarm at once, vectorised with numpy.

Why vectorised: a 16-UAV swarm at 100 Hz is 1,600 controller updates per simulated second,
and a per-UAV Python loop would cost more than the physics.  Every array here has one row
per UAV; commands write one row, `update` computes all rows together.

Cascade (all NED / body FRD, as the MAVLink layer and the command language speak):
position -> velocity (P with a braking curve, speed limits, slew-limited to an acceleration)
-> acceleration (PID on velocity) -> thrust vector under a tilt limit -> attitude (geometric
SO(3) error, Lee et al. 2010) -> body rates (P, rate limits) -> torques (inertia-scaled P plus
the gyroscopic term) -> four motor thrusts through the airframe's allocation matrix, with
yaw given up first when a motor saturates.

Modes: takeoff, offboard position / velocity setpoints, hold, orbit, return to launch and
land (with a land detector that disarms on touchdown); a failure detector cuts the motors of a
UAV that has flipped (after a collision, typically).  Failsafe: with no setpoint or
heartbeat from the companion for LINK_LOSS_TIMEOUT_S an airborne UAV holds, and after
FAILSAFE_HOLD_S more it returns to launch.

Default gains and limits are PX4 v1.14 parameter defaults where PX4 has an SI equivalent
(named in the comments); the rate loop, which PX4 tunes per airframe in normalised units,
is set in SI for the Skydio X2's inertia.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntEnum

import numpy as np

from scenarios.sim.mjcf import Airframe

GRAVITY = 9.81  # m/s^2
LINK_LOSS_TIMEOUT_S = 3.0  # three missed 1 Hz MAVLink heartbeats from the companion
FAILSAFE_HOLD_S = 5.0  # hold this long after a link loss before returning to launch (time for the link to recover)
TAKEOFF_DONE_M = 0.3  # within this of the takeoff altitude the takeoff is complete (then hold)
RTL_CLIMB_DONE_M = 0.5  # RTL climb phase complete within this of the return altitude
RTL_ARRIVED_M = 1.0  # RTL return phase complete within this horizontal distance of home (then land)
LAND_SLOW_RANGE_M = 5.0  # below this rangefinder distance the descent slows to LAND_SPEED (PX4 MPC_LAND_ALT2 = 5 m)
LAND_DETECT_S = 0.5  # land detector: conditions must hold this long before disarming
LAND_MAX_VZ = 0.15  # m/s, land detector: no vertical motion
LAND_MAX_VXY = 0.5  # m/s, land detector: no horizontal motion
LAND_THRUST_FRACTION = 0.75  # land detector: collective below this fraction of hover thrust (the ground carries it)
FAILURE_TILT_RAD = float(np.radians(60.0))  # failure detector: PX4 FD_FAIL_R / FD_FAIL_P default 60 deg ...
FAILURE_TILT_S = 0.3  # ... held for PX4 FD_FAIL_R_TTRI = 0.3 s -> flight termination (motors cut)
IDLE_THRUST_FRACTION = 0.02  # armed on the ground: motors spin at idle (PX4 ~15 % throttle, thrust ~ throttle^2)


class Mode(IntEnum):
    DISARMED = 0
    IDLE = 1  # armed on the ground, motors idling
    TAKEOFF = 2
    POSITION = 3  # offboard position setpoint
    VELOCITY = 4  # offboard velocity setpoint
    HOLD = 5
    ORBIT = 6
    RTL = 7
    LAND = 8


_DISARMED, _IDLE, _TAKEOFF, _VELOCITY, _HOLD, _ORBIT, _RTL, _LAND = (
    int(m) for m in (Mode.DISARMED, Mode.IDLE, Mode.TAKEOFF, Mode.VELOCITY, Mode.HOLD, Mode.ORBIT, Mode.RTL, Mode.LAND))
AIRBORNE_MODES = (Mode.TAKEOFF, Mode.POSITION, Mode.VELOCITY, Mode.HOLD, Mode.ORBIT, Mode.RTL, Mode.LAND)
_FAILSAFE_MODES = np.array([m in (Mode.TAKEOFF, Mode.POSITION, Mode.VELOCITY, Mode.HOLD, Mode.ORBIT) for m in Mode])


class Ack(Enum):
    """A command's outcome, as MAVLink's MAV_RESULT will report it."""

    ACCEPTED = 0  # MAV_RESULT_ACCEPTED
    DENIED = 2  # MAV_RESULT_DENIED: not possible in the current state (e.g. takeoff while disarmed)


@dataclass(frozen=True)
class Limits:
    max_speed_xy: float = 12.0  # m/s, PX4 MPC_XY_VEL_MAX
    max_speed_up: float = 3.0  # m/s, PX4 MPC_Z_VEL_MAX_UP
    max_speed_down: float = 1.5  # m/s, PX4 MPC_Z_VEL_MAX_DN
    cruise_speed: float = 5.0  # m/s, PX4 MPC_XY_CRUISE: the default goto / RTL speed
    takeoff_speed: float = 1.5  # m/s, PX4 MPC_TKO_SPEED
    land_speed: float = 0.7  # m/s, PX4 MPC_LAND_SPEED
    max_acc_xy: float = 3.0  # m/s^2, PX4 MPC_ACC_HOR: slew limit of the velocity reference
    max_acc_up: float = 4.0  # m/s^2, PX4 MPC_ACC_UP_MAX
    max_acc_down: float = 3.0  # m/s^2, PX4 MPC_ACC_DOWN_MAX
    max_tilt_rad: float = float(np.radians(35.0))  # PX4 MPC_TILTMAX_AIR is 45 deg; 35 leaves thrust for control
    max_rate_rp: float = float(np.radians(220.0))  # rad/s, PX4 MC_ROLLRATE_MAX / MC_PITCHRATE_MAX
    max_rate_yaw: float = float(np.radians(200.0))  # rad/s, PX4 MC_YAWRATE_MAX
    min_thrust_fraction: float = 0.1  # of hover thrust: never command free fall in flight


@dataclass(frozen=True)
class Gains:
    pos_xy: float = 0.95  # 1/s, PX4 MPC_XY_P
    pos_z: float = 1.0  # 1/s, PX4 MPC_Z_P
    vel_p_xy: float = 1.8  # 1/s, PX4 MPC_XY_VEL_P_ACC
    vel_i_xy: float = 0.4  # 1/s^2, PX4 MPC_XY_VEL_I_ACC
    vel_d_xy: float = 0.2  # PX4 MPC_XY_VEL_D_ACC
    vel_p_z: float = 4.0  # 1/s, PX4 MPC_Z_VEL_P_ACC
    vel_i_z: float = 2.0  # 1/s^2, PX4 MPC_Z_VEL_I_ACC
    vel_i_max: float = 4.0  # m/s^2, integrator clamp (wind up to ~12 m/s with the drag model in swarm_sim)
    att_rp: float = 6.5  # 1/s, PX4 MC_ROLL_P / MC_PITCH_P
    att_yaw: float = 2.8  # 1/s, PX4 MC_YAW_P
    rate_rp: float = 25.0  # 1/s, rate-loop bandwidth: about a quarter of the 100 Hz control rate in rad/s
    rate_yaw: float = 10.0  # 1/s
    orbit_radial: float = 1.0  # 1/s, pull back onto the orbit circle
    brake_fraction: float = 0.8  # of max_acc_xy: the deceleration the braking curve plans with


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ni,ni->n", a, b)


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def _clip_norm(v: np.ndarray, limit: np.ndarray | float) -> np.ndarray:
    """Scale rows of v down to at most `limit` in norm."""
    n = _norm(v)
    return v * np.minimum(1.0, limit / np.maximum(n, 1e-12))[..., None]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays (np.cross costs ~15x more on small arrays)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _yaw_of(rot: np.ndarray) -> np.ndarray:
    return np.arctan2(rot[:, 1, 0], rot[:, 0, 0])


class SwarmAutopilot:
    """The flight controllers of n identical UAVs.  Times are simulation seconds; positions NED metres."""

    def __init__(self, airframe: Airframe, n: int, dt: float, *, limits: Limits = Limits(), gains: Gains = Gains(),
                 failsafe: bool = True, cruise_speed: float | None = None, rtl_altitude: float = 30.0) -> None:
        self.airframe, self.n, self.dt = airframe, n, dt
        self.limits, self.gains, self.failsafe_enabled = limits, gains, failsafe
        self.cruise_speed = cruise_speed if cruise_speed is not None else limits.cruise_speed
        self.rtl_altitude = rtl_altitude
        self.hover_thrust = airframe.mass * GRAVITY
        self._alloc_inv = np.linalg.inv(airframe.allocation())
        self._alloc_inv_rp = self._alloc_inv[:, 1:3].T.copy()
        # Gains and limits as arrays, once.
        self._kp_vel = np.array([gains.vel_p_xy, gains.vel_p_xy, gains.vel_p_z])
        self._ki_vel = np.array([gains.vel_i_xy, gains.vel_i_xy, gains.vel_i_z])
        self._k_att = -np.array([gains.att_rp, gains.att_rp, gains.att_yaw])
        self._inertia_t = airframe.inertia.T.copy()  # rows @ J^T = (J @ row) for each UAV
        self._k_rate = np.array([gains.rate_rp, gains.rate_rp, gains.rate_yaw])
        self._rate_max = np.array([limits.max_rate_rp, limits.max_rate_rp, limits.max_rate_yaw])
        self._tan_tilt = float(np.tan(limits.max_tilt_rad))
        self._brake_2a = 2.0 * gains.brake_fraction * limits.max_acc_xy
        # Vertical acceleration limits: keep 20 % of the motors' total thrust for attitude control; never below
        # min_thrust_fraction of hover thrust.
        self._a_up_max = GRAVITY * (0.8 * 4 * airframe.thrust_max / self.hover_thrust - 1.0)
        self._a_down_max = GRAVITY * (1.0 - limits.min_thrust_fraction)
        self._thrust_min = limits.min_thrust_fraction * self.hover_thrust
        self._thrust_max = 4 * airframe.thrust_max
        self._zeros3 = np.zeros((n, 3))
        self._cos_failure_tilt = float(np.cos(FAILURE_TILT_RAD))
        self.mode = np.full(n, int(Mode.DISARMED))
        self.armed = np.zeros(n, dtype=bool)
        self.failsafe = np.zeros(n, dtype=bool)  # in a link-loss failsafe (hold, then RTL)
        self.failsafe_since = np.zeros(n)
        self.last_contact = np.zeros(n)
        self.home = np.zeros((n, 3))
        self.pos_sp = np.zeros((n, 3))
        self.vel_cmd = np.zeros((n, 3))
        self.yaw_sp = np.zeros(n)
        self.speed_sp = np.full(n, self.cruise_speed)  # horizontal speed limit of the current setpoint
        self.orbit_centre = np.zeros((n, 2))
        self.orbit_radius = np.ones(n)
        self.orbit_speed = np.zeros(n)  # signed: positive clockwise seen from above
        self.rtl_phase = np.zeros(n, dtype=int)  # 0 climb, 1 return
        self.land_timer = np.zeros(n)
        self.tilt_timer = np.zeros(n)
        self.terminated = np.zeros(n, dtype=bool)  # flight terminated by the failure detector (a crash)
        self.vel_ref = np.zeros((n, 3))
        self.integ = np.zeros((n, 3))
        self.prev_vel = np.zeros((n, 3))
        self.thrust = np.zeros(n)  # last collective thrust demand, N
        self.motors = np.zeros((n, 4))
        self.pos = np.zeros((n, 3))
        self.vel = np.zeros((n, 3))
        self.rot = np.tile(np.eye(3), (n, 1, 1))
        self.omega = np.zeros((n, 3))
        self.down_range = np.full(n, np.inf)

    # ---------------------------------------------------------------- state in
    def observe(self, pos: np.ndarray, vel: np.ndarray, rot: np.ndarray, omega: np.ndarray,
                down_range: np.ndarray | None = None) -> None:
        """Latest state estimate (ground truth here): NED position, velocity, FRD->NED rotation, FRD body rates."""
        self.pos, self.vel, self.rot, self.omega = pos, vel, rot, omega
        if down_range is not None:
            self.down_range = down_range

    # ---------------------------------------------------------------- commands (one UAV each)
    def contact(self, i: int, t: float) -> None:
        """The companion was heard from (a heartbeat or any command): feeds the link-loss failsafe."""
        self.last_contact[i] = t

    def _set_mode(self, i: int, mode: Mode, t: float) -> Ack:
        self.contact(i, t)
        self.mode[i] = int(mode)
        self.failsafe[i] = False
        return Ack.ACCEPTED

    def _can_fly(self, i: int) -> bool:
        return bool(self.armed[i])

    def arm(self, i: int, t: float) -> Ack:
        self.contact(i, t)
        if self.armed[i]:
            return Ack.ACCEPTED
        if self.mode[i] != Mode.DISARMED:
            return Ack.DENIED
        self.armed[i] = True
        self.terminated[i] = False
        self.home[i] = self.pos[i]  # PX4 sets home on arming
        self.yaw_sp[i] = _yaw_of(self.rot[i:i + 1])[0]
        self.integ[i] = 0.0
        self.vel_ref[i] = 0.0
        return self._set_mode(i, Mode.IDLE, t)

    def disarm(self, i: int, t: float, *, force: bool = False) -> Ack:
        """Disarm on the ground; `force` cuts the motors anywhere (a kill switch, an empty battery)."""
        self.contact(i, t)
        if not force and self.mode[i] not in (Mode.DISARMED, Mode.IDLE):
            return Ack.DENIED
        self.armed[i] = False
        return self._set_mode(i, Mode.DISARMED, t)

    def takeoff(self, i: int, t: float, altitude: float) -> Ack:
        self.contact(i, t)
        if not self._can_fly(i) or altitude <= 0:
            return Ack.DENIED
        self.pos_sp[i] = (self.pos[i, 0], self.pos[i, 1], -altitude)
        return self._set_mode(i, Mode.TAKEOFF, t)

    def goto(self, i: int, t: float, target: tuple[float, float, float], speed: float | None = None,
             yaw: float | None = None) -> Ack:
        self.contact(i, t)
        if not self._can_fly(i):
            return Ack.DENIED
        self.pos_sp[i] = target
        self.speed_sp[i] = min(speed if speed is not None else self.cruise_speed, self.limits.max_speed_xy)
        if yaw is not None:
            self.yaw_sp[i] = yaw
        return self._set_mode(i, Mode.POSITION, t)

    def velocity(self, i: int, t: float, vel: tuple[float, float, float], yaw: float | None = None) -> Ack:
        self.contact(i, t)
        if not self._can_fly(i):
            return Ack.DENIED
        self.vel_cmd[i] = vel
        if yaw is not None:
            self.yaw_sp[i] = yaw
        return self._set_mode(i, Mode.VELOCITY, t)

    def hold(self, i: int, t: float) -> Ack:
        self.contact(i, t)
        if not self._can_fly(i) or self.mode[i] == Mode.IDLE:
            return Ack.DENIED
        self._enter_hold(i)
        return self._set_mode(i, Mode.HOLD, t)

    def orbit(self, i: int, t: float, centre: tuple[float, float], radius: float, speed: float,
              altitude: float | None = None) -> Ack:
        """Circle `centre` at `radius`; speed > 0 flies clockwise seen from above (MAV_CMD_DO_ORBIT's convention)."""
        self.contact(i, t)
        if not self._can_fly(i) or radius <= 0:
            return Ack.DENIED
        self.orbit_centre[i] = centre
        self.orbit_radius[i] = radius
        self.orbit_speed[i] = float(np.clip(speed, -self.limits.max_speed_xy, self.limits.max_speed_xy))
        self.pos_sp[i, 2] = -altitude if altitude is not None else self.pos[i, 2]
        return self._set_mode(i, Mode.ORBIT, t)

    def rtl(self, i: int, t: float) -> Ack:
        self.contact(i, t)
        if not self._can_fly(i):
            return Ack.DENIED
        if self.mode[i] == Mode.IDLE:
            return self.disarm(i, t)
        self._enter_rtl(i)
        return self._set_mode(i, Mode.RTL, t)

    def land(self, i: int, t: float) -> Ack:
        self.contact(i, t)
        if not self._can_fly(i):
            return Ack.DENIED
        if self.mode[i] == Mode.IDLE:
            return self.disarm(i, t)
        self._enter_land(i)
        return self._set_mode(i, Mode.LAND, t)

    def _enter_hold(self, i: int) -> None:
        self.pos_sp[i] = self.pos[i]
        self.speed_sp[i] = self.cruise_speed

    def _enter_rtl(self, i: int) -> None:
        self.rtl_phase[i] = 0
        self.pos_sp[i] = (self.pos[i, 0], self.pos[i, 1], min(self.pos[i, 2], -self.rtl_altitude))
        self.speed_sp[i] = self.cruise_speed

    def _enter_land(self, i: int) -> None:
        self.pos_sp[i, :2] = self.pos[i, :2]
        self.land_timer[i] = 0.0

    # ---------------------------------------------------------------- the control step
    # Hot path: Mode members are read once into ints (_TAKEOFF, ...) and np.clip is avoided, because at
    # 16 UAVs the cost of update() is numpy call overhead, not arithmetic.
    def _transitions(self, t: float) -> None:
        """Mode logic that does not come from a command: takeoff done, RTL phases, failsafe."""
        mode = self.mode
        if self.failsafe_enabled:
            lost = self.armed & _FAILSAFE_MODES[mode] & ~self.failsafe & (t - self.last_contact > LINK_LOSS_TIMEOUT_S)
            for i in np.flatnonzero(lost):
                self._enter_hold(i)
                mode[i] = _HOLD
                self.failsafe[i], self.failsafe_since[i] = True, t
            if self.failsafe.any():
                expired = self.failsafe & (mode == _HOLD) & (t - self.failsafe_since > FAILSAFE_HOLD_S)
                for i in np.flatnonzero(expired):
                    self._enter_rtl(i)
                    mode[i] = _RTL
        takeoff = mode == _TAKEOFF
        if takeoff.any():
            done = takeoff & (np.abs(self.pos[:, 2] - self.pos_sp[:, 2]) < TAKEOFF_DONE_M)
            mode[done] = _HOLD  # hold at the takeoff point (the setpoint is already there)
        rtl = mode == _RTL
        if rtl.any():
            climbed = rtl & (self.rtl_phase == 0) & (np.abs(self.pos[:, 2] - self.pos_sp[:, 2]) < RTL_CLIMB_DONE_M)
            for i in np.flatnonzero(climbed):
                self.rtl_phase[i] = 1
                self.pos_sp[i, :2] = self.home[i, :2]
            arrived = rtl & (self.rtl_phase == 1) & (_norm(self.pos[:, :2] - self.home[:, :2]) < RTL_ARRIVED_M)
            for i in np.flatnonzero(arrived):
                self._enter_land(i)
                self.pos_sp[i, :2] = self.home[i, :2]
                mode[i] = _LAND

    def _velocity_setpoint(self) -> tuple[np.ndarray, np.ndarray]:
        """Velocity setpoints (n, 3) and acceleration feed-forward of the orbit's centripetal term (n, 3)."""
        lim, g = self.limits, self.gains
        mode = self.mode
        err = self.pos_sp - self.pos
        # Horizontal: P, capped by the setpoint's speed and by a braking curve v = sqrt(2 a d).
        dist = _norm(err[:, :2])
        speed = np.minimum(self.speed_sp, np.sqrt(self._brake_2a * dist))
        v_sp = np.empty_like(err)
        v_sp[:, :2] = _clip_norm(g.pos_xy * err[:, :2], speed)
        v_sp[:, 2] = g.pos_z * err[:, 2]
        a_ff = self._zeros3
        takeoff = mode == _TAKEOFF
        if takeoff.any():
            v_sp[takeoff, 2] = np.maximum(v_sp[takeoff, 2], -lim.takeoff_speed)
        vel_mode = mode == _VELOCITY
        if vel_mode.any():
            v_sp[vel_mode] = self.vel_cmd[vel_mode]
        land = mode == _LAND
        if land.any():
            slow = self.down_range[land] < LAND_SLOW_RANGE_M
            v_sp[land, 2] = np.where(slow, lim.land_speed, lim.max_speed_down)
        orbit = mode == _ORBIT
        if orbit.any():
            d = self.pos[orbit, :2] - self.orbit_centre[orbit]
            rho = np.maximum(_norm(d), 1e-6)
            u_r = d / rho[:, None]
            u_t = np.stack([-u_r[:, 1], u_r[:, 0]], axis=1)  # clockwise seen from above (north -> east)
            radial = np.clip(g.orbit_radial * (self.orbit_radius[orbit] - rho), -lim.cruise_speed, lim.cruise_speed)
            v_orbit = self.orbit_speed[orbit]
            v_sp[orbit, :2] = v_orbit[:, None] * u_t + radial[:, None] * u_r
            self.yaw_sp[orbit] = np.arctan2(-d[:, 1], -d[:, 0])  # face the centre
            a_ff = np.zeros_like(err)
            a_ff[orbit, :2] = -(v_orbit**2 / np.maximum(rho, self.orbit_radius[orbit]))[:, None] * u_r
        v_sp[:, :2] = _clip_norm(v_sp[:, :2], lim.max_speed_xy)
        v_sp[:, 2] = np.minimum(np.maximum(v_sp[:, 2], -lim.max_speed_up), lim.max_speed_down)
        return v_sp, a_ff

    def update(self, t: float) -> np.ndarray:
        """One control step for every UAV: (n, 4) motor thrusts in newtons, in the airframe's rotor order."""
        lim, g, dt = self.limits, self.gains, self.dt
        self._transitions(t)
        armed = self.armed
        flying = armed & (self.mode != _IDLE)
        flying_col = flying[:, None]
        # Velocity reference: slew-limited towards the setpoint (acceleration limits), its rate fed forward.
        v_sp, a_orbit = self._velocity_setpoint()
        dv = v_sp - self.vel_ref
        dv[:, :2] = _clip_norm(dv[:, :2], lim.max_acc_xy * dt)
        dv[:, 2] = np.minimum(np.maximum(dv[:, 2], -lim.max_acc_up * dt), lim.max_acc_down * dt)
        self.vel_ref = np.where(flying_col, self.vel_ref + dv, self.vel)
        # Velocity PID -> acceleration setpoint (D on the measured acceleration).
        err = self.vel_ref - self.vel
        acc = np.where(flying_col, dv * (1.0 / dt), 0.0) + a_orbit + self._kp_vel * err + self.integ
        acc[:, :2] -= (g.vel_d_xy / dt) * (self.vel[:, :2] - self.prev_vel[:, :2])
        self.prev_vel = self.vel
        # Limits on the thrust vector a_T = acc - g e_z (NED): vertical first, then tilt.
        acc_z = np.minimum(np.maximum(acc[:, 2], -self._a_up_max), self._a_down_max)
        thrust_z = acc_z - GRAVITY  # < 0: upward
        acc_xy = _clip_norm(acc[:, :2], -thrust_z * self._tan_tilt)
        unsat_xy = np.abs(acc_xy - acc[:, :2]).sum(axis=1) < 1e-9
        unsat_z = np.abs(acc_z - acc[:, 2]) < 1e-9
        # Integrate (anti-windup: not while saturated, not on the ground), clamp.
        grow = np.empty_like(err)
        grow[:, 0] = grow[:, 1] = flying & unsat_xy
        grow[:, 2] = flying & unsat_z
        integ = self.integ + grow * (self._ki_vel * dt) * err
        self.integ = np.minimum(np.maximum(integ, -g.vel_i_max), g.vel_i_max) * flying_col
        a_t = np.empty_like(err)
        a_t[:, :2] = acc_xy
        a_t[:, 2] = thrust_z
        # Desired attitude: body z (down) opposite the thrust vector, heading from the yaw setpoint.
        b3 = a_t * (-1.0 / _norm(a_t))[:, None]
        b1c = np.zeros_like(err)
        b1c[:, 0] = np.cos(self.yaw_sp)
        b1c[:, 1] = np.sin(self.yaw_sp)
        b2 = _cross(b3, b1c)
        b2 *= (1.0 / _norm(b2))[:, None]
        b1 = _cross(b2, b3)
        # Collective thrust: the thrust vector projected on the current body z axis.
        r = self.rot
        r1, r2, r3 = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        collective = -self.airframe.mass * np.einsum("ni,ni->n", a_t, r3)
        collective = np.minimum(np.maximum(collective, self._thrust_min), self._thrust_max)
        # Attitude error e_R = vee(R_d^T R - R^T R_d) / 2 -> body-rate setpoint, rate limits.  With R_d's columns
        # b1, b2, b3 and R's columns r1, r2, r3, (R_d^T R)_ik = b_i . r_k.
        e_r = np.empty_like(err)
        e_r[:, 0] = _dot(b3, r2) - _dot(b2, r3)
        e_r[:, 1] = _dot(b1, r3) - _dot(b3, r1)
        e_r[:, 2] = _dot(b2, r1) - _dot(b1, r2)
        e_r *= 0.5
        rate_sp = np.minimum(np.maximum(self._k_att * e_r, -self._rate_max), self._rate_max)
        # Rate loop -> torques: J K (w_sp - w) + w x J w.
        torque = (self._k_rate * (rate_sp - self.omega)) @ self._inertia_t + _cross(
            self.omega, self.omega @ self._inertia_t)
        motors = self._mix(collective, torque)
        motors[armed & ~flying] = IDLE_THRUST_FRACTION * self.airframe.thrust_max
        motors[~armed] = 0.0
        self.thrust = collective * flying
        self._land_detector(flying)
        self._failure_detector(flying)
        motors[~self.armed] = 0.0
        self.motors = motors
        return motors

    def _mix(self, collective: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """Motor thrusts from (collective, torques); the yaw share is scaled down first if a motor would saturate."""
        inv, fmax = self._alloc_inv, self.airframe.thrust_max
        f0 = collective[:, None] * inv[:, 0] + torque[:, :2] @ self._alloc_inv_rp
        fy = torque[:, 2:3] * inv[:, 3]
        margin = np.where(fy > 0, fmax - f0, f0)  # room left in the direction the yaw share pushes each motor
        scale = np.minimum(np.maximum((margin / np.maximum(np.abs(fy), 1e-9)).min(axis=1), 0.0), 1.0)
        return np.minimum(np.maximum(f0 + scale[:, None] * fy, 0.0), fmax)

    def _failure_detector(self, flying: np.ndarray) -> None:
        """Cut the motors of a UAV tilted past FAILURE_TILT_RAD for FAILURE_TILT_S (it has crashed or flipped)."""
        tilted = flying & (self.rot[:, 2, 2] < self._cos_failure_tilt)
        self.tilt_timer = np.where(tilted, self.tilt_timer + self.dt, 0.0)
        for i in np.flatnonzero(self.tilt_timer >= FAILURE_TILT_S):
            self.armed[i], self.mode[i], self.terminated[i] = False, _DISARMED, True
            self.failsafe[i] = False
            self.tilt_timer[i] = 0.0

    def _land_detector(self, flying: np.ndarray) -> None:
        land = flying & (self.mode == _LAND)
        if not land.any():
            self.land_timer[:] = 0.0
            return
        still = (land & (np.abs(self.vel[:, 2]) < LAND_MAX_VZ) & (_norm(self.vel[:, :2]) < LAND_MAX_VXY)
                 & (self.thrust < LAND_THRUST_FRACTION * self.hover_thrust))
        self.land_timer = np.where(still, self.land_timer + self.dt, 0.0)
        for i in np.flatnonzero(self.land_timer >= LAND_DETECT_S):
            self.armed[i] = False
            self.mode[i] = _DISARMED
            self.failsafe[i] = False
            self.land_timer[i] = 0.0
