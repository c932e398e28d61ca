"""What slows a CPU learner in a Ray driver: the same SAC update timed in one process as
Ray's pieces are added, interleaved so that the machine's drift falls on every condition.

Conditions, each timed ``--rounds`` times in turn (``--threads`` torch threads, 1 by default, KS-sized transitions, the
run's default network, SAC 2 x 512 at batch 256):

- ``plain``: in a fresh process without Ray (one per round);
- ``ray, idle actors``: after ``ray.init`` of a private local instance (its daemons running),
  beside two actors that wait on a condition (no wake-ups);
- ``polling actors``: two more actors whose thread sleeps 2 ms at a time, as a paused
  worker's loop does (``aptrl.training.worker.PAUSE_POLL``);
- ``take calls``: the idle actors, with the driver calling a remote method on each every 50 ms,
  as the backend's ``take`` does (``take_wait``).

    python benchmarks/ray_learner_probe.py [--rounds 4] [--updates 30]

Writes results/ray_learner_probe.json: per condition, the median seconds per update of each
round, and their ratio to ``plain``.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from typing import Any

import numpy as np

from harness import RESULTS, machine, sac_on_ks_sized_data


def make_update(hidden: tuple[int, ...], batch: int, threads: int = 1) -> Any:
    agent, buf = sac_on_ks_sized_data(hidden, batch, threads)
    batches = [buf.sample(batch) for _ in range(8)]

    def timed(n: int) -> float:
        times = []
        for i in range(n):
            t0 = time.perf_counter()
            agent.update(batches[i % len(batches)])
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    timed(5)
    return timed


class Idle:
    def __init__(self) -> None:
        self.cond = threading.Condition()

    def ping(self) -> int:
        return 1

    def take(self, timeout: float) -> int:
        with self.cond:
            self.cond.wait(timeout)
        return 0


class Polling(Idle):
    def __init__(self) -> None:
        super().__init__()
        self.stop = False
        threading.Thread(target=self._loop, daemon=True).start()

    def _loop(self) -> None:
        while not self.stop:
            time.sleep(0.002)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--updates", type=int, default=30)
    p.add_argument("--threads", type=int, default=1, help="torch threads of the update")
    p.add_argument("--name", default="ray_learner_probe")
    p.add_argument("--plain-once", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    timed = make_update((512, 512), 256, args.threads)
    if args.plain_once:
        print(timed(args.updates))
        return
    import subprocess
    import sys

    import ray

    def plain() -> float:
        out = subprocess.run([sys.executable, __file__, "--plain-once", "--updates", str(args.updates),
                              "--threads", str(args.threads)],
                             capture_output=True, text=True, check=True)
        return float(out.stdout.split()[-1])

    ray.init(address="local", num_cpus=4, include_dashboard=False, log_to_driver=False)
    idle = [ray.remote(Idle).options(max_concurrency=4, num_cpus=1).remote() for _ in range(2)]
    ray.get([a.ping.remote() for a in idle])

    def with_takes(n: int) -> float:
        stop = threading.Event()

        def caller() -> None:
            pending = [a.take.remote(0.05) for a in idle]
            while not stop.is_set():
                done, _ = ray.wait(pending, num_returns=len(pending), timeout=0.001)
                if len(done) == len(pending):
                    pending = [a.take.remote(0.05) for a in idle]
            ray.get(pending)

        th = threading.Thread(target=caller, daemon=True)
        th.start()
        try:
            return timed(n)
        finally:
            stop.set()
            th.join()

    results: dict[str, list[float]] = {k: [] for k in ("plain", "ray, idle actors", "polling actors", "take calls")}
    for _ in range(args.rounds):
        results["plain"].append(plain())
        results["ray, idle actors"].append(timed(args.updates))
        polling = [ray.remote(Polling).options(max_concurrency=4, num_cpus=1).remote() for _ in range(2)]
        ray.get([a.ping.remote() for a in polling])
        results["polling actors"].append(timed(args.updates))
        for a in polling:
            ray.kill(a)
        results["take calls"].append(with_takes(args.updates))
    ray.shutdown()
    base = float(np.median(results["plain"]))
    summary = {name: {"median_s": float(np.median(v)), "rounds_s": v, "over_plain": float(np.median(v)) / base}
               for name, v in results.items()}
    for name, row in summary.items():
        print(f"{name:17s} {1e3 * row['median_s']:6.1f} ms per update ({row['over_plain']:.2f}x plain); rounds "
              + ", ".join(f"{1e3 * x:.1f}" for x in row["rounds_s"]), flush=True)
    out = {"machine": machine(), "threads": args.threads, "updates_per_round": args.updates, "rounds": args.rounds,
           "conditions": summary}
    (RESULTS / f"{args.name}.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
