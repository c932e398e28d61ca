"""The machine facts quoted beside timings: CPU time shares from /proc/stat, steal included."""

from __future__ import annotations

import pytest

from aptrl import machine
from aptrl.machine import cpu_shares, cpu_times


def stat_file(tmp_path, name: str, line: str):
    path = tmp_path / name
    path.write_text(f"{line}\ncpu0 1 2 3 4 5 6 7 8 0 0\nintr 12\n")
    return str(path)


def test_shares_of_busy_idle_and_steal_between_two_reads(tmp_path) -> None:
    before = cpu_times(stat_file(tmp_path, "a", "cpu  100 0 20 300 10 0 5 50 0 0"))
    after = cpu_times(stat_file(tmp_path, "b", "cpu  160 0 30 330 10 0 5 90 0 0"))
    assert before == {"user": 100, "nice": 0, "system": 20, "idle": 300, "iowait": 10, "irq": 0,
                      "softirq": 5, "steal": 50}
    shares = cpu_shares(before, after)  # 60 + 10 busy, 30 idle, 40 steal of 140
    assert shares == pytest.approx({"busy": 70 / 140, "idle": 30 / 140, "steal": 40 / 140})


def test_no_shares_without_proc_stat_or_elapsed_time(tmp_path) -> None:
    same = cpu_times(stat_file(tmp_path, "a", "cpu  1 2 3 4"))  # an old kernel: no steal column
    assert same is not None and same["steal"] == 0
    assert cpu_times(str(tmp_path / "missing")) is None
    assert cpu_shares(None, same) is None
    assert cpu_shares(same, same) is None  # no time passed


def test_boot_id_reads_the_kernel_file_and_gives_none_without_one(tmp_path):
    f = tmp_path / "boot_id"
    f.write_text("3f1c9a2e-0000-4000-8000-000000000001\n")
    assert machine.boot_id(str(f)) == "3f1c9a2e-0000-4000-8000-000000000001"
    assert machine.boot_id(str(tmp_path / "absent")) is None


def test_cpu_generation_tells_masked_model_names_apart(tmp_path):
    """Hypervisors mask the model name; family and model of the first processor still say
    which generation it is, and a CPU without them (aarch64) gives nothing."""
    from aptrl.machine import cpu_generation

    amd = tmp_path / "amd"
    amd.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\nmodel\t\t: 1\n"
                   "model name\t: AMD EPYC\n\nprocessor\t: 1\ncpu family\t: 25\nmodel\t\t: 17\n")
    assert cpu_generation(str(amd)) == "family 23 model 1"
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd\nCPU part\t: 0xd0c\n")
    assert cpu_generation(str(arm)) == ""
    assert cpu_generation(str(tmp_path / "missing")) == ""


def test_cpu_summary_names_model_generation_and_features_from_one_cpuinfo(tmp_path):
    """The line printed beside every figure: model, family/model, cores, the features that
    change speed; on aarch64 the model comes from the trailer's Hardware line."""
    from aptrl.machine import cpu_model, cpu_summary, usable_cores

    amd = tmp_path / "amd"
    amd.write_text("processor\t: 0\ncpu family\t: 23\nmodel\t\t: 1\nmodel name\t: AMD EPYC\n"
                   "flags\t\t: fpu sse2 avx2 fma\n\nprocessor\t: 1\ncpu family\t: 23\nmodel\t\t: 1\n"
                   "flags\t\t: fpu avx512f\n")
    assert cpu_summary(str(amd)) == f"AMD EPYC (family 23 model 1), {usable_cores()} cores (avx2; no AVX-512/AMX)"
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd\n\nprocessor\t: 1\nFeatures\t: fp asimd\n\n"
                   "Hardware\t: Neoverse board\n")
    assert cpu_model(str(arm)) == "Neoverse board"
    assert cpu_summary(str(arm)).endswith("cores (no AVX2/AVX-512/AMX)")
    assert cpu_summary(str(tmp_path / "missing")).endswith("cores (features unknown)")
