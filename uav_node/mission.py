"""The onboard mission layer of one UAV: the scenario's mission as a phase machine, and each cycle's Observation.

The command model decides what to do from a caption; the caption states the mission phase, the
next waypoint, the formation plan and the pending events, which only the vehicle can know.  This
module keeps that state for UAV `uav_id` of a scenario and turns telemetry into the captioner's
`Observation` (with its `MissionPlan`) every decision cycle.

Mission steps, from the scenario: a formation step first when the mission flies a formation
(the swarm forms up after take-off), then one step per mission waypoint, and a formation step
after each waypoint the scenario's `mission.formation_changes` names (the swarm re-forms into the
new formation there; `Mission.formation` is the formation of the last formation step reached).  A waypoint inside the
scenario's survey area is a survey point: the UAV holds there for `survey_dwell_s` before the step
counts as done.  Phases (`uav_node.language.mission_state.Phase`):

    on_ground --take-off done--> formation_change --formed--> transit --arrived--> [survey --held-->]
        transit ... --last step done--> returning --over home--> at_home --landed--> (ended)

- on_ground -> the first step: airborne no lower than TAKEOFF_TOLERANCE_M under the mission altitude,
  or the take-off command completed (whichever the node sees first).
- formation_change is done when a SetFormation this UAV flew has completed (its slot reached) and
  the formation is intact (every known member within the captioner's tolerance of its slot, the
  slots laid out by `uav_node.world.geometry` around the leader, `captioner.formation_intact`).
- transit is done when a MoveTo (or a Reroute) to the step's waypoint has completed: the vehicle
  reached the end of the guard's plan (its formation slot around the waypoint when it keeps
  formation) within the executor's tolerance.  At a survey point the phase becomes survey.
- survey is done when a Hold flown in the survey phase has lasted its duration.
- The swarm moves on together: a UAV leaves step k only when every peer heard from (its beacon,
  `uav_node.links.swarm_link`, not older than STALE_S) that is still stepping through the mission (on
  its pad before take-off, or flying it: not going home, not ended) has completed step k too; a
  silent peer is not waited for.  The formation is judged on the members flying the mission only
  (the Observation's `others`); the guard gets every known position, for separation.  While a UAV
  waits, the caption still says the phase of step k, so the model re-issues the step's command (a
  MoveTo to where the vehicle already is, a Hold, a SetFormation).
- returning: after the last step, or as soon as a ReturnToHome is approved (low battery, lost
  link, the model's own decision).  mission_complete: the mission duration (`duration_s`, mission
  time) ran out before the last step; the expert's answer to both is Return to home.  The
  formation is dissolved while going home (each UAV lands on its own pad).
- at_home: returning and within AT_HOME_RADIUS_M of the home pad, airborne (the expert: Land).
- ended: the vehicle landed after having flown, or a Land was approved on the ground (stand down).

Events (`scenario.mission.events`) fire at their mission time (seconds since the first update).
A tasking event (detection, operator inspect or monitor) goes to one UAV only, so two vehicles are
never sent to the same point (the guard does no time-parameterised deconfliction): the k-th
tasking event goes to UAV n - 1 - (k mod n), the followers first, so the leader keeps the
formation's reference.  Operator notes go to everyone and expire after NOTE_TTL_S.  A tasking
event is investigated, and leaves the caption, when an Inspect (or Orbit) of its location has
completed: the inspection point reached, or one full orbit flown.

Other UAVs' positions come from the swarm link's beacons; the rangefinder hits within
SWARM_HIT_MATCH_M of a known member are the swarm itself, not obstacles, and are dropped.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from uav_node import captioner as cap
from uav_node.guard import AirborneMixin
from uav_node.language import commands as c
from uav_node.language.mission_state import AT_HOME_TOLERANCE_M, Phase
from uav_node.language.mission_state import Event as EventFact
from uav_node.world import geometry as geo
from uav_node.world.scenario import Event as ScenarioEvent
from uav_node.world.scenario import EventKind as ScenarioEventKind
from uav_node.world.scenario import Scenario

TAKEOFF_TOLERANCE_M = 0.5  # take-off done within this of the mission altitude (the sim's is 0.3 m)
AT_HOME_RADIUS_M = 0.8  # inside the captioner's AT_HOME_TOLERANCE_M after its 0.1 m rounding
DEFAULT_SURVEY_DWELL_S = 10.0  # the scenario schema has no dwell time; a node config sets it
NOTE_TTL_S = 20.0  # an operator note stays in the captions this long (mission time)
TARGET_MATCH_M = 0.11  # a command's target is "the waypoint" / "the event" within the caption's 0.1 m grid
SWARM_HIT_MATCH_M = 1.5  # a ray hit this close to a known member is that member (X2 half-span + beacon lag)
SWARM_HIT_ALTITUDE_M = 2.0
GROUND_RETURN_M = 0.5  # a ray whose hit point (with the vehicle's roll and pitch) is this close to the ground hit it
# ... give or take the attitude's error at the range's instant: ATTITUDE (10 Hz) and DISTANCE_SENSOR (5 Hz) are not
# sampled together, and an X2 accelerating to cruise pitches by ~25 degrees within half a second.
ATTITUDE_ERROR_DEG = 5.0
# MAV_SENSOR_ORIENTATION of the DISTANCE_SENSOR messages -> the captioner's ray names (scenarios.sim.rangefinder).
ORIENTATION_RAYS = {0: "front", 1: "front_right", 2: "right", 3: "back_right", 4: "back", 5: "back_left",
                    6: "left", 7: "front_left", 25: "down"}
MAV_LANDED_STATE_ON_GROUND = 1
# The forward ray's hit is an obstacle on the path only when the UAV has a level leg to fly towards it: its next
# point (waypoint slot, task, home) is farther than LEG_MIN_M away, within AHEAD_CONE_DEG of the nose (the rays
# are 45 degrees apart: a leg between the front and a front-side ray still counts) and beyond the hit.
LEG_MIN_M = 1.0  # uav_node.executor.ARRIVE_TOLERANCE_M: closer than this the UAV is at its point, not flying a leg
AHEAD_CONE_DEG = 45.0
FLYING_THE_MISSION = ("formation_change", "transit", "survey")  # members the formation is judged on
STEPPING = ("on_ground", *FLYING_THE_MISSION)  # members the swarm waits for at a step (not going home, not ended)
ENDED = "ended"  # the phase a beacon carries once the mission has ended

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class VehicleSnapshot(AirborneMixin):
    """This UAV's telemetry at one instant, in the mission layer's terms."""

    t: float  # the mission clock, s (the vehicle's boot time, see node.py)
    position: Vec3
    velocity: Vec3
    yaw_deg: float
    battery_pct: float
    armed: bool
    landed: bool
    distances: Mapping[str, float] = field(default_factory=dict)  # ray name -> m (inf: nothing in range)
    roll_deg: float = 0.0
    pitch_deg: float = 0.0

    @classmethod
    def from_telemetry(cls, tel: object, t: float) -> VehicleSnapshot:
        """From a `uav_node.links.mavlink_client.Telemetry` that has a position (duck-typed)."""
        roll, pitch, yaw = (0.0, 0.0, 0.0) if tel.attitude is None else (math.degrees(a) for a in tel.attitude)
        yaw %= 360.0
        landed = (not tel.armed) or tel.landed_state == MAV_LANDED_STATE_ON_GROUND
        distances = {ORIENTATION_RAYS[o]: float(d) for o, d in tel.distances.items() if o in ORIENTATION_RAYS}
        return cls(t, tuple(map(float, tel.position)), tuple(map(float, tel.velocity or (0.0, 0.0, 0.0))), yaw,
                   100.0 if tel.battery_pct is None else float(tel.battery_pct), bool(tel.armed), bool(landed),
                   distances, roll, pitch)



@dataclass(frozen=True)
class Step:
    kind: str  # "formation" or "waypoint"
    waypoint: Vec3 | None = None
    survey: bool = False
    formation: geo.FormationLayout | None = None  # formation steps: the formation to form


@dataclass
class MissionEvent:
    """One scenario event and what became of it on this UAV."""

    index: int
    spec: ScenarioEvent
    assignee: int | None  # None: every UAV (operator notes)
    status: str = "scheduled"  # scheduled -> pending -> done | expired; "elsewhere": another UAV's task
    fired_at: float | None = None
    done_at: float | None = None

    @property
    def tasking(self) -> bool:
        return self.spec.kind is not ScenarioEventKind.OPERATOR_NOTE

    def fact(self) -> EventFact:
        return cap.event_from_scenario(self.spec)


def _body_to_ned(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """Rotation from body FRD to NED for ZYX Euler angles (MAVLink ATTITUDE's roll, pitch, yaw)."""
    r, p, y = (math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                     [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                     [-sp, sr * cp, cr * cp]])


def assign_events(events: Sequence[ScenarioEvent], swarm_size: int) -> list[tuple[ScenarioEvent, int | None]]:
    """Each event with its UAV: the k-th tasking event to UAV n - 1 - (k mod n); notes to everyone (None)."""
    out, k = [], 0
    for e in events:
        if e.kind is ScenarioEventKind.OPERATOR_NOTE:
            out.append((e, None))
        else:
            out.append((e, swarm_size - 1 - (k % swarm_size)))
            k += 1
    return out


def _close(a: Sequence[float], b: Sequence[float], tol: float = TARGET_MATCH_M) -> bool:
    return all(abs(float(x) - float(y)) <= tol for x, y in zip(a, b, strict=True))


class Mission:
    """The mission of UAV `uav_id` in `scenario` (see the module docstring)."""

    def __init__(self, scenario: Scenario, uav_id: int, *, survey_dwell_s: float = DEFAULT_SURVEY_DWELL_S,
                 duration_s: float | None = None, ceiling_m: float = c.MAX_ALTITUDE_M) -> None:
        if not 0 <= uav_id < scenario.swarm.size:
            raise ValueError(f"UAV {uav_id} is not in the swarm of {scenario.swarm.size} of scenario "
                             f"{scenario.name}")
        if survey_dwell_s <= 0:
            raise ValueError("survey_dwell_s must be positive")
        ms = scenario.mission
        if ms.altitude > ceiling_m:
            raise ValueError(f"mission altitude {ms.altitude:g} m is above the {ceiling_m:g} m ceiling")
        self.scenario, self.uav_id, self.n = scenario, uav_id, scenario.swarm.size
        self.survey_dwell_s, self.duration_s, self.ceiling_m = survey_dwell_s, duration_s, ceiling_m
        self.altitude_m, self.cruise_speed_ms = ms.altitude, ms.cruise_speed
        hx, hy = scenario.swarm.homes[uav_id]
        self.home: Vec3 = (float(hx), float(hy), 0.0)
        first = geo.FormationLayout.of(ms.formation) if ms.formation is not None else None
        area = ms.survey_area
        changes = {f.after_waypoint: geo.FormationLayout.of(f) for f in ms.formation_changes}
        steps = [Step("formation", formation=first)] if first is not None else []
        for k, w in enumerate(ms.waypoints):
            inside = (area is not None and abs(w[0] - area.x) <= area.size_x / 2
                      and abs(w[1] - area.y) <= area.size_y / 2)
            steps.append(Step("waypoint", (float(w[0]), float(w[1]), float(w[2])), inside))
            if k in changes:
                steps.append(Step("formation", formation=changes[k]))
        self.steps: tuple[Step, ...] = tuple(steps)
        self.events = [MissionEvent(k, e, who) for k, (e, who) in enumerate(assign_events(ms.events, self.n))]
        self.phase = Phase.ON_GROUND
        self.step = 0  # index into steps; len(steps): past the last one
        self.reached = 0  # steps completed (what the beacons carry)
        self.t0: float | None = None
        self.now: float = 0.0
        self.flown = False
        self.ended = False
        self.end_reason: str | None = None
        self._formed = False  # a SetFormation completed in this formation step
        self.survey_since: float | None = None

    # ------------------------------------------------------------------ clock and state
    @property
    def mission_time(self) -> float:
        return 0.0 if self.t0 is None else self.now - self.t0

    @property
    def current_step(self) -> Step | None:
        return self.steps[self.step] if self.step < len(self.steps) else None

    @property
    def formation(self) -> geo.FormationLayout | None:
        """The formation in force: the last formation step's at or before the current step (the first one's
        before take-off; None once going home, or for a mission without a formation)."""
        upto = self.steps[: min(self.step, len(self.steps) - 1) + 1] if self.steps else ()
        layouts = [s.formation for s in upto if s.kind == "formation"]
        return layouts[-1] if layouts else None

    def _next_waypoint_step(self) -> int | None:
        return next((k for k in range(self.step, len(self.steps)) if self.steps[k].kind == "waypoint"), None)

    @property
    def waypoint_index(self) -> int | None:
        """Index (in scenario.mission.waypoints) of the waypoint the mission flies to next; None once past them."""
        k = self._next_waypoint_step()
        return None if k is None else sum(1 for s in self.steps[:k] if s.kind == "waypoint")

    def next_waypoint(self) -> Vec3 | None:
        k = self._next_waypoint_step()
        return None if k is None else self.steps[k].waypoint

    @property
    def going_home(self) -> bool:
        return self.phase in (Phase.RETURNING, Phase.MISSION_COMPLETE, Phase.AT_HOME)

    def status(self) -> dict:
        return {"phase": self.phase.value, "step": self.step, "steps": len(self.steps), "reached": self.reached,
                "waypoint_index": self.waypoint_index, "mission_time_s": round(self.mission_time, 2),
                "ended": self.ended, "end_reason": self.end_reason,
                "events": {e.index: e.status for e in self.events if e.status != "scheduled"}}

    def beacon_state(self, v: VehicleSnapshot) -> dict:
        return {"pos": v.position, "vel": v.velocity, "landed": v.landed,
                "phase": ENDED if self.ended else self.phase.value, "reached": self.reached}

    @staticmethod
    def formation_members(peers: Mapping[int, object]) -> dict[int, object]:
        """The peers flying the mission: those the formation is judged on (not on the pad, going home or done)."""
        return {k: p for k, p in peers.items() if getattr(p, "phase", "transit") in FLYING_THE_MISSION}

    # ------------------------------------------------------------------ transitions
    def _enter_step(self, k: int, why: str) -> str:
        self.step = k
        self._formed = False
        self.survey_since = None
        step = self.current_step
        if step is None:
            self.phase = Phase.RETURNING
        else:
            self.phase = Phase.FORMATION_CHANGE if step.kind == "formation" else Phase.TRANSIT
        return f"{why}: step {k} -> {self.phase.value}"

    def _end(self, reason: str) -> str:
        self.ended, self.end_reason = True, reason
        self.phase = Phase.ON_GROUND
        return f"mission ended: {reason}"

    def formation_intact(self, v: VehicleSnapshot, peers: Mapping[int, object]) -> bool:
        if self.formation is None:
            return True
        shim = SimpleNamespace(swarm_size=self.n, uav_id=self.uav_id, position=v.position,
                               others={k: p.position for k, p in self.formation_members(peers).items()})
        return cap.formation_intact(shim, self.formation)

    def _fire_events(self) -> list[str]:
        out = []
        t = self.mission_time
        for e in self.events:
            if e.status == "scheduled" and t >= e.spec.t_s:
                e.fired_at = self.now
                mine = e.assignee is None or e.assignee == self.uav_id
                e.status = "pending" if mine else "elsewhere"
                out.append(f"event {e.index} ({e.spec.kind.value}) fired: "
                           f"{'for this UAV' if mine else f'for UAV {e.assignee}'}")
            elif e.status == "pending" and not e.tasking and t > e.spec.t_s + NOTE_TTL_S:
                e.status = "expired"
                out.append(f"event {e.index} (operator note) expired")
        return out

    def update(self, v: VehicleSnapshot, peers: Mapping[int, object]) -> list[str]:
        """Advance the phase machine with this cycle's telemetry and the peers' beacons; returns what changed."""
        self.now = v.t
        if self.t0 is None:
            self.t0 = v.t
        out = self._fire_events()
        if self.ended:
            return out
        if v.airborne:
            self.flown = True
        elif self.flown and v.landed:
            out.append(self._end("landed"))
            return out
        ph = self.phase
        if ph is Phase.ON_GROUND:
            if v.airborne and v.altitude_m >= self.altitude_m - TAKEOFF_TOLERANCE_M:  # an overshoot is up too
                out.append(self._enter_step(0, "take-off done"))
        elif ph in (Phase.FORMATION_CHANGE, Phase.TRANSIT, Phase.SURVEY):
            if self.duration_s is not None and self.mission_time >= self.duration_s:
                self.phase = Phase.MISSION_COMPLETE
                out.append(f"mission time {self.mission_time:.1f} s is up: mission_complete")
            else:
                if (ph is Phase.FORMATION_CHANGE and self._formed and self.reached <= self.step
                        and self.formation_intact(v, peers)):
                    self.reached = self.step + 1
                    out.append(f"step {self.step} done: formation formed")
                if self.reached > self.step:
                    waiting = sorted(k for k, p in peers.items()
                                     if p.reached <= self.step and getattr(p, "phase", "transit") in STEPPING)
                    if not waiting:
                        out.append(self._enter_step(self.step + 1, "swarm done"))
        elif ph in (Phase.RETURNING, Phase.MISSION_COMPLETE):
            off = math.hypot(v.position[0] - self.home[0], v.position[1] - self.home[1])
            if v.airborne and off <= AT_HOME_RADIUS_M:
                self.phase = Phase.AT_HOME
                out.append("over the home pad: at_home")
        elif ph is Phase.AT_HOME:
            if math.hypot(v.position[0] - self.home[0], v.position[1] - self.home[1]) > AT_HOME_TOLERANCE_M:
                self.phase = Phase.RETURNING
                out.append("drifted off the home pad: returning")
        return out

    def command_started(self, cmd: c._Command, airborne: bool) -> list[str]:
        """An approved command is being flown."""
        if isinstance(cmd, c.ReturnToHome) and self.phase not in (Phase.RETURNING, Phase.AT_HOME):
            left = len(self.steps) - self.step
            self.phase = Phase.RETURNING
            return ["return to home approved: returning" + (f" ({left} steps not flown)" if left > 0 else "")]
        if isinstance(cmd, c.Land) and not airborne and not self.ended:
            return [self._end("stood down (Land on the ground)")]
        return []

    def command_completed(self, cmd: c._Command) -> list[str]:
        """A flown command reached its end (see uav_node.executor.Executor for when each kind is complete)."""
        out: list[str] = []
        step = self.current_step
        if isinstance(cmd, c.TakeOff) and self.phase is Phase.ON_GROUND and not self.ended:
            self.flown = True
            out.append(self._enter_step(0, "take-off done"))
        elif isinstance(cmd, c.SetFormation) and self.phase is Phase.FORMATION_CHANGE:
            self._formed = True
        elif isinstance(cmd, (c.MoveTo, c.Reroute)) and self.phase is Phase.TRANSIT and step is not None:
            if step.waypoint is not None and _close((cmd.x, cmd.y, cmd.z), step.waypoint):
                if step.survey:
                    self.phase, self.survey_since = Phase.SURVEY, self.now
                    out.append(f"arrived at survey point {self.waypoint_index}: survey")
                elif self.reached <= self.step:
                    self.reached = self.step + 1
                    out.append(f"step {self.step} done: arrived at waypoint {self.waypoint_index}")
        elif isinstance(cmd, c.Hold) and self.phase is Phase.SURVEY and self.reached <= self.step:
            self.reached = self.step + 1
            out.append(f"step {self.step} done: surveyed waypoint {self.waypoint_index}")
        elif isinstance(cmd, (c.Inspect, c.Orbit)):
            for e in self.events:
                if e.status == "pending" and e.tasking and e.spec.location is not None and _close(
                        (cmd.x, cmd.y), e.spec.location):
                    e.status, e.done_at = "done", self.now
                    out.append(f"event {e.index} investigated")
                    break
        return out

    # ------------------------------------------------------------------ the captioner's inputs
    def plan(self) -> cap.MissionPlan:
        alt = self.altitude_m
        if self.going_home:
            waypoint, formation = (self.home[0], self.home[1], -alt), None
        else:
            nxt = self.next_waypoint()
            waypoint = nxt if nxt is not None else (self.home[0], self.home[1], -alt)
            formation = self.formation
        task = None if self.going_home else self._task_point()
        return cap.MissionPlan(phase=self.phase, waypoint=waypoint, cruise_speed_ms=self.cruise_speed_ms,
                               mission_altitude_m=alt, ceiling_m=self.ceiling_m, survey_dwell_s=self.survey_dwell_s,
                               formation=formation, task=task)

    def _task_point(self) -> tuple[float, float] | None:
        """The point of the first pending tasking event (the one the caption states), if any."""
        tasks = (e for e in self.events if e.status == "pending" and e.tasking and e.spec.location is not None)
        pending = sorted(tasks, key=lambda e: (e.spec.t_s, e.index))
        return (float(pending[0].spec.location[0]), float(pending[0].spec.location[1])) if pending else None

    def pending_events(self) -> list[EventFact]:
        pending = sorted((e for e in self.events if e.status == "pending"), key=lambda e: (e.spec.t_s, e.index))
        return [e.fact() for e in pending]

    def obstacle_hits(self, v: VehicleSnapshot, others: Mapping[int, Sequence[float]]) -> dict[str, cap.RangeHit]:
        """The rangefinder hits, identified against the map, without ground returns and known swarm members.

        The rays are fixed to the airframe, so a vehicle pitched forward to accelerate sees the
        ground with its "horizontal" front ray (at 6 m up and 24 degrees of pitch, 15 m ahead): a
        hit whose point, with the vehicle's roll and pitch, lies within GROUND_RETURN_M plus
        range * sin(ATTITUDE_ERROR_DEG) of the ground is the ground.  (The price: a car seen from
        a few metres up, on take-off or landing, is taken for the ground too.)
        """
        p = np.asarray(v.position, dtype=float)
        rot = _body_to_ned(v.roll_deg, v.pitch_deg, v.yaw_deg)
        kept = {}
        for name, d in v.distances.items():
            if name not in cap.RAY_YAW_DEG or not math.isfinite(d):
                continue
            a = math.radians(cap.RAY_YAW_DEG[name])
            hit3 = p + d * (rot @ np.array([math.cos(a), math.sin(a), 0.0]))
            if hit3[2] > -(GROUND_RETURN_M + d * math.sin(math.radians(ATTITUDE_ERROR_DEG))):
                continue
            fwd, _ = geo.heading_vectors(v.yaw_deg + cap.RAY_YAW_DEG[name])
            hit = p[:2] + d * fwd
            member = any(math.hypot(hit[0] - q[0], hit[1] - q[1]) <= SWARM_HIT_MATCH_M
                         and abs(p[2] - q[2]) <= SWARM_HIT_ALTITUDE_M for q in others.values())
            if not member:
                kept[name] = d
        return cap.identify_hits(v.position, v.yaw_deg, kept, self.scenario.buildings)

    def path_target(self, v: VehicleSnapshot, peers: Mapping[int, object] | None = None) -> tuple[float, float]:
        """Where this UAV's next level leg goes: nowhere on its pad, taking off or holding over a survey point (its
        own position); else its pending task's point, home, its slot around the leader while forming up, or its
        slot around the waypoint."""
        here = (v.position[0], v.position[1])
        if self.phase is Phase.ON_GROUND or self.phase is Phase.SURVEY:
            return here
        if self.going_home:
            return self.home[0], self.home[1]
        task = self._task_point()
        if task is not None:
            return task
        if self.phase is Phase.FORMATION_CHANGE and self.formation is not None:
            if self.uav_id == 0:
                return here
            lead = (peers or {}).get(0)
            if lead is not None:
                slot = geo.formation_target(lead.position, self.formation, self.n, self.uav_id)
                return float(slot[0]), float(slot[1])
        wp = self.next_waypoint()
        if wp is None:
            return self.home[0], self.home[1]
        if self.formation is not None and self.n > 1:
            slot = geo.formation_target(wp, self.formation, self.n, self.uav_id)
            return float(slot[0]), float(slot[1])
        return wp[0], wp[1]

    def obstacle_on_path(self, v: VehicleSnapshot, hits: Mapping[str, cap.RangeHit],
                         peers: Mapping[int, object] | None = None) -> dict[str, cap.RangeHit]:
        """The hits without the forward one when it is not on the path ahead (see LEG_MIN_M): a UAV descending onto
        its inspection point beside a tower, or hovering at its slot facing a wall, has nothing ahead to climb over
        (it climbed, then came down to look again, for ever); nor has one taking off or forming up beside a mast
        (the plaintext model, never shown an obstacle on the pad, answered Climb, Land and Take off in turn)."""
        front = hits.get(cap.AHEAD_RAY)
        if front is None:
            return dict(hits)
        tx, ty = self.path_target(v, peers)
        dx, dy = tx - v.position[0], ty - v.position[1]
        leg = math.hypot(dx, dy)
        off = abs((math.degrees(math.atan2(dy, dx)) - v.yaw_deg + 180.0) % 360.0 - 180.0) if leg > 0 else 180.0
        if leg > LEG_MIN_M and off <= AHEAD_CONE_DEG and front.distance_m < leg:
            return dict(hits)
        return {k: h for k, h in hits.items() if k != cap.AHEAD_RAY}

    def observation(self, v: VehicleSnapshot, peers: Mapping[int, object], *, link_pct: float = 100.0
                    ) -> cap.Observation:
        """This cycle's Observation for the captioner (call `update` first)."""
        sc = self.scenario
        others = {k: tuple(p.position) for k, p in peers.items() if k != self.uav_id}
        members = {k: others[k] for k in self.formation_members(peers) if k in others}
        gust = sc.wind.gusts.sigma if sc.wind.gusts.sigma > 0 else None
        return cap.Observation(
            uav_id=self.uav_id, swarm_size=self.n, position=v.position, velocity=v.velocity,
            battery_pct=v.battery_pct, link_pct=link_pct, home=self.home[:2], plan=self.plan(), landed=v.landed,
            obstacles=self.obstacle_on_path(v, self.obstacle_hits(v, others), peers), movers_tracked=0,
            no_fly_zones=tuple(sc.no_fly_zones),
            events=tuple(self.pending_events()), others=members, visibility_pct=sc.visibility_pct,
            wind_ned=tuple(sc.wind.mean), gust_ms=gust, time_of_day=time.strftime("%H:%M"),
            building_count=len(sc.buildings))
