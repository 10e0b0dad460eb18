"""The UAV node: mission layer, swarm beacons and config in process; then real processes end to end.

(a) `swarm-sim run` (signed MAVLink, real time) and two `uav-node run` processes with the expert
    source fly a short mission: take off, form up, one leg, return, land; both exit by themselves.
(b) three party daemons serving a tiny command model (trained here on onboard captions, shared with
    `privswarm model share`) and one `uav-node run` with the secure source: the command parsed from
    the secure result equals the plaintext (MPC-aware) model's for the same caption, the UAV holds
    only the tokenizer, and the parties' logs never contain the caption.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import random
import re
import shutil
import signal
import subprocess
import time
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import yaml

from scenarios.demo.run import free_udp_base, script
from uav_node.captioner import TelemetryCaptioner, observation_state
from uav_node.config import ConfigError, load_config
from uav_node.language import commands as c
from uav_node.language.expert import expert_command
from uav_node.language.mission_state import Phase
from uav_node.links.swarm_link import SwarmLink, encode_beacon
from uav_node.mission import Mission, VehicleSnapshot
from uav_node.world import geometry as geo
from uav_node.world.scenario import load_scenario, parse_scenario

pytestmark = pytest.mark.timeout(180)
REPO = Path(__file__).resolve().parents[2]
ALT = 8.0
WAYPOINT = (15.0, 40.0, -ALT)


def short_scenario(events: list | None = None) -> dict:
    """urban-2 with a mission short enough for a test: 8 m up, one 10 m leg in a line formation, home."""
    d = yaml.safe_load((resources.files("uav_node.world") / "missions" / "urban-2.yaml").read_text())
    d["name"] = "urban-2-short"
    d["mission"].update(altitude=ALT, rtl_altitude=ALT, waypoints=[list(WAYPOINT)], survey_area=None,
                        events=events or [])
    return d


def _env() -> dict[str, str]:
    return dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")


_script = script  # the demo's helpers: an installed console script, a free UDP port range
_free_udp_base = free_udp_base


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
    if proc.poll() is None:
        with contextlib.suppress(OSError):
            proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    return proc.returncode


def _records(log_dir: Path, uav: int) -> list[dict]:
    path = log_dir / f"uav-{uav}.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def _snap(t, pos, *, landed=False, armed=True, battery=90.0) -> VehicleSnapshot:
    return VehicleSnapshot(t, tuple(pos), (0.0, 0.0, 0.0), 0.0, battery, armed, landed, {})


class _Peer:
    def __init__(self, position, reached, phase="transit"):
        self.position, self.reached, self.phase = tuple(position), reached, phase


def _expert(m: Mission, v, peers=None) -> str:
    return c.render(expert_command(observation_state(m.observation(v, peers or {}))))


# ------------------------------------------------------------------------------------------------
# In process
# ------------------------------------------------------------------------------------------------

def test_mission_phases_events_and_swarm_progress():
    """UAV 1 (a follower): take-off, form-up waiting for the leader, a detection it alone inspects, the leg,
    home, landing; the expert's command on each cycle's Observation is the one the phase calls for."""
    sc = parse_scenario(short_scenario(events=[
        {"t_s": 5, "kind": "detection", "what": "movement", "location": [20, 46]},
        {"t_s": 6, "kind": "operator_note", "text": "heavy traffic on the main road"}]))
    m, leader = Mission(sc, 1, survey_dwell_s=2), Mission(sc, 0, survey_dwell_s=2)
    home = (5.0, 41.0, 0.0)
    v = _snap(100.0, home, landed=True, armed=False)
    assert m.update(v, {}) == [] and m.phase is Phase.ON_GROUND and m.waypoint_index == 0
    assert _expert(m, v) == f"Take off to {c.fmt(ALT)} m altitude"
    assert m.command_completed(c.TakeOff(altitude_m=ALT)) and m.phase is Phase.FORMATION_CHANGE
    up = _snap(102.0, (5.0, 41.0, -ALT))
    m.update(up, {})
    assert _expert(m, up) == "Form a line formation with 5 m spacing, heading 0 degrees"
    m.command_completed(c.SetFormation(shape="line", spacing_m=5, heading_deg=0))
    slot = (5.0, 43.0, -ALT)  # 5 m right (east) of the leader at (5, 38)
    lead = _Peer((5.0, 38.0, -ALT), reached=0)
    m.update(_snap(103.0, slot), {0: lead})
    assert m.reached == 1 and m.phase is Phase.FORMATION_CHANGE  # formed, but the leader is not done yet
    m.update(_snap(103.5, slot), {0: _Peer(lead.position, 1)})
    assert m.phase is Phase.TRANSIT and m.next_waypoint() == WAYPOINT
    v = _snap(105.0, slot)
    notes = m.update(v, {0: _Peer(lead.position, 1)})
    assert any("event 0" in n and "for this UAV" in n for n in notes)
    assert _expert(m, v, {0: _Peer(lead.position, 1)}) == "Inspect point (20, 46) from 15 m altitude"
    leader.update(_snap(100.0, (5, 38, 0), landed=True, armed=False), {})
    leader.update(_snap(105.0, (5, 38, 0), landed=True, armed=False), {})
    assert [e.status for e in leader.events][:1] == ["elsewhere"]  # a task goes to one UAV only
    assert m.command_completed(c.Inspect(x=20, y=46, altitude_m=15)) == ["event 0 investigated"]
    m.update(_snap(106.5, slot), {0: _Peer(lead.position, 1)})
    assert [e.kind.value for e in m.pending_events()] == ["operator_note"]  # notes stay, tasks are gone
    assert _expert(m, _snap(106.5, slot), {0: _Peer(lead.position, 1)}).startswith("Move to position (15, 40, -8)")
    m.command_completed(c.MoveTo(x=15, y=40, z=-ALT, speed_ms=5, keep_formation=True))
    m.update(_snap(110.0, (15.0, 45.0, -ALT)), {0: _Peer((15, 40, -ALT), 2)})
    assert m.phase is Phase.RETURNING and m.plan().formation is None
    assert _expert(m, _snap(110.0, (15.0, 45.0, -ALT))) == "Return to home"
    m.update(_snap(120.0, (5.3, 41.2, -ALT)), {})
    assert m.phase is Phase.AT_HOME and _expert(m, _snap(120.0, (5.3, 41.2, -ALT))) == "Land"
    m.update(_snap(130.0, (5.3, 41.2, 0.0), landed=True, armed=False), {})
    assert m.ended and m.end_reason == "landed" and m.status()["events"] == {0: "done", 1: "expired"}


def test_mission_time_limit_and_return_on_command():
    sc = parse_scenario(short_scenario())
    m = Mission(sc, 0, duration_s=10)
    m.update(_snap(0.0, (5, 38, 0), landed=True, armed=False), {})
    m.command_completed(c.TakeOff(altitude_m=ALT))
    m.update(_snap(11.0, (5, 38, -ALT)), {})
    assert m.phase is Phase.MISSION_COMPLETE and _expert(m, _snap(11.0, (5, 38, -ALT))) == "Return to home"
    m2 = Mission(sc, 0)
    m2.update(_snap(0.0, (5, 38, 0), landed=True, armed=False), {})
    m2.command_completed(c.TakeOff(altitude_m=ALT))
    assert m2.command_started(c.ReturnToHome(), airborne=True)[0].startswith("return to home approved")
    assert m2.phase is Phase.RETURNING
    # A peer going home is neither waited for nor judged for the formation; one on its pad is waited for.
    m4 = Mission(sc, 0)
    m4.update(_snap(0.0, (5, 38, 0), landed=True, armed=False), {})
    m4.command_completed(c.TakeOff(altitude_m=ALT))
    m4.command_completed(c.SetFormation(shape="line", spacing_m=5, heading_deg=0))
    far = _Peer((40.0, 70.0, -ALT), 0, "returning")
    assert m4.formation_intact(_snap(1.0, (5, 38, -ALT)), {1: far})
    m4.update(_snap(1.0, (5, 38, -ALT)), {1: _Peer((5, 41, 0), 0, "on_ground")})
    assert m4.reached == 1 and m4.phase is Phase.FORMATION_CHANGE  # waits for the one still on its pad
    m4.update(_snap(1.5, (5, 38, -ALT)), {1: far})
    assert m4.phase is Phase.TRANSIT
    m3 = Mission(sc, 0)
    m3.update(_snap(0.0, (5, 38, 0), landed=True, armed=False, battery=20.0), {})
    assert _expert(m3, _snap(0.0, (5, 38, 0), landed=True, armed=False, battery=20.0)) == "Land"
    m3.command_started(c.Land(), airborne=False)
    assert m3.ended and "stood down" in m3.end_reason


def test_formation_change_is_a_mission_step_the_swarm_takes_together():
    """urban-2-short with a second waypoint and a change to a V after waypoint 0: the steps, the formation in
    force, the expert's command in each phase, and the MoveTo of the last leg in the new formation's slots."""
    d = short_scenario()
    d["mission"].update(waypoints=[list(WAYPOINT), [30.0, 40.0, -ALT]],
                        formation_changes=[{"after_waypoint": 0, "shape": "V", "spacing": 4, "heading_deg": 0}])
    sc = parse_scenario(d)
    m = Mission(sc, 0, survey_dwell_s=2)
    assert [s.kind for s in m.steps] == ["formation", "waypoint", "formation", "waypoint"]
    line, v4 = m.steps[0].formation, m.steps[2].formation
    assert line.shape is c.Formation.LINE and v4 == geo.FormationLayout(c.Formation.V, 4.0, 0.0)
    m.update(_snap(0.0, (5, 38, 0), landed=True, armed=False), {})
    assert m.formation == line and m.waypoint_index == 0
    m.command_completed(c.TakeOff(altitude_m=ALT))
    m.command_completed(c.SetFormation(shape="line", spacing_m=5, heading_deg=0))
    m.update(_snap(1.0, (5, 38, -ALT)), {1: _Peer((5, 43, -ALT), 1)})
    assert m.phase is Phase.TRANSIT and m.waypoint_index == 0
    m.command_completed(c.MoveTo(x=15, y=40, z=-ALT, speed_ms=5, keep_formation=True))
    at_wp = _snap(5.0, (15, 40, -ALT))
    m.update(at_wp, {1: _Peer((15, 45, -ALT), 2)})
    assert m.phase is Phase.FORMATION_CHANGE and m.formation == v4 and m.waypoint_index == 1
    peer = {1: _Peer((15, 45, -ALT), 2, "formation_change")}
    assert _expert(m, at_wp, peer) == "Form a V formation with 4 m spacing, heading 0 degrees"
    m.command_completed(c.SetFormation(shape="V", spacing_m=4, heading_deg=0))
    m.update(_snap(6.0, (15, 40, -ALT)), peer)  # member 1 is 3.5 m off its V slot: not formed yet
    assert m.phase is Phase.FORMATION_CHANGE and m.reached == 2
    slot = geo.formation_target((15, 40, -ALT), v4, 2, 1)
    formed = {1: _Peer(tuple(slot), 3, "transit")}
    m.update(_snap(7.0, (15, 40, -ALT)), formed)
    assert m.reached == 3 and m.phase is Phase.TRANSIT and m.next_waypoint() == (30.0, 40.0, -ALT)
    assert _expert(m, _snap(7.0, (15, 40, -ALT)), formed) == \
        "Move to position (30, 40, -8) at 5 m/s, maintain formation spacing"


def test_a_uav_tasked_beyond_a_zone_inspects_instead_of_taking_turns_with_the_reroute():
    """urban-4: UAV 3 with the waypoint beyond NFZ-1 reroutes; with a detection pending it inspects (the guard
    plans the inspection around the zone), not Reroute / Inspect on alternate cycles as its way crosses the zone."""
    from uav_node.world.scenario import load_scenario

    sc = load_scenario("urban-4")
    m = Mission(sc, 3)
    m.update(_snap(0.0, (20, 47, 0), landed=True, armed=False), {})
    m.command_completed(c.TakeOff(altitude_m=25))
    m.command_completed(c.SetFormation(shape="wedge", spacing_m=6, heading_deg=0))
    m.reached, m.step, m.phase = 2, 2, Phase.TRANSIT  # flying the leg from waypoint 0 to waypoint 1
    v = _snap(10.0, (40.0, 44.0, -25.0))
    m.update(v, {})
    assert m.next_waypoint() == (75.0, 45.0, -25.0)
    assert _expert(m, v) == "Reroute around no-fly zone NFZ-1 to (75, 45, -25)"
    m.events[0].status = "pending"  # the detection (46, 30), this UAV's task
    assert _expert(m, v) == "Inspect point (46, 30) from 15 m altitude"


def test_a_wall_beside_the_inspection_point_is_not_an_obstacle_ahead():
    """urban-4: UAV 3 over its inspection point (46, 30) faces B3's wall 6 m away; it is not flying towards it, so
    the caption has no obstacle ahead (it climbed to 55 m and came down to look again, for ever).  The leader on
    the leg to waypoint 1 with the same wall ahead climbs."""
    from uav_node.world.scenario import load_scenario

    sc = load_scenario("urban-4")
    m = Mission(sc, 3)
    m.update(_snap(0.0, (20, 47, 0), landed=True, armed=False), {})
    m.command_completed(c.TakeOff(altitude_m=25))
    m.events[0].status = "pending"

    def facing_b3(pos, d):
        return VehicleSnapshot(20.0, pos, (0.0, 0.0, 0.0), 0.0, 90.0, True, False, {"front": d})

    over = facing_b3((46.0, 30.0, -20.0), 6.0)
    m.update(over, {})
    assert _expert(m, over) == "Inspect point (46, 30) from 15 m altitude"
    lead = Mission(sc, 0)
    lead.update(_snap(0.0, (20, 38, 0), landed=True, armed=False), {})
    lead.command_completed(c.TakeOff(altitude_m=25))
    lead.reached, lead.step, lead.phase = 2, 2, Phase.TRANSIT
    on_leg = facing_b3((40.0, 25.0, -25.0), 12.0)  # waypoint 1 (75, 45) is 30 degrees off the nose, 40 m away
    lead.update(on_leg, {})
    assert _expert(lead, on_leg) == "Climb to 55 m altitude to clear obstacle"
    # The mast M1 6.5 m ahead of the leader's pad: not an obstacle taking off or forming up (no level leg yet; the
    # plaintext model, never shown one on the pad, answered Climb, Land and Take off in turn), one in transit.
    m0 = Mission(sc, 0)
    pad = VehicleSnapshot(0.0, (20.0, 38.0, -12.0), (0.0, 0.0, 0.0), 0.0, 90.0, True, False, {"front": 6.5})
    m0.update(pad, {})
    assert m0.phase is Phase.ON_GROUND and observation_state(m0.observation(pad, {})).obstacle is None
    m0.command_completed(c.TakeOff(altitude_m=25))
    up = dataclasses.replace(pad, position=(20.0, 38.0, -25.0))
    m0.update(up, {})
    assert m0.phase is Phase.FORMATION_CHANGE and observation_state(m0.observation(up, {})).obstacle is None
    m0.reached, m0.step, m0.phase = 1, 1, Phase.TRANSIT
    assert _expert(m0, up) == "Climb to 38 m altitude to clear obstacle"


@pytest.mark.parametrize("name", ["urban-2", "urban-3", "urban-4", "urban-8", "urban-16"])
def test_every_shipped_swarm_can_form_up_at_home_and_be_captioned(name):
    """The formation laid out around the leader's pad at the mission altitude lies inside the geofence and clear of
    the buildings (urban-8/16 started at the map edge: the grid behind the leader was outside the fence), and the
    last UAV's caption state validates (urban-16's 16 UAVs were past MissionState's 2..8)."""
    from uav_node.guard import BUILDING_MARGIN_M, MissionLimits
    from uav_node.world.scenario import load_scenario

    sc = load_scenario(name)
    lim, n, alt = MissionLimits.from_scenario(sc), sc.swarm.size, sc.mission.altitude
    layout = geo.FormationLayout.of(sc.mission.formation)
    lead = (*sc.swarm.homes[0], -alt)
    for k in range(n):
        x, y, _ = geo.formation_target(lead, layout, n, k)
        assert lim.x_min <= x <= lim.x_max and lim.y_min <= y <= lim.y_max, (k, x, y)
        assert not any(b.contains_xy(x, y, BUILDING_MARGIN_M) and b.height + BUILDING_MARGIN_M > alt
                       for b in sc.buildings), (k, x, y)
    m = Mission(sc, n - 1)
    v = _snap(0.0, (*sc.swarm.homes[n - 1], 0.0), landed=True, armed=False)
    m.update(v, {})
    assert _expert(m, v) == f"Take off to {c.fmt(alt)} m altitude"


