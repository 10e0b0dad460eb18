"""The optional forward camera: an RGB and a segmentation frame per UAV, rendered offscreen by MuJoCo.

Each airframe carries a level forward camera on its nose (scenarios.sim.mjcf: CAMERA_POS_FLU, CAMERA_FOVY_DEG).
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

import numpy as np

DEFAULT_GL_BACKEND = "egl"  # headless; osmesa is the software fallback (MuJoCo's documented MUJOCO_GL values)


def use_headless_gl() -> None:
    """Pick the headless GL backend unless the user chose one; effective only before mujoco's first import."""
    os.environ.setdefault("MUJOCO_GL", DEFAULT_GL_BACKEND)


if "mujoco" not in sys.modules:
    use_headless_gl()

import mujoco  # noqa: E402 - after choosing the GL backend

from scenarios.sim.mjcf import GROUP_UAV, GeomKind, World, camera_name  # noqa: E402
from uav_node.links.camera_link import (  # noqa: E402
    DEFAULT_CAMERA_HZ,
    MAX_CAMERA_HZ,
    MAX_CAMERA_PIXELS,
    CameraFrame,
    SegClass,
    camera_key,
    encode_frame,
    link_config,
)
from uav_node.world.scenario import ObstacleKind  # noqa: E402

CAMERA_WIDTH, CAMERA_HEIGHT = 96, 72  # 4:3; at 2 Hz x 16 UAVs ~0.9 MB/s of frames, small enough for loopback Zenoh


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


class CameraPublisher:
    """The simulator's side: renders each UAV's camera at `hz` simulated frames per second and publishes it.

    Call `maybe_publish(sim)` from the simulation thread (the GL context lives there) after each tick.  It renders
    at most one UAV per call, the UAVs' frame times staggered over the period, so a tick never stalls for the
    whole swarm's renders (16 x ~12 ms would hold MAVLink servicing for ~0.2 s); the rate a swarm can get is
    therefore at most one frame per tick in all.
    """

    def __init__(self, sim, listen: str, hz: float = DEFAULT_CAMERA_HZ, width: int | None = None,
                 height: int | None = None) -> None:
        import zenoh

        if not 0 < hz <= MAX_CAMERA_HZ:
            raise ValueError(f"camera rate must be within (0, {MAX_CAMERA_HZ}] frames per second")
        self.period_s = 1.0 / hz
        self._due = [i * self.period_s / sim.n for i in range(sim.n)]
        self.rig = CameraRig(sim.world, width or CAMERA_WIDTH, height or CAMERA_HEIGHT)
        try:
            self.session = zenoh.open(link_config(listen=listen))
            self._pubs = [self.session.declare_publisher(camera_key(i)) for i in range(sim.n)]
        except Exception:
            self.rig.close()
            raise
        self.frames = 0

    def maybe_publish(self, sim) -> None:
        i = min(range(len(self._due)), key=self._due.__getitem__)
        if sim.time + 1e-9 < self._due[i]:
            return
        self._due[i] = max(self._due[i] + self.period_s, sim.time)
        self._pubs[i].put(encode_frame(self.rig.frame(sim.data, i, sim.time)))
        self.frames += 1

    def close(self) -> None:
        try:
            self.rig.close()
        finally:
            self.session.close()
