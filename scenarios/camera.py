"""The optional forward camera: an RGB and a segmentation frame per UAV, rendered offscreen by MuJoCo.

Each airframe carries a level forward camera on its nose (scenarios.mjcf: CAMERA_POS_FLU, CAMERA_FOVY_DEG).
`CameraRig` renders every UAV's view at a low resolution: the RGB image a vision model would see, and a
segmentation image whose pixels are `SegClass` labels (what the pixel shows: ground, building, ground vehicle,
aircraft, UAV, or nothing). The simulator publishes both on Zenoh (scenarios.camera_publisher); the UAV node
uses the segmentation to label what its forward rangefinder hit (uav_node.camera_feed).

Rendering needs an OpenGL context without a display: MUJOCO_GL=egl (or osmesa) in the environment *before*
mujoco is first imported (MuJoCo picks its GL backend at import; `use_headless_gl()`), and the system's EGL/Mesa
libraries (Debian: libegl1 libgl1 libegl-mesa0). `rendering_unavailable()` says why it cannot run here.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

DEFAULT_GL_BACKEND = "egl"  # headless; osmesa is the software fallback (MuJoCo's documented MUJOCO_GL values)


def use_headless_gl() -> None:
    """Pick the headless GL backend unless the user chose one; effective only before mujoco's first import."""
    os.environ.setdefault("MUJOCO_GL", DEFAULT_GL_BACKEND)


if "mujoco" not in sys.modules:
    use_headless_gl()

import mujoco  # noqa: E402 - after choosing the GL backend

from scenarios.mjcf import GROUP_UAV, GeomKind, World, camera_name  # noqa: E402
from scenarios.scenario import ObstacleKind  # noqa: E402

CAMERA_WIDTH, CAMERA_HEIGHT = 96, 72  # 4:3; at 2 Hz x 16 UAVs ~0.9 MB/s of frames, small enough for loopback Zenoh
MAX_CAMERA_PIXELS = 640 * 480  # the largest frame the wire format accepts (VGA)
CENTRE_PATCH_FRACTION = 0.1  # the central patch that must agree with the centre pixel: 10 x 8 pixels at 96 x 72


class SegClass(IntEnum):
    """What a segmentation pixel shows (uint8 on the wire)."""

    NONE = 0  # sky: no geom
    GROUND = 1
    BUILDING = 2
    GROUND_VEHICLE = 3
    AIRCRAFT = 4
    UAV = 5


SEG_CLASS_COUNT = len(SegClass)


@dataclass(frozen=True)
class CameraFrame:
    """One UAV's view at one simulated instant."""

    uav: int
    t_sim: float  # simulated seconds
    rgb: np.ndarray  # (height, width, 3) uint8
    seg: np.ndarray  # (height, width) uint8 SegClass values
    centre_depth_m: float = float("inf")  # depth of the centre pixel (along the optical axis); inf: nothing

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])


def rendering_unavailable() -> str | None:
    """None when an offscreen MuJoCo context can be made here, else the reason (for messages and test skips)."""
    try:
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom type='sphere' size='1'/></worldbody>"
                                               "</mujoco>")
        with mujoco.Renderer(model, 8, 8) as renderer:
            renderer.update_scene(mujoco.MjData(model))
            renderer.render()
    except Exception as exc:  # noqa: BLE001 - any failure to make a GL context means "not here"
        return (f"offscreen rendering unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): "
                f"{type(exc).__name__}: {str(exc)[:200]}")
    return None


def geom_classes(world: World) -> np.ndarray:
    """(ngeom,) SegClass of every geom of the world: the static map, each moving obstacle by its kind, the UAVs."""
    model = world.model
    out = np.full(model.ngeom, int(SegClass.BUILDING), dtype=np.uint8)
    kinds = [o.kind for o in world.scenario.dynamic_obstacles]
    for g in range(model.ngeom):
        kind = GeomKind(int(world.geom_kind[g]))
        if kind is GeomKind.GROUND:
            out[g] = SegClass.GROUND
        elif kind is GeomKind.UAV:
            out[g] = SegClass.UAV
        elif kind is GeomKind.OBSTACLE:
            k = int(model.body_mocapid[model.geom_bodyid[g]])
            out[g] = SegClass.GROUND_VEHICLE if kinds[k] is ObstacleKind.GROUND_VEHICLE else SegClass.AIRCRAFT
    return out