def test_swarm_beacons_are_signed_checked_and_not_replayable(tmp_path):
    from protocol.pki.deployment import init_deployment
    from protocol.pki.swarm_key import create_swarm_key

    keys = init_deployment(tmp_path / "keys", 3).directory
    create_swarm_key(keys)
    links = [SwarmLink(i, 3, ("127.0.0.1", 0), {}, lambda i=i: {"pos": (i, 2.0, -8.0), "vel": (0, 0, 0),
                                                                 "landed": False, "phase": "transit", "reached": i},
                       key_dir=keys) for i in range(3)]
    try:
        for a in links:
            a.peers = {b.uav: b.address for b in links if b is not a}
            a.start()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not all(len(x.peer_states()) == 2 for x in links):
            time.sleep(0.05)
        states = links[2].peer_states()
        assert sorted(states) == [0, 1] and states[1].position == (1.0, 2.0, -8.0) and states[1].reached == 1
        rx = links[2]
        n0 = time.time_ns() // 1000 + 10**7  # sequences are microsecond-clock based: ahead of the live beacons
        body = {"v": 1, "uav": 0, "n": n0, "t": time.time(), "pos": [9, 9, -9], "vel": [0, 0, 0],
                "landed": False, "phase": "transit", "reached": 5}
        good = encode_beacon(body, links[0]._signer, links[0]._aead)
        assert rx.receive(good) is not None
        assert rx.receive(good) is None and rx.counters.replayed >= 1
        tampered = bytearray(encode_beacon(dict(body, n=n0 + 1), links[0]._signer, links[0]._aead))
        tampered[20] ^= 1
        assert rx.receive(bytes(tampered)) is None and rx.counters.undecryptable == 1
        forged = encode_beacon(dict(body, n=n0 + 2), links[1]._signer, links[1]._aead)  # uav-1 claiming uav 0
        assert rx.receive(forged) is None and rx.counters.bad_certificate == 1
        assert rx.receive(encode_beacon(dict(body, n=n0 + 3), None)) is None and rx.counters.unsigned == 1
        old = encode_beacon(dict(body, n=n0 + 4, t=time.time() - 60), links[0]._signer, links[0]._aead)
        assert rx.receive(old) is None and rx.counters.stale == 1
        assert rx.receive(b"junk") is None and rx.counters.malformed >= 1
    finally:
        for x in links:
            x.close()


