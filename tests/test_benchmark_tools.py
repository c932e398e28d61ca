"""The benchmarks' A/B helper imports a commit's solver beside the checkout's, not the checkout's
twice (an A/A run passed off as an A/B would report a ratio of 1 for any change)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

_CHECK = """
import sys, tempfile
from pathlib import Path
sys.path.insert(0, "benchmarks")
import fsi_paired
with tempfile.TemporaryDirectory() as tmp:
    root = fsi_paired.base_package("HEAD", Path(tmp))
    package = root / "aptrl_base"
    left = [str(p) for p in package.rglob("*.py")
            if "import aptrl\\n" in p.read_text() or "from aptrl " in p.read_text()
            or "from aptrl." in p.read_text() or "import aptrl." in p.read_text()]
    assert not left, f"imports of the checkout left in the base: {left}"
    sys.path.insert(0, str(root))
    import aptrl_base.solvers.fsi.simulation as base
    import aptrl.solvers.fsi.simulation as checkout
    assert Path(base.__file__).resolve().is_relative_to(Path(tmp).resolve()), base.__file__
    assert base.FinRaySimulation is not checkout.FinRaySimulation
    assert base.Markers.__module__ == "aptrl_base.solvers.fsi.ib"
    assert not any(m.startswith("aptrl.") and Path(getattr(sys.modules[m], "__file__", "") or "").resolve()
                   .is_relative_to(Path(tmp).resolve()) for m in list(sys.modules))
print("ok")
"""


def test_fsi_paired_imports_the_base_commit_under_its_own_name() -> None:
    if subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    out = subprocess.run([sys.executable, "-c", _CHECK], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok")
