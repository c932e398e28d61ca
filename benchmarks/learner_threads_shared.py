"""Learner threads on a shared machine: time per SAC update on 1 thread and on every core,
alone and beside another job that keeps one core busy (aptrl.training.threads).

The learner's thread count follows the cores that the run's own processes leave free; it
cannot see another job. This measures what that costs where one is there, and what
``ThreadChooser`` (which times both counts and keeps the faster) picks in each case.

Two learners: the paper's (SAC 2 x 512, batch 256, fin-ray-sized 112/1 transitions) and a
small one (2 x 64, batch 64) such as the tests train. Rounds alternate the conditions;
figures are medians over rounds.

    python benchmarks/learner_threads_shared.py [--rounds 5] [--updates 24]

Writes results/learner_threads_shared.csv and .json (with the CPU it ran on).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import torch

from aptrl.agents import SACConfig, make_agent
from aptrl.machine import usable_cores
from aptrl.replay.prefetch import batch_source
from aptrl.training.threads import ThreadChooser
from harness import machine, write
from learner import filled_buffer

LEARNERS = {"paper 2x512 b256": ((512, 512), 256), "small 2x64 b64": ((64, 64), 64)}


def seconds_per_update(agent, source, threads: int, n: int) -> float:  # noqa: ANN001
    agent.set_threads(threads)
    for _ in range(2):
        agent.step(source.next())
    agent.metrics()
    t0 = time.perf_counter()
    for _ in range(n):
        agent.step(source.next())
    agent.metrics()
    return (time.perf_counter() - t0) / n


def chosen(agent, source, free: int, n: int) -> int:  # noqa: ANN001
    """What the chooser settles on, driven by real updates as the learner drives it."""
    chooser = ThreadChooser(trial_updates=n)
    for _ in range(2 * (n // 8 + 2)):
        epoch = chooser.epoch
        agent.set_threads(chooser.choose(free))
        t0 = time.perf_counter()
        for _ in range(8):
            agent.step(source.next())
        agent.metrics()
        chooser.record(epoch, 8, time.perf_counter() - t0)
    return chooser.choose(free)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--updates", type=int, default=24, help="timed updates per thread count and round")
    args = p.parse_args()
    cores = usable_cores()
    if cores < 2:
        sys.exit("learner_threads_shared.py needs 2 usable cores or more")
    buf = filled_buffer(112, 1, 20_000, seed=1)
    agents = {}
    for name, (hidden, batch) in LEARNERS.items():
        agents[name] = (make_agent("sac", 112, 1, SACConfig(hidden=hidden, batch_size=batch, device="cpu"), seed=0),
                        batch)
    rows = []
    for r in range(args.rounds):
        for beside in (False, True):
            busy = None
            if beside:  # another job: one core kept busy
                busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
                time.sleep(0.5)
            try:
                for name, (agent, batch) in agents.items():
                    with batch_source(buf, batch, agent.device, 2) as source:
                        for threads in (1, cores) if r % 2 == 0 else (cores, 1):
                            t = seconds_per_update(agent, source, threads, args.updates)
                            rows.append({"round": r, "learner": name, "another_job": beside, "threads": threads,
                                         "ms_per_update": round(1e3 * t, 3), "load_average": os.getloadavg()[0]})
                        if r == args.rounds - 1:
                            rows.append({"round": r, "learner": name, "another_job": beside,
                                         "threads": f"chooser: {chosen(agent, source, cores, args.updates)}",
                                         "ms_per_update": "", "load_average": os.getloadavg()[0]})
            finally:
                if busy is not None:
                    busy.kill()
                    busy.wait()
    torch.set_num_threads(1)
    summary: dict = {"machine": machine(), "usable_cores": cores, "rounds": args.rounds, "updates": args.updates}
    for name in LEARNERS:
        for beside in (False, True):
            key = f"{name}, {'beside another job' if beside else 'alone'}"
            med = {t: statistics.median(x["ms_per_update"] for x in rows if x["learner"] == name
                                        and x["another_job"] == beside and x["threads"] == t) for t in (1, cores)}
            pick = [x["threads"] for x in rows if x["learner"] == name and x["another_job"] == beside
                    and isinstance(x["threads"], str)]
            summary[key] = {"ms_per_update_1_thread": round(med[1], 2), f"ms_per_update_{cores}_threads":
                            round(med[cores], 2), "speedup_of_more_threads": round(med[1] / med[cores], 2),
                            "chooser_picked": pick[0].split(": ")[1] if pick else None}
            print(f"{key:>40}: 1 thread {med[1]:7.2f} ms, {cores} threads {med[cores]:7.2f} ms "
                  f"({med[1] / med[cores]:.2f}x); chooser: {summary[key]['chooser_picked']}")
    write("learner_threads_shared", rows, summary)


if __name__ == "__main__":
    main()
