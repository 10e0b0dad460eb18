"""The swarm simulator against the real MuJoCo model: scenarios, control, sensors, battery, failsafe.

Most tests build a small scenario (one 10 x 10 x 30 m building, one or two UAVs) so they run
fast; the shipped urban-N scenarios are validated and compiled separately.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from scenarios.sim.autopilot import FAILSAFE_HOLD_S, LINK_LOSS_TIMEOUT_S, Ack, Gains, Mode
from scenarios.sim.battery import AVIONICS_POWER_W, Batteries, rotor_power_w
from scenarios.sim.demo_flight import DemoFlight
from scenarios.sim.mjcf import X2_MASS_KG, build_world
from scenarios.sim.obstacles import PathFollower
from scenarios.sim.swarm_sim import SwarmSim
from uav_node.world.frames import mj_to_ned, ned_to_mj
from uav_node.world.scenario import ScenarioError, available_scenarios, load_scenario, parse_scenario

HOME = (20.0, 20.0)
# A building north of HOME: x 45..55, y 15..25, 30 m tall.  Its south face is 25 m north of HOME.
BUILDING = {"name": "tower", "x": 50.0, "y": 20.0, "size_x": 10.0, "size_y": 10.0, "height": 30.0}
SOUTH_FACE_X = 45.0


def make_sim(n: int = 1, homes: list | None = None, *, wind: dict | None = None, failsafe: bool = False,
             seed: int = 0, gains: Gains | None = None, obstacles: list | None = None,
             rtl_altitude: float = 15.0) -> SwarmSim:
    data = {
        "name": "test",
        "buildings": [BUILDING],
        "swarm": {"size": n, "homes": homes or [list(HOME)]},
        "mission": {"rtl_altitude": rtl_altitude},
    }
    if wind is not None:
        data["wind"] = wind
    if obstacles is not None:
        data["dynamic_obstacles"] = obstacles
    return SwarmSim(parse_scenario(data), seed=seed, failsafe=failsafe, gains=gains)


def hover(sim: SwarmSim, altitude: float, i: int = 0, settle_s: float = 6.0) -> None:
    """Arm, take off, wait for the hold and settle, heartbeating like a companion at 10 Hz."""
    drone = sim.drone(i)
    assert drone.arm() is Ack.ACCEPTED
    assert drone.takeoff(altitude) is Ack.ACCEPTED
    for _ in range(300):
        sim.step(0.1)
        drone.heartbeat()
        if drone.state().mode == "HOLD":
            break
    assert drone.state().mode == "HOLD"
    for _ in range(round(settle_s / 0.1)):
        sim.step(0.1)
        drone.heartbeat()


def track(sim: SwarmSim, seconds: float, i: int = 0, dt: float = 0.05) -> np.ndarray:
    out = []
    for _ in range(round(seconds / dt)):
        sim.step(dt)
        out.append(sim.pos[i].copy())
    return np.array(out)


# ---------------------------------------------------------------- control


def test_hover_holds_position_within_10_cm() -> None:
    sim = make_sim()
    hover(sim, 10.0)
    target = np.array([HOME[0], HOME[1], -10.0])
    err = np.linalg.norm(track(sim, 5.0) - target, axis=1)
    assert err.max() < 0.1, err.max()
    s = sim.drone(0).state()
    assert s.armed and not s.landed and abs(s.euler[0]) < 0.01 and abs(s.euler[1]) < 0.01


def test_step_to_a_waypoint_10_m_away_overshoots_under_30_cm_and_settles() -> None:
    """A 10 m step north at 5 m/s: overshoot bound 0.3 m (measured ~0.01 m), within 0.1 m in under 8 s."""
    sim = make_sim()
    hover(sim, 10.0)
    start = sim.pos[0].copy()
    target = start + np.array([10.0, 0.0, 0.0])
    assert sim.drone(0).goto(*target, speed=5.0) is Ack.ACCEPTED
    path = track(sim, 12.0)
    overshoot = path[:, 0].max() - target[0]
    assert overshoot < 0.3, overshoot
    assert np.abs(path[:, 1] - start[1]).max() < 0.1  # no lateral wander
    assert np.abs(path[:, 2] - start[2]).max() < 0.3  # altitude kept while accelerating
    err = np.linalg.norm(path - target, axis=1)
    outside = np.flatnonzero(err > 0.1)
    settle_s = (outside[-1] + 1) * 0.05 if len(outside) else 0.0
    assert settle_s < 8.0, settle_s
    assert np.abs(np.diff(path[:, 0])).max() / 0.05 < 5.3  # the speed limit holds (5 m/s)


def test_takeoff_then_land_disarms_on_the_ground() -> None:
    sim = make_sim()
    drone = sim.drone(0)
    assert drone.takeoff(5.0) is Ack.DENIED  # not armed yet
    hover(sim, 5.0, settle_s=1.0)
    assert abs(sim.pos[0, 2] + 5.0) < 0.3
    assert drone.land() is Ack.ACCEPTED
    for _ in range(300):
        sim.step(0.1)
        if not drone.state().armed:
            break
    s = drone.state()
    assert not s.armed and s.landed and s.mode == "DISARMED"
    assert abs(s.position[2]) < 0.05  # on the ground (z = 0 is ground level)
    assert np.hypot(s.position[0] - HOME[0], s.position[1] - HOME[1]) < 0.3
    assert s.collisions == 0  # a landing is not a collision


def test_return_to_launch_climbs_flies_home_and_lands() -> None:
    sim = make_sim(rtl_altitude=15.0)
    drone = sim.drone(0)
    hover(sim, 5.0, settle_s=0.5)
    drone.goto(35.0, 30.0, -8.0, speed=8.0)
    sim.step(8.0)
    assert np.linalg.norm(sim.pos[0] - (35.0, 30.0, -8.0)) < 0.5
    assert drone.rtl() is Ack.ACCEPTED
    top = 0.0
    for _ in range(600):
        sim.step(0.1)
        top = min(top, sim.pos[0, 2])
        if not drone.state().armed:
            break
    s = drone.state()
    assert not s.armed and s.mode == "DISARMED"
    assert top < -14.5  # climbed to the RTL altitude first
    assert np.hypot(s.position[0] - HOME[0], s.position[1] - HOME[1]) < 1.0
    assert abs(s.position[2]) < 0.05


def test_orbit_and_velocity_modes() -> None:
    sim = make_sim()
    drone = sim.drone(0)
    hover(sim, 8.0, settle_s=0.5)
    centre = (HOME[0] + 8.0, HOME[1])
    assert drone.orbit(*centre, radius=8.0, speed=3.0) is Ack.ACCEPTED
    sim.step(8.0)
    path = track(sim, 6.0, dt=0.1)
    radius = np.hypot(path[:, 0] - centre[0], path[:, 1] - centre[1])
    assert np.abs(radius - 8.0).max() < 0.5
    speed = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1) / 0.1
    assert abs(speed.mean() - 3.0) < 0.3
    # Clockwise seen from above: the angle from north towards east grows.
    angle = np.unwrap(np.arctan2(path[:, 1] - centre[1], path[:, 0] - centre[0]))
    assert angle[-1] > angle[0]
    assert drone.velocity(0.0, 2.0, 0.0) is Ack.ACCEPTED  # due east
    sim.step(6.0)
    v = drone.state().velocity
    assert abs(v[0]) < 0.15 and abs(v[1] - 2.0) < 0.15 and abs(v[2]) < 0.1


def test_wind_pushes_and_the_controller_compensates() -> None:
    """A 6 m/s wind to the north: without the velocity integrator the UAV drifts downwind; with it, it holds."""
    wind = {"mean": [6.0, 0.0, 0.0], "gusts": {"sigma": 0.3, "sigma_vertical": 0.1, "tau_s": 2.0}}
    target = np.array([HOME[0], HOME[1], -10.0])
    offsets = {}
    for name, gains in (("no_integrator", Gains(vel_i_xy=0.0)), ("default", Gains())):
        sim = make_sim(wind=wind, seed=3, gains=gains)
        hover(sim, 10.0, settle_s=10.0)
        path = track(sim, 5.0)
        offsets[name] = (path - target).mean(axis=0)
        if name == "default":
            assert np.linalg.norm(path - target, axis=1).max() < 0.5
            pitch = np.degrees(sim.drone(0).state().euler[1])
            assert 2.0 < pitch < 8.0, pitch  # nose up: the thrust leans into the wind (south)
    assert offsets["no_integrator"][0] > 0.3  # pushed north, downwind
    assert abs(offsets["default"][0]) < 0.1
    assert abs(offsets["default"][0]) < offsets["no_integrator"][0] / 3


# ---------------------------------------------------------------- world, sensors, battery


def test_collision_with_a_building_is_counted() -> None:
    sim = make_sim()
    hover(sim, 10.0, settle_s=0.5)
    sim.drone(0).goto(SOUTH_FACE_X + 5.0, HOME[1], -10.0, speed=4.0)
    for _ in range(200):
        sim.step(0.1)
        if sim.collisions[0]:
            break
    s = sim.drone(0).state()
    assert s.collisions >= 1
    event = sim.collision_log[0]
    assert event.uav == 0 and event.other == "building0" and event.speed > 1.0
    assert s.position[0] < SOUTH_FACE_X  # the wall stopped it
    assert not s.crashed  # the first contact alone does not trip the failure detector


def test_uav_uav_collision_counts_for_both() -> None:
    sim = make_sim(2, [[20.0, 20.0], [20.0, 30.0]])
    for i in (0, 1):
        sim.drone(i).arm()
        sim.drone(i).takeoff(6.0)
    sim.step(8.0)
    sim.drone(0).goto(20.0, 30.0, -6.0, speed=3.0)
    sim.drone(1).goto(20.0, 20.0, -6.0, speed=3.0)
    sim.step(6.0)
    assert sim.collisions[0] >= 1 and sim.collisions[1] >= 1
    assert {(e.uav, e.other) for e in sim.collision_log} >= {(0, "uav1"), (1, "uav0")}


def test_rangefinders_report_building_and_ground_distances() -> None:
    sim = make_sim()
    hover(sim, 10.0)
    s = sim.drone(0).state()
    x = s.position[0]
    assert s.obstacle_distances["front"] == pytest.approx(SOUTH_FACE_X - x, abs=0.05)
    assert s.obstacle_distances["down"] == pytest.approx(-s.position[2] + 0.02, abs=0.05)  # sensor 2 cm up
    assert s.obstacle_distances["back"] == float("inf")  # nothing within 40 m
    # Face east: the building is now on the left (body frame FRD: left is -y).
    sim.drone(0).goto(*s.position, yaw=np.pi / 2)
    sim.step(5.0)
    s = sim.drone(0).state()
    assert s.euler[2] == pytest.approx(np.pi / 2, abs=0.02)
    assert s.obstacle_distances["left"] == pytest.approx(SOUTH_FACE_X - s.position[0], abs=0.05)
    assert s.obstacle_distances["front"] == float("inf")


def test_battery_drains_faster_at_higher_thrust() -> None:
    hover_n = X2_MASS_KG * 9.81 / 4
    low, high = np.full((1, 4), hover_n), np.full((1, 4), 2 * hover_n)
    assert rotor_power_w(high)[0] == pytest.approx(rotor_power_w(low)[0] * 2**1.5)  # P ~ T^1.5
    a, b = Batteries(1), Batteries(1)
    armed = np.array([True])
    for _ in range(100):
        a.drain(low, armed, 0.1)
        b.drain(high, armed, 0.1)
    assert (100 - b.percent[0]) > 2.5 * (100 - a.percent[0])
    # In the simulator: hover power is ~160 W for the 1.325 kg X2; manoeuvring (more thrust) drains faster.
    sim = make_sim(2, [[20.0, 20.0], [20.0, 60.0]])
    for i in (0, 1):
        sim.drone(i).arm()
        sim.drone(i).takeoff(10.0)
    sim.step(12.0)
    s = sim.drone(0).state()
    assert s.mode == "HOLD" and 140.0 < s.power_w < 180.0 and 99.0 < s.battery_pct < 100.0
    start = sim.batteries.energy_j.copy()
    sim.drone(1).velocity(8.0, 0.0, 0.0)
    sim.step(4.0)
    sim.drone(1).velocity(-8.0, 0.0, 0.0)
    sim.step(4.0)
    used = start - sim.batteries.energy_j
    assert used[1] > 1.05 * used[0]
    assert used[0] / 8.0 == pytest.approx(s.power_w, rel=0.02)  # the hovering UAV drew hover power throughout


def test_energy_drawn_does_not_count_a_part_charged_packs_missing_charge() -> None:
    hover_n = X2_MASS_KG * 9.81 / 4
    packs = Batteries(2, initial_pct=[37.0, 100.0])
    assert packs.drawn_j.tolist() == [0.0, 0.0]
    for _ in range(50):
        packs.drain(np.full((2, 4), hover_n), np.array([True, True]), 0.1)
    assert packs.drawn_j[0] > 0.0 and packs.drawn_j[0] == pytest.approx(packs.drawn_j[1])
    assert packs.drawn_j[0] == pytest.approx((rotor_power_w(np.full((1, 4), hover_n))[0] + AVIONICS_POWER_W) * 5.0)


def test_trace_energy_of_a_part_charged_pack_starts_at_zero(tmp_path) -> None:
    import json

    from scenarios.sim.trace import TraceWriter

    data = {"name": "test", "buildings": [BUILDING],
            "swarm": {"size": 2, "homes": [[20.0, 20.0], [20.0, 60.0]], "battery_pct": [37.0, 100.0]}}
    sim = SwarmSim(parse_scenario(data))
    trace = TraceWriter(tmp_path / "trace.jsonl", sim)
    for i in (0, 1):
        sim.drone(i).arm()
        sim.drone(i).takeoff(10.0)
    for _ in range(30):
        sim.step(0.1)
        trace.maybe_write(sim)
    trace.close(sim)
    end = [json.loads(line) for line in (tmp_path / "trace.jsonl").read_text().splitlines()][-1]
    assert end["type"] == "end" and 0.0 < end["energy_j"][1] < 5000.0  # ~3 s of take-off power
    assert end["energy_j"][0] == pytest.approx(end["energy_j"][1], rel=0.05)  # not 63 % of a pack more


def test_dynamic_obstacle_follows_its_looping_path() -> None:
    car = {"name": "car", "kind": "ground_vehicle", "path": [[10, 60, -0.75], [90, 60, -0.75]], "speed": 8.0}
    sim = make_sim(obstacles=[car])
    sim.step(12.5)  # 100 m along the 160 m loop: 80 m out, then 20 m back
    follower = PathFollower(sim.scenario.dynamic_obstacles[0])
    pos, heading = follower.at(sim.time)
    assert pos[0] == pytest.approx(70.0, abs=0.2) and heading == pytest.approx(np.pi)
    mocap = mj_to_ned(sim.data.mocap_pos[sim.world.obstacle_mocap_ids[0]])
    assert np.allclose(mocap, pos, atol=0.1)


def test_ned_and_mujoco_frames_agree() -> None:
    assert np.allclose(ned_to_mj([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert np.allclose(mj_to_ned(ned_to_mj([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])
    sim = make_sim()
    hover(sim, 5.0, settle_s=0.5)
    sim.drone(0).goto(HOME[0], HOME[1] + 5.0, -5.0)  # 5 m east
    sim.step(6.0)
    body = sim.world.body_ids[0]
    assert sim.data.xpos[body][0] == pytest.approx(HOME[1] + 5.0, abs=0.1)  # MuJoCo x is east
    assert sim.data.xpos[body][2] == pytest.approx(5.0, abs=0.1)  # MuJoCo z is up


# ---------------------------------------------------------------- failsafe, determinism


def test_link_loss_failsafe_holds_then_returns_to_launch() -> None:
    sim = make_sim(failsafe=True)
    drone = sim.drone(0)
    hover(sim, 5.0, settle_s=0.0)  # hover() commands within the timeout
    drone.goto(HOME[0] + 5.0, HOME[1], -5.0)
    for _ in range(6):  # a companion heartbeating at 1 Hz keeps the mission going
        sim.step(1.0)
        drone.heartbeat()
    assert drone.state().mode == "POSITION" and not drone.state().failsafe
    silent_since = sim.time
    while sim.time - silent_since < LINK_LOSS_TIMEOUT_S + 0.2:
        sim.step(0.1)
    s = drone.state()
    assert s.mode == "HOLD" and s.failsafe
    held_at = np.array(s.position)
    sim.step(FAILSAFE_HOLD_S - 0.5)
    assert drone.state().mode == "HOLD"
    assert np.linalg.norm(sim.pos[0] - held_at) < 0.3
    sim.step(1.0)
    assert drone.state().mode == "RTL" and drone.state().failsafe
    sim.step(30.0)
    s = drone.state()
    assert not s.armed and np.hypot(s.position[0] - HOME[0], s.position[1] - HOME[1]) < 1.0


def test_same_seed_same_flight_other_seed_other_gusts() -> None:
    def fly(seed: int) -> np.ndarray:
        sim = SwarmSim("urban-3", seed=seed)
        sim.run(8.0, on_tick=DemoFlight(sim))
        return np.concatenate([sim.pos.ravel(), sim.batteries.energy_j])

    a, b, c = fly(7), fly(7), fly(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


# ---------------------------------------------------------------- scenario files


def test_shipped_scenarios_validate_and_compile() -> None:
    names = available_scenarios()
    assert {"urban-2", "urban-3", "urban-4", "urban-8", "urban-16"} <= set(names)
    for name in names:
        sc = load_scenario(name)
        assert sc.name == name and len(sc.swarm.homes) == sc.swarm.size
        assert sc.map.size_x == sc.map.size_y == 100.0
        world = build_world(sc)
        assert world.model.nu == 4 * sc.swarm.size
        assert world.airframe.mass == pytest.approx(X2_MASS_KG)
        assert world.model.nmocap == len(sc.dynamic_obstacles)
    sc = load_scenario("urban-16")
    assert sc.swarm.size == 16 and sc.links.between(15, 0).loss_pct == 5.0
    assert sc.no_fly_zones_at((80.0, 12.0, -10.0)) == ["NFZ-1"]


def test_json_scenario_loads(tmp_path) -> None:
    path = tmp_path / "small.json"
    path.write_text(json.dumps({"name": "small", "swarm": {"size": 1, "homes": [[5, 5]]}}))
    sc = load_scenario(path)
    assert sc.map.size_x == 100.0 and sc.wind.mean == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(("text", "field"), [
    ("name: bad\nbuildings:\n- {x: 50, y: 50, size_x: 5, size_y: 5, height: 10}\n"
     "- {x: 20, y: 20, size_x: 5, size_y: 5, height: -3}\nswarm: {size: 1, homes: [[5, 5]]}\n",
     "buildings[1].height"),
    ("name: bad\nwnd: {mean: [1, 0, 0]}\nswarm: {size: 1, homes: [[5, 5]]}\n", "wnd"),
    ("name: bad\nswarm: {size: 2, homes: [[5, 5]]}\n", "swarm"),
    ("name: bad\nno_fly_zones:\n- {name: zone-1, box: {x: 1, y: 1, size_x: 2, size_y: 2}}\n"
     "swarm: {size: 1, homes: [[5, 5]]}\n", "no_fly_zones[0].name"),
])
def test_bad_scenario_file_names_the_field(tmp_path, text: str, field: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert field in str(info.value) and "bad.yaml" in str(info.value)


def test_per_uav_initial_battery_and_the_part_charged_uav_of_urban_4() -> None:
    """A scenario may start a UAV on a part-charged pack; it drains from there (urban-4's UAV 1 goes home early)."""
    data = {"name": "packs", "swarm": {"size": 2, "homes": [[20, 20], [20, 30]], "battery_pct": [100, 35.5]}}
    sim = SwarmSim(parse_scenario(data))
    assert [sim.drone(i).state().battery_pct for i in (0, 1)] == pytest.approx([100.0, 35.5])
    for i in (0, 1):
        sim.drone(i).arm()
        sim.drone(i).takeoff(10.0)
    sim.step(10.0)
    used = [100.0 - sim.drone(0).state().battery_pct, 35.5 - sim.drone(1).state().battery_pct]
    assert 0.1 < used[0] == pytest.approx(used[1], rel=0.1)  # the same airframe draws the same power
    bad = dict(data, swarm=dict(data["swarm"], battery_pct=[100]))
    with pytest.raises(ScenarioError, match="battery_pct"):
        parse_scenario(bad)
    with pytest.raises(ValueError, match="initial_pct"):
        Batteries(2, initial_pct=[100, 120])
    sc = load_scenario("urban-4")
    low = [i for i, p in enumerate(sc.swarm.battery_pct) if p < 100]
    assert low == [1]  # not the leader (the formation's reference) and above the 30 % take-off reserve
    assert 30.0 < sc.swarm.battery_pct[1] < 50.0


def test_a_ground_vehicle_may_not_drive_over_a_home_pad() -> None:
    """urban-4's car-2 used to start at (12, 45) and ran over UAV 2's pad at (20, 44) in the first second."""
    car = {"name": "car", "kind": "ground_vehicle", "path": [[12, 45, -0.75], [75, 45, -0.75]], "speed": 6}
    data = {"name": "road", "swarm": {"size": 2, "homes": [[20, 38], [20, 44]]}, "dynamic_obstacles": [car]}
    with pytest.raises(ScenarioError, match=r"car\) passes 1.0 m from swarm.homes\[1\]"):
        parse_scenario(data)
    high = dict(car, kind="crossing_aircraft", path=[[12, 45, -40], [75, 45, -40]])  # 40 m up: no matter
    parse_scenario(dict(data, dynamic_obstacles=[high]))
    moved = dict(car, path=[[30, 45, -0.75], [75, 45, -0.75]])
    parse_scenario(dict(data, dynamic_obstacles=[moved]))
    # In the simulator: nothing touches the urban-4 swarm on its pads (the car hit UAV 2 within a second).
    sim = SwarmSim("urban-4")
    sim.step(8.0)
    assert int(sim.collisions.sum()) == 0


def test_formation_changes_are_validated() -> None:
    base = {"name": "f", "swarm": {"size": 2, "homes": [[20, 20], [20, 30]]},
            "mission": {"waypoints": [[40, 40, -20], [60, 60, -20], [80, 60, -20]],
                        "formation": {"shape": "line", "spacing": 5},
                        "formation_changes": [{"after_waypoint": 0, "shape": "V", "spacing": 6, "heading_deg": 45}]}}
    assert parse_scenario(base).mission.formation_changes[0].shape.value == "V"
    for change, msg in [({"after_waypoint": 2, "shape": "V", "spacing": 6}, "before the last waypoint"),
                        ({"after_waypoint": 0, "shape": "V", "spacing": 0.5}, "spacing")]:
        bad = {**base, "mission": {**base["mission"], "formation_changes": [change]}}
        with pytest.raises(ScenarioError, match=msg):
            parse_scenario(bad)
    no_formation = {**base, "mission": {k: v for k, v in base["mission"].items() if k != "formation"}}
    with pytest.raises(ScenarioError, match="need a mission formation"):
        parse_scenario(no_formation)


def test_unknown_scenario_name_lists_the_shipped_ones() -> None:
    with pytest.raises(ScenarioError, match="urban-4"):
        load_scenario("urban-99")


def test_drone_interface_acks_and_state_fields() -> None:
    sim = make_sim(rtl_altitude=10.0)
    drone = sim.drone(0)
    assert drone.hold() is Ack.DENIED and drone.goto(1, 1, -1) is Ack.DENIED  # disarmed
    assert drone.state().home == (0.0, 0.0, 0.0)  # set on arming
    assert drone.arm() is Ack.ACCEPTED and drone.state().mode == Mode.IDLE.name
    assert drone.disarm() is Ack.ACCEPTED and not drone.state().armed
    drone.arm()
    s = drone.state()
    assert s.home == pytest.approx((HOME[0], HOME[1], 0.0), abs=0.01)
    assert len(s.quaternion) == 4 and s.quaternion[0] == pytest.approx(1.0)
    assert set(s.obstacle_distances) >= {"front", "right", "back", "left", "down"}
    assert drone.link(2).latency_ms >= 0


# ---------------------------------------------------------------- command line and benchmark


def test_swarm_sim_cli_prints_a_status_line_per_uav_each_second() -> None:
    from typer.testing import CliRunner

    from scenarios.sim.cli import app

    result = CliRunner().invoke(app, ["run", "--scenario", "urban-2", "--fast", "--duration", "2"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert sum(line.strip().startswith("uav") for line in lines) == 2 * 2  # 2 UAVs x 2 seconds
    assert "TAKEOFF" in result.output
    bad = CliRunner().invoke(app, ["run", "--scenario", "urban-99", "--fast"])
    assert bad.exit_code == 2 and "urban-99" in bad.output


def test_bench_writes_json_with_machine_facts(tmp_path) -> None:
    from scenarios.sim.bench import run_bench

    path = tmp_path / "sim.json"
    r = run_bench("urban-2", seconds=2.0, pin=False, json_path=path)
    assert json.loads(path.read_text())["uavs"] == 2
    assert r["sim_seconds"] == pytest.approx(2.0) and r["speedup_wall"] > 0
    assert {"cpu_model", "cpu_count", "python", "mujoco"} <= set(r["machine"])
