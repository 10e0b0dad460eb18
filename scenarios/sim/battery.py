"""Battery state of every UAV, drained by the power its rotors draw.

Rotor power from momentum theory: an ideal rotor making thrust T needs T^1.5 / sqrt(2 rho A);
a real one needs that divided by its figure of merit, and the battery supplies that divided by
the motor and ESC efficiency.  So P = sum over rotors of k T^1.5 (+ avionics), which drains
faster than linearly with thrust, the way a manoeuvring or heavily loaded quadrotor does.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from scenarios.sim.mjcf import X2_ROTOR_ELLIPSOID
from scenarios.sim.wind import AIR_DENSITY

ROTOR_DISC_AREA_M2 = float(np.pi * X2_ROTOR_ELLIPSOID[0] ** 2)  # the rotor geoms of x2.xml: radius 0.13 m
FIGURE_OF_MERIT = 0.55  # small multirotor propellers measure ~0.5-0.65
DRIVE_EFFICIENCY = 0.75  # brushless motor x ESC, ~0.8 x ~0.93 at hover throttle
POWER_COEFF_W_PER_N15 = 1.0 / (FIGURE_OF_MERIT * DRIVE_EFFICIENCY * np.sqrt(2 * AIR_DENSITY * ROTOR_DISC_AREA_M2))
AVIONICS_POWER_W = 5.0  # flight controller, companion computer and radios, while armed
# A 4S 5000 mAh LiPo (14.8 V nominal = 74 Wh) is the usual pack of a 1.2-1.5 kg quadrotor.  With the X2's
# 1.325 kg that is ~157 W at hover (k = 6.7 W/N^1.5) and ~27 minutes to empty, in line with such airframes.
CAPACITY_WH = 74.0


def rotor_power_w(thrusts: np.ndarray) -> np.ndarray:
    """(n, 4) rotor thrusts in N -> (n,) electrical power in W drawn by the rotors."""
    return POWER_COEFF_W_PER_N15 * np.sum(np.maximum(thrusts, 0.0) ** 1.5, axis=-1)


class Batteries:
    def __init__(self, n: int, capacity_wh: float = CAPACITY_WH, initial_pct: Sequence[float] | None = None) -> None:
        """`initial_pct`: each pack's state of charge at start, % (default: all full)."""
        self.capacity_j = capacity_wh * 3600.0
        if initial_pct is None:
            self.energy_j = np.full(n, self.capacity_j)
        else:
            pct = np.asarray(initial_pct, dtype=float)
            if pct.shape != (n,) or np.any(pct < 0) or np.any(pct > 100):
                raise ValueError(f"initial_pct needs {n} values in [0, 100]")
            self.energy_j = self.capacity_j * pct / 100.0
        self.initial_j = self.energy_j.copy()
        self.power_w = np.zeros(n)

    def drain(self, thrusts: np.ndarray, armed: np.ndarray, dt: float) -> None:
        self.power_w = np.where(armed, rotor_power_w(thrusts) + AVIONICS_POWER_W, 0.0)
        self.energy_j = np.maximum(self.energy_j - self.power_w * dt, 0.0)

    @property
    def percent(self) -> np.ndarray:
        return 100.0 * self.energy_j / self.capacity_j

    @property
    def drawn_j(self) -> np.ndarray:
        """Energy drawn since the start, J: a part-charged pack's missing charge is not energy the UAV used."""
        return self.initial_j - self.energy_j

    @property
    def remaining_wh(self) -> np.ndarray:
        return self.energy_j / 3600.0

    @property
    def empty(self) -> np.ndarray:
        return self.energy_j <= 0.0