class _FakeVehicle:
    """Stands in for MavlinkClient: a settable Telemetry, every command ACCEPTED and recorded."""

    def __init__(self, position):
        from uav_node.links.mavlink_client import Telemetry

        self.tel = Telemetry(system_id=1, last_heartbeat=time.monotonic(), armed=False, landed_state=1,
                             time_boot_ms=1000, position=tuple(position), velocity=(0.0, 0.0, 0.0),
                             attitude=(0.0, 0.0, 0.0), battery_pct=90.0)
        self.calls: list[str] = []

    def telemetry(self):
        return self.tel

    def fly(self, position, t_ms):
        from dataclasses import replace

        self.tel = replace(self.tel, armed=True, landed_state=2, position=tuple(position), time_boot_ms=t_ms)

    def __getattr__(self, name):
        from uav_node.links.mavlink_client import MavResult

        if name in ("arm", "takeoff", "goto", "hold", "rtl", "land", "orbit"):
            return lambda *a, **k: (self.calls.append(name), MavResult.ACCEPTED)[1]
        if name == "move_setpoint":  # the streamed setpoint moved (no acknowledgement in MAVLink)
            return lambda *a, **k: (self.calls.append(name), True)[1]
        raise AttributeError(name)


def _node_on_bench(tmp_path, sc, scenario_name: str, at: tuple[float, float, float], **config):
    """A UavNode (expert source) on a fake vehicle at `at`, its executor ticked by hand (no thread, no sim)."""
    from uav_node.captioner import TelemetryCaptioner
    from uav_node.config import NodeConfig
    from uav_node.executor import Executor
    from uav_node.guard import MissionLimits, SafetyGuard
    from uav_node.node import UavNode

    node = UavNode(NodeConfig(scenario=scenario_name, key_dir=tmp_path, source="expert", **config), 0)
    node.scenario, node.mission = sc, Mission(sc, 0)
    node.limits, node.captioner, node.guard = MissionLimits.from_scenario(sc), TelemetryCaptioner(), SafetyGuard()
    node.client = _FakeVehicle(at)
    node.executor = Executor(node.client, node.clock, node.snapshot)
    return node


