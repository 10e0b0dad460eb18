"""The swarm simulator: MuJoCo physics for N Skydio X2 quadrotors in a scenario's city, with autopilots.

`SwarmSim(scenario, seed)` builds the world (`scenarios.sim.mjcf`), then each control tick
(CONTROL_HZ) it moves the dynamic obstacles, reads every UAV's state (converted to NED in
`uav_node.world.frames`, nowhere else), casts the rangefinders, runs the vectorised autopilot,
drains the batteries, applies wind drag and steps the physics.  Everything random (the
gusts) comes from one numpy generator seeded by `seed`, and MuJoCo is deterministic, so a
seed replays exactly.

The per-UAV interface is `sim.drone(i)`: a `Drone` with `state()` (a `DroneState` snapshot:
position, velocity, attitude, rates, battery, obstacle distances, armed, mode, collisions)
and commands that return an `Ack` (arm, disarm, takeoff, goto, velocity, hold, orbit, rtl,
land, heartbeat).  It maps one-to-one onto a MAVLink vehicle: one UDP endpoint per drone
can translate messages to these calls and `DroneState` to telemetry.  The simulator is
single-threaded: call it from one thread, e.g. service network sockets from `run`'s
`on_tick` callback.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from scenarios.sim.autopilot import AIRBORNE_MODES, Ack, Gains, Limits, Mode, SwarmAutopilot
from scenarios.sim.battery import Batteries
from scenarios.sim.mjcf import GeomKind, World, build_world, uav_name
from scenarios.sim.obstacles import PathFollower
from scenarios.sim.rangefinder import DOWN, RANGEFINDER_RATE_HZ, RAY_NAMES, Rangefinders
from scenarios.sim.wind import WindField
from uav_node.world.frames import euler_from_mat, flu_to_frd, mat_to_quat, mj_rotation_to_ned, mj_to_ned, ned_to_mj
from uav_node.world.scenario import Event, LinkSpec, Scenario, load_scenario

CONTROL_HZ = 100  # autopilot rate: PX4 runs position control at 50-100 Hz; attitude is fine here at 100 Hz too
HARD_LANDING_SPEED = 2.0  # m/s: ground contact faster than this is a crash, slower is a landing
COLLISION_DEBOUNCE_S = 1.0  # a contact pair that reappears within this is the same collision (bounces, scraping)
_UAV_KEY = 1 << 20  # contact-partner keys: a geom id below this, another UAV as _UAV_KEY + its index
_PAIR_KEY = 1 << 21  # (UAV, partner key) packed as uav * _PAIR_KEY + key


@dataclass(frozen=True)
class CollisionEvent:
    time_s: float
    uav: int
    other: str  # "ground", "building3", "obstacle0" or "uav5"
    speed: float  # the UAV's speed when the contact began, m/s


@dataclass(frozen=True)
class DroneState:
    """A snapshot of one UAV, in the units and frames MAVLink telemetry uses (NED, FRD, SI, radians)."""

    index: int
    name: str
    time_s: float
    position: tuple[float, float, float]  # NED, m, from the map origin
    velocity: tuple[float, float, float]  # NED, m/s
    quaternion: tuple[float, float, float, float]  # (w, x, y, z), body FRD -> NED
    euler: tuple[float, float, float]  # roll, pitch, yaw (rad; yaw from north, clockwise)
    angular_velocity: tuple[float, float, float]  # body FRD, rad/s
    battery_pct: float
    battery_wh: float
    power_w: float
    obstacle_distances: dict[str, float]  # rangefinder name -> m (inf: nothing within range)
    armed: bool
    mode: str  # a `Mode` name
    landed: bool  # the autopilot is on the ground (disarmed or idling); see `crashed`
    crashed: bool  # the failure detector cut the motors (flipped after a collision); cleared by arming
    failsafe: bool  # in the link-loss failsafe
    collisions: int
    home: tuple[float, float, float]  # NED, set on arming
    no_fly_zones: tuple[str, ...]  # the zones the UAV is inside now

    def status_line(self) -> str:
        x, y, z = self.position
        speed = float(np.linalg.norm(self.velocity))
        near = min(self.obstacle_distances[k] for k in RAY_NAMES if k != "down")
        return (f"{self.name:>5} {self.mode:<8} {'armed' if self.armed else 'disarm'} "
                f"pos=({x:6.1f},{y:6.1f},{z:6.1f}) v={speed:4.1f} bat={self.battery_pct:5.1f}% "
                f"obst={near:5.1f}m coll={self.collisions}" + (" FAILSAFE" if self.failsafe else "")
                + (f" in {','.join(self.no_fly_zones)}" if self.no_fly_zones else ""))


@dataclass(frozen=True)
class RunStats:
    sim_seconds: float
    wall_seconds: float

    @property
    def speedup(self) -> float:
        return self.sim_seconds / self.wall_seconds if self.wall_seconds > 0 else float("inf")


class SwarmSim:
    """A scenario's world and swarm; see the module docstring."""

    def __init__(self, scenario: Scenario | str | Path, seed: int = 0, *, control_hz: int = CONTROL_HZ,
                 failsafe: bool = True, limits: Limits | None = None, gains: Gains | None = None,
                 cameras: bool = False) -> None:
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.seed = seed
        self.world: World = build_world(self.scenario, cameras)  # cameras: scenarios.sim.camera's forward cameras
        self.model = self.world.model
        self.data = mujoco.MjData(self.model)
        self.n = self.world.n
        physics_dt = self.model.opt.timestep
        self.substeps = max(1, round(1.0 / (control_hz * physics_dt)))
        self.control_dt = self.substeps * physics_dt
        self.rng = np.random.default_rng(seed)
        self.wind = WindField(self.scenario.wind, self.n, self.rng)
        self.batteries = Batteries(self.n, initial_pct=self.scenario.swarm.battery_pct)
        self.rangefinders = Rangefinders(self.world)
        self._ray_every = max(1, round(1.0 / (RANGEFINDER_RATE_HZ * self.control_dt)))
        self.obstacles = [PathFollower(o) for o in self.scenario.dynamic_obstacles]
        self.autopilot = SwarmAutopilot(
            self.world.airframe, self.n, self.control_dt, limits=limits or Limits(), gains=gains or Gains(),
            failsafe=failsafe, cruise_speed=self.scenario.mission.cruise_speed,
            rtl_altitude=self.scenario.mission.rtl_altitude)
        adr = self.world.qpos_adr
        self._qpos_idx = adr[:, None] + np.arange(7)
        self._qvel_idx = self.world.qvel_adr[:, None] + np.arange(6)
        self._geom_names = [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
                            for g in range(self.model.ngeom)]
        self.collisions = np.zeros(self.n, dtype=int)
        self.collision_log: list[CollisionEvent] = []
        self._contact_seen: dict[tuple[int, int], float] = {}
        self._ticks = 0
        self._drones = [Drone(self, i) for i in range(self.n)]
        self._move_obstacles()
        mujoco.mj_forward(self.model, self.data)
        self._read_state()
        self._cast_rays()
        self.autopilot.observe(self.pos, self.vel, self.rot, self.omega, self.rangefinders.distances[:, DOWN])

    # ---------------------------------------------------------------- access
    @property
    def time(self) -> float:
        return float(self.data.time)

    def drone(self, i: int) -> Drone:
        return self._drones[i]

    @property
    def drones(self) -> list[Drone]:
        return list(self._drones)

    def positions(self) -> np.ndarray:
        """(n, 3) NED positions (a copy)."""
        return self.pos.copy()

    def velocities(self) -> np.ndarray:
        return self.vel.copy()

    def fired_events(self) -> list[Event]:
        """The scenario's mission events whose time has come."""
        return [e for e in self.scenario.mission.events if e.t_s <= self.time]

    def state(self, i: int) -> DroneState:
        ap = self.autopilot
        rot = self.rot[i]
        quat = mat_to_quat(rot)
        pos = tuple(float(v) for v in self.pos[i])
        mode = Mode(int(ap.mode[i]))
        return DroneState(
            index=i, name=uav_name(i), time_s=self.time,
            position=pos, velocity=tuple(float(v) for v in self.vel[i]),
            quaternion=tuple(float(v) for v in quat), euler=euler_from_mat(rot),
            angular_velocity=tuple(float(v) for v in self.omega[i]),
            battery_pct=float(self.batteries.percent[i]), battery_wh=float(self.batteries.remaining_wh[i]),
            power_w=float(self.batteries.power_w[i]),
            obstacle_distances=dict(zip(RAY_NAMES, (float(d) for d in self.rangefinders.distances[i]), strict=True)),
            armed=bool(ap.armed[i]), mode=mode.name, landed=mode not in AIRBORNE_MODES,
            crashed=bool(ap.terminated[i]),
            failsafe=bool(ap.failsafe[i]), collisions=int(self.collisions[i]),
            home=tuple(float(v) for v in ap.home[i]),
            no_fly_zones=tuple(self.scenario.no_fly_zones_at(pos)),
        )

    def states(self) -> list[DroneState]:
        return [self.state(i) for i in range(self.n)]

    # ---------------------------------------------------------------- stepping
    def step(self, seconds: float) -> None:
        """Advance the simulation by `seconds` (rounded to whole control ticks)."""
        for _ in range(max(0, round(seconds / self.control_dt))):
            self._tick()

    def run(self, seconds: float, *, realtime: bool = False, rate: float = 1.0,
            on_tick: Callable[[SwarmSim], None] | None = None, tick_s: float = 1.0) -> RunStats:
        """Run for `seconds`: as fast as possible, or paced to `rate` x wall-clock time with `realtime`.

        `on_tick(sim)` is called every `tick_s` simulated seconds (after the step): print status, send
        telemetry, read commands there.
        """
        ticks_per_call = max(1, round(tick_s / self.control_dt))
        total = max(0, round(seconds / self.control_dt))
        start_wall, start_sim = time.perf_counter(), self.time
        done = 0
        while done < total:
            chunk = min(ticks_per_call, total - done)
            for _ in range(chunk):
                self._tick()
            done += chunk
            if realtime:
                ahead = (self.time - start_sim) / rate - (time.perf_counter() - start_wall)
                if ahead > 0:
                    time.sleep(ahead)
            if on_tick is not None:
                on_tick(self)
        return RunStats(self.time - start_sim, time.perf_counter() - start_wall)

    def _move_obstacles(self) -> None:
        if not self.obstacles:
            return
        t = self.time
        placed = [f.at(t) for f in self.obstacles]
        ids = self.world.obstacle_mocap_ids
        self.data.mocap_pos[ids] = ned_to_mj(np.array([p for p, _ in placed]))
        half = 0.5 * (np.pi / 2 - np.array([h for _, h in placed]))  # NED heading -> turn about MuJoCo's z
        quat = np.zeros((len(placed), 4))
        quat[:, 0], quat[:, 3] = np.cos(half), np.sin(half)
        self.data.mocap_quat[ids] = quat

    def _read_state(self) -> None:
        """UAV state from qpos / qvel and the body rotations of the last kinematics pass (mj_step1 / mj_forward)."""
        qpos = self.data.qpos[self._qpos_idx]
        qvel = self.data.qvel[self._qvel_idx]
        self._pos_mj = qpos[:, :3]
        self._rot_mj = self.data.xmat[self.world.body_ids].reshape(self.n, 3, 3)
        self.pos = mj_to_ned(qpos[:, :3])
        self.vel = mj_to_ned(qvel[:, :3])  # free joint: linear velocity in the world frame
        self.rot = mj_rotation_to_ned(self._rot_mj)
        self.omega = flu_to_frd(qvel[:, 3:])  # free joint: angular velocity in the body frame

    def _cast_rays(self) -> None:
        self.rangefinders.measure(self.data, self._pos_mj, self._rot_mj)

    def _tick(self) -> None:
        data, ap = self.data, self.autopilot
        self._move_obstacles()
        # Split step: kinematics and collisions for the current state (mj_step1), then the controls, then the
        # integration (mj_step2) and any further physics substeps with the same controls.
        mujoco.mj_step1(self.model, data)
        self._read_state()
        if self._ticks % self._ray_every == 0:
            self._cast_rays()
        self._ticks += 1
        ap.observe(self.pos, self.vel, self.rot, self.omega, self.rangefinders.distances[:, DOWN])
        motors = ap.update(self.time)
        self.batteries.drain(motors, ap.armed, self.control_dt)
        for i in np.flatnonzero(self.batteries.empty & ap.armed):
            ap.disarm(i, self.time, force=True)  # an empty pack cuts the motors wherever the UAV is
            motors[i] = 0.0
        data.ctrl[self.world.actuator_ids] = motors
        self.wind.step(self.control_dt)
        data.xfrc_applied[self.world.body_ids, :3] = ned_to_mj(self.wind.drag_force(self.vel))
        mujoco.mj_step2(self.model, data)
        if self.substeps > 1:
            mujoco.mj_step(self.model, data, nstep=self.substeps - 1)
        if data.ncon:
            self._record_contacts()

    def _record_contacts(self) -> None:
        """Count collisions: a new contact of a UAV with a building, an obstacle, another UAV, or a hard landing."""
        w, t = self.world, self.time
        geoms = self.data.contact.geom[: self.data.ncon]
        pairs = []
        for side in (0, 1):
            uav = w.geom_uav[geoms[:, side]]
            other = geoms[:, 1 - side]
            other_uav = w.geom_uav[other]
            keys = np.where(other_uav >= 0, _UAV_KEY + other_uav, other)
            pairs.append((uav * _PAIR_KEY + keys)[uav >= 0])
        current = [divmod(int(p), _PAIR_KEY) for p in np.unique(np.concatenate(pairs))]
        for u, k in current:
            last = self._contact_seen.get((u, k))
            self._contact_seen[(u, k)] = t
            if last is not None and t - last <= COLLISION_DEBOUNCE_S + self.control_dt:
                continue
            speed = float(np.linalg.norm(self.vel[u]))
            if k < _UAV_KEY and w.geom_kind[k] == GeomKind.GROUND:
                if speed < HARD_LANDING_SPEED:
                    continue
                name = "ground"
            else:
                name = uav_name(k - _UAV_KEY) if k >= _UAV_KEY else self._geom_names[k]
            self.collisions[u] += 1
            self.collision_log.append(CollisionEvent(t, u, name, speed))

    # ---------------------------------------------------------------- commands (forwarded by Drone)
    def _command(self, name: str, i: int, *args: object, **kwargs: object) -> Ack:
        return getattr(self.autopilot, name)(i, self.time, *args, **kwargs)


