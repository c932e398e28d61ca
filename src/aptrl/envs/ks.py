"""``aptrl/KS-v0``: the paper's Kuramoto-Sivashinsky control benchmark as a Gymnasium env."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from aptrl.solvers.ks import ACTION_BOUND, ACTUATOR_FRACTIONS, KSSolver, attractor_bank

__all__ = ["KSEnv"]


class KSEnv(gym.Env[np.ndarray, np.ndarray]):
    """Four Gaussian actuators suppressing the chaos of a periodic Kuramoto-Sivashinsky field.

    ## Description

    The field u(x, t) on the periodic domain [0, l), l = 8 pi, obeys the forced
    Kuramoto-Sivashinsky equation (paper, section 4.1.1, eq. 18)

        u_t + u_xx + u_xxxx + u u_x = f(x, t),

    driven by four actuators of Gaussian shape centred at x_i in {0, l/4, l/2, 3l/4}
    (eq. 19): f = sum_i a_i exp(-(x - x_i)^2 / 2) / sqrt(2 pi). The agent sets the
    amplitudes a_i once per control step of duration T = 0.25 so as to minimise the
    energy dissipation together with the power it puts in. Numerics (the paper's):
    64 grid points, second-order upwind convection, sixth-order central u_xx and u_xxxx,
    classical RK4 with dt = 0.001, 250 RK4 steps per control step; see
    :mod:`aptrl.solvers.ks`.

    ## Action Space

    ``Box(-1, 1, (4,), float32)``, mapped linearly to the paper's amplitudes
    a_i = 0.5 * action_i in [-0.5, 0.5]. Finite actions outside the box are clipped to
    it (the actuators are bounded); actions of the wrong shape or with NaN/inf raise
    ``ValueError``.

    | Num | Action                                   | Min | Max |
    |-----|------------------------------------------|-----|-----|
    | 0   | amplitude of the actuator at x = 0       | -1  | 1   |
    | 1   | amplitude of the actuator at x = l/4     | -1  | 1   |
    | 2   | amplitude of the actuator at x = l/2     | -1  | 1   |
    | 3   | amplitude of the actuator at x = 3l/4    | -1  | 1   |

    ## Observation Space

    ``Box(-inf, inf, (n,), float32)``: the field u at the n = 64 grid points
    x_j = j l / n, the full state. On the attractor |u| stays below about 3.

    ## Rewards

    The paper's eq. (20) over the control step [t0, t0 + T]:

        r = -1/(T l) int_{t0}^{t0+T} int_0^l (u_xx^2 + u_x^2 + u f) dx dt
          = -(dissipation + power),

    with u_x and u_xx by sixth-order central differences, the space integral by the
    periodic rectangle rule and the time integral by the trapezoid rule over the 250
    RK4 sub-steps. ``info["dissipation"]`` (time mean of <u_xx^2 + u_x^2>) and
    ``info["power"]`` (time mean of <u f>) are the two parts; they are listed in
    ``metadata["physics_keys"]`` so training code stores them with each transition and
    rewards can be recomputed. Uncontrolled (zero action) 400-step episodes return
    -473 +- 9 (mean +- std over the 256 bank states; docs/physics.md, "Reference measurements": about -470).

    ## Starting State

    A state drawn uniformly, with the env's ``np_random``, from a bank of states on the
    uncontrolled chaotic attractor (:func:`aptrl.solvers.ks.attractor_bank`, generated
    deterministically by the package and cached on disk on first use). The bank leaves
    out the stable stationary three-cell state that the discrete system also has
    (uncontrolled return about -1150), onto which some random starts settle.
    ``reset(options={"start_index": k})`` starts from bank state k exactly (test episodes
    from fixed states). ``info["start_index"]`` reports the state used.

    ## Episode End

    KS has no terminal state, so ``terminated`` is always False. Episodes are truncated
    after 400 control steps by the registered ``TimeLimit`` (``max_episode_steps=400``,
    the authors' demo code's length). If the field becomes non-finite,
    :class:`aptrl.solvers.ks.SimulationDiverged` is raised (it cannot happen with the
    default parameters); training code treats it as a truncated episode.

    ## Arguments

    ```python
    gymnasium.make("aptrl/KS-v0", n=64, length=8 * math.pi, dt=1e-3, steps_per_control=250,
                   bank_size=256, bank_seed=0, backend="numba")
    ```

    * ``n``: grid points (paper: 64).
    * ``length``: domain length l (paper: 8 pi).
    * ``dt``: RK4 time step (paper: 0.001).
    * ``steps_per_control``: RK4 steps per control step, T = steps_per_control * dt
      (demo code: 250).
    * ``bank_size``, ``bank_seed``: size and seed of the start-state bank.
    * ``backend``: ``"numba"`` (compiled) or ``"numpy"`` (the slow readable reference).

    ## Differences from the authors' demo code

    The demo (jx-wang-s-group/PIMBRL, ``src/envs.py``) departs from the paper in three
    places where this env follows the paper: its actuator at x = 0 is a half Gaussian
    (the distance is not wrapped periodically; here it is); its reward omits the 1/dx and
    1/dx^2 scalings of the derivatives and uses the upwind difference of u^2 in place of
    u_x (here: properly scaled sixth-order central u_x and u_xx); and its convection is a
    fourth-order one-sided difference of u^2 (here: the paper's second-order upwind u u_x).
    Its start states are a fixed file of 200 states; here they are generated. Its
    observation is float32 torch; here float32 numpy, with the solver in float64.

    ## Version History

    * v0: initial version.
    """

    metadata: dict[str, Any] = {
        "render_modes": [],
        "physics_keys": ("dissipation", "power"),
    }

    def __init__(
        self,
        n: int = 64,
        length: float = 8.0 * math.pi,
        dt: float = 1e-3,
        steps_per_control: int = 250,
        bank_size: int = 256,
        bank_seed: int = 0,
        backend: str = "numba",
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"KSEnv has no render modes, got render_mode={render_mode!r}")
        self.render_mode = render_mode
        self.solver = KSSolver(n=n, length=length, dt=dt, steps_per_control=steps_per_control, backend=backend)
        self.bank = attractor_bank(self.solver, size=bank_size, seed=bank_seed)
        n_act = len(ACTUATOR_FRACTIONS)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)
        self._u: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        if "start_index" in options:
            index = int(options["start_index"])
            if not 0 <= index < len(self.bank):
                raise ValueError(f"start_index must be in [0, {len(self.bank)}), got {options['start_index']}")
        else:
            index = int(self.np_random.integers(len(self.bank)))
        self._u = self.bank[index].copy()
        return self._u.astype(np.float32), {"start_index": index}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._u is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a.tolist()}")
        amplitudes = ACTION_BOUND * np.clip(a, -1.0, 1.0)
        self._u, dissipation, power = self.solver.step(self._u, amplitudes)
        info = {"dissipation": dissipation, "power": power}
        return self._u.astype(np.float32), -(dissipation + power), False, False, info