EN_ROUTE_START = (5.0, 38.0)  # short_scenario's first pad: the leg to WAYPOINT runs about east-north-east


def _node_en_route(tmp_path):
    """A bench node on short_scenario, airborne at EN_ROUTE_START with take-off and formation done: in transit to
    WAYPOINT, so a forward rangefinder hit lies on its path."""
    node = _node_on_bench(tmp_path, parse_scenario(short_scenario()), "urban-2", (*EN_ROUTE_START, 0.0))
    node.client.fly((*EN_ROUTE_START, -ALT), 3000)
    node.mission.command_completed(c.TakeOff(altitude_m=ALT))
    node.mission.command_completed(c.parse("Form a line formation with 5 m spacing, heading 0 degrees"))
    return node


class _Script:
    name = "script"

    def __init__(self, answers):
        self.answers = list(answers)

    def command(self, caption, state):
        from uav_node.command_source import SourceError, SourceResult

        a = self.answers.pop(0)
        if a is None:
            raise SourceError("parties unreachable")
        return SourceResult(a, {"decide": 0.0})

    def close(self):
        pass


def test_decision_loop_continue_refusal_kept_plan_and_lost_link_return(tmp_path):
    sc = parse_scenario(short_scenario())
    node = _node_on_bench(tmp_path, sc, "urban-2", (5.0, 38.0, 0.0), lost_link_cycles=3)  # ticks by hand
    takeoff = f"Take off to {c.fmt(ALT)} m altitude"
    node.source = _Script([takeoff, takeoff, "Fly to the moon", "Hold position for 5 s", None, None, None])
    r = node.run_cycle()
    assert r["decision"] == "approved" and r["mavlink"] == ["arm:ACCEPTED", "takeoff:ACCEPTED"]
    node.client.fly((5.0, 38.0, -4.0), 3000)
    assert node.run_cycle()["decision"] == "continue"  # climbing: the take-off is re-stated, not re-judged
    r = node.run_cycle()
    assert r["decision"] == "refused" and r["refusal_reason"] == "unparsable" and r["parsed"] is False
    assert node.client.calls[-1] == "hold" and node.executor.active is None
    r = node.run_cycle()
    assert r["decision"] == "approved" and r["action"] == "hold"
    for _ in (1, 2):
        r = node.run_cycle()
        assert r["decision"] == "source_error" and r["kept"] == "Hold position for 5 s" and "failsafe" not in r
    assert r["link_pct"] < 100
    r = node.run_cycle()  # the third cycle in a row without a command: the lost-link return, through the guard
    assert r["failsafe"] == "lost_link_return" and r["mavlink"] == ["rtl:ACCEPTED"] and r["phase"] == "on_ground"
    assert r["plan_waypoints"], r
    assert node.mission.phase is Phase.RETURNING and node.guard.stats.approved == 3
    assert {"observe", "caption", "state", "cycle"} <= set(r["timings_ms"])


def test_a_take_off_completed_while_the_model_thinks_still_reaches_the_mission(tmp_path):
    """The take-off completes during the source call; the re-stated take-off is then refused in the air and the
    vehicle told to hold.  The completion must still reach the mission (it was dropped with the replaced plan, and
    a four-node plaintext run sat at 28 m in phase on_ground refusing its own take-off)."""
    sc = parse_scenario(short_scenario())
    node = _node_on_bench(tmp_path, sc, "urban-2", (5.0, 38.0, 0.0))  # no executor thread: ticks by hand
    takeoff = f"Take off to {c.fmt(ALT)} m altitude"

    class Thinking(_Script):
        def command(self, caption, state):
            node.client.fly((5.0, 38.0, -(ALT - 0.3)), 4000)  # reached the altitude meanwhile
            node.executor.tick()
            return super().command(caption, state)

    node.source = _Script([takeoff])
    assert node.run_cycle()["decision"] == "approved"
    node.client.fly((5.0, 38.0, -3.0), 2000)
    node.source = Thinking([takeoff])
    r = node.run_cycle()
    assert r["phase"] == "on_ground" and r["decision"] == "refused" and r["refusal_reason"] == "wrong_flight_state"
    node.source = _Script(["Hold position for 1 s"])
    r = node.run_cycle()
    assert r["completed"]["command"] == takeoff and r["phase"] == "formation_change", r


def test_a_command_refused_for_low_battery_sends_the_uav_home(tmp_path):
    """Below the return reserve a model that misses the low-battery rule (a four-node plaintext run: the formation
    command at 26 %, refused every cycle, the UAV hovering) does not keep the UAV in the air: it goes home."""
    from dataclasses import replace

    sc = parse_scenario(short_scenario())
    node = _node_on_bench(tmp_path, sc, "urban-2", (5.0, 38.0, 0.0))
    node.client.fly((5.0, 38.0, -ALT), 3000)
    node.client.tel = replace(node.client.tel, battery_pct=26.0)
    node.mission.command_completed(c.TakeOff(altitude_m=ALT))
    form = "Form a line formation with 5 m spacing, heading 0 degrees"
    node.source = _Script([form, form, "Return to home"])
    r = node.run_cycle()
    assert r["decision"] == "refused" and r["refusal_reason"] == "low_battery", r
    assert r["failsafe"] == "low_battery_return" and r["mavlink"] == ["rtl:ACCEPTED"], r
    assert r["plan_waypoints"] and r["plan_waypoints"][-1][:2] == [5.0, 38.0], r  # the trajectory metric's plan
    assert node.mission.phase is Phase.RETURNING and node.client.calls[-1] == "rtl"
    r = node.run_cycle()  # refused again: the return carries on (no hold)
    assert r["failsafe"] == "low_battery_return" and r["kept"] == "Return to home" and r["mavlink"] == []
    assert node.client.calls.count("hold") == 0
    assert node.run_cycle()["decision"] == "continue"  # the model catches up


