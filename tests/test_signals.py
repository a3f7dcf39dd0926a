"""Killed stages: env workers die with their parent, and nothing is left half-written."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

HOLD_WORKERS = textwrap.dedent("""
    import sys, time
    from vpil_data.envs.spec import EnvSpec
    from vpil_data.rl.vec_env import VecEnv
    envs = VecEnv(EnvSpec("InvertedPendulum-v5"), 4, n_workers=2)
    print(" ".join(str(p.pid) for p in envs._processes), flush=True)
    time.sleep(120)
""")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its parent) is gone for our purpose
    with open(f"/proc/{pid}/stat") as stat:
        return stat.read().split(")")[-1].split()[0] != "Z"


@pytest.mark.parametrize("signal_number", [signal.SIGKILL, signal.SIGTERM])
def test_env_workers_exit_when_their_parent_is_killed(signal_number):
    parent = subprocess.Popen([sys.executable, "-c", HOLD_WORKERS], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "MUJOCO_GL": "egl"})
    workers = [int(pid) for pid in parent.stdout.readline().split()]
    assert workers and all(alive(pid) for pid in workers)
    parent.send_signal(signal_number)
    parent.wait(timeout=30)
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(pid) for pid in workers)
