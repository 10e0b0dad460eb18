"""The one place where the project's NED convention meets MuJoCo's z-up world.

The project (scenarios, commands, autopilot, MAVLink) speaks local NED: x north, y east,
z down, body axes forward-right-down (FRD).  MuJoCo's world here is ENU (x east, y north,
z up) with flight-level body axes forward-left-up (FLU), as in MuJoCo Menagerie's Skydio X2.
Both changes of axes are proper rotations (determinant +1), so quaternions convert too.

Every conversion in the simulator goes through this module; nothing else swaps axes.
"""

from __future__ import annotations

import numpy as np

# World: NED <-> ENU swaps the horizontal axes and flips z.  The matrix is its own inverse.
NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Body: FRD <-> FLU flips y and z (a half turn about the forward axis); its own inverse too.
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])


def ned_to_mj(v: np.ndarray) -> np.ndarray:
    """World vector(s) NED -> MuJoCo ENU; works on (..., 3) arrays."""
    v = np.asarray(v, dtype=float)
    return v[..., [1, 0, 2]] * np.array([1.0, 1.0, -1.0])


def mj_to_ned(v: np.ndarray) -> np.ndarray:
    """World vector(s) MuJoCo ENU -> NED; the same swap as `ned_to_mj` (an involution)."""
    return ned_to_mj(v)


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """Body vector(s) FLU (MuJoCo body frame) -> FRD; its own inverse."""
    v = np.asarray(v, dtype=float)
    return v * np.array([1.0, -1.0, -1.0])


frd_to_flu = flu_to_frd


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) as (w, x, y, z) -> rotation matrices (..., 3, 3), vectorised."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    r = np.asarray(r, dtype=float)
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


# NED_TO_ENU @ R @ FRD_TO_FLU written as a row permutation and a sign pattern (cheaper than two matmuls).
_ROT_ROWS = [1, 0, 2]
_ROT_SIGNS = np.array([[1.0, -1.0, -1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, 1.0]])


def mj_rotation_to_ned(rot_mj: np.ndarray) -> np.ndarray:
    """MuJoCo body rotations (..., 3, 3) (FLU -> ENU, as in mjData.xmat) -> rotations FRD -> NED."""
    return rot_mj[..., _ROT_ROWS, :] * _ROT_SIGNS


def mj_attitude_to_ned(quat_mj: np.ndarray) -> np.ndarray:
    """MuJoCo body quaternions (..., 4) (FLU -> ENU) -> rotation matrices (..., 3, 3) FRD -> NED."""
    return mj_rotation_to_ned(quat_to_mat(quat_mj))


def euler_from_mat(r: np.ndarray) -> tuple[float, float, float]:
    """FRD -> NED rotation matrix -> (roll, pitch, yaw) in radians, aerospace ZYX order (yaw from north, east +)."""
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    pitch = float(-np.arcsin(np.clip(r[2, 0], -1.0, 1.0)))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


def yaw_to_mj_quat(yaw_ned: float) -> np.ndarray:
    """A level body yawed `yaw_ned` (radians from north, clockwise seen from above) -> MuJoCo quaternion."""
    # NED yaw psi (clockwise from north) is ENU heading pi/2 - psi (anticlockwise from east).
    a = 0.5 * (np.pi / 2 - yaw_ned)
    return np.array([np.cos(a), 0.0, 0.0, np.sin(a)])


# Where the airframe's sensors sit in its body frame (FLU, metres from the body origin): the onboard node needs them
# (the camera's depth against the rangefinder's range) as much as the simulator's model (scenarios.sim.mjcf) does.
RANGEFINDER_ORIGIN_FLU = (0.0, 0.0, 0.02)  # x2.xml's "imu" site: sensors sit 2 cm above the skids
# The optional forward camera: on the nose, just ahead of the front rotor discs (their tips reach x = 0.27 m), level
# like the forward rangefinder whose hit it labels.
CAMERA_POS_FLU = (0.30, 0.0, 0.02)
