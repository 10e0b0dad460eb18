"""Wind on every UAV: a mean wind plus seeded gusts, felt as aerodynamic drag on the airframe.

Why drag and not a force field: the force a UAV feels depends on its airspeed (wind minus
ground velocity), so the same model also damps fast flight in still air, and a UAV flying
into the wind works harder.  The simulator applies the force at the centre of mass
(MuJoCo's xfrc_applied).
"""

from __future__ import annotations

import numpy as np

from uav_node.world.scenario import WindSpec

AIR_DENSITY = 1.225  # kg/m^3, ISA sea level (also the density in Menagerie's x2.xml <option>)
# Drag area Cd * A of the airframe, m^2: an estimate, not a measurement.  The X2's frontal area with arms,
# motors and payload is ~0.04 m^2 (fuselage 0.32 x 0.08 m in x2.xml plus arms and rotor hubs); a bluff
# body has Cd ~ 1.2.  Isotropic: the same in every direction (the rotor discs' larger vertical area is ignored).
DRAG_AREA_M2 = 0.05


class WindField:
    """Mean wind plus a first-order Gauss-Markov gust per UAV and axis, advanced with the exact discretisation."""

    def __init__(self, spec: WindSpec, n: int, rng: np.random.Generator) -> None:
        self.mean = np.asarray(spec.mean, dtype=float)
        self.sigma = np.array([spec.gusts.sigma, spec.gusts.sigma, spec.gusts.sigma_vertical])
        self.tau = spec.gusts.tau_s
        self.rng = rng
        self.gust = rng.standard_normal((n, 3)) * self.sigma  # start in the stationary distribution

    def step(self, dt: float) -> None:
        a = np.exp(-dt / self.tau)
        self.gust = a * self.gust + np.sqrt(1.0 - a * a) * self.sigma * self.rng.standard_normal(self.gust.shape)

    def air_velocity(self) -> np.ndarray:
        """(n, 3) wind velocity at each UAV, NED m/s."""
        return self.mean + self.gust

    def drag_force(self, ground_velocity: np.ndarray) -> np.ndarray:
        """(n, 3) drag force, NED newtons: 0.5 rho CdA |v_air| v_air with v_air = wind - ground velocity."""
        rel = self.air_velocity() - ground_velocity
        speed = np.sqrt(np.einsum("ni,ni->n", rel, rel))
        return (0.5 * AIR_DENSITY * DRAG_AREA_M2) * speed[:, None] * rel
