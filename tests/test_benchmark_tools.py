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
    assert base.Markers.__module__ == "aptrl_base.solvers.fsi.transfer"
    assert not any(m.startswith("aptrl.") and Path(getattr(sys.modules[m], "__file__", "") or "").resolve()
                   .is_relative_to(Path(tmp).resolve()) for m in list(sys.modules))
print("ok")
"""


def _run_from_the_checkout(script: str) -> None:
    """Run ``script`` in a fresh interpreter at the repository root (the benchmarks set thread
    variables when imported, which must not leak into this process) and expect it to print ok."""
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok")


def test_fsi_paired_imports_the_base_commit_under_its_own_name() -> None:
    if subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    _run_from_the_checkout(_CHECK)


_KERNELS = """
import sys
sys.path.insert(0, "benchmarks")
import numpy as np
import fsi_kernels
import aptrl.solvers.fsi.fluid, aptrl.solvers.fsi.lattice, aptrl.solvers.fsi.transfer
from aptrl.solvers.fsi.simulation import FinRayConfig, FinRaySimulation
sim = FinRaySimulation(FinRayConfig(), 0.003)
for k in range(5):
    sim.step(0.003)
for name, (path, build) in fsi_kernels.KERNELS.items():
    module = sys.modules["aptrl." + path]
    (a, out_a), (b, out_b) = build(module, sim), build(module, sim)
    a(), b()
    assert all(np.array_equal(x, y) for x, y in zip(out_a, out_b, strict=True)), name
    assert any(np.any(x != 0) for x in out_a[:1]), f"{name}: the kernel wrote nothing"
print("ok")
"""


def test_fsi_kernels_calls_every_kernel_on_a_real_step() -> None:
    # an A/A run of each kernel on the checkout: the builders wire real arguments, the kernel
    # writes its output, and two builds of one side agree (so an A/B difference is the code's)
    _run_from_the_checkout(_KERNELS)


_ROUNDS = """
import sys
sys.path.insert(0, "benchmarks")
import fsi_step
runs = [{"case": "c", "cpu_s": t, "wall_s": t + 0.1, "total_thrust": 1.0} for t in (5.2, 4.8, 6.9)]
out = fsi_step.combine_rounds(runs)
assert out["cpu_s"] == 5.2 and out["cpu_s_min"] == 4.8 and out["cpu_s_runs"] == [5.2, 4.8, 6.9], out
assert abs(out["wall_s"] - 5.3) < 1e-12 and out["total_thrust"] == 1.0 and runs[0]["cpu_s"] == 5.2
print("ok")
"""


def test_fsi_step_judges_repeated_episodes_on_their_median() -> None:
    _run_from_the_checkout(_ROUNDS)


_KS_CAMPAIGN = """
import math, sys
sys.path.insert(0, "benchmarks")
import ks_peers
assert ks_peers.check_variant("apt4-fp32-paperutd") is None
assert ks_peers.check_variant("st-fp32") is None
assert "schedule 'fast'" in ks_peers.check_variant("apt4-fp32-fast")
assert ks_peers.parse_minutes_of("st-fp32=75, apt4-fp32=30", ["st-fp32", "apt4-fp32"]) == {"st-fp32": 75.0,
                                                                                         "apt4-fp32": 30.0}
for bad, why in (("spt4-fp32=40", "VARIANT=MINUTES"), ("st-fp32=0", "positive"), ("st-fp32=x", "positive"),
                 ("st-fp32", "VARIANT=MINUTES")):
    try:
        ks_peers.parse_minutes_of(bad, ["st-fp32"])
    except ValueError as e:
        assert why in str(e) and bad in str(e), e
    else:
        raise AssertionError(bad)
rows = lambda pts: [{"wall_time": t, "interactions": n, "updates": n, "test_return": r} for t, n, r in pts]
evals = {("st-fp32", 0): rows([(100, 1000, -400), (200, 2000, -290), (300, 3000, -240)]),
         ("apt4-fp32", 0): rows([(20, 1500, -380), (40, 3000, -299), (60, 4500, -260)])}
