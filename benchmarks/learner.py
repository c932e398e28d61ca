"""Learner benchmark: SAC updates per second by threads x precision x compile x prefetch.

The paper's networks (two hidden layers of 512, batch 256) on KS-sized transitions
(64 observations, 4 actions) and fin-ray-sized ones (112 / 1). Each update takes its
batch from a filled replay buffer as the trainer does: sampled in the loop
(prefetch 0) or by the background prefetcher (prefetch 2). Metrics are read once per
chunk of updates, as a trainer reads them once per metrics row.

The baseline is the learner as it was before these options: fp32, Adam's per-tensor
loop (torch's CPU default), 1 thread, sampling in the loop and metrics read after every
update. The issue's target: updates/s on 2 cores >= 2.5x the baseline.

The machine may be shared: every variant is measured in every round, round-robin, and
the figures are medians over rounds, reported as ratios to the baseline of the same
run; the load average is recorded each round.

    python benchmarks/learner.py [--rounds 8] [--updates 16] [--threads 1,2] [--devices cpu,cuda]

Writes results/learner.csv, results/learner.json, results/learner.png. On a machine
with CUDA both devices are measured (``--devices`` defaults to what is present).
"""

from __future__ import annotations

import argparse
import itertools
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from aptrl.agents import SACConfig, make_agent
from aptrl.agents.base import Agent
from aptrl.agents.execution import compile_problem, cpu_bf16_matmul, resolve_precision
from aptrl.machine import cpu_flags, cpu_model, cpu_shares, cpu_times
from aptrl.replay.buffer import ReplayBuffer, transition_dtype
from aptrl.replay.prefetch import batch_source
from harness import RESULTS, machine, write

SHAPES = {"ks": (64, 4), "finray": (112, 1)}
BATCH = 256
HIDDEN = (512, 512)


@dataclass(frozen=True)
class Variant:
    device: str
    shape: str
    threads: int
    precision: str
    compile: bool
    prefetch: int
    adam: str = "fused"
    metrics_every_update: bool = False

    @property
    def name(self) -> str:
        if self.metrics_every_update:
            return f"{self.device}/{self.shape}/baseline"
        c = "compiled" if self.compile else "eager"
        return f"{self.device}/{self.shape}/{self.threads}t/{self.precision}/{c}/prefetch{self.prefetch}/{self.adam}"

    def agent_key(self) -> tuple[str, str, str, bool, str, int]:
        # a compiled CPU learner is compiled for its thread count (inductor's C++ kernels keep it)
        return (self.device, self.shape, self.precision, self.compile, self.adam, self.threads if self.compile else 0)


def filled_buffer(obs_dim: int, act_dim: int, n: int, seed: int) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n, obs_dim, act_dim, seed=seed)
    rec = np.zeros(n, dtype=transition_dtype(obs_dim, act_dim, 0))
    rec["obs"] = rng.standard_normal((n, obs_dim))
    rec["next_obs"] = rng.standard_normal((n, obs_dim))
    rec["action"] = rng.uniform(-1, 1, (n, act_dim))
    rec["reward"] = rng.standard_normal(n)
    rec["terminated"] = rng.random(n) < 0.01
    buf.add(rec)
    return buf


def time_chunk(agent: Agent, buf: ReplayBuffer, v: Variant, n: int) -> float:
    """Seconds per update over ``n`` updates (after 2 untimed ones with the same source)."""
    agent.set_threads(v.threads)
    with batch_source(buf, BATCH, agent.device, v.prefetch) as source:
        for _ in range(2):
            agent.step(source.next())
        agent.metrics()  # waits for the device
        t0 = time.perf_counter()
        for _ in range(n):
            agent.step(source.next())
            if v.metrics_every_update:
                agent.metrics()
        agent.metrics()
        return (time.perf_counter() - t0) / n


def cpu_info() -> dict[str, Any]:
    model = cpu_model()
    flags = cpu_flags()
    return {
        "model": model,
        "bf16_matmul": cpu_bf16_matmul(),
        "amx_bf16": "amx_bf16" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
        "avx512f": "avx512f" in flags,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }


