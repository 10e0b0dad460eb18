"""One MuJoCo MJCF world from a scenario: the ground, the buildings, the moving obstacles and N quadrotors.

Generated as MJCF text (readable, diffable, loadable in MuJoCo's own viewer) and compiled
once; `World` keeps the compiled model together with the index arrays the simulator needs
(which body, joint, actuator and geom belongs to which UAV), so nothing later looks names up.

Collision filtering: the static world (ground, buildings) and the moving obstacles are
contype 2 / conaffinity 1, the UAVs contype 1 / conaffinity 3.  So a UAV collides with
everything, including other UAVs, and the world never collides with itself (a mocap car on
the ground plane would otherwise make contacts every step).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import mujoco
import numpy as np

from uav_node.world.frames import CAMERA_POS_FLU, RANGEFINDER_ORIGIN_FLU, flu_to_frd, ned_to_mj, yaw_to_mj_quat
from uav_node.world.scenario import DynamicObstacle, ObstacleKind, Scenario

# --- Airframe: MuJoCo Menagerie's Skydio X2 (google-deepmind/mujoco_menagerie, skydio_x2/x2.xml, Apache-2.0,
# assets from Skydio).  Body axes FLU.  The mass is carried by four rotor geoms of 0.25 kg and an invisible
# 0.325 kg ellipsoid (total 1.325 kg); MuJoCo computes the inertia from those geoms, as it does for x2.xml.
X2_ROTOR_MASS_KG = 0.25
X2_CORE_MASS_KG = 0.325
X2_MASS_KG = 4 * X2_ROTOR_MASS_KG + X2_CORE_MASS_KG  # 1.325 kg
X2_CORE_ELLIPSOID = ((0.16, 0.04, 0.02), (0.0, 0.0, 0.02))  # (half sizes, position), m
X2_ROTOR_ELLIPSOID = (0.13, 0.13, 0.01)  # rotor disc: radius 0.13 m, half thickness 0.01 m
# Rotor (and thrust site) positions, m, FLU: 1 rear right, 2 rear left, 3 front left, 4 front right.
X2_ROTOR_POS = ((-0.14, -0.18, 0.05), (-0.14, 0.18, 0.05), (0.14, 0.18, 0.08), (0.14, -0.18, 0.08))
# The fuselage collision boxes of x2.xml: (half sizes, position, quaternion).
X2_COLLISION_BOXES = (
    ((0.06, 0.027, 0.02), (0.04, 0.0, 0.02), (1.0, 0.0, 0.0, 0.0)),
    ((0.06, 0.027, 0.02), (0.04, 0.0, 0.06), (1.0, 0.0, 0.0, 0.0)),
    ((0.05, 0.027, 0.02), (-0.07, 0.0, 0.065), (1.0, 0.0, 0.0, 0.0)),
    ((0.023, 0.017, 0.01), (-0.137, 0.008, 0.065), (1.0, 0.0, 0.0, 1.0)),
)
X2_THRUST_MAX_N = 13.0  # motor ctrlrange 0..13 N in x2.xml (thrust-to-weight ~4)
X2_YAW_TORQUE_PER_N = 0.0201  # reaction torque per newton of thrust, N m / N (the motors' gear in x2.xml)
# Spin directions as the sign of each rotor's yaw gear.  x2.xml has (-, +, +, -), which puts both rotors of a
# spin direction on the same side, so yaw torque is a multiple of roll torque and yaw cannot be controlled
# (mujoco_menagerie issue #219, fixed upstream by PR #220).  We use the corrected pattern: diagonal rotors
# (1 & 3, 2 & 4) spin the same way.
X2_YAW_SIGNS = (-1.0, 1.0, -1.0, 1.0)
# What other UAVs' rangefinders see of this one: one box around the rotor tips (x +-0.27, y +-0.31, z 0..0.09 m)
# instead of its nine collision geoms, so ray casting tests one geom per UAV.  Not collidable.
X2_RAY_PROXY = ((0.27, 0.31, 0.045), (0.0, 0.0, 0.045))
# The optional forward camera (scenarios.sim.camera): on the nose, just ahead of the front rotor discs (their tips reach
# x = 0.27 m) so they stay out of the picture, level like the forward rangefinder whose hit it labels.  MuJoCo
# cameras look along their -z with +y up: xyaxes "0 -1 0 0 0 1" puts the image's right on FLU -y and up on +z.
CAMERA_XYAXES = (0.0, -1.0, 0.0, 0.0, 0.0, 1.0)
CAMERA_FOVY_DEG = 60.0  # vertical field of view, a typical small-UAV FPV/inspection camera (e.g. 60-90 deg)

# --- World
# 200 Hz: x2.xml uses 10 ms; halved so the 100 Hz controller gets two physics steps per tick and a fast contact
# (a UAV at 5 m/s into a wall) is resolved over more steps.
PHYSICS_TIMESTEP_S = 0.005
GROUND_MARGIN_M = 50.0  # the ground plane reaches this far beyond the map (rendering only; collision is infinite)
# Contact bits, see the module docstring.
WORLD_CONTYPE, WORLD_CONAFFINITY = 2, 1
UAV_CONTYPE, UAV_CONAFFINITY = 1, 3
# Geom groups: 0 static world, 1 moving obstacles, 2 visual-only UAV parts, 3 UAV collision geoms, 4 UAV ray proxies.
GROUP_WORLD, GROUP_OBSTACLE, GROUP_UAV_VISUAL, GROUP_UAV, GROUP_UAV_RAY = 0, 1, 2, 3, 4
RAY_GEOMGROUP = np.array([1, 1, 0, 0, 1, 0], dtype=np.uint8)  # rangefinders see the world, obstacles, UAV proxies


class GeomKind(IntEnum):
    GROUND = 0
    BUILDING = 1
    OBSTACLE = 2
    UAV = 3


def uav_name(i: int) -> str:
    return f"uav{i}"


def camera_name(i: int) -> str:
    return f"uav{i}_camera"


def _v(values: object) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(values))


def _uav_xml(i: int, home_ned: tuple[float, float], yaw_deg: float, camera: bool = False) -> str:
    name = uav_name(i)
    pos = ned_to_mj((home_ned[0], home_ned[1], 0.0))
    quat = yaw_to_mj_quat(np.radians(yaw_deg))
    lines = [f'    <body name="{name}" pos="{_v(pos)}" quat="{_v(quat)}" childclass="x2">',
             f'      <freejoint name="{name}"/>']
    for k, (size, p, q) in enumerate(X2_COLLISION_BOXES):
        lines.append(f'      <geom name="{name}_box{k}" type="box" size="{_v(size)}" pos="{_v(p)}" quat="{_v(q)}"/>')
    for k, p in enumerate(X2_ROTOR_POS):
        lines.append(f'      <geom name="{name}_rotor{k + 1}" type="ellipsoid" size="{_v(X2_ROTOR_ELLIPSOID)}" '
                     f'pos="{_v(p)}" mass="{X2_ROTOR_MASS_KG}"/>')
    size, p = X2_CORE_ELLIPSOID
    lines.append(f'      <geom name="{name}_core" class="x2_mass" type="ellipsoid" size="{_v(size)}" pos="{_v(p)}" '
                 f'mass="{X2_CORE_MASS_KG}"/>')
    size, p = X2_RAY_PROXY
    lines.append(f'      <geom name="{name}_ray" class="x2_mass" type="box" size="{_v(size)}" pos="{_v(p)}" '
                 f'group="{GROUP_UAV_RAY}"/>')
    for k, p in enumerate(X2_ROTOR_POS):
        lines.append(f'      <site name="{name}_thrust{k + 1}" pos="{_v(p)}"/>')
    lines.append(f'      <site name="{name}_rangefinder" pos="{_v(RANGEFINDER_ORIGIN_FLU)}"/>')
    if camera:
        lines.append(f'      <camera name="{camera_name(i)}" pos="{_v(CAMERA_POS_FLU)}" xyaxes="{_v(CAMERA_XYAXES)}" '
                     f'fovy="{CAMERA_FOVY_DEG:g}"/>')
    lines.append("    </body>")
    return "\n".join(lines)


def _obstacle_xml(k: int, obstacle: DynamicObstacle) -> str:
    length, width, height = obstacle.box_size
    # Along-track length on the body x axis; the simulator turns the body to face its direction of travel.
    half = (length / 2, width / 2, height / 2)
    pos = ned_to_mj(obstacle.path[0])
    shape = "box" if obstacle.kind is ObstacleKind.GROUND_VEHICLE else "ellipsoid"
    rgba = "0.8 0.3 0.2 1" if obstacle.kind is ObstacleKind.GROUND_VEHICLE else "0.9 0.8 0.1 1"
    return (f'    <body name="obstacle{k}" mocap="true" pos="{_v(pos)}">\n'
            f'      <geom name="obstacle{k}" class="obstacle" type="{shape}" size="{_v(half)}" rgba="{rgba}"/>\n'
            f"    </body>")


def build_mjcf(scenario: Scenario, cameras: bool = False) -> str:
    """The MJCF text of the scenario's world (`cameras`: each UAV's forward camera, for scenarios.sim.camera; off,
    MuJoCo does not pose cameras it does not have every step)."""
    m = scenario.map
    centre = ned_to_mj((m.size_x / 2, m.size_y / 2, 0.0))
    half_extent = np.abs(ned_to_mj((m.size_x / 2 + GROUND_MARGIN_M, m.size_y / 2 + GROUND_MARGIN_M, 0.0)))
    world = [f'    <geom name="ground" class="world" type="plane" pos="{_v(centre)}" '
             f'size="{_v(half_extent[:2])} 1" rgba="0.35 0.4 0.35 1"/>']
    for k, b in enumerate(scenario.buildings):
        pos = ned_to_mj((b.x, b.y, -b.height / 2))
        half = np.abs(ned_to_mj((b.size_x / 2, b.size_y / 2, b.height / 2)))
        world.append(f'    <geom name="building{k}" class="world" type="box" pos="{_v(pos)}" size="{_v(half)}" '
                     f'rgba="0.6 0.6 0.65 1"/>')
    obstacles = [_obstacle_xml(k, o) for k, o in enumerate(scenario.dynamic_obstacles)]
    uavs = [_uav_xml(i, h, scenario.swarm.home_yaw_deg, cameras) for i, h in enumerate(scenario.swarm.homes)]
    motors = []
    for i in range(scenario.swarm.size):
        for k, sign in enumerate(X2_YAW_SIGNS):
            motors.append(f'    <motor name="{uav_name(i)}_thrust{k + 1}" site="{uav_name(i)}_thrust{k + 1}" '
                          f'gear="0 0 1 0 0 {sign * X2_YAW_TORQUE_PER_N:.6g}" ctrlrange="0 {X2_THRUST_MAX_N:g}"/>')
    return f"""<mujoco model="{scenario.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_TIMESTEP_S}"/>
  <visual><global offwidth="1280" offheight="720"/></visual>
  <default>
    <default class="world">
      <geom contype="{WORLD_CONTYPE}" conaffinity="{WORLD_CONAFFINITY}" group="{GROUP_WORLD}"/>
    </default>
    <default class="obstacle">
      <geom contype="{WORLD_CONTYPE}" conaffinity="{WORLD_CONAFFINITY}" group="{GROUP_OBSTACLE}"/>
    </default>
    <default class="x2">
      <geom mass="0" contype="{UAV_CONTYPE}" conaffinity="{UAV_CONAFFINITY}" group="{GROUP_UAV}" rgba="0.2 0.2 0.25 1"/>
      <site group="5"/>
      <default class="x2_mass">
        <geom contype="0" conaffinity="0" group="{GROUP_UAV_VISUAL}" rgba="0 0 0 0"/>
      </default>
    </default>
  </default>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 100" dir="0 0 -1"/>
{chr(10).join(world)}
{chr(10).join(obstacles)}
{chr(10).join(uavs)}
  </worldbody>
  <actuator>
{chr(10).join(motors)}
  </actuator>