def test_in_flight_a_uav_stops_for_one_ahead_and_head_on_the_higher_index_gives_way():
    """The right of way while a plan is flown (executor.YIELD_RADIUS_M): stop for a UAV ahead on the leg, carry on once
    it is clear; one behind or beside is no reason; head-on only the higher index stops."""
    from types import SimpleNamespace

    from uav_node.executor import YIELD_RADIUS_M, Executor
    from uav_node.guard import Action, Plan, Waypoint

    here = {"pos": (10.0, 10.0, -25.0)}
    peers: dict = {}
    vehicle = _FakeVehicle((10.0, 10.0, -25.0))

    def snap():
        return VehicleSnapshot(1.0, here["pos"], (0.0, 0.0, 0.0), 0.0, 90.0, True, False, {})

    def executor(index):
        ex = Executor(vehicle, lambda: 1.0, snap, peers=lambda: dict(peers), index=index)
        plan = Plan(c.MoveTo(x=40, y=10, z=-25, speed_ms=5), Action.GOTO, (Waypoint(40.0, 10.0, -25.0, 5.0),))
        ex.execute(plan, "Move to position (40, 10, -25) at 5 m/s", 1, snap())
        return ex

    def peer(x, y, vx=0.0):
        return SimpleNamespace(position=(x, y, -25.0), velocity=(vx, 0.0, 0.0))

    ex = executor(1)
    peers[0] = peer(10.0 + YIELD_RADIUS_M - 1, 10.0)  # the leader, hovering 4 m ahead
    vehicle.calls.clear()
    ex.tick()
    assert ex.active.yielding_to == 0 and vehicle.calls == ["hold"] and ex.yields == 1
    ex.tick()
    assert vehicle.calls == ["hold"]  # still stopped, not re-sent
    peers[0] = peer(10.0 + YIELD_RADIUS_M + 1, 10.0)  # moved on
    ex.tick()
    assert ex.active.yielding_to is None and vehicle.calls == ["hold", "goto"] and not ex.active.failed
    # Each stop is logged for the end record: when, where, for whom, on which leg, until when.
    assert list(ex.yield_log) == [{"t": 1.0, "for": 0, "cycle": 1, "waypoint": 0, "position": [10.0, 10.0, -25.0],
                                   "resumed_t": 1.0}]
    for p in (peer(7.0, 10.0), peer(11.0, 14.0)):  # behind, beside (76 degrees off the way)
        peers[0] = p
        ex.tick()
        assert ex.active.yielding_to is None
    head_on = peer(13.0, 10.0, vx=-2.0)
    peers.clear()
    peers[2] = head_on
    low = executor(0)
    low.tick()
    assert low.active.yielding_to is None  # UAV 0 has the right of way over UAV 2
    peers.clear()
    peers[0] = head_on
    high = executor(2)
    high.tick()
    assert high.active.yielding_to == 0
    # Converging from the side (off the cone): the higher index stops for the lower one, not the other way round.
    peers.clear()
    peers[0] = SimpleNamespace(position=(12.0, 13.0, -25.0), velocity=(0.0, -2.0, 0.0))  # 3.6 m off, 56 degrees
    side = executor(1)
    side.tick()
    assert side.active.yielding_to == 0
    peers.clear()
    peers[2] = SimpleNamespace(position=(12.0, 13.0, -25.0), velocity=(0.0, -2.0, 0.0))
    lower = executor(0)
    lower.tick()
    assert lower.active.yielding_to is None


def test_in_flight_a_formation_member_keeping_its_slot_on_the_same_leg_is_no_reason_to_stop():
    """A grid at 5 m spacing hovers with its rows 4.6-5.0 m apart, inside YIELD_RADIUS_M: on a leg every member flies
    slot to slot (guard.Plan.formation_gaps) the member ahead is stopped for only inside FORMATION_YIELD_FRACTION of
    the slots' distance, or when it closes faster than FORMATION_CLOSING_MS; a UAV outside the formation, as before."""
    from types import SimpleNamespace

    from uav_node.executor import FORMATION_CLOSING_MS, FORMATION_YIELD_FRACTION, YIELD_RADIUS_M, Executor
    from uav_node.guard import Action, Plan, Waypoint

    gap = 5.0
    own_velocity = {"v": (0.0, 0.0, 0.0)}
    peers: dict = {}
    vehicle = _FakeVehicle((10.0, 10.0, -25.0))

    def snap():
        return VehicleSnapshot(1.0, (10.0, 10.0, -25.0), own_velocity["v"], 0.0, 90.0, True, False, {})

    def executor(gaps):
        ex = Executor(vehicle, lambda: 1.0, snap, peers=lambda: dict(peers), index=4)
        plan = Plan(c.MoveTo(x=40, y=10, z=-25, speed_ms=5, keep_formation=True), Action.GOTO,
                    (Waypoint(40.0, 10.0, -25.0, 5.0),), speed_ms=5.0, formation_gaps=gaps)
        ex.execute(plan, "Move to position (40, 10, -25) at 5 m/s, maintain formation spacing", 1, snap())
        return ex

    def stops_for(ahead_m, gaps, own_vx=0.0):
        own_velocity["v"] = (own_vx, 0.0, 0.0)
        peers.clear()
        peers[1] = SimpleNamespace(position=(10.0 + ahead_m, 10.0, -25.0), velocity=(0.0, 0.0, 0.0))
        ex = executor(gaps)
        ex.tick()
        return ex.active.yielding_to == 1

    inside = FORMATION_YIELD_FRACTION * gap
    assert inside < 4.6 < YIELD_RADIUS_M
    assert not stops_for(4.6, ((1, gap),))  # the row ahead, hovering at its slot: fly on together
    assert stops_for(4.6, ())  # the same UAV, not a formation member on this leg: stop
    assert stops_for(inside - 0.2, ((1, gap),))  # well inside the slots' distance: stop
    assert stops_for(4.6, ((1, gap),), own_vx=FORMATION_CLOSING_MS + 0.5)  # closing fast: not keeping its slot
    assert not stops_for(4.6, ((1, gap),), own_vx=FORMATION_CLOSING_MS - 0.5)
    assert stops_for(4.6, ((2, gap),))  # the gap given is another member's


def test_near_its_waypoint_a_uav_stops_only_for_one_on_the_waypoint_itself():
    """Inside PASS_TOLERANCE_M of the waypoint the right of way's cone is no reason to stop (the next slot's member
    is near), but another UAV on the waypoint is: nearer to it than MIN_SEPARATION_M and than this UAV.  In an
    urban-8 run a member flew on into a slot 1.1 m from a neighbour still hovering over its pad."""
    from types import SimpleNamespace

    from uav_node.executor import PASS_TOLERANCE_M, Executor
    from uav_node.guard import MIN_SEPARATION_M, Action, Plan, Waypoint

    here = {"pos": (10.0, 10.0, -25.0)}
    peers: dict = {}
    vehicle = _FakeVehicle((10.0, 10.0, -25.0))
    slot = (11.2, 10.0, -25.0)  # 1.2 m ahead: inside the tolerance

    def snap():
        return VehicleSnapshot(1.0, here["pos"], (0.0, 0.0, 0.0), 0.0, 90.0, True, False, {})

    ex = Executor(vehicle, lambda: 1.0, snap, peers=lambda: dict(peers), index=3)
    ex.execute(Plan(c.SetFormation(shape="grid", spacing_m=5, heading_deg=0), Action.GOTO, (Waypoint(*slot, 5.0),)),
               "Form a grid formation with 5 m spacing, heading 0 degrees", 1, snap())
    assert 1.2 < PASS_TOLERANCE_M
    peers[6] = SimpleNamespace(position=(12.2, 10.0, -25.0), velocity=(0.0, 0.0, 0.0))  # 1.0 m past the slot
    ex.tick()
    assert ex.active.yielding_to == 6
    here["pos"] = (10.6, 10.0, -25.0)  # drifted while stopped: now nearer to the slot than the other
    ex.tick()
    assert ex.active.yielding_to == 6  # still stopped for it
    peers[6] = SimpleNamespace(position=(11.2 + MIN_SEPARATION_M + 0.5, 10.0, -25.0), velocity=(0.0, 0.0, 0.0))
    ex.tick()
    assert ex.active.yielding_to is None  # it has left the slot: carry on
    here["pos"] = (11.0, 10.0, -25.0)
    peers[6] = SimpleNamespace(position=(12.4, 10.0, -25.0), velocity=(0.0, 0.0, 0.0))  # the next slot's member
    ex.tick()
    assert ex.active.yielding_to is None  # 1.2 m from the slot, but this UAV is nearer: no stop


