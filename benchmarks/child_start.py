"""Child start-up benchmark: how long a run's worker process takes to be ready, spawn against
the fork server (aptrl.processes.child_context).

Each child is started the way the training backends start theirs (``start_child``) and runs
what every worker and the evaluator do first: import torch and the agent code, build a SAC
actor and act once. The time is from ``start()`` to the child's answer on a queue. The fork
server's own start (one interpreter importing torch) is paid by the first child; it is
reported separately, then each later child is timed on its own.

    python benchmarks/child_start.py [--children 6]

Writes results/child_start.csv and results/child_start.json (with the CPU it ran on).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

from aptrl.processes import child_context, start_child
from harness import machine, write


def ready(answer) -> None:  # noqa: ANN001  (runs in the child)
    """What a worker does before its first step: torch, the actor, one action."""
    import numpy as np
    import torch

    from aptrl.agents.base import ActorSpec

    torch.set_num_threads(1)
    actor = ActorSpec("sac", obs_dim=8, act_dim=1, hidden=(64, 64)).build()
    actor.act(np.zeros((1, 8), np.float32))
    answer.put(time.perf_counter())


def time_children(ctx: mp.context.BaseContext, n: int) -> list[float]:
    """Seconds from ``start()`` to ready, for ``n`` children started one after another."""
    out = []
    for k in range(n):
        answer = ctx.Queue()
        t0 = time.perf_counter()
        proc = start_child(ctx, "child_start:ready", (), (answer,), name=f"bench-child-{k}")
        answer.get(timeout=300)
        out.append(time.perf_counter() - t0)
        proc.join(30)  # type: ignore[attr-defined]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--children", type=int, default=6)
    args = p.parse_args()
    rows = []
    summary: dict = {"machine": machine(), "children": args.children}
    for method in ("spawn", "forkserver"):
        if method not in mp.get_all_start_methods():
            continue
        # the fork server as the training backends get it (its preload included)
        ctx = child_context() if method == "forkserver" else mp.get_context(method)
        times = time_children(ctx, args.children)
        for k, t in enumerate(times):
            rows.append({"start_method": method, "child": k, "seconds_to_ready": round(t, 4)})
        later = sorted(times[1:])
        summary[method] = {"first_s": round(times[0], 3), "later_median_s": round(later[len(later) // 2], 4)}
        print(f"{method:>10}: first child {times[0]:.2f} s, later ones median {later[len(later) // 2]:.3f} s")
    if "spawn" in summary and "forkserver" in summary:
        summary["later_ratio_spawn_over_forkserver"] = round(
            summary["spawn"]["later_median_s"] / summary["forkserver"]["later_median_s"], 1)
    write("child_start", rows, summary)


if __name__ == "__main__":
    main()