def variants(devices: list[str], threads: list[int], compile_ok: dict[str, bool]) -> list[Variant]:
    out = []
    for device, shape in itertools.product(devices, SHAPES):
        out.append(Variant(device, shape, 1, "fp32", False, 0, adam="loop", metrics_every_update=True))
        precisions = ["fp32"]
        try:
            resolve_precision("bf16", torch.device(device))
            precisions.append("bf16")
        except ValueError as exc:
            print(f"{device}: no bf16 ({exc})")
        dev_threads = threads if device == "cpu" else [1]
        compiles = [False, True] if compile_ok[device] else [False]
        for t, p, c, f in itertools.product(dev_threads, precisions, compiles, (0, 2)):
            out.append(Variant(device, shape, t, p, c, f))
        # the Adam kernel alone: per-tensor loop against fused, otherwise equal
        out.append(Variant(device, shape, dev_threads[-1], precisions[-1], False, 0, adam="loop"))
        out.append(Variant(device, shape, dev_threads[-1], precisions[-1], False, 0, adam="foreach"))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--updates", type=int, default=16, help="timed updates per variant and round")
    p.add_argument("--threads", default="1,2")
    default_devices = "cpu,cuda" if torch.cuda.is_available() else "cpu"
    p.add_argument("--devices", default=default_devices)
    p.add_argument("--buffer", type=int, default=50_000, help="transitions in the sampled replay buffer")
    p.add_argument("--name", default="learner", help="results/NAME.{csv,json,png}")
    p.add_argument("--replot", action="store_true", help="only redraw the figure from results/NAME.json")
    args = p.parse_args()
    if args.replot:
        import json

        saved = json.loads((RESULTS / f"{args.name}.json").read_text())
        devices = saved["setup"]["devices"].split(",")
        plot(
            saved["rows"],
            devices,
            RESULTS / f"{args.name}.png",
            saved["machine"]["cpu"],
            saved["load_average_per_round"],
        )
        return
    devices = args.devices.split(",")
    threads = [int(t) for t in args.threads.split(",")]
    compile_ok = {d: compile_problem(torch.device(d)) is None for d in devices}
    vs = variants(devices, threads, compile_ok)
    buffers = {s: filled_buffer(*SHAPES[s], args.buffer, seed=1) for s in SHAPES}

    agents: dict[tuple[str, str, str, bool, str, int], Agent] = {}
    compile_s: dict[str, float] = {}
    for v in vs:
        key = v.agent_key()
        if key in agents:
            continue
        cfg = SACConfig(
            hidden=HIDDEN, batch_size=BATCH, device=v.device, precision=v.precision, compile=v.compile, adam=v.adam
        )
        agent = make_agent("sac", *SHAPES[v.shape], cfg, seed=0)
        t0 = time.perf_counter()
        agent.set_threads(v.threads)
        with batch_source(buffers[v.shape], BATCH, agent.device, 0) as src:
            for _ in range(3):  # compiles, when compiled
                agent.step(src.next())
            agent.metrics()
        compile_s["/".join(map(str, key))] = time.perf_counter() - t0
        agents[key] = agent
        print(f"built {key} in {compile_s['/'.join(map(str, key))]:.1f} s", flush=True)

    times: dict[str, list[float]] = {v.name: [] for v in vs}
    loads: list[list[float]] = []
    shares: list[dict[str, float] | None] = []  # busy / idle / steal of the machine, per round
    order = np.random.default_rng(0)
    for r in range(args.rounds):
        loads.append(list(os.getloadavg()))
        before = cpu_times()
        for i in order.permutation(len(vs)):  # a fresh order each round: no variant always follows another
            v = vs[i]
            times[v.name].append(time_chunk(agents[v.agent_key()], buffers[v.shape], v, args.updates))
        shares.append(cpu_shares(before, cpu_times()))
        steal = f", steal {shares[-1]['steal']:.0%}" if shares[-1] else ""
        print(f"round {r + 1}/{args.rounds}, load {loads[-1][0]:.2f}{steal}", flush=True)
    loads.append(list(os.getloadavg()))

    rows = []
    for v in vs:
        t = np.array(times[v.name])
        base = np.array(times[Variant(v.device, v.shape, 1, "fp32", False, 0, "loop", True).name])
        rows.append(
            {
                "variant": v.name,
                "device": v.device,
                "shape": v.shape,
                "obs_dim": SHAPES[v.shape][0],
                "act_dim": SHAPES[v.shape][1],
                "threads": v.threads,
                "precision": v.precision,
                "compile": v.compile,
                "prefetch": v.prefetch,
                "adam": v.adam,
                "metrics_every_update": v.metrics_every_update,
                "ms_per_update": 1e3 * float(np.median(t)),
                "ms_q25": 1e3 * float(np.quantile(t, 0.25)),
                "ms_q75": 1e3 * float(np.quantile(t, 0.75)),
                "updates_per_s": float(1.0 / np.median(t)),
                # per round, against the baseline of the same round: robust to load drifting
                "speedup_vs_baseline": float(np.median(base / t)),
            }
        )
    for row in sorted(rows, key=lambda r: -r["speedup_vs_baseline"]):
        print(f"{row['variant']:55s} {row['ms_per_update']:7.2f} ms  x{row['speedup_vs_baseline']:.2f}")

    best: dict[str, Any] = {}
    for device, shape in itertools.product(devices, SHAPES):
        cands = [r for r in rows if r["device"] == device and r["shape"] == shape and not r["metrics_every_update"]]
        top = max(cands, key=lambda r: r["speedup_vs_baseline"])
        best[f"{device}/{shape}"] = {"variant": top["variant"], "speedup_vs_baseline": top["speedup_vs_baseline"]}
    summary = {
        "machine": {**machine(), "cpu": cpu_info(), "cuda_device": _cuda_name()},
        "setup": {**vars(args), "batch": BATCH, "hidden": list(HIDDEN), "shapes": SHAPES},
        "load_average_per_round": loads,
        # steal: CPU time a shared VM's hypervisor gave other guests, lost to every variant of the round
        "cpu_shares_per_round": shares,
        "build_and_compile_seconds": compile_s,
        "target": "updates/s on 2 CPU cores >= 2.5x the baseline (fp32, per-tensor Adam, 1 thread)",
        "best": best,
        "rows": rows,
    }
    write(args.name, rows, summary)
    plot(rows, devices, RESULTS / f"{args.name}.png", summary["machine"]["cpu"], loads)
    print(f"wrote {RESULTS / args.name}.csv/.json/.png")