def test_a_speed_cap_during_a_tracked_formation_leg_leaves_the_leg_flying():
    """Reduce speed approved while a formation reroute is flown in time (uav_node.tracking): the leg stays the active
    execution and streams its setpoints at the capped speed; replaced by the cap, it was no longer ticked and the
    UAV stopped at its last setpoint."""
    from uav_node.executor import Executor
    from uav_node.guard import Action, Plan, Waypoint

    clock = {"t": 10.0}
    vehicle = _FakeVehicle((10.0, 10.0, -25.0))

    def snap():
        return VehicleSnapshot(clock["t"], (10.0, 10.0, -25.0), (0.0, 0.0, 0.0), 0.0, 90.0, True, False, {})

    ex = Executor(vehicle, lambda: clock["t"], snap)
    path = (Waypoint(20.0, 10.0, -25.0, 5.0), Waypoint(25.0, 15.0, -25.0, 5.0), Waypoint(25.0, 30.0, -25.0, 5.0))
    ex.execute(Plan(c.Reroute(zone="NFZ-1", x=25, y=30, z=-25), Action.GOTO, path, speed_ms=5.0,
                    formation_body=True), "Reroute around no-fly zone NFZ-1 to (25, 30, -25)", 1, snap())
    leg = ex.active
    assert leg.track is not None and vehicle.calls == ["goto"]
    cap = ex.execute(Plan(c.ReduceSpeed(speed_ms=2), Action.SET_SPEED, (), speed_ms=2.0),
                     "Reduce speed to 2 m/s due to low visibility", 2, snap())
    assert cap.complete and ex.active is leg and ex.speed_cap == 2.0
    clock["t"] = 11.0
    ex.tick()
    assert vehicle.calls == ["goto", "move_setpoint"] and leg.track.v_ref <= 2.0


def test_config_errors_name_the_field(tmp_path):
    def write(data) -> Path:
        p = tmp_path / "node.json"
        p.write_text(json.dumps(data) if not isinstance(data, str) else data)
        return p

    base = {"scenario": "urban-2", "key_dir": "keys", "source": "expert"}
    cfg = load_config(write(base))
    assert cfg.key_dir == tmp_path / "keys" and cfg.mavlink.address(1) == ("127.0.0.1", 14581)
    for data, message in [
        ({**base, "source": "magic"}, "source: Input should be 'secure', 'plaintext' or 'expert'"),
        ({**base, "source": "secure"}, "needs 'parties'"),
        ({**base, "perod_s": 1}, "perod_s: Extra inputs are not permitted"),
        ({**base, "mavlink": {"endpoint": "nowhere"}}, "mavlink: Value error, expected host:port"),
        ({**base, "period_s": -1}, "period_s: Input should be greater than 0"),
        ({**base, "source": "secure", "parties": {"addresses": ["a:1", "b:2"]}}, "parties.addresses"),
        ("{not json", "not valid JSON"),
    ]:
        with pytest.raises(ConfigError, match=None) as err:
            load_config(write(data))
        assert message in str(err.value), str(err.value)
    write({**base, "source": "plaintext", "model_dir": "no-model"})
    out = subprocess.run([_script("uav-node"), "run", "--uav-id", "0", "--config", str(tmp_path / "node.json")],
                         capture_output=True, text=True, env=_env(), timeout=60)
    assert out.returncode == 2 and "MAVLink signing key (privswarm keys init)" in out.stderr, out.stderr
    assert "the command model's weights (plaintext source)" in out.stderr, out.stderr
    write(base)
    out = subprocess.run([_script("uav-node"), "run", "--uav-id", "5", "--config", str(tmp_path / "node.json")],
                         capture_output=True, text=True, env=_env(), timeout=60)
    assert out.returncode == 2 and "UAV 5 is not in the swarm of 2" in out.stderr, out.stderr


# ------------------------------------------------------------------------------------------------
# Real processes
# ------------------------------------------------------------------------------------------------

def _start_sim(root: Path, scenario: Path, keys: Path, base: int, duration: float) -> subprocess.Popen:
    return subprocess.Popen([_script("swarm-sim"), "run", "--scenario", str(scenario), "--idle", "--keys-dir",
                             str(keys), "--base-port", str(base), "--duration", str(duration)],
                            cwd=root, env=_env(), stdout=open(root / "sim.out", "w"), stderr=subprocess.STDOUT)


def _start_node(root: Path, uav: int, config: Path) -> subprocess.Popen:
    return subprocess.Popen([_script("uav-node"), "run", "--uav-id", str(uav), "--config", str(config)], cwd=root,
                            env=_env(), stdout=open(root / f"node-{uav}.out", "w"), stderr=subprocess.STDOUT)


