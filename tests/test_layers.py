"""The layering the design relies on: analysis/ and baselines/ read run folders and drive
environments, never the training layer, and they do not import each other in a circle."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import aptrl

PACKAGE = Path(aptrl.__file__).parent


def _modules(*subpackages: str) -> dict[str, Path]:
    return {
        "aptrl." + ".".join(f.relative_to(PACKAGE).with_suffix("").parts): f
        for sub in subpackages
        for f in sorted((PACKAGE / sub).glob("*.py"))
    }


def _imports(path: Path, module: str) -> set[str]:
    """Every module ``path`` imports, at module level or inside functions, resolved to full names."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the module's package
                base = module.split(".")[: -node.level]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.add(name)
            found.update(f"{name}.{alias.name}" for alias in node.names)
    return found


def test_analysis_and_baselines_import_nothing_from_training():
    modules = _modules("analysis", "baselines")
    assert "aptrl.analysis.report" in modules and "aptrl.baselines.sinusoid" in modules
    offenders = {m: sorted(i for i in _imports(f, m) if i == "aptrl.training" or i.startswith("aptrl.training."))
                 for m, f in modules.items()}
    assert not {m: i for m, i in offenders.items() if i}, offenders


def test_analysis_and_baselines_import_no_circle():
    modules = _modules("analysis", "baselines")
    graph = {m: {i for i in _imports(f, m) if i in modules and i != m} for m, f in modules.items()}

    def visit(node: str, path: list[str]) -> None:
        assert node not in path, f"import circle: {' -> '.join(path + [node])}"
        for nxt in graph[node]:
            visit(nxt, path + [node])

    for m in graph:
        visit(m, [])
    # the leaves really are leaves
    assert graph["aptrl.analysis.plotting"] == set()
    assert graph["aptrl.baselines.cases"] == set()


def test_importing_analysis_and_baselines_loads_no_training_module():
    code = ("import sys, aptrl.analysis.figures, aptrl.analysis.finray, aptrl.analysis.replay, "
            "aptrl.analysis.report, aptrl.analysis.ks, aptrl.analysis.groups, aptrl.baselines.sinusoid; "
            "print(sorted(m for m in sys.modules if m.startswith('aptrl.training')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_one_simulation_diverged_for_every_solver():
    from aptrl.solvers import errors, ks
    from aptrl.solvers.fsi import SimulationDiverged as fsi_error

    assert ks.SimulationDiverged is errors.SimulationDiverged is fsi_error
    e = errors.SimulationDiverged(7, "cfl", 2.5, 1.0)
    assert (e.step, e.quantity, e.value, e.bound, e.rows.tolist()) == (7, "cfl", 2.5, 1.0, [])
    assert str(e) == "simulation diverged at step 7: cfl = 2.5 (bound 1)"
    batch = errors.SimulationDiverged(None, "nan", rows=[1, 3])
    assert batch.rows.tolist() == [1, 3] and "row(s) [1, 3]" in str(batch)


def test_one_cache_folder(monkeypatch, tmp_path):
    from aptrl.cache import cache_dir

    monkeypatch.setenv("APTRL_CACHE_DIR", str(tmp_path))
    assert cache_dir() == tmp_path
    monkeypatch.delenv("APTRL_CACHE_DIR")
    assert cache_dir() == Path.home() / ".cache" / "aptrl"
