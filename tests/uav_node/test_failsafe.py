"""The failsafe timer: an airborne UAV holds, then returns home, when the MPC service is lost during a call, and
goes home on a low battery without waiting for the command; on the node, with its guard and executor."""

from __future__ import annotations

import threading
from dataclasses import replace

import pytest

from tests.uav_node.test_node import ALT, _node_on_bench, short_scenario
from uav_node.command_source import SourceResult
from uav_node.failsafe import Action, FailsafeTimer
from uav_node.language import commands as c
from uav_node.language.mission_state import Phase
from uav_node.world.scenario import parse_scenario

PERIOD_S = 1.0
LOST_CYCLES = 3


def _timer() -> FailsafeTimer:
    return FailsafeTimer(return_after_s=LOST_CYCLES * PERIOD_S, reserve_pct=30.0)


def _decide(t: FailsafeTimer, now: float, **kw) -> Action:
    args = {"in_call": True, "airborne": True, "going_home": False, "battery_pct": 80.0, "service_lost": False}
    return t.decide(now, **(args | kw))


def test_a_lost_service_holds_at_once_then_returns_home_after_the_lost_link_time():
    t = _timer()
    assert _decide(t, 0.0) is Action.NONE
    assert _decide(t, 0.5, service_lost=True) is Action.HOLD
    assert _decide(t, 1.0, service_lost=True) is Action.NONE  # held already
    assert _decide(t, 3.4, service_lost=True) is Action.NONE
    assert _decide(t, 3.5, service_lost=True) is Action.RETURN  # lost for LOST_CYCLES periods
    assert _decide(t, 4.0, service_lost=True) is Action.NONE


def test_a_service_back_in_time_clears_the_loss():
    t = _timer()
    assert _decide(t, 0.0, service_lost=True) is Action.HOLD
    assert _decide(t, 1.0) is Action.NONE
    assert _decide(t, 2.5, service_lost=True) is Action.HOLD  # a new loss: its own hold, its own clock
    assert _decide(t, 5.0, service_lost=True) is Action.NONE
    assert _decide(t, 5.5, service_lost=True) is Action.RETURN


@pytest.mark.parametrize("state", [{"in_call": False}, {"airborne": False}, {"going_home": True}])
def test_nothing_on_the_ground_going_home_or_between_calls(state):
    t = _timer()
    assert _decide(t, 0.0, service_lost=True, battery_pct=10.0, **state) is Action.NONE


def test_a_battery_below_the_reserve_sends_the_uav_home_during_a_call_once():
    assert _decide(_timer(), 0.0, battery_pct=30.0) is Action.NONE
    t = _timer()
    assert _decide(t, 0.0, battery_pct=29.9) is Action.LOW_BATTERY_RETURN
    assert _decide(t, 0.5, battery_pct=29.8) is Action.NONE  # a return the guard refused is not retried each tick
    assert _decide(t, 1.0, battery_pct=29.8, in_call=False) is Action.NONE
    assert _decide(t, 1.5, battery_pct=29.7) is Action.LOW_BATTERY_RETURN  # the next call tries again


class _SlowSecure:
    """A source whose call does not return until released, and whose presence tracker can lose a party."""

    name = "secure"

    def __init__(self, answer: str) -> None:
        self.answer, self.release, self.missing = answer, threading.Event(), set()

    def command(self, caption, state):
        self.release.wait(30)
        return SourceResult(self.answer, {})

    def missing_parties(self):
        return set(self.missing)

    def close(self):
        pass


def _airborne_node(tmp_path, **config):
    node = _node_on_bench(tmp_path, parse_scenario(short_scenario()), "urban-2", (5.0, 38.0, 0.0),
                          period_s=PERIOD_S, lost_link_cycles=LOST_CYCLES, **config)
    node.client.fly((5.0, 38.0, -ALT), 3000)
    node.mission.command_completed(c.TakeOff(altitude_m=ALT))
    return node


def _cycle_in_background(node):
    box = {}
    t = threading.Thread(target=lambda: box.setdefault("rec", node.run_cycle()), daemon=True)
    t.start()
    for _ in range(200):
        if node._call_started is not None:
            return t, box
        t.join(0.01)
    raise AssertionError("the cycle never called its source")


def test_the_node_holds_then_returns_home_while_its_call_waits_on_a_lost_party(tmp_path):
    node = _airborne_node(tmp_path)
    node.source = _SlowSecure("Hold position for 5 s")
    t, box = _cycle_in_background(node)
    start = node._call_started
    assert node.failsafe_tick(start + 0.5) is None  # every party present: a slow call is only slow
    node.source.missing = {"party-2"}
    rec = node.failsafe_tick(start + 1.0)
    assert rec["failsafe"] == "mpc_lost_hold" and rec["missing_parties"] == ["party-2"]
    assert node.client.calls[-1] == "hold" and rec["in_call_s"] == pytest.approx(1.0, abs=0.01)
    assert node.failsafe_tick(start + 2.0) is None
    rec = node.failsafe_tick(start + 1.0 + LOST_CYCLES * PERIOD_S)
    assert rec["trigger"] == "mpc_lost_return" and rec["failsafe"] == "lost_link_return", rec
    assert node.client.calls[-1] == "rtl" and node.mission.phase is Phase.RETURNING
    node.source.release.set()  # the late command, captioned before the return, must not undo it
    t.join(10)
    assert box["rec"]["decision"] == "superseded_by_failsafe" and box["rec"]["command"] == "Hold position for 5 s"
    assert node.client.calls[-1] == "rtl" and node.mission.phase is Phase.RETURNING


def test_the_node_goes_home_on_a_low_battery_without_waiting_for_its_call(tmp_path):
    node = _airborne_node(tmp_path)
    node.source = _SlowSecure("Return to home")
    t, box = _cycle_in_background(node)
    node.client.tel = replace(node.client.tel, battery_pct=22.0)
    rec = node.failsafe_tick(node._call_started + 0.5)
    assert rec["failsafe"] == "low_battery_return" and rec["mavlink"] == ["rtl:ACCEPTED"], rec
    assert node.mission.phase is Phase.RETURNING
    node.source.release.set()
    t.join(10)
    assert box["rec"]["decision"] == "continue"  # the model's own return home is the plan already flown
