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


SECOND_SIGNAL_WHILE_EXITING = textwrap.dedent("""
    import os, signal
    from vpil_cli import main
    signal.signal(signal.SIGINT, main._stop)
    try:
        main.fail("interrupted; nothing was committed", 130)
    finally:
        os.kill(os.getpid(), signal.SIGINT)  # a second Ctrl-C while the process exits
""")


def test_a_second_signal_while_exiting_keeps_the_status_and_the_line():
    done = subprocess.run([sys.executable, "-c", SECOND_SIGNAL_WHILE_EXITING], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 130, done.stderr
    assert done.stderr.strip() == "error: interrupted; nothing was committed"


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


def vpil(store, *args, **popen):
    command = [sys.executable, "-m", "vpil_cli", "--store", str(store), *args]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "MUJOCO_GL": "egl"}, **popen)


def drafts(root):
    """Drafts in <store>/.tmp and staging folders beside the versions of <kind>/<name>."""
    from vpil_data.artifacts.store import KINDS

    return sorted([*(p for p in (root / ".tmp").glob("*") if p.is_dir()),
                   *(p for kind in KINDS for p in (root / kind).glob("*/.*"))])


def draft_locks(root):
    """The lock files drafts' writers hold (beside their drafts in <store>/.tmp)."""
    return sorted((root / ".tmp").glob("*.lock"))


def wait_for_a_draft(root, process):
    deadline = time.monotonic() + 120
    while not drafts(root):
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.05)


@pytest.mark.parametrize("signal_number", [signal.SIGTERM, signal.SIGINT])
def test_a_stage_stopped_by_a_signal_leaves_nothing(pipeline, tmp_path, signal_number):
    import shutil

    store, trained, _ = pipeline
    root = tmp_path / "store"
    shutil.copytree(store.root, root)
    before = sorted(root.glob("*/*/*/manifest.json"))
    process = vpil(root, "collect", "--demonstrators", trained.ref, "--episodes", "400", "--name", "stopped")
    wait_for_a_draft(root, process)
    process.send_signal(signal_number)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "nothing was committed" in stderr and len(stderr.strip().splitlines()[-1:]) == 1
    assert drafts(root) == [] and sorted(root.glob("*/*/*/manifest.json")) == before


def test_a_killed_stage_leaves_a_draft_that_the_next_write_and_gc_remove(pipeline, tmp_path):
    import shutil

    from vpil_data.artifacts import Store

    store, trained, _ = pipeline
    root = tmp_path / "store"
    shutil.copytree(store.root, root)
    process = vpil(root, "collect", "--demonstrators", trained.ref, "--episodes", "400", "--name", "killed")
    wait_for_a_draft(root, process)
    process.kill()
    process.communicate(timeout=60)
    left = drafts(root)
    assert left and Store(root).stale_drafts() == sorted(left)
    # a live writer's draft is never taken for stale, nor another host's (on a shared store its
    # pid says nothing about a process here)
    live = root / ".tmp" / f"pool-live-{os.getpid()}-x"
    live.mkdir()
    elsewhere = root / ".tmp" / f"pool-far-otherhost+{process.pid}-x"  # that pid is dead here
    elsewhere.mkdir()
    gc = subprocess.run([sys.executable, "-m", "vpil_cli", "--store", str(root), "gc"], capture_output=True, text=True)
    assert gc.returncode == 0 and gc.stdout.strip().startswith(f"{len(left)} stale draft")
    assert drafts(root) == sorted([live, elsewhere]) and draft_locks(root) == []  # the killed one's lock went too


def test_a_draft_whose_writer_holds_its_lock_is_kept_whatever_its_pid_says(store):
    """A writer in another PID namespace on this host (a container) has a pid gc cannot see; the
    lock it holds on its draft is what says it is alive."""
    import fcntl

    from vpil_data.artifacts.store import _HOST

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    draft = store.root / ".tmp" / f"pool-elsewhere-{_HOST}+{int(dead.stdout)}-x"
    draft.mkdir(parents=True)
    with open(draft.with_name(draft.name + ".lock"), "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # as its writer does while it writes
        assert store.remove_stale_drafts() == [] and draft.is_dir()
    assert store.remove_stale_drafts() == [draft]  # released: its writer is gone
    assert not draft.exists() and draft_locks(store.root) == []


def test_names_are_anchored_and_bounded(store):
    from vpil_data.errors import InputError

    for bad in ("trailing\n", "a" * 101, "Upper", "-dash"):
        with pytest.raises(InputError, match="invalid artifact name"):
            store.create("pool", bad, {}, [], lambda draft: None)
    assert store.create("pool", "a" * 100, {}, [], lambda draft: None).name == "a" * 100
    import vpil_schemas
    from jsonschema import ValidationError

    manifest = __import__("json").loads((store.resolve("a" * 100).path / "manifest.json").read_text())
    with pytest.raises(ValidationError):
        vpil_schemas.validate("manifest", {**manifest, "name": "trailing\n"})


def test_identical_stages_started_together_make_one_artifact(pipeline, tmp_path):
    import shutil

    store, trained, _ = pipeline
    root = tmp_path / "store"
    shutil.copytree(store.root, root)
    args = ("collect", "--demonstrators", trained.ref, "--episodes", "30", "--name", "together")
    first, second = vpil(root, *args), vpil(root, *args)
    outputs = [p.communicate(timeout=300) for p in (first, second)]
    assert first.returncode == second.returncode == 0, outputs
    assert outputs[0][0].strip().splitlines()[-1] == outputs[1][0].strip().splitlines()[-1] == "together@1"
    assert sorted(p.name for p in (root / "pool" / "together").iterdir()) == ["1"]
    assert sum("found existing" in err for _, err in outputs) == 1


def test_a_training_killed_after_a_checkpoint_resumes_and_leaves_nothing(pipeline, tmp_path):
    """Killed outright mid-run: the checkpoint is left and no draft (a run opens its artifact's
    draft only once training is done); --resume finishes from the checkpoint, and the
    finished run removes it."""
    import shutil

    from vpil_data import api

    store, _, pool = pipeline
    root = tmp_path / "store"
    shutil.copytree(store.root, root)
    annotation = api.annotate(root, pool=pool.ref, alpha=0.3333, n_trajectories=6, name="killed")
    args = ("train", "--annotation", annotation.ref, "--method", "gail", "--steps", "12288", "--checkpoint-every",
            "2048", "--eval-episodes", "2", "--eval-every", "12288")
    process = vpil(root, *args)
    deadline = time.monotonic() + 180
    while not list(root.glob(".runs/*/checkpoint.pt")):
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.1)
    process.kill()
    process.communicate(timeout=60)
    assert drafts(root) == [] and list(root.glob(".runs/*/checkpoint.pt"))
    resumed = vpil(root, *args, "--resume")
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    assert out.strip().splitlines()[-1] == "killed-gail@1"
    assert not list(root.glob(".runs/*/checkpoint.pt")) and drafts(root) == []