def _wait_port_open(proc: subprocess.Popen, out: Path, text: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while text not in (out.read_text() if out.exists() else ""):
        assert proc.poll() is None, f"exited early:\n{out.read_text()}"
        assert time.monotonic() < deadline, f"{text!r} not printed:\n{out.read_text()}"
        time.sleep(0.1)


def test_two_expert_nodes_fly_a_short_mission_over_signed_mavlink(tmp_path):
    root = tmp_path
    (root / "scenario.yaml").write_text(yaml.safe_dump(short_scenario()))
    subprocess.run([_script("privswarm"), "keys", "init", str(root / "keys"), "--uavs", "2"], check=True,
                   capture_output=True, env=_env(), timeout=60)
    mav, swarm = _free_udp_base(2), _free_udp_base(2)
    config = {"scenario": "scenario.yaml", "key_dir": "keys", "source": "expert", "period_s": 0.5,
              "log_dir": "logs", "mavlink": {"base_port": mav}, "swarm": {"base_port": swarm},
              "stop": {"max_wall_s": 75}}
    (root / "node.json").write_text(json.dumps(config))
    procs: list[subprocess.Popen] = []
    started = time.monotonic()
    try:
        sim = _start_sim(root, root / "scenario.yaml", root / "keys", mav, 150)
        procs.append(sim)
        _wait_port_open(sim, root / "sim.out", f"MAVLink uav-1: udp 127.0.0.1:{mav + 1} system id 2 (signed)")
        nodes = [_start_node(root, i, root / "node.json") for i in range(2)]
        procs += nodes
        for n in nodes:
            n.wait(90)
        flight_s = time.monotonic() - started
    finally:
        for p in reversed(procs):
            _stop(p, signal.SIGINT if p is procs[0] else signal.SIGTERM)
    sim_out = (root / "sim.out").read_text()
    outs = [(root / f"node-{i}.out").read_text() for i in range(2)]
    assert [n.returncode for n in nodes] == [0, 0], outs
    assert "collisions 0" in sim_out.splitlines()[-4] or "collisions 0" in sim_out, sim_out[-2000:]
    home = short_scenario()["swarm"]["homes"]
    for i in range(2):
        recs = _records(root / "logs", i)
        cycles = [r for r in recs if r["type"] == "cycle"]
        end = recs[-1]
        assert end["type"] == "end" and end["reason"] == "mission ended (landed)" and end["exit_code"] == 0, end
        assert end["beacons"]["accepted"] > 10 and end["beacons"]["bad_signature"] == 0
        assert end["mavlink"]["bad_signature"] == end["mavlink"]["unsigned"] == 0
        assert len(end["yield_events"]) == end["yields"]  # every stop to give way logged with its time
        decided = [r for r in cycles if "command" in r]
        assert decided and all(r["decision"] in ("approved", "continue") for r in decided), \
            [(r["cycle"], r["decision"], r.get("refusal_reason")) for r in decided if r["decision"] != "approved"]
        for r in decided:
            assert {"observe", "caption", "decide", "parse", "cycle"} <= set(r["timings_ms"]), r
            assert r["caption_chars"] == len(r["caption"]) > 0 and r["agrees_with_expert"]
            if r["decision"] == "approved":
                assert {"guard", "mavlink_send"} <= set(r["timings_ms"])
                assert r["mavlink"] and all(x.endswith(":ACCEPTED") for x in r["mavlink"]), r["mavlink"]
        kinds = [r["command_kind"] for r in decided if r["decision"] == "approved"]
        assert kinds[0] == "takeoff" and "formation" in kinds and "move" in kinds and "rth" in kinds, kinds
        assert decided[0]["mavlink"] == ["arm:ACCEPTED", "takeoff:ACCEPTED"]
        legs = [r["completed"] for r in cycles if "completed" in r and r["completed"]["command"].startswith("Move")]
        assert legs, "no commanded leg completed"
        phases = {r["phase"] for r in cycles}
        assert {"on_ground", "formation_change", "transit", "returning"} <= phases, phases
        assert any(r["peers"] for r in cycles), "never heard the other UAV"
        last = cycles[-1]
        assert last["decision"] == "mission_ended" and last["landed"]
        assert abs(last["position"][0] - home[i][0]) < 1.5 and abs(last["position"][1] - home[i][1]) < 1.5
        assert max(-r["position"][2] for r in cycles) > ALT - 0.6
        # stderr (docker compose logs): one line per cycle with its kind and the guard's decision, and never a
        # caption or a command's text (uav_node.cycle_log)
        lines = re.findall(rf"uav-{i} cycle=(\d+) phase=\w+ decision=(\w+)(?: kind=(\w+))?(?: guard=(\w+))?",
                           outs[i])
        assert len(lines) == len(cycles), outs[i][-2000:]
        assert any(d == g == "approved" and k == "takeoff" for _, d, k, g in lines), lines[:5]
        assert not any(t in outs[i] for r in decided for t in (r["caption"], r["command"])), outs[i][-2000:]
        assert f"uav-{i}: stopped (mission ended (landed))" in outs[i]
    print(f"\nexpert mission flown in {flight_s:.1f} s wall; cycles: "
          f"{[len([r for r in _records(root / 'logs', i) if r['type'] == 'cycle']) for i in range(2)]}")


def _onboard_dataset(path: Path, scenario, n: int = 300, seed: int = 0) -> None:
    """Captions of UAVs on their pads, as the node writes them, labelled by the expert (take off / stand down)."""
    cap = TelemetryCaptioner()
    rng = random.Random(seed)
    rows = []
    for _ in range(n):
        uav = rng.randrange(scenario.swarm.size)
        m = Mission(scenario, uav)
        hx, hy = scenario.swarm.homes[uav]
        v = _snap(0.0, (hx + rng.uniform(-0.3, 0.3), hy + rng.uniform(-0.3, 0.3), 0.0), landed=True, armed=False,
                  battery=float(rng.randrange(20, 101)))
        m.update(v, {})
        obs = m.observation(v, {})
        rows.append({"caption": cap.caption(obs), "command": c.render(expert_command(observation_state(obs)))})
    path.mkdir(parents=True)
    for name, part in (("train", rows[:240]), ("val", rows[240:280]), ("test", rows[280:])):
        (path / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in part))


def test_secure_node_gets_the_plaintext_models_command_and_parties_never_see_the_caption(tmp_path):
    from command_model.train import TrainConfig, train
    from protocol.pki.mavlink_keys import create_mavlink_keys
    from tests.harness.daemons import Daemons
    from uav_node.command_source import PlaintextSource

    root = tmp_path
    (root / "scenario.yaml").write_text(yaml.safe_dump(short_scenario()))
    scenario = parse_scenario(short_scenario())
    _onboard_dataset(root / "dataset", scenario)
    train(TrainConfig(dataset=str(root / "dataset"), out=str(root / "model"), epochs=6, batch_size=16,
                      eval_every=10, patience=50, n_layer=1, n_embd=64, n_head=2, n_positions=64, lr=1e-2,
                      warmup_ratio=0.1, threads=1))
    share = subprocess.run([_script("privswarm"), "model", "share", str(root / "model"), "--out",
                            str(root / "shares")], capture_output=True, text=True, env=_env(), timeout=120)
    assert share.returncode == 0, share.stderr
    # What the UAV gets of the model: the tokenizer and the architecture, never the weights.
    uav_model = root / "uav-model"
    uav_model.mkdir()
    for f in (root / "model").iterdir():
        if f.is_file() and (f.name.startswith(("tokenizer", "special_tokens")) or f.name == "config.json"):
            shutil.copy(f, uav_model / f.name)
    assert not list(uav_model.glob("*.safetensors"))
    d = Daemons(root / "parties", uavs=2, extra_args=("--model-shares", str(root / "shares")))
    procs: list[subprocess.Popen] = []
    try:
        create_mavlink_keys(d.keys.directory, 2)
        d.start()
        mav = _free_udp_base(2)
        sim = _start_sim(root, root / "scenario.yaml", d.keys.directory, mav, 120)
        procs.append(sim)
        _wait_port_open(sim, root / "sim.out", f"MAVLink uav-0: udp 127.0.0.1:{mav} system id 1 (signed)")
        config = {"scenario": str(root / "scenario.yaml"), "key_dir": str(d.keys.directory), "source": "secure",
                  "model_dir": str(uav_model), "period_s": 1.0, "log_dir": str(root / "logs"),
                  "mavlink": {"base_port": mav}, "swarm": {"base_port": _free_udp_base(2)},
                  "parties": {"deployment": d.deployment, "addresses": d.addresses, "timeout_s": 120}}
        (root / "node.json").write_text(json.dumps(config))
        node = _start_node(root, 0, root / "node.json")
        procs.append(node)
        deadline = time.monotonic() + 90
        while len([r for r in _records(root / "logs", 0) if "command" in r]) < 2:
            assert node.poll() is None, (root / "node-0.out").read_text()
            assert time.monotonic() < deadline, "two secure cycles did not finish in 90 s"
            time.sleep(0.2)
        node.send_signal(signal.SIGTERM)  # most likely in the middle of the third secure call
        node.wait(30)
        party_logs = [d.log(i) for i in range(3)]
    finally:
        for p in reversed(procs):
            _stop(p, signal.SIGINT if p is procs[0] else signal.SIGTERM)
        d.close()
    out = (root / "node-0.out").read_text()
    assert node.returncode == 0, out
    recs = _records(root / "logs", 0)
    end = recs[-1]
    assert end["type"] == "end" and end["reason"] == "signal SIGTERM" and end["exit_code"] == 0, end
    assert end["on_shutdown"] == ["hold:ACCEPTED"], end  # it was airborne: told to hold at exit
    cycles = [r for r in recs if r["type"] == "cycle" and "command" in r]
    assert len(cycles) >= 2
    plain = PlaintextSource(root / "model")
    for r in cycles:
        ref = plain.command(r["caption"])
        assert r["command"] == ref.text, (r["caption"], r["command"], ref.text)  # MPC-aware plaintext = secure
        assert r["prompt_tokens"] == ref.prompt_tokens and r["generated_tokens"] == ref.generated_tokens
        with contextlib.suppress(c.CommandParseError):
            assert c.parse(r["command"]) == c.parse(ref.text)
        assert {"tokenize", "share_wait", "reconstruct_detokenize", "parse", "cycle"} <= set(r["timings_ms"])
        assert len(r["upload_bytes"]) == 3
        for i, text in enumerate(party_logs):
            assert r["caption"] not in text and r["command"] not in text, f"party {i}'s log holds the caption"
    for i, text in enumerate(party_logs):
        assert "event=request" in text and "gpt2.generate" in text, f"party {i} served nothing"
    first = cycles[0]
    assert first["command"] == first["expert"] == f"Take off to {c.fmt(ALT)} m altitude"
    assert first["decision"] == "approved" and first["mavlink"] == ["arm:ACCEPTED", "takeoff:ACCEPTED"]
    assert cycles[1]["decision"] in ("continue", "approved", "refused")
    t = cycles[0]["timings_ms"]
    print(f"\nsecure cycle 1 ({cycles[0]['prompt_tokens']} prompt tokens, {cycles[0]['generated_tokens']} generated): "
          + ", ".join(f"{k} {v:.1f} ms" for k, v in t.items()) + f"; upload bytes {cycles[0]['upload_bytes']}")


