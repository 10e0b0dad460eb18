"""The optional forward camera: MuJoCo renders each UAV's RGB + segmentation view, the simulator publishes it on
Zenoh, and the node labels what its forward rangefinder hit from the view (scenarios.sim.camera, camera_link,
uav_node.camera_feed).  Real renders (headless EGL), real Zenoh sessions and a real swarm-sim process."""

from __future__ import annotations

import math
import os
import subprocess
import time
from dataclasses import replace
from types import MappingProxyType

import mujoco
import numpy as np
import pytest

from protocol.bench.processes import free_addresses
from scenarios.demo.run import script
from scenarios.sim.camera import CAMERA_HEIGHT, CAMERA_WIDTH, CameraRig, rendering_unavailable
from scenarios.sim.mjcf import camera_name
from scenarios.sim.swarm_sim import SwarmSim
from uav_node.language import commands as c
from uav_node.language.mission_state import ObstacleKind as HitKind
from uav_node.links.camera_link import (
    HEADER_BYTES,
    MAX_UAVS,
    CameraFrame,
    CameraFrameError,
    SegClass,
    camera_key,
    centre_class,
    decode_frame,
    encode_frame,
    link_config,
)
from uav_node.world.frames import ned_to_mj
from uav_node.world.scenario import ObstacleKind

NO_GL = rendering_unavailable()
needs_gl = pytest.mark.skipif(NO_GL is not None, reason=NO_GL or "")
CAMERA_TEST_ALTITUDE_M = 5.0  # UAV 0 hovers this high in the render tests (below urban-4's mast M1, 28 m)
AHEAD_M = 4.0  # the obstacle's centre ahead of the camera in the render tests (urban-4's mast M1 is 6.5 m ahead)


def _put_obstacle_ahead(sim: SwarmSim, k: int, uav: int, ahead_m: float) -> None:
    """Move moving obstacle k's centre to `ahead_m` in front of UAV `uav`'s camera, at the camera's height (the UAV
    is on its pad facing its home yaw)."""
    mujoco.mj_forward(sim.model, sim.data)
    cam = sim.data.cam_xpos[sim.model.camera(camera_name(uav)).id]
    yaw = math.radians(sim.scenario.swarm.home_yaw_deg)
    ahead = ned_to_mj((ahead_m * math.cos(yaw), ahead_m * math.sin(yaw), 0.0))
    sim.data.mocap_pos[sim.world.obstacle_mocap_ids[k]] = cam + ahead
    mujoco.mj_forward(sim.model, sim.data)


def _lift(sim: SwarmSim, uav: int, altitude_m: float = CAMERA_TEST_ALTITUDE_M) -> None:
    """Put UAV `uav` `altitude_m` above its pad (on the pad the camera is 4 cm up and the ground's edge, right on
    the horizon, crosses the image centre)."""
    adr = sim.world.qpos_adr[uav]
    sim.data.qpos[adr + 2] += altitude_m
    mujoco.mj_forward(sim.model, sim.data)


def _kinds(sim: SwarmSim) -> dict[ObstacleKind, int]:
    return {o.kind: k for k, o in reversed(list(enumerate(sim.scenario.dynamic_obstacles)))}