class CameraRig:
    """Renders the UAVs' forward cameras of one simulation (call from the thread that made it: GL contexts are
    per thread)."""

    def __init__(self, world: World, width: int = CAMERA_WIDTH, height: int = CAMERA_HEIGHT) -> None:
        if width * height > MAX_CAMERA_PIXELS or width < 1 or height < 1:
            raise ValueError(f"camera frame {width}x{height} outside 1..{MAX_CAMERA_PIXELS} pixels")
        self.world = world
        self._cameras = [mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_CAMERA, camera_name(i))
                         for i in range(world.n)]
        if min(self._cameras, default=0) < 0:
            raise ValueError("the world has no forward camera per UAV (build it with cameras=True)")
        # Segmentation pixels are (object id, object type); -1 is background.  Index ngeom stands for "no geom".
        self._classes = np.append(geom_classes(world), np.uint8(SegClass.NONE))
        # The UAVs' solid parts are in geom group GROUP_UAV, which MuJoCo does not draw by default: without it
        # another UAV ahead would be invisible (its visual-only core is transparent).
        self._option = mujoco.MjvOption()
        self._option.geomgroup[GROUP_UAV] = 1
        self._rgb = self._seg = None
        try:
            self._rgb = mujoco.Renderer(world.model, height, width)
            self._seg = mujoco.Renderer(world.model, height, width)
        except Exception:
            self.close()
            raise
        self._seg.enable_segmentation_rendering()
        for renderer in (self._rgb, self._seg):  # software GL (Mesa llvmpipe): shadows and reflections cost ~10x
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX):
                renderer.scene.flags[flag] = 0
        self._geomid = np.zeros(1, dtype=np.int32)

    def frame(self, data: mujoco.MjData, uav: int, t_sim: float) -> CameraFrame:
        """UAV `uav`'s view in `data` (positions as of the last mj_forward/mj_step)."""
        cam = self._cameras[uav]
        self._rgb.update_scene(data, camera=cam, scene_option=self._option)
        rgb = self._rgb.render().copy()
        self._seg.update_scene(data, camera=cam, scene_option=self._option)
        ids = self._seg.render()
        geom = np.where(ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0], -1)
        geom = np.where(geom < 0, len(self._classes) - 1, geom)
        return CameraFrame(uav, float(t_sim), rgb, self._classes[geom], self._centre_depth(data, uav, cam))

    def _centre_depth(self, data: mujoco.MjData, uav: int, cam: int) -> float:
        """The centre pixel's depth, ray-cast along the optical axis (what a depth image's centre would hold)."""
        axis = -data.cam_xmat[cam].reshape(3, 3)[:, 2]  # MuJoCo cameras look along their -z
        group = np.array([1, 1, 0, 1, 0, 0], dtype=np.uint8)  # world, obstacles, UAV solids: what is drawn
        d = mujoco.mj_ray(self.world.model, data, data.cam_xpos[cam], axis, group, 1,
                          int(self.world.body_ids[uav]), self._geomid)
        return float(d) if d >= 0 else float("inf")

    def close(self) -> None:
        for renderer in (self._rgb, self._seg):
            if renderer is not None:
                renderer.close()
        self._rgb = self._seg = None


def centre_class(seg: np.ndarray, fraction: float = CENTRE_PATCH_FRACTION) -> SegClass:
    """What the middle of a segmentation frame shows (the forward rangefinder's ray is the optical axis): the class
    of the centre pixel when the central patch (`fraction` of each side) agrees with it by majority, else NONE (an
    edge between two objects, or sky)."""
    h, w = seg.shape
    dh, dw = max(1, round(h * fraction / 2)), max(1, round(w * fraction / 2))
    patch = seg[h // 2 - dh:h // 2 + dh, w // 2 - dw:w // 2 + dw].ravel()
    counts = np.bincount(patch, minlength=SEG_CLASS_COUNT)[:SEG_CLASS_COUNT]
    centre = int(seg[h // 2, w // 2])
    return SegClass(centre) if 2 * counts[centre] > patch.size else SegClass.NONE
