"""A scripted companion for the simulator: the swarm flies the mission waypoints together, then lands at home.

Why: `swarm-sim run` and the benchmark need the swarm airborne and busy without the MAVLink
and command-model layers.  Each UAV flies the mission waypoints shifted by its home pad's
offset from the swarm's centre, and the swarm moves on to the next waypoint only when every
UAV has reached the current one, so the pad layout is kept all the way and UAVs stay apart
(a plain RTL from each UAV's own position would cross their paths).  It is the companion
too: every call sends a heartbeat, so the link-loss failsafe stays quiet.
"""

from __future__ import annotations

import numpy as np

from scenarios.sim.autopilot import Mode
from scenarios.sim.swarm_sim import SwarmSim

WAYPOINT_REACHED_M = 1.5  # close enough to a waypoint for the swarm to move on


class DemoFlight:
    """Call it every simulated second or so (`SwarmSim.run(on_tick=...)`)."""

    def __init__(self, sim: SwarmSim) -> None:
        sc = sim.scenario
        homes = np.array(sc.swarm.homes, dtype=float)
        offsets = homes - homes.mean(axis=0)
        altitude = sc.mission.altitude
        legs = [np.array(w, dtype=float) for w in sc.mission.waypoints]
        # Each leg: one target per UAV.  The last leg is back over the home pads at the return-to-launch altitude
        # (the scenario's clearance over the buildings on the way home).
        self.targets = [np.column_stack([w[:2] + offsets, np.full(sim.n, w[2])]) for w in legs]
        self.targets.append(np.column_stack([homes, np.full(sim.n, -sc.mission.rtl_altitude)]))
        self.leg = -1  # -1: taking off; len(targets): landing
        for drone in sim.drones:
            drone.arm()
            drone.takeoff(altitude)

    @property
    def done(self) -> bool:
        return self.leg >= len(self.targets)

    def __call__(self, sim: SwarmSim) -> None:
        for drone in sim.drones:
            drone.heartbeat()
        active = sim.autopilot.armed  # a UAV that crashed or ran flat does not hold the swarm back
        if self.leg == -1:
            ready = bool(np.all(sim.autopilot.mode[active] == Mode.HOLD))
        elif self.leg < len(self.targets):
            dist = np.linalg.norm(sim.pos - self.targets[self.leg], axis=1)
            ready = bool(np.all(dist[active] < WAYPOINT_REACHED_M))
        else:
            return
        if not ready:
            return
        self.leg += 1
        for i, drone in enumerate(sim.drones):
            if not active[i]:
                continue
            if self.leg < len(self.targets):
                drone.goto(*self.targets[self.leg][i])
            else:
                drone.land()