@needs_gl
def test_the_forward_camera_sees_and_labels_what_is_in_front_of_the_uav():
    sim = SwarmSim("urban-4", cameras=True)
    rig = CameraRig(sim.world)
    try:
        kinds = _kinds(sim)
        car, aircraft = kinds[ObstacleKind.GROUND_VEHICLE], kinds[ObstacleKind.CROSSING_AIRCRAFT]
        _lift(sim, 0)
        before = rig.frame(sim.data, 0, sim.time)
        assert before.rgb.shape == (CAMERA_HEIGHT, CAMERA_WIDTH, 3) and before.seg.shape == (CAMERA_HEIGHT,
                                                                                             CAMERA_WIDTH)
        assert centre_class(before.seg) not in (SegClass.GROUND_VEHICLE, SegClass.AIRCRAFT)

        _put_obstacle_ahead(sim, car, 0, AHEAD_M)
        seen = rig.frame(sim.data, 0, sim.time)
        assert centre_class(seen.seg) is SegClass.GROUND_VEHICLE
        h, w = seen.seg.shape
        r, g, b = seen.rgb[h // 2, w // 2].astype(int)
        assert r > g and r > b  # the car is red (scenarios.sim.mjcf), so the RGB image shows it where the labels do

        assert AHEAD_M - 2.5 < seen.centre_depth_m < AHEAD_M  # the car's near side, along the optical axis

        _put_obstacle_ahead(sim, car, 0, 500.0)  # gone
        _put_obstacle_ahead(sim, aircraft, 0, AHEAD_M)
        assert centre_class(rig.frame(sim.data, 0, sim.time).seg) is SegClass.AIRCRAFT

        _put_obstacle_ahead(sim, aircraft, 0, 500.0)
        cam = sim.data.cam_xpos[sim.model.camera(camera_name(0)).id]
        yaw = math.radians(sim.scenario.swarm.home_yaw_deg)
        adr = sim.world.qpos_adr[1]  # another UAV of the swarm hovering 3 m in front of UAV 0's camera
        sim.data.qpos[adr:adr + 3] = cam + ned_to_mj((3.0 * math.cos(yaw), 3.0 * math.sin(yaw), 0.0)) - [0, 0, 0.045]
        mujoco.mj_forward(sim.model, sim.data)
        other = rig.frame(sim.data, 0, sim.time)
        h, w = other.seg.shape  # drawn (a thin airframe: a few pixels high), on the optical axis
        assert (other.seg[h // 2 - 4:h // 2 + 4, w // 2 - 5:w // 2 + 5] == SegClass.UAV).sum() >= 4
        assert 2.5 < other.centre_depth_m < 3.0
    finally:
        rig.close()


def test_a_world_built_without_cameras_has_none_to_render():
    with pytest.raises(ValueError, match="cameras=True"):
        CameraRig(SwarmSim("urban-2").world)


def _frame(uav: int = 1, t: float = 3.5, w: int = 6, h: int = 4) -> CameraFrame:
    rng = np.random.default_rng(uav)
    return CameraFrame(uav, t, rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                       rng.integers(0, len(SegClass), (h, w), dtype=np.uint8))


def _header(f: CameraFrame, **fields) -> bytes:
    """f's encoding with header fields replaced (magic, version, reserved, uav, width, height, t_sim, depth)."""
    import struct

    names = ("magic", "version", "reserved", "uav", "width", "height", "t_sim", "depth")
    wire = encode_frame(f)
    values = dict(zip(names, struct.unpack_from("<4sBBHHHdd", wire), strict=True))
    values.update(fields)
    return struct.pack("<4sBBHHHdd", *(values[n] for n in names)) + wire[HEADER_BYTES:]


def test_frames_round_trip_and_malformed_ones_are_refused():
    f = _frame()
    got = decode_frame(encode_frame(f), 1)
    assert got.uav == 1 and got.t_sim == f.t_sim and got.centre_depth_m == f.centre_depth_m
    assert np.array_equal(got.rgb, f.rgb) and np.array_equal(got.seg, f.seg)
    wire = encode_frame(f)
    bad = [
        (wire[:10], "shorter than the header"),
        (_header(f, magic=b"XXXX"), "not a camera frame"),
        (_header(f, version=2), "not a camera frame"),
        (_header(f, reserved=1), "not a camera frame"),
        (_header(f, uav=2), "uav-2 on uav-1"),
        (_header(f, width=0), "outside 1"),
        (_header(f, width=60000, height=60000), "outside 1"),
        (wire[:-1], "needs"),
        (wire + b"\0", "needs"),
        (wire[:-1] + bytes([200]), "labels outside"),
        (_header(f, t_sim=float("nan")), "finite simulated time"),
        (_header(f, t_sim=float("inf")), "finite simulated time"),
        (_header(f, t_sim=-1.0), "finite simulated time"),
        (_header(f, depth=-1.0), "centre depth"),
        (_header(f, depth=float("nan")), "centre depth"),
    ]
    for payload, message in bad:
        with pytest.raises(CameraFrameError, match=message):
            decode_frame(payload, 1)
    many = replace(f, uav=MAX_UAVS)
    with pytest.raises(CameraFrameError, match=f"uav-{MAX_UAVS}"):
        decode_frame(encode_frame(many), MAX_UAVS)
    assert decode_frame(_header(f, depth=float("inf")), 1).centre_depth_m == float("inf")  # nothing on the axis


def test_the_camera_labels_the_hit_only_when_it_sees_one_mover_where_the_rangefinder_measured():
    from uav_node.camera_feed import CAMERA_AHEAD_OF_RANGEFINDER_M, DEPTH_MATCH_M, label_front_hit
    from uav_node.captioner import RangeHit
    from uav_node.language.mission_state import ObstacleKind as Kind

    seg = np.full((8, 10), int(SegClass.BUILDING), dtype=np.uint8)
    seg[2:6, 3:7] = SegClass.GROUND_VEHICLE
    car = CameraFrame(0, 1.0, np.zeros((8, 10, 3), np.uint8), seg, 5.0)
    at = 5.0 + CAMERA_AHEAD_OF_RANGEFINDER_M
    assert label_front_hit({"front": RangeHit(at)}, car)["front"].kind is Kind.GROUND_VEHICLE
    assert label_front_hit({"front": RangeHit(at + DEPTH_MATCH_M + 0.1)}, car)["front"].kind is None  # not it
    assert label_front_hit({"front": RangeHit(at)}, None)["front"].kind is None
    building = {"front": RangeHit(at, Kind.BUILDING, 20.0)}
    assert label_front_hit(building, car) == building  # the map's word stands
    edge = seg.copy()
    edge[4, 3:5] = SegClass.AIRCRAFT  # the centre pixel shows another object than the patch round it
    edge[4, 5] = SegClass.AIRCRAFT
    assert centre_class(edge) is SegClass.NONE
    assert label_front_hit({"front": RangeHit(at)}, replace(car, seg=edge))["front"].kind is None


def _free_tcp_address() -> str:
    return free_addresses(1)[0]


def _wait(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


@needs_gl
def test_swarm_sim_publishes_each_uav_its_own_frames(tmp_path):
    from uav_node.camera_feed import CameraFeed

    address = _free_tcp_address()
    sim = subprocess.Popen([script("swarm-sim"), "run", "--scenario", "urban-2", "--idle", "--insecure-mavlink",
                            "--base-port", "0", "--duration", "60", "--quiet", "--camera-listen", address,
                            "--camera-hz", "4"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           env=dict(os.environ, OMP_NUM_THREADS="1"))
    feed = None
    try:
        feed = CameraFeed(address, 1)
        assert _wait(lambda: feed.received >= 3, 60.0), "no camera frames from swarm-sim"
        first = feed.latest()
        assert first is not None and first.uav == 1 and first.rgb.shape == (CAMERA_HEIGHT, CAMERA_WIDTH, 3)
        assert feed.rejected == 0
        assert _wait(lambda: feed.latest() is not None and feed.latest().t_sim > first.t_sim, 10.0)
        assert _wait(lambda: feed.received >= 6, 30.0)
        assert feed.rejected == 0  # uav-0's frames, published beside these, never reach uav-1's feed
    finally:
        if feed is not None:
            feed.close()
        sim.terminate()
        out, _ = sim.communicate(timeout=30)
    assert "camera: 2 forward cameras at 4 Hz" in out
    assert "camera: published" in out


def test_a_feed_refuses_and_counts_malformed_frames_and_other_uavs_frames_and_keeps_the_good_one():
    import zenoh

    from uav_node.camera_feed import CameraFeed

    address = _free_tcp_address()
    publisher = zenoh.open(link_config(listen=address))
    feed = CameraFeed(address, 1)
    try:
        pub = publisher.declare_publisher(camera_key(1))
        good = _frame(uav=1, t=2.0)
        assert _wait(lambda: (pub.put(encode_frame(good)), feed.received > 0)[1], 15.0)
        pub.put(b"not a frame")
        pub.put(encode_frame(_frame(uav=0, t=1e6)))
        assert _wait(lambda: feed.rejected >= 2, 10.0)
        assert "uav-0 on uav-1" in (feed.last_error or "")
        kept = feed.latest()
        assert kept is not None and kept.t_sim == good.t_sim and np.array_equal(kept.seg, good.seg)
        assert feed.latest(now_t=2.0 + 5.0) is None  # too old against the vehicle's clock
        restarted = _frame(uav=1, t=0.0)  # a restarted simulator's clock starts again: its frames are taken
        assert _wait(lambda: (pub.put(encode_frame(restarted)), feed.latest() is not None
                              and feed.latest().t_sim == 0.0)[1], 10.0)
    finally:
        feed.close()
        publisher.close()


@needs_gl
def test_the_node_takes_the_kind_of_an_unknown_hit_ahead_from_its_camera(tmp_path):
    """Without the camera an unidentified hit ahead is taken for a crossing aircraft (20 m detour); the camera
    shows a car there, so the caption says ground vehicle and the expert asks for the car's 5 m."""
    import zenoh

    from tests.uav_node.test_node import ALT, EN_ROUTE_START, WAYPOINT, _node_en_route
    from uav_node.camera_feed import CAMERA_AHEAD_OF_RANGEFINDER_M, CameraFeed

    sim = SwarmSim("urban-4", cameras=True)
    rig = CameraRig(sim.world)
    try:
        _lift(sim, 0)
        _put_obstacle_ahead(sim, _kinds(sim)[ObstacleKind.GROUND_VEHICLE], 0, AHEAD_M)
        view = rig.frame(sim.data, 0, 4.0)
    finally:
        rig.close()
    assert centre_class(view.seg) is SegClass.GROUND_VEHICLE

    start = np.array(EN_ROUTE_START)
    node = _node_en_route(tmp_path)
    yaw = math.atan2(WAYPOINT[1] - start[1], WAYPOINT[0] - start[0])
    node.client.fly((*start, -ALT), 4000)
    measured = view.centre_depth_m + CAMERA_AHEAD_OF_RANGEFINDER_M  # the rangefinder sees the same car
    node.client.tel = replace(node.client.tel, attitude=(0.0, 0.0, yaw),
                              distances=MappingProxyType({0: measured}))
    v = node.snapshot()
    node.mission.update(v, {})  # en route to the waypoint: the hit is on the path ahead

    rec: dict = {}
    plain = node._observation(v, {}, rec)
    assert plain.obstacles["front"].kind is None and "camera" not in rec
    from uav_node.captioner import observation_state
    from uav_node.language.expert import decide

    assert "20 m clearance" in c.render(decide(observation_state(plain)).command)

    address = _free_tcp_address()
    publisher = zenoh.open(link_config(listen=address))
    node.camera = CameraFeed(address, 0)
    try:
        pub = publisher.declare_publisher(camera_key(0))
        assert _wait(lambda: (pub.put(encode_frame(view)), node.camera.received > 0)[1], 15.0)
        obs = node._observation(v, {}, rec)
    finally:
        node.camera.close()
        publisher.close()
    assert rec["camera"] == {"t_sim": 4.0, "centre": "ground_vehicle", "centre_depth_m": round(view.centre_depth_m, 2)}
    assert obs.obstacles["front"].kind is HitKind.GROUND_VEHICLE
    seen, unseen = node.captioner.caption(obs), node.captioner.caption(plain)
    assert "vehicle" in seen and "vehicle" not in unseen, (seen, unseen)
    assert "5 m clearance" in c.render(decide(observation_state(obs)).command)
