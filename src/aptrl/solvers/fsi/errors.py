"""The one failure a caller of the FSI solver has to handle: :class:`SimulationDiverged`,
shared by every solver of the package (:mod:`aptrl.solvers.errors`)."""

from __future__ import annotations

from aptrl.solvers.errors import SimulationDiverged

__all__ = ["SimulationDiverged"]
