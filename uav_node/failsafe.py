"""The node's failsafe timer: what an airborne UAV does on its own while it waits for a command.

Why: a secure command can take tens of seconds, and the decision cycle waits for it. A UAV that judged its
battery and its link to the parties only when a command arrived would hover on a flat pack, or fly its last
plan on, for as long as the call lasted (the whole timeout when a party is down). So a timer beside the cycle
checks, every `tick_s`, while a source call is in flight:

- **Low battery**: below the guard's return reserve (guard.RETURN_RESERVE_PCT) the UAV goes home at once, as the
  guard would send it home on the next refused command (PX4's COM_LOW_BAT_ACT = Return).
- **Lost MPC service**: from the moment the source reports a party missing (its presence tracker: the party's
  liveliness token is gone), the UAV holds (within one tick, so at most `tick_s` + the detection itself), and if
  the service is still lost after `return_after_s` it returns home (the standard lost-link procedure: hold,
  then return). A service that comes back before that clears the state; the cycle then carries on as usual.

Between calls the cycle itself applies the same rules (node.UavNode._source_failed and the guard's low-battery
refusal), so the timer acts only during a call. Decisions here are pure (time and state in, an action out), so
they are tested without threads; node.UavNode runs them on its watchdog thread and executes the action.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

DEFAULT_TICK_FRACTION = 0.5
"""The timer ticks twice per decision period, so an action starts within 2 periods of its cause (issue 32's
bound: a failsafe within 2 decision periods of losing the MPC service)."""


class Action(str, Enum):
    NONE = "none"
    HOLD = "mpc_lost_hold"
    RETURN = "mpc_lost_return"
    LOW_BATTERY_RETURN = "low_battery_return"


@dataclass
class FailsafeTimer:
    """The timer's state: when the MPC service was first seen lost, and what it already did about it."""

    return_after_s: float
    """How long the service may stay lost before the UAV returns home (lost_link_cycles x period_s)."""
    reserve_pct: float
    lost_since: float | None = None
    held: bool = False
    returned: bool = False
    low_battery_acted: bool = False

    def decide(self, now: float, *, in_call: bool, airborne: bool, going_home: bool, battery_pct: float,
               service_lost: bool) -> Action:
        """The action for this tick (each action at most once per loss or per call below the reserve; nothing on
        the ground or going home)."""
        if not service_lost:
            self.lost_since, self.held, self.returned = None, False, False
        elif self.lost_since is None:
            self.lost_since = now
        if not in_call or battery_pct >= self.reserve_pct:
            self.low_battery_acted = False  # once per call below the reserve (a refused return is not retried)
        if not in_call or not airborne or going_home:
            return Action.NONE
        if battery_pct < self.reserve_pct and not self.low_battery_acted:
            self.low_battery_acted = True
            return Action.LOW_BATTERY_RETURN
        if self.lost_since is None:
            return Action.NONE
        if not self.returned and now - self.lost_since >= self.return_after_s:
            self.returned = True
            return Action.RETURN
        if not self.held:
            self.held = True
            return Action.HOLD
        return Action.NONE
