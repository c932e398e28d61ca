"""Checkpoints of a run: the learner's state and the replay buffer in ``checkpoints/``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch


class Checkpointer:
    """Writes and reads the run state of one run folder."""

    def __init__(self, directory: Path) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)

    def exists(self) -> bool:
        return (self.dir / "checkpoint.pt").exists()

    def save(self, state: dict[str, Any], buffer: Any) -> Path:
        tmp = self.dir / "checkpoint.pt.tmp"
        torch.save(state, tmp)
        tmp.replace(self.dir / "checkpoint.pt")
        buffer.save(self.dir / "buffer.npz")
        return self.dir / "checkpoint.pt"

    def load(self, buffer: Any) -> dict[str, Any]:
        state = torch.load(self.dir / "checkpoint.pt", map_location="cpu", weights_only=False)
        buffer.load(self.dir / "buffer.npz")
        return state
