"""Obstacle distance sensors: body-fixed rangefinder rays cast with MuJoCo's ray query.

Eight horizontal rays every 45 degrees plus one straight down, each with the MAVLink
DISTANCE_SENSOR orientation it will be reported under, so the MAVLink layer can send them
as they are.  The rays are fixed to the airframe (they tilt with it, as a real sensor does),
start at the X2's IMU site and ignore the UAV's own geoms.  All rays of one UAV are cast in
one mj_multiRay call (mj_ray's batched form: same semantics, one call).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from scenarios.sim.mjcf import RAY_GEOMGROUP, World
from uav_node.world.frames import RANGEFINDER_ORIGIN_FLU, frd_to_flu

RANGEFINDER_MAX_M = 40.0  # Garmin LIDAR-Lite v3's rated range, a common small-UAV lidar
RANGEFINDER_MIN_M = 0.05  # returns closer than this are not reported (the sensor's own housing)
RANGEFINDER_RATE_HZ = 20.0  # update rate; the simulator casts the rays this often


@dataclass(frozen=True)
class RayDirection:
    name: str
    frd: tuple[float, float, float]  # unit vector in the body frame
    mavlink_orientation: int  # MAV_SENSOR_ORIENTATION value for DISTANCE_SENSOR.orientation


_H = math.sqrt(0.5)
RAY_DIRECTIONS: tuple[RayDirection, ...] = (
    RayDirection("front", (1.0, 0.0, 0.0), 0),  # MAV_SENSOR_ROTATION_NONE
    RayDirection("front_right", (_H, _H, 0.0), 1),  # MAV_SENSOR_ROTATION_YAW_45
    RayDirection("right", (0.0, 1.0, 0.0), 2),  # MAV_SENSOR_ROTATION_YAW_90
    RayDirection("back_right", (-_H, _H, 0.0), 3),  # MAV_SENSOR_ROTATION_YAW_135
    RayDirection("back", (-1.0, 0.0, 0.0), 4),  # MAV_SENSOR_ROTATION_YAW_180
    RayDirection("back_left", (-_H, -_H, 0.0), 5),  # MAV_SENSOR_ROTATION_YAW_225
    RayDirection("left", (0.0, -1.0, 0.0), 6),  # MAV_SENSOR_ROTATION_YAW_270
    RayDirection("front_left", (_H, -_H, 0.0), 7),  # MAV_SENSOR_ROTATION_YAW_315
    RayDirection("down", (0.0, 0.0, 1.0), 25),  # MAV_SENSOR_ROTATION_PITCH_270
)
RAY_NAMES = tuple(r.name for r in RAY_DIRECTIONS)
DOWN = RAY_NAMES.index("down")


class Rangefinders:
    """Casts every UAV's rays; distances in metres, inf where nothing is within range."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.dirs_flu = frd_to_flu(np.array([r.frd for r in RAY_DIRECTIONS]))
        self.origin_flu = np.array(RANGEFINDER_ORIGIN_FLU)
        self.nray = len(RAY_DIRECTIONS)
        self.distances = np.full((world.n, self.nray), np.inf)
        self._geomid = np.zeros(self.nray, dtype=np.int32)
        self._dist = np.zeros(self.nray)

    def measure(self, data: mujoco.MjData, pos_mj: np.ndarray, rot_mj: np.ndarray) -> np.ndarray:
        """Cast all rays from the UAV poses (MuJoCo frame: positions (n, 3), body rotations (n, 3, 3))."""
        rot = rot_mj
        origins = pos_mj + rot @ self.origin_flu
        dirs = np.einsum("nij,kj->nki", rot, self.dirs_flu)
        model = self.world.model
        for i in range(self.world.n):
            mujoco.mj_multiRay(model, data, origins[i], dirs[i].ravel(), RAY_GEOMGROUP, 1,
                               int(self.world.body_ids[i]), self._geomid, self._dist, None, self.nray,
                               RANGEFINDER_MAX_M)
            d = self._dist
            self.distances[i] = np.where((d >= RANGEFINDER_MIN_M) & (d <= RANGEFINDER_MAX_M), d, np.inf)
        return self.distances
