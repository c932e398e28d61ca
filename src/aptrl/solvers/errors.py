"""The one failure a caller of a solver (fin-ray FSI or Kuramoto-Sivashinsky) has to handle."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class SimulationDiverged(RuntimeError):
    """The simulation left its valid range; its state must not be used further.

    Raised instead of returning garbage. The FSI solver raises it when a non-finite value
    appears, the CFL number exceeds its bound, the fluid-structure coupling does not
    converge, or the structure's implicit step fails (the original error is chained as
    ``__cause__``); the KS solver when a state of its batch becomes non-finite.

    Attributes:
        step: index of the numerical step that failed (0-based, counted from reset), or
            ``None`` where the solver does not count steps (KS advances states it is given).
        quantity: what went wrong: ``"nan"``, ``"cfl"``, ``"coupling_residual"``,
            ``"structure"``, ``"ray_position"`` (the ray left the region where the
            immersed-boundary kernel fits inside the domain).
        value: the offending value (``nan`` when not a number).
        bound: the bound it violated (``nan`` when not applicable).
        rows: the affected rows of a batched solver (empty otherwise).
        detail: the likely cause, where the solver could diagnose one ('' otherwise).
    """

    def __init__(self, step: int | None, quantity: str, value: float = float("nan"),
                 bound: float = float("nan"), rows: Sequence[int] | np.ndarray = (), detail: str = "") -> None:
        where = f" at step {step}" if step is not None else ""
        message = f"simulation diverged{where}: {quantity} = {value:.4g} (bound {bound:.4g})"
        self.rows = np.asarray(rows, dtype=int)
        if self.rows.size:
            message += f" in batch row(s) {self.rows.tolist()}"
        super().__init__(message + (f"; likely cause: {detail}" if detail else ""))
        self.step, self.quantity, self.value, self.bound = step, quantity, value, bound
        self.detail = detail
