"""Fixtures shared by the test modules."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest


@pytest.fixture
def figure_of(monkeypatch: pytest.MonkeyPatch) -> Callable[[Callable[[], Any]], Any]:
    """``figure_of(draw)`` runs ``draw`` and returns the matplotlib figure it saved, so that a
    test can check the plotted data rather than the file."""
    import matplotlib.figure

    def run(draw: Callable[[], Any]) -> Any:
        saved: list[Any] = []
        original = matplotlib.figure.Figure.savefig
        monkeypatch.setattr(matplotlib.figure.Figure, "savefig",
                            lambda self, *a, **k: (saved.append(self), original(self, *a, **k))[1])
        draw()
        return saved[-1]

    return run
