"""A formation body's leg flown in time (uav_node.tracking) keeps the members in their slots.

Two UAVs of the real MuJoCo simulator, each driven over real signed MAVLink by its own
`MavlinkClient` and node `Executor`, fly the same rounded path (the second translated by its
slot offset), as the guard plans a formation reroute.  The second member's executor is ticked
at half the first one's rate, as a node starved of CPU beside the MPC parties is: flown
waypoint by waypoint it falls behind at every vertex; flown in time it stays in its slot.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from protocol.pki.mavlink_keys import create_mavlink_keys
from scenarios.sim.mavlink_vehicle import MavlinkSwarm
from scenarios.sim.swarm_sim import SwarmSim
from uav_node import tracking
from uav_node.executor import Executor
from uav_node.guard import Action, Plan, Waypoint
from uav_node.language import commands as c
from uav_node.links.mavlink_client import MavlinkClient
from uav_node.mission import VehicleSnapshot
from uav_node.world.scenario import parse_scenario

RATE = 2.0  # simulated seconds per wall second
ALT = 10.0
OFFSET = np.array([0.0, 6.0])  # the second member's slot, east of the first
HOMES = [[20.0, 20.0], [20.0, 26.0]]
SPEED = 5.0
SCENARIO = {"name": "tracking-test", "buildings": [], "swarm": {"size": 2, "homes": HOMES},
            "mission": {"rtl_altitude": ALT}}
TICK_HZ = (10.0, 5.0)  # executor ticks per simulated second: the node's own rate, and a starved node's


def rounded_path(start: np.ndarray) -> np.ndarray:
    """North 8 m, a 90-degree turn of radius 5 m to the west in 15-degree steps, west 8 m, a turn back north, north
    8 m: the rounded corners of a reroute round a zone, as (k, 2) points after `start`."""
    pts = [start + [8.0, 0.0]]
    centre = pts[-1] + [0.0, -5.0]
    for deg in range(15, 91, 15):  # heading north, turning towards the west (negative y)
        a = math.radians(deg)
        pts.append(centre + 5.0 * np.array([math.sin(a), math.cos(a)]))
    pts.append(pts[-1] + [0.0, -8.0])
    centre = pts[-1] + [5.0, 0.0]
    for deg in range(15, 91, 15):  # heading west, turning back north
        a = math.radians(deg)
        pts.append(centre + 5.0 * np.array([-math.cos(a), -math.sin(a)]))
    pts.append(pts[-1] + [8.0, 0.0])
    return np.array(pts)


def _plan(points2: np.ndarray, formation_body: bool) -> Plan:
    wps = tuple(Waypoint(float(x), float(y), -ALT, SPEED) for x, y in points2)
    cmd = c.Reroute(zone="NFZ-1", x=float(points2[-1][0]), y=float(points2[-1][1]), z=-ALT)
    return Plan(cmd, Action.GOTO, wps, speed_ms=SPEED, formation_body=formation_body)


def _fly(tmp_path, formation_body: bool) -> tuple[list[float], list[Executor]]:
    keys = tmp_path / "keys"
    create_mavlink_keys(keys, 2)
    sim = SwarmSim(parse_scenario(SCENARIO), seed=0)
    swarm = MavlinkSwarm(sim, base_port=0, key_dir=keys)
    clients = [MavlinkClient.from_key_dir(swarm.addresses[k], keys, k, heartbeat_hz=RATE) for k in range(2)]
    errors: list[float] = []
    executors: list[Executor] = []
    failures: list[BaseException] = []
    start_line = threading.Barrier(2)

    def snapshot(client):
        tel = client.telemetry()
        return None if tel.position is None else VehicleSnapshot.from_telemetry(tel, tel.time_boot_ms / 1000.0)

    def member(k: int) -> None:
        try:
            cl = clients[k]
            cl.wait_for(lambda t: t.position is not None and t.last_heartbeat is not None, 10)
            assert cl.arm().name == "ACCEPTED" and cl.takeoff(ALT).name == "ACCEPTED"
            cl.wait_for(lambda t: t.altitude > ALT - 0.3 and t.mode == "AUTO.LOITER", 30, "take-off")
            ex = Executor(cl, lambda: 0.0, lambda: snapshot(cl), index=k)
            executors.append(ex)
            home0 = np.array(HOMES[0])
            path = rounded_path(home0) + (OFFSET if k == 1 else 0.0)
            start_line.wait(timeout=30)
            ex.execute(_plan(path, formation_body), "reroute", 1, snapshot(cl))
            assert not ex.active.failed, ex.active.results
            period = 1.0 / (TICK_HZ[k] * RATE)
            deadline = time.monotonic() + 60.0 / RATE
            while not ex.active.complete and time.monotonic() < deadline and ex.active.failed is None:
                time.sleep(period)
                ex.tick()
        except BaseException as exc:  # noqa: BLE001 (reported by the test thread)
            failures.append(exc)

    for cl in clients:
        cl.start()
    threads = [threading.Thread(target=member, args=(k,), daemon=True) for k in range(2)]
    for t in threads:
        t.start()

    def watch(s: SwarmSim) -> None:
        swarm.service()
        if len(executors) == 2 and all(e.active is not None and e.active.stage == "legs" for e in executors):
            a, b = (np.asarray(s.drone(k).state().position[:2]) for k in range(2))
            errors.append(float(np.linalg.norm(b - a - OFFSET)))

    try:
        deadline = time.monotonic() + 90.0
        while any(t.is_alive() for t in threads) and time.monotonic() < deadline:
            sim.run(0.25, realtime=True, rate=RATE, on_tick=watch, tick_s=0.02)
    finally:
        for cl in clients:
            cl.close()
        swarm.close()
    assert not failures, failures
    return errors, executors


def test_a_formation_reroute_flown_in_time_keeps_the_slots_whatever_each_node_s_tick_rate(tmp_path):
    errors, executors = _fly(tmp_path, formation_body=True)
    assert len(executors) == 2 and all(e.active.complete and e.active.failed is None for e in executors)
    assert all(e.active.track is not None for e in executors)  # flown in time, not waypoint by waypoint
    assert len(errors) > 100
    # On the path they stay within a metre of the slot (0.3-0.7 m here; flown waypoint by waypoint, the same
    # flight drifted 2.0-3.2 m from it and took 1.8 times as long).
    assert max(errors) < 1.0, f"max slot error {max(errors):.2f} m"


def test_the_track_leads_its_reference_and_never_runs_far_ahead_of_the_vehicle():
    start = np.array([0.0, 0.0, -10.0])
    path = np.column_stack([rounded_path(start[:2]), np.full(len(rounded_path(start[:2])), -10.0)])
    assert tracking.trackable(start, path) and not tracking.trackable(start, path + [0.0, 0.0, -3.0])
    tr = tracking.PathTrack.start(start, path, t=100.0)
    for k in range(1, 41):  # 4 s at 10 Hz: from rest at ACCELERATION_MS2 up to SPEED, then at SPEED
        tr.advance(100.0 + 0.1 * k, SPEED)
    ramp = SPEED / tracking.ACCELERATION_MS2
    assert tr.v_ref == SPEED and tr.s_ref == pytest.approx(0.5 * SPEED * ramp + SPEED * (4.0 - ramp), abs=0.05)
    # The vehicle kept up: the setpoint is the reference plus the controller's lead and half a tick's way.
    point, _, at_end = tr.setpoint(tr.point_at(tr.s_ref)[0])
    expected, _ = tr.point_at(tr.s_ref + SPEED * (1 / tracking.POSITION_GAIN_PER_S + 0.5 * 0.1))
    assert np.allclose(point, expected, atol=1e-6) and not at_end
    # The vehicle stopped at the start (gave way) and its node stalled for 10 s: the setpoint stays
    # MAX_AHEAD_M + the lead (with at most MAX_TICK_GAP_S of it) ahead of the vehicle, not 50 m along the path.
    tr2 = tracking.PathTrack.start(start, path, t=0.0)
    tr2.advance(10.0, SPEED)
    point, _, _ = tr2.setpoint(start)
    lead = SPEED * (1 / tracking.POSITION_GAIN_PER_S + 0.5 * tracking.MAX_TICK_GAP_S)
    assert np.allclose(point, tr2.point_at(tracking.MAX_AHEAD_M + lead)[0])
    # The reference never passes the end; there the setpoint is the last waypoint.
    tr.advance(1e4, SPEED)
    for s in np.arange(tr.s_own, tr.length, 1.0):  # the vehicle flies on along the path
        tr.setpoint(tr.point_at(s)[0])
    point, index, at_end = tr.setpoint(path[-1])
    assert tr.s_ref == pytest.approx(tr.length) and at_end and np.allclose(point, path[-1])
    assert index == len(path) - 1
