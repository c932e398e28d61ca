"""Prescribed root kinematics of the fin ray: pitching and plunging, the paper's eq. (1).

The paper (section 2.1, "Fin-ray FSI environment") drives the root of the ray with

    beta(t) = beta0 sin(2 pi f t),                  pitch, rad                     (1a)
    h(t)    = h0 sin(2 pi f t + pi / 2),            plunge, m                      (1b)

with beta0 = 0.392, h0 = 0.25 (read as 0.25 L = 1 cm, which gives the paper's Strouhal
number St = 2 h0 f / v = 0.4 at v = 10 cm/s; docs/physics.md, "Fin-ray FSI environment") and f = 2 Hz.

Conventions (shared with :mod:`aptrl.solvers.fsi.finray` and the fluid solver):

* The inflow is along +x. The plunge h(t) is along +y, added to the mean root position.
* ``angle`` is the pitch beta, the direction of the ray's mean line at the root measured
  counter-clockwise from +x; the ray extends from the root along (cos beta, sin beta),
  i.e. it trails downstream at beta = 0.
* All derivatives are analytic (no differencing): the structural solver's implicit
  step uses the root acceleration at the end of each step.

The paper starts the motion impulsively: at t = 0 the root already pitches at
beta0 2 pi f rad/s and sits at the top of its plunge, h = h0. ``ramp_cycles > 0``
offers a smooth start instead: both motions are multiplied by the quintic smoothstep
r(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5, tau = f t / ramp_cycles clipped to [0, 1],
which starts from rest with zero velocity and acceleration and joins eq. (1) with
continuous position, velocity and acceleration (C^2), so the implicit structure step
never sees a jump in the prescribed acceleration. It is an addition, not the paper's
setup; the default 0 keeps the paper's start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PitchPlunge", "RootState"]


@dataclass(frozen=True)
class RootState:
    """Kinematic state of the ray's root point and mean-line root angle at one instant.

    Attributes:
        position: (2,) root point [m].
        velocity: (2,) root velocity [m/s].
        acceleration: (2,) root acceleration [m/s^2].
        angle: pitch beta [rad], direction of the ray at the root, counter-clockwise
            from +x (the downstream direction).
        angular_velocity: d beta / dt [rad/s].
        angular_acceleration: d^2 beta / dt^2 [rad/s^2].
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    angle: float
    angular_velocity: float
    angular_acceleration: float

    @classmethod
    def at_rest(cls, position: tuple[float, float] = (0.0, 0.0), angle: float = 0.0) -> RootState:
        """A root fixed at ``position`` [m] with pitch ``angle`` [rad]."""
        return cls(
            position=np.array(position, dtype=float),
            velocity=np.zeros(2),
            acceleration=np.zeros(2),
            angle=float(angle),
            angular_velocity=0.0,
            angular_acceleration=0.0,
        )


def _smoothstep(tau: float) -> tuple[float, float, float]:
    """Quintic smoothstep r(tau) and its first two tau-derivatives, tau clipped to [0, 1]."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    r = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    dr = 30.0 * tau**2 * (1.0 - tau) ** 2
    ddr = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return r, dr, ddr


@dataclass(frozen=True)
class PitchPlunge:
    """Paper eq. (1): beta(t) = beta0 sin(2 pi f t), h(t) = h0 sin(2 pi f t + pi/2).

    Attributes:
        beta0: pitch amplitude [rad] [paper].
        h0: plunge amplitude [m]; 0.25 L with L = 4 cm, so that St = 2 h0 f / v = 0.4 at
            v = 10 cm/s [paper + derived].
        frequency: beating frequency f [Hz] [paper].
        plunge_phase: phase lead of the plunge over the pitch [rad] [paper].
        root: mean root position [m]; the plunge is added along y.
        ramp_cycles: number of cycles over which both amplitudes grow from 0 by a C^2
            quintic smoothstep; 0 is the paper's impulsive start [derived option].
    """

    beta0: float = 0.392
    h0: float = 0.01
    frequency: float = 2.0
    plunge_phase: float = np.pi / 2
    root: tuple[float, float] = (0.0, 0.0)
    ramp_cycles: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.frequency) and self.frequency > 0.0):
            raise ValueError(f"frequency must be finite and > 0, got {self.frequency}")
        if not (math.isfinite(self.ramp_cycles) and self.ramp_cycles >= 0.0):
            raise ValueError(f"ramp_cycles must be finite and >= 0, got {self.ramp_cycles}")
        for name in ("beta0", "h0", "plunge_phase"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)}")

    @property
    def period(self) -> float:
        """Period of the prescribed motion 1 / f [s]."""
        return 1.0 / self.frequency

    def strouhal(self, inflow_speed: float) -> float:
        """Strouhal number St = 2 h0 f / v of the plunge (the paper's definition)."""
        return 2.0 * self.h0 * self.frequency / inflow_speed

    def root_state(self, t: float) -> RootState:
        """Root position, pitch and their first two time derivatives at time ``t`` [s]."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"time must be finite, got {t}")
        omega = 2.0 * math.pi * self.frequency
        # Ramp factor a(t) multiplying both amplitudes, with a' and a'' in time.
        if self.ramp_cycles > 0.0:
            t_ramp = self.ramp_cycles / self.frequency
            r, dr, ddr = _smoothstep(t / t_ramp)
            a, da, dda = r, dr / t_ramp, ddr / t_ramp**2
        else:
            a, da, dda = 1.0, 0.0, 0.0

        def modulated(amplitude: float, phase: float) -> tuple[float, float, float]:
            # q = a(t) A sin(w t + phase); product rule for q' and q''.
            sin, cos = math.sin(omega * t + phase), math.cos(omega * t + phase)
            g, dg, ddg = amplitude * sin, amplitude * omega * cos, -amplitude * omega**2 * sin
            return a * g, da * g + a * dg, dda * g + 2.0 * da * dg + a * ddg

        beta, dbeta, ddbeta = modulated(self.beta0, 0.0)
        h, dh, ddh = modulated(self.h0, self.plunge_phase)
        return RootState(
            position=np.array([self.root[0], self.root[1] + h]),
            velocity=np.array([0.0, dh]),
            acceleration=np.array([0.0, ddh]),
            angle=beta,
            angular_velocity=dbeta,
            angular_acceleration=ddbeta,
        )