def _cuda_name() -> str | None:
    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else None


def plot(
    rows: list[dict[str, Any]], devices: list[str], path: Any, cpu: dict[str, Any], loads: list[list[float]]
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(itertools.product(devices, SHAPES))
    fig, axes = plt.subplots(len(panels), 1, figsize=(11, 4.2 * len(panels)), squeeze=False)
    for ax, (device, shape) in zip(axes[:, 0], panels):
        sel = [r for r in rows if r["device"] == device and r["shape"] == shape]
        sel.sort(
            key=lambda r: (
                not r["metrics_every_update"],
                r["adam"] != "fused",
                r["threads"],
                r["precision"],
                r["compile"],
                r["prefetch"],
            )
        )
        labels = [
            "baseline"
            if r["metrics_every_update"]
            else f"{r['threads']}t {r['precision']} {'comp' if r['compile'] else 'eager'} pf{r['prefetch']} {r['adam']}"
            for r in sel
        ]
        y = [r["speedup_vs_baseline"] for r in sel]
        colors = ["0.5" if r["metrics_every_update"] else ("C1" if r["precision"] == "bf16" else "C0") for r in sel]
        hatches = ["//" if r["compile"] else "" for r in sel]
        bars = ax.bar(range(len(sel)), y, color=colors)
        for b, h in zip(bars, hatches):
            b.set_hatch(h)
        base_ms = next(r["ms_per_update"] for r in sel if r["metrics_every_update"])
        if device == "cpu":
            ax.axhline(2.5, color="k", ls="--", lw=1, label="target: 2.5x baseline on 2 cores")
            ax.legend(loc="upper right")
        ax.set_ylim(0, 1.15 * max(2.6, *y))
        ax.set_xticks(range(len(sel)), labels, rotation=60, ha="right", fontsize=8)
        ax.set_ylabel("updates/s / baseline")
        ax.set_title(
            f"SAC 2x512, batch 256, {device}, {shape} ({SHAPES[shape][0]} obs / {SHAPES[shape][1]} act); "
            f"baseline {base_ms:.1f} ms/update"
        )
        for i, v in enumerate(y):
            ax.text(i, v, f"{v:.2f}", ha="center", va="bottom", fontsize=7)
    load = np.mean([x[0] for x in loads])
    fig.suptitle(
        f"CPU: {cpu['model']} (bf16 matmul: {cpu['bf16_matmul']}); mean 1-min load {load:.2f}; "
        "orange bf16, blue fp32, hatched compiled",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