def test_a_landing_refused_over_a_road_sends_the_uav_home(tmp_path):
    """The model asked to land over urban-4's car-2 road (a four-node plaintext run: the UAV was then driven over
    every lap): the guard refuses it and the node sends the UAV home, whose pad is clear of traffic."""
    sc = load_scenario("urban-4")
    home = sc.swarm.homes[0]
    node = _node_on_bench(tmp_path, sc, "urban-4", (home[0], home[1], 0.0))
    node.client.fly((35.5, 45.1, -10.0), 3000)
    node.mission.command_completed(c.TakeOff(altitude_m=sc.mission.altitude))
    node.source = _Script(["Land"])
    r = node.run_cycle()
    assert r["decision"] == "refused" and r["refusal_reason"] == "unsafe_landing", r
    assert r["failsafe"] == "unsafe_landing_return" and node.client.calls[-1] == "rtl", r
    assert node.client.calls.count("land") == 0


def test_a_command_is_judged_and_flown_from_where_the_vehicle_is_when_it_arrives(tmp_path):
    """A secure command takes tens of seconds; meanwhile the vehicle flew on. A plan laid from the position at the
    caption sent a UAV of a secure urban-4 demo back along a path nobody checked, into the mast M1."""
    sc = parse_scenario(short_scenario())
    node = _node_on_bench(tmp_path, sc, "urban-2", (5.0, 38.0, 0.0))
    node.client.fly((5.0, 38.0, -ALT), 3000)
    node.mission.command_completed(c.TakeOff(altitude_m=ALT))
    moved = (12.0, 40.0, -ALT)

    class Slow(_Script):
        def command(self, caption, state):
            node.client.fly(moved, 28000)  # 25 s later the vehicle is elsewhere
            return super().command(caption, state)

    node.source = Slow([f"Climb to {c.fmt(ALT + 5)} m altitude to clear obstacle"])
    r = node.run_cycle()
    assert r["position"] == [5.0, 38.0, -ALT]  # what the caption described
    assert r["decision"] == "approved", (r.get("refusal_reason"), r.get("refusal_detail"))
    assert r["judged_at"]["position"] == list(moved)
    assert r["plan_waypoints"] == [[moved[0], moved[1], -(ALT + 5)]]  # straight up from where it is now


def test_a_detour_is_planned_round_the_obstacle_where_the_rangefinder_sees_it_when_the_command_arrives(tmp_path):
    """The obstacle estimate is the vehicle's position plus the forward range: judged from the position at arrival
    with the range from the caption, the obstacle would sit as far beyond its place as the UAV flew meanwhile."""
    from dataclasses import replace
    from types import MappingProxyType

    from uav_node.world.scenario import DEFAULT_OBSTACLE_SIZE_M, ObstacleKind

    start = np.array(EN_ROUTE_START)
    node = _node_en_route(tmp_path)
    track = np.asarray(WAYPOINT[:2]) - start
    track /= np.linalg.norm(track)
    lateral = np.array([-track[1], track[0]])
    yaw = math.atan2(track[1], track[0])
    sx, sy, _ = DEFAULT_OBSTACLE_SIZE_M[ObstacleKind.CROSSING_AIRCRAFT]
    radius = math.hypot(sx, sy) / 2
    first_range, flown = 6.0, 3.0
    centre = start + (first_range + radius) * track  # where the obstacle is, seen at the caption and at arrival

    def sees(position, rng, t_ms):
        node.client.fly((*position, -ALT), t_ms)
        node.client.tel = replace(node.client.tel, attitude=(0.0, 0.0, yaw), velocity=(*(2.0 * track), 0.0),
                                  distances=MappingProxyType({0: rng}))

    sees(start, first_range, 4000)
    clearance = 3.0

    class Slow(_Script):
        def command(self, caption, state):
            sees(start + flown * track, first_range - flown, 5500)  # it flew on towards the obstacle meanwhile
            return super().command(caption, state)

    node.source = Slow([c.render(c.Detour(side="left", clearance_m=clearance))])
    r = node.run_cycle()
    assert "crossing the path at 6 m" in r["caption"]
    assert r["decision"] == "approved", (r.get("refusal_reason"), r.get("refusal_detail"))
    wps = np.array(r["plan_waypoints"])[:, :2] - start
    abeam = wps[np.argmax(np.abs(wps @ lateral))]  # the detour's widest point is beside the obstacle
    assert abs(abeam @ track - (first_range + radius)) < 1.0
    assert np.min(np.linalg.norm(wps + start - centre, axis=1)) >= radius + clearance - 0.1