</mujoco>
"""


@dataclass(frozen=True)
class Airframe:
    """What the autopilot knows of the airframe, read back from the compiled model (NED/FRD, about the CoM)."""

    mass: float  # kg
    inertia: np.ndarray  # (3, 3) inertia tensor about the CoM in FRD axes, kg m^2
    rotor_xy: np.ndarray  # (4, 2) rotor positions relative to the CoM, FRD, m
    yaw_per_newton: np.ndarray  # (4,) FRD yaw (z down) torque per newton of each rotor's thrust, N m / N
    thrust_max: float  # per motor, N

    def allocation(self) -> np.ndarray:
        """The 4x4 matrix from motor thrusts to (collective thrust, roll, pitch, yaw torque) in FRD.

        A thrust f along -z_FRD at (x, y) gives torque r x F = (-y f, x f, 0).
        """
        x, y = self.rotor_xy[:, 0], self.rotor_xy[:, 1]
        return np.stack([np.ones(4), -y, x, self.yaw_per_newton])


@dataclass(frozen=True)
class World:
    """A compiled scenario world and its index arrays."""

    scenario: Scenario
    xml: str
    model: mujoco.MjModel
    n: int
    body_ids: np.ndarray  # (n,) UAV body ids
    qpos_adr: np.ndarray  # (n,) start of each UAV's free joint in qpos (x y z, qw qx qy qz)
    qvel_adr: np.ndarray  # (n,) start in qvel (linear world velocity, angular body velocity)
    actuator_ids: np.ndarray  # (n, 4) motor actuators
    obstacle_mocap_ids: np.ndarray  # (n_obstacles,)
    geom_uav: np.ndarray  # (ngeom,) owning UAV index, or -1
    geom_kind: np.ndarray  # (ngeom,) GeomKind
    airframe: Airframe


def _airframe(model: mujoco.MjModel, body_id: int, actuator_ids: np.ndarray) -> Airframe:
    com = model.body_ipos[body_id]
    # MuJoCo stores the principal moments and the principal axes' orientation; rebuild the full tensor in body
    # axes (the rotors' different heights, 5 and 8 cm, give a product of inertia Ixz ~6 % of Ixx), then FRD.
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.body_iquat[body_id])
    rot = rot.reshape(3, 3)
    inertia_flu = rot @ np.diag(model.body_inertia[body_id]) @ rot.T
    flip = np.diag([1.0, -1.0, -1.0])  # FLU <-> FRD
    inertia_frd = flip @ inertia_flu @ flip
    site_ids = model.actuator_trnid[actuator_ids, 0]
    rotor_frd = flu_to_frd(model.site_pos[site_ids] - com)
    yaw_flu = model.actuator_gear[actuator_ids, 5]
    return Airframe(
        mass=float(model.body_subtreemass[body_id]),
        inertia=inertia_frd,
        rotor_xy=rotor_frd[:, :2].copy(),
        yaw_per_newton=-yaw_flu,  # a torque about z-up is minus that about z-down
        thrust_max=float(model.actuator_ctrlrange[actuator_ids[0], 1]),
    )


def build_world(scenario: Scenario, cameras: bool = False) -> World:
    """Generate, compile and index the scenario's world."""
    xml = build_mjcf(scenario, cameras)
    model = mujoco.MjModel.from_xml_string(xml)
    n = scenario.swarm.size
    obj = mujoco.mjtObj
    body_ids = np.array([mujoco.mj_name2id(model, obj.mjOBJ_BODY, uav_name(i)) for i in range(n)])
    joint_ids = np.array([mujoco.mj_name2id(model, obj.mjOBJ_JOINT, uav_name(i)) for i in range(n)])
    actuator_ids = np.array([[mujoco.mj_name2id(model, obj.mjOBJ_ACTUATOR, f"{uav_name(i)}_thrust{k + 1}")
                              for k in range(4)] for i in range(n)])
    obstacle_bodies = [mujoco.mj_name2id(model, obj.mjOBJ_BODY, f"obstacle{k}")
                       for k in range(len(scenario.dynamic_obstacles))]
    geom_uav = np.full(model.ngeom, -1)
    owner = {int(b): i for i, b in enumerate(body_ids)}
    geom_kind = np.full(model.ngeom, int(GeomKind.BUILDING))
    for g in range(model.ngeom):
        body = int(model.geom_bodyid[g])
        if body in owner:
            geom_uav[g], geom_kind[g] = owner[body], GeomKind.UAV
        elif model.body_mocapid[body] >= 0:
            geom_kind[g] = GeomKind.OBSTACLE
        elif model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            geom_kind[g] = GeomKind.GROUND
    return World(
        scenario=scenario, xml=xml, model=model, n=n, body_ids=body_ids,
        qpos_adr=model.jnt_qposadr[joint_ids].copy(), qvel_adr=model.jnt_dofadr[joint_ids].copy(),
        actuator_ids=actuator_ids,
        obstacle_mocap_ids=np.array([model.body_mocapid[b] for b in obstacle_bodies], dtype=int),
        geom_uav=geom_uav, geom_kind=geom_kind,
        airframe=_airframe(model, int(body_ids[0]), actuator_ids[0]),
    )