s = ks_peers.summarise(evals)
assert s["per_run"]["st-fp32/seed0"]["interactions_to"]["-300.0"] == 2000
assert s["per_run"]["apt4-fp32/seed0"]["time_to"]["-300.0"] == 40
r = s["ratios_per_seed"]["seed0"]
assert r["st-fp32 / apt4-fp32 time to -300"] == 5.0 and r["st-fp32 / apt4-fp32 interactions to -300"] == 2000 / 3000
assert s["variants"]["apt4-fp32"]["interactions_to_-250"] != s["variants"]["apt4-fp32"]["interactions_to_-250"]
print("ok")
"""


def test_ks_campaign_variants_budgets_and_interactions_to_target() -> None:
    """The strategy campaign's variants (an update-to-data schedule by name), per-variant budgets
    (a bad one names itself) and the interactions and time to a target, read from eval rows."""
    _run_from_the_checkout(_KS_CAMPAIGN)


_KS_BF16 = """
import sys
sys.path.insert(0, "benchmarks")
import ks_peers
rows = lambda pts: [{"wall_time": u, "interactions": u, "updates": u, "test_return": r} for u, r in pts]
evals = {}
for seed, luck in enumerate([0.0, 40.0, -30.0, 10.0, -5.0]):
    evals["st-fp32", seed] = rows([(0, -500 + luck), (1000, -350 + luck), (2000, -300 + luck)])
    evals["st-bf16", seed] = rows([(0, -500 + luck), (1000, -352 + luck), (2500, -299 + luck)])
c = ks_peers.precision_check(evals)["st-bf16 vs st-fp32"]["paired"]
auc = c["area_under_return_vs_updates"]
assert auc["seeds"] == 5 and -10.0 < auc["ci95"][0] <= auc["ci95"][1] < 0.0, auc  # a loss, the same each seed
assert c["bf16_loses_no_more_than_fp32_spread"] is True, c
print("ok")
"""


def test_ks_peers_decides_bf16_by_the_paired_test() -> None:
    """bf16 against fp32 over five seeds whose luck both precisions share: the paired test on
    the area under return against updates finds the loss and that it is within fp32's spread."""
    _run_from_the_checkout(_KS_BF16)


_HARMONIC = """
import sys, math
sys.path.insert(0, "benchmarks")
import numpy as np
from finray_harmonic import first_harmonic
tau, f = 0.05, 1.25
t = tau * np.arange(1, 81)
eps = 2e-4 + 1.4e-3 * np.sin(2 * math.pi * f * t + math.radians(45.0))
eps[:20] = 0.0  # a start the fit leaves out
fit = first_harmonic(eps, tau, f)
assert abs(fit["amplitude"] - 1.4e-3) < 1e-12 and abs(fit["phi_deg"] - 45.0) < 1e-8, fit
assert abs(fit["mean"] - 2e-4) < 1e-12 and fit["residual_rms"] < 1e-12
noisy = eps + 1e-4 * np.random.default_rng(0).standard_normal(80)
rough = first_harmonic(noisy, tau, f)
assert abs(rough["amplitude"] - 1.4e-3) < 1e-4 and 0.5e-4 < rough["residual_rms"] < 1.5e-4, rough
late = first_harmonic(-1.4e-3 * np.sin(2 * math.pi * f * t), tau, f)
assert abs(late["phi_deg"] - 180.0) < 1e-8  # a phase in 0-360
print("ok")
"""


def test_finray_harmonic_recovers_a_sinusoids_amplitude_and_phase() -> None:
    """The first-harmonic fit of a policy's offsets: exact on a sinusoid past the start it
    skips, and the residual's rms measures the jitter."""
    _run_from_the_checkout(_HARMONIC)
