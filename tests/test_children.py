"""The run's child processes (aptrl.processes.start_child): forked from a fork server where
the platform has one, they still see the parent's environment and import path as they are at
their start, and they end with the parent however it ends, the fork server with them."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from aptrl.processes import alive, child_context, start_child

HAS_FORKSERVER = "forkserver" in mp.get_all_start_methods()


def _wait_gone(pids: list[int], timeout: float) -> list[int]:
    deadline = time.time() + timeout
    while time.time() < deadline and any(alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


@pytest.mark.skipif(not HAS_FORKSERVER, reason="no fork server on this platform")
def test_a_forked_child_gets_the_environment_and_path_of_its_start(tmp_path):
    ctx = child_context()
    assert ctx.get_start_method() == "forkserver"
    probe = tmp_path / "probe_mod"
    probe.mkdir()
    (probe / "aptrl_probe.py").write_text(textwrap.dedent("""
        import os, sys
        def write(path):
            with open(path, "w") as f:
                f.write(os.environ.get("APTRL_PROBE", "-") + "\\n" + str(os.getppid()))
    """))
    first = start_child(ctx, "time:sleep", (0,), (), name="aptrl-probe-0")  # the server runs now
    first.join(60)
    assert first.exitcode == 0
    out = tmp_path / "out.txt"
    os.environ["APTRL_PROBE"] = "set after the server started"
    sys.path.insert(0, str(probe))
    try:
        child = start_child(ctx, "aptrl_probe:write", (str(out),), (), name="aptrl-probe-1")
        child.join(60)
    finally:
        sys.path.remove(str(probe))
        del os.environ["APTRL_PROBE"]
    assert child.exitcode == 0
    value, ppid = out.read_text().splitlines()
    assert value == "set after the server started"
    assert int(ppid) != os.getpid()  # forked by the server, not by us


PARENT = """
import multiprocessing as mp, sys, time
from aptrl.processes import child_context, start_child
ctx = child_context() if sys.argv[1] == "forkserver" else mp.get_context("spawn")
kids = [start_child(ctx, "time:sleep", (300,), (), name=f"aptrl-sleeper-{k}") for k in range(2)]
time.sleep(0.5)
server = []
if sys.argv[1] == "forkserver":
    from multiprocessing import forkserver
    server = [forkserver._forkserver._forkserver_pid]
print(" ".join(str(p) for p in [*(k.pid for k in kids), *server]), flush=True)
time.sleep(300)
"""


@pytest.mark.parametrize("method", ["forkserver", "spawn"])
def test_children_and_the_fork_server_end_with_a_sigkilled_parent(method):
    if method == "forkserver" and not HAS_FORKSERVER:
        pytest.skip("no fork server on this platform")
    parent = subprocess.Popen([sys.executable, "-c", PARENT, method], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert len(pids) == (3 if method == "forkserver" else 2), pids
        assert all(alive(p) for p in pids)
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait(30)
    assert not _wait_gone(pids, 10.0), f"{method}: processes outlived their SIGKILLed parent"
