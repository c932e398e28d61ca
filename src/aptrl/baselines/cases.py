"""The cases of the sinusoidal baseline (paper section 3.2): prescribed root offsets

    epsilon(t) = epsilon0 sin(2 pi f t + phi),

epsilon0 from 0.0002 to 0.007 in steps of 0.0004 (18 values) and phi from 0 to 315 degrees
in steps of 45 (8 values), and the unactuated ray (epsilon0 = 0) as the reference of the
phase regions. A leaf: the search (:mod:`aptrl.baselines.sinusoid`) and the analysis that
reads a baseline folder (:mod:`aptrl.analysis.finray`, :mod:`aptrl.analysis.baseline`)
both name cases by it without importing each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

EPSILON0 = tuple(round(0.0002 + 0.0004 * k, 6) for k in range(18))  # [paper]
PHI_DEG = tuple(range(0, 360, 45))  # [paper]


@dataclass(frozen=True)
class Case:
    epsilon0: float
    phi_deg: float

    @property
    def name(self) -> str:
        """The case's file name stem in a baseline folder (``cases/``, ``trajectories/``)."""
        return f"eps{self.epsilon0:.4f}_phi{int(round(self.phi_deg)):03d}"

    def offset(self, env: Any, i: int) -> np.ndarray:
        """epsilon(t) = epsilon0 sin(2 pi f t + phi) at the ends of the numerical steps of
        control step ``i`` (1-based) of a FinRay-v0 ``env``; ``i = 0``: the offset at t = 0."""
        c = env.config
        omega, phi = 2 * math.pi * c.motion.frequency, math.radians(self.phi_deg)
        if i == 0:
            return np.array([self.epsilon0 * math.sin(phi)])
        t = ((i - 1) * env.n + np.arange(1, env.n + 1)) * c.dt
        return self.epsilon0 * np.sin(omega * t + phi)


#: the unactuated ray, the reference of the phase regions
REFERENCE = Case(0.0, 0.0)

#: phase regions relative to the unactuated ray (Bodaghi et al.): more thrust only, higher
#: efficiency only, both, or neither
REGIONS = ("thrust", "efficiency", "both", "neither", "failed")
