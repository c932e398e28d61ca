"""The one failure a caller of the FSI solver has to handle."""

from __future__ import annotations


class SimulationDiverged(RuntimeError):
    """The coupled simulation left its valid range; its state must not be used further.

    Raised instead of returning garbage when a non-finite value appears, the CFL
    number exceeds its bound, the fluid-structure coupling does not converge, or the
    structure's implicit step fails (the original error is chained as ``__cause__``).

    Attributes:
        step: index of the numerical step that failed (0-based, counted from reset).
        quantity: what went wrong: ``"nan"``, ``"cfl"``, ``"coupling_residual"``,
            ``"structure"``, ``"ray_position"`` (the ray left the region where the
            immersed-boundary kernel fits inside the domain).
        value: the offending value (``nan`` when not a number).
        bound: the bound it violated (``nan`` when not applicable).
        detail: the likely cause, when the solver could diagnose one ('' otherwise).
    """

    def __init__(self, step: int, quantity: str, value: float = float("nan"),
                 bound: float = float("nan"), detail: str = "") -> None:
        super().__init__(f"simulation diverged at step {step}: {quantity} = {value:.4g}"
                         f" (bound {bound:.4g})" + (f"; likely cause: {detail}" if detail else ""))
        self.step, self.quantity, self.value, self.bound = step, quantity, value, bound
        self.detail = detail