class Drone:
    """One UAV of a `SwarmSim`: its state and its commands (the per-vehicle surface a MAVLink endpoint wraps)."""

    def __init__(self, sim: SwarmSim, index: int) -> None:
        self.sim, self.index, self.name = sim, index, uav_name(index)

    def state(self) -> DroneState:
        return self.sim.state(self.index)

    def link(self, party: int) -> LinkSpec:
        """The scenario's latency / loss between this UAV and MPC party 0, 1 or 2."""
        return self.sim.scenario.links.between(self.index, party)

    def heartbeat(self) -> None:
        """The companion is alive (MAVLink HEARTBEAT): keeps the link-loss failsafe from triggering."""
        self.sim.autopilot.contact(self.index, self.sim.time)

    def arm(self) -> Ack:
        return self.sim._command("arm", self.index)

    def disarm(self, force: bool = False) -> Ack:
        return self.sim._command("disarm", self.index, force=force)

    def takeoff(self, altitude: float) -> Ack:
        """Climb to `altitude` metres above the map origin's ground (z = -altitude), then hold."""
        return self.sim._command("takeoff", self.index, altitude)

    def goto(self, x: float, y: float, z: float, speed: float | None = None, yaw: float | None = None) -> Ack:
        """Fly to NED (x, y, z) at up to `speed` m/s horizontally (default: the mission's cruise speed)."""
        return self.sim._command("goto", self.index, (x, y, z), speed, yaw)

    def velocity(self, vx: float, vy: float, vz: float, yaw: float | None = None) -> Ack:
        """Fly at a NED velocity until told otherwise."""
        return self.sim._command("velocity", self.index, (vx, vy, vz), yaw)

    def hold(self) -> Ack:
        return self.sim._command("hold", self.index)

    def orbit(self, cx: float, cy: float, radius: float, speed: float, altitude: float | None = None) -> Ack:
        """Circle (cx, cy) at `radius`; `speed` > 0 clockwise seen from above; altitude default: the current one."""
        return self.sim._command("orbit", self.index, (cx, cy), radius, speed, altitude)

    def rtl(self) -> Ack:
        return self.sim._command("rtl", self.index)

    def land(self) -> Ack:
        return self.sim._command("land", self.index)
