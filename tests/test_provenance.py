"""The commit a result records is dirty when code differs from it, not when the project's own
outputs (benchmark figures, published runs) do."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from aptrl.provenance import OUTPUT_PATHS, git_commit


def _git(repo: Path, *args: str) -> None:
    subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True)


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "config", "user.email", "test@example.com")
    _git(tmp_path, "config", "user.name", "test")
    for path in ("src/pkg/code.py", *(f"{p}/figure.json" for p in OUTPUT_PATHS)):
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text("1\n")
    _git(tmp_path, "add", "-A")
    _git(tmp_path, "commit", "-qm", "start")
    return tmp_path


def test_a_changed_output_leaves_the_commit_clean_and_changed_code_makes_it_dirty(repo: Path) -> None:
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True,
                          check=True).stdout.strip()
    where = repo / "src" / "pkg"
    assert git_commit(where) == head
    for path in OUTPUT_PATHS:
        (repo / path / "figure.json").write_text("2\n")
    assert git_commit(where) == head  # a benchmark's own earlier output
    (where / "code.py").write_text("2\n")
    assert git_commit(where) == head + "-dirty"


def test_outside_a_checkout_the_commit_is_unknown(tmp_path: Path) -> None:
    assert git_commit(tmp_path) == "unknown"
