"""Sweeps: a spec expands as written, shared work is made once, a rerun does only what is missing,
a failing cell stays alone, a dead worker's task runs again."""

import csv
import dataclasses
import json
import os
import shutil
import signal
import threading
import time
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from test_cli import assert_bad_input, in_process
from vpil_data.artifacts.store import NotInStore, Store
from vpil_data.errors import InputError
from vpil_data.sweeps import report as sweep_report
from vpil_data.sweeps import grid, runner
from vpil_data.sweeps import spec as sweep_spec
from vpil_data.stages import collect, estimate_alpha


def _spec(name="tiny", demonstrators="tiny@1", **overrides):
    # each test's pools and annotations are its own (the session's store is shared by every test file)
    data = {"name": name, "data_seed": zlib.crc32(name.encode()) % 100_000 + 100, "envs": ["InvertedPendulum-v5"], "alphas": [0.5, 0.25], "methods": ["compiler", "bc"],
            "seeds": [0, 1], "steps": 1024, "episodes": 3, "n_trajectories": 4, "eval_points": 2,
            "ppo": {"n_envs": 4, "n_steps": 128, "batch_size": 128, "n_epochs": 2},
            "demonstrators": demonstrators if isinstance(demonstrators, dict) else {"InvertedPendulum-v5": demonstrators},
            "method_options": {"compiler": {"eval_episodes": 2}, "bc": {"eval_episodes": 2}}}
    data.update(overrides)
    if "figure3" in overrides:  # the measured protocol's classifier, smaller: each estimate in about a second
        data["figure3"] = {"options": SMALL_ESTIMATES, **overrides["figure3"]}
    return sweep_spec.from_dict(data)


SMALL_ESTIMATES = {"hidden": [64, 64], "max_epochs": 5}


class InlineBackend:
    """Tasks run one at a time in this process: for tests of what a finished sweep holds, which
    need no process of their own per task (each would import torch again)."""

    name, slots, retries = "inline", 1, False

    def submit(self, unit, spec, store_root, token, parents):
        from concurrent.futures import Future

        future = Future()
        try:
            future.set_result(runner.run_task(unit, spec, str(store_root), token, parents))
        except Exception as error:  # noqa: BLE001 - as a worker's error reaches the runner
            future.set_exception(error)
        return future

    def close(self, abandon=False):
        pass


class CountingBackend(runner.LocalBackend):
    """The local backend, counting what it is given."""

    def __init__(self, workers=1):
        super().__init__(workers)
        self.submitted = []

    def submit(self, unit, spec, store_root, token, parents):
        self.submitted += [task.key for task in unit]
        return super().submit(unit, spec, store_root, token, parents)


def test_grid_expands_as_written():
    spec = sweep_spec.from_dict({
        "name": "g", "envs": ["Hopper-v5", "Swimmer-v5"], "alphas": [0.1, 0.3, 0.5], "methods": ["compiler", "gail"],
        "seeds": [0, 1, 2], "figure3": {"estimators": ["bbe", "km1"]},
        "figure4": {"alphas": [0.5], "noise": [-0.1, 0.1]}})
    tasks = grid.expand(spec)
    by_stage = {stage: [t for t in tasks if t.stage == stage] for stage in grid.STAGES}
    assert [len(by_stage[s]) for s in grid.STAGES] == [2, 2, 6, 12, 2 * (3 * 2 + 2)]
    keys = {t.key for t in tasks}
    assert len(keys) == len(tasks)
    position = {t.key: i for i, t in enumerate(tasks)}
    assert all(t.depends is None or position[t.depends] < position[t.key] for t in tasks)  # parents first
    noisy = [t for t in by_stage["train"] if t.epsilon]
    assert sorted((t.env_id, t.alpha, t.method, t.epsilon) for t in noisy) == sorted(
        (env, 0.5, "compiler", eps) for env in ("Hopper-v5", "Swimmer-v5") for eps in (-0.1, 0.1))
    assert all(t.seeds == (0, 1, 2) for t in by_stage["train"])  # a cell's seeds train together
    config = grid.train_config(spec, noisy[0], "a@1")
    assert config.alpha == pytest.approx(0.5 + noisy[0].epsilon) and config.eval_every == spec.steps // 10


def test_env_options_set_one_envs_learners_and_a_spec_without_them_reads_as_before():
    """[env_options."Walker2d-v5"] reaches every method's TrainConfig on that env (the adversarial
    learner's discriminator included) and no other env's; a method's own option goes on top."""
    data = {"name": "per-env", "envs": ["Hopper-v5", "Walker2d-v5"], "alphas": [0.1], "methods": ["gail", "compiler"],
            "ppo": {"n_envs": 4},
            "env_options": {"Walker2d-v5": {"adversarial": {"discriminator": {"gradient_penalty": 10.0}},
                                            "eval_episodes": 7}},
            "method_options": {"compiler": {"eval_episodes": 3}}}
    spec = sweep_spec.from_dict(data)
    configs = {(t.env_id, t.method): grid.train_config(spec, t, "a@1") for t in grid.expand(spec) if t.stage == "train"}
    penalty = {cell: c.adversarial.discriminator.gradient_penalty for cell, c in configs.items()}
    assert penalty == {("Hopper-v5", "gail"): 0.0, ("Hopper-v5", "compiler"): 0.0,
                       ("Walker2d-v5", "gail"): 10.0, ("Walker2d-v5", "compiler"): 10.0}
    assert all(c.adversarial.ppo.n_envs == 4 for c in configs.values())  # [ppo] stays under the env's options
    assert configs["Walker2d-v5", "gail"].eval_episodes == 7 and configs["Walker2d-v5", "compiler"].eval_episodes == 3
    stored = runner._spec_tables(json.loads(json.dumps(spec.to_dict())))  # as the journal's spec.json holds it
    assert sweep_spec.from_dict(stored) == spec
    # a spec.json written before env_options existed is the same grid as its spec read now
    del data["env_options"]
    plain = sweep_spec.from_dict(data)
    older = {k: v for k, v in plain.to_dict().items() if k != "env_options"}
    assert sweep_spec.from_dict(runner._spec_tables(json.loads(json.dumps(older)))).same_grid(plain)
    assert not plain.same_grid(spec)


def test_figure3_estimates_many_annotation_seeds_per_alpha():
    """[figure3] seeds = 3: per α the training annotation (data_seed) and two more, each with
    every estimator; ``pairs`` is one; the spec survives its journal's round trip."""
    spec = sweep_spec.from_dict({"name": "f3", "envs": ["Hopper-v5"], "alphas": [0.1, 0.3], "methods": ["compiler"],
                                 "data_seed": 4, "figure3": {"estimators": ["bbe", "pairs"], "seeds": 3,
                                                             "options": {"hidden": [64, 32], "folds": 3}}})
    tasks = grid.expand(spec)
    annotations = [t for t in tasks if t.stage == "annotation"]
    estimates = [t for t in tasks if t.stage == "estimate"]
    assert [(t.alpha, t.annotation_seed) for t in annotations] == [(a, s) for a in (0.1, 0.3) for s in (None, 5, 6)]
    assert len(estimates) == 2 * 3 * 2 and len({t.key for t in tasks}) == len(tasks)
    by_key = {t.key: t for t in tasks}
    assert all(by_key[t.depends].annotation_seed == t.annotation_seed for t in estimates)  # each its own draw
    train, = [t for t in tasks if t.stage == "train" and t.alpha == 0.1]
    assert by_key[train.depends].annotation_seed is None  # learners train on the data_seed annotation
    stored = runner._spec_tables(json.loads(json.dumps(spec.to_dict())))  # as the journal's spec.json holds it
    assert stored["figure3"] == {"estimators": ["bbe", "pairs"], "seeds": 3, "options": {"hidden": [64, 32], "folds": 3}}
    assert sweep_spec.from_dict(stored) == spec
    estimate = spec.estimate_config("a@1", "bbe", 5)  # the measured protocol, both directions, the options on top
    assert (estimate.classifier.hidden, estimate.folds, estimate.directions) == ((64, 32), 3, ("under", "over"))
    assert estimate.classifier.max_epochs == estimate_alpha.protocol_config("measured", "a@1").classifier.max_epochs
    with pytest.raises(InputError, match="figure3.seeds must be from 1"):
        sweep_spec.from_dict({"name": "f3", "envs": ["Hopper-v5"], "alphas": [0.1], "figure3": {"seeds": 0}})


@pytest.mark.parametrize("change, message", [
    ({"colour": 1}, "unknown key 'colour'"),
    ({"methods": ["compiler", "airl2"]}, "unknown method 'airl2'"),
    ({"alphas": [0.1, 1.2]}, r"α must be in \(0, 1\)"),
    ({"figure4": {"alphas": [0.5], "noise": [0.6]}}, "outside"),
    ({"figure3": {"estimators": ["magic"]}}, "unknown estimator"),
    ({"figure3": {"estimators": ["bbe"], "options": {"hidden_size": 3}}}, "figure3.options: unknown estimate-alpha setting"),
    ({"figure3": {"estimators": ["bbe"], "options": {"estimator": "km1"}}}, "figure3.options.estimator is the grid's"),
    ({"figure3": {"estimators": ["bbe"], "options": {"max_epochs": 0}}}, "figure3.options: classifier needs positive"),
    ({"figure3": {"estimators": ["bbe"], "options": {"folds": "2"}}}, "figure3.options: folds"),
    ({"ppo": {"n_envz": 3}}, "ppo.n_envz"),
    ({"method_options": {"compiler": {"steps": 3}}}, "not a setting a sweep may change"),
    ({"seeds": [1, 1]}, "repeats"),
    ({"alphas": [0.1, 0.1000001]}, "alphas repeats"),
    ({"figure4": {"noise": [0.1, 0.1]}}, "noise repeats"),
    ({"seeds": [-1]}, "non-negative"),
    ({"flip_rate": 1.5}, "flip_rate"),
    ({"methods": ["gail"], "figure4": {"noise": [0.1]}}, "add compiler"),
    ({"methods": ["gail"], "method_options": {"gail": {"objective": "reference"}}}, "applies to compiler"),
    ({"method_options": {"compiler": {"eval_episodes": 0}}}, "must be positive"),
    ({"env_options": {"Swimmer-v5": {"eval_episodes": 2}}}, "env_options names 'Swimmer-v5', which is not among envs"),
    ({"env_options": {"Hopper-v5": {"seed": 2}}}, "env_options.Hopper-v5.'seed' is not a setting a sweep may change"),
    ({"env_options": {"Hopper-v5": {"adversarial": {"discriminator": {"gradient_penalty": "lots"}}}}},
     r"compiler on Hopper-v5 \(env_options\): adversarial.discriminator.gradient_penalty = 'lots' is not a finite"),
    ({"env_options": {"Hopper-v5": {"adversarial": {"discriminator": {"gradient_penalty": -1.0}}}}},
     r"on Hopper-v5 \(env_options\): discriminator .* penalty and entropy weights non-negative"),
    ({"method_options": {"compiler": {"adversarial": {"discriminator": {"gradient_penalty": 1.0}}}}},
     "not a setting a sweep may change"),
    ({"alphas": [0.1, 0.99], "n_trajectories": 4}, "need between 1 and N"),
    # values of the wrong type are refused, never coerced: 1.9 is not 1, "8192" is not 8192
    ({"steps": float("inf")}, "steps must be a whole number"),
    ({"steps": 1.9}, "steps must be a whole number"),
    ({"steps": "8192"}, "steps must be a whole number"),
    ({"seeds": [True, False]}, r"seeds\[0\] must be a whole number"),
    ({"alphas": ["0.3"]}, r"alphas\[0\] must be a finite number"),
    ({"figure3": 5}, "figure3 must be a table"),
    ({"name": "x" * 300}, "1 to 100 ASCII letters"),
    ({"name": "../pool"}, "1 to 100 ASCII letters"),
    ({"method_options": {"compiler": {"eval_episodes": "many"}}}, "eval_episodes = 'many' is not a whole number"),
    # every [ppo] value checked before any work, by the rules the CLI's options follow
    ({"ppo": {"n_envs": "eight"}}, "ppo.n_envs = 'eight' is not a whole number"),
    ({"ppo": {"n_envs": {"a": 1}}}, "ppo.n_envs is a setting, not a table"),
    ({"ppo": {"learning_rate": float("nan")}}, "ppo.learning_rate = nan is not a finite number"),
    ({"ppo": {"learning_rate": -1.0}}, "ppo.learning_rate must be positive"),
    ({"ppo": {"gamma": 2.0}}, r"ppo.gamma must lie in \[0, 1\]"),
    ({"ppo": {"clip_range": -0.2}}, "ppo.clip_range must be positive"),
    ({"ppo": {"policy": "x"}}, "ppo.policy = 'x' is not PolicyConfig"),
    ({"ppo": {"policy": {"pi_layers": [-5]}}}, "policy.pi_layers"),
    ({"ppo": {"n_envs": 100000}}, "at most 1024 envs"),
])
def test_bad_specs_are_one_line_errors(change, message):
    data = {"name": "bad", "envs": ["Hopper-v5"], "alphas": [0.1, 0.5]}
    data.update(change)
    with pytest.raises(InputError, match=message):
        sweep_spec.from_dict(data)


# any TOML value: what a hand-edited spec may hold where the keys' values go
_EDGES = [float("inf"), float("-inf"), float("nan"), 0, -1, 1.9, 10**30, -(10**30), True, "", "x" * 200, [], {}]
_values = st.recursive(
    st.sampled_from(_EDGES) | st.booleans() | st.integers(-10**12, 10**12) | st.floats(allow_nan=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=8)
_KEYS = sorted(sweep_spec._TOP | set(sweep_spec._TABLES) | {"ppo.n_envs", "ppo.gamma", "ppo.policy",
                                                               "method_options.gail", "figure4.noise"})


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(_KEYS), _values, min_size=1, max_size=3))
def test_a_malformed_spec_is_a_one_line_error_never_an_exception(changes):
    data = {"name": "fuzz", "envs": ["Hopper-v5"], "alphas": [0.2], "methods": ["gail"]}
    for key, value in changes.items():
        head, _, rest = key.partition(".")
        if rest:
            data[head] = {rest: value}
        else:
            data[key] = value
    try:
        sweep_spec.from_dict(data)
    except InputError as error:
        assert "\n" not in str(error) and str(error)


def test_cli_refuses_a_bad_spec_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nenvs = ["Hopper-v5"]\nalphas = [0.1]\nmethods = [\n')
    assert_bad_input(in_process(tmp_path / "s", "sweep", str(bad)), "not valid TOML")
    assert_bad_input(in_process(tmp_path / "s", "sweep"), "--example")
    assert not (tmp_path / "s").exists()


def test_a_sweep_on_a_store_it_cannot_write_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")  # a store beneath a plain file: every write fails, as on a read-only mount
    assert_bad_input(in_process(blocker / "store", "sweep", "--example", "small"), "cannot write to store")


def still_running(psutil, processes, seconds=30.0):
    """Those of ``processes`` still running after up to ``seconds`` (a zombie has ended: it waits
    only for its new parent, here the container's init, to collect it)."""
    deadline = time.monotonic() + seconds
    while True:
        alive = []
        for process in processes:
            try:
                if process.is_running() and process.status() != psutil.STATUS_ZOMBIE:
                    alive.append(process)
            except psutil.NoSuchProcess:
                pass
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.2)


def test_a_killed_sweep_leaves_no_process_and_gc_removes_its_marker(tmp_path):
    import subprocess
    import sys

    psutil = pytest.importorskip("psutil")
    spec = tmp_path / "long.toml"  # its first task trains demonstrators for minutes
    spec.write_text('name = "killed"\nenvs = ["InvertedPendulum-v5"]\nalphas = [0.5]\nmethods = ["bc"]\n'
                    "demonstrator_steps = 5000000\n")
    store = tmp_path / "s"
    sweep = subprocess.Popen([sys.executable, "-m", "vpil_cli", "--store", str(store), "sweep", str(spec)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        started = False
        def command(process):  # "" for one that ended since it was listed
            try:
                return " ".join(process.cmdline()), process.children()
            except psutil.NoSuchProcess:
                return "", []

        while time.monotonic() < deadline and not started:  # the task's process: the forkserver's child, or spawned
            shown = [command(c) for c in psutil.Process(sweep.pid).children(recursive=True)]
            started = any("spawn_main" in line or "forkserver" in line and children for line, children in shown)
            time.sleep(0.2)
        assert started, "the sweep started no task process"
        time.sleep(2.0)
        descendants = psutil.Process(sweep.pid).children(recursive=True)  # the task, its env workers, their servers
    finally:
        sweep.kill()
    sweep.wait(timeout=30)
    alive = still_running(psutil, descendants)
    assert not alive, [p.cmdline() for p in alive]  # none left behind with parent 1
    markers = list((store / "sweeps" / "killed").glob(".visible-*"))
    assert len(markers) == 1  # the killed run's: nobody holds it now
    gc = in_process(store, "gc")
    assert gc.returncode == 0 and "1 stale sweep marker removed" in gc.stdout
    assert not list((store / "sweeps" / "killed").glob(".visible-*"))


def test_a_dry_run_refuses_what_the_run_would_and_the_order_of_methods_is_not_a_new_spec(tmp_path):
    store = tmp_path / "s"
    spec = tmp_path / "a.toml"
    body = 'name = "order"\nenvs = ["Hopper-v5"]\nalphas = [0.2]\nseeds = [0]\nsteps = 1024\n'
    spec.write_text(body + 'methods = ["gail", "bc"]\n')
    runner.Journal(Store(store), "order").start(sweep_spec.load(spec))  # as a run records it first
    reordered = tmp_path / "b.toml"
    reordered.write_text(body + 'methods = ["bc", "gail"]\n')
    assert in_process(store, "sweep", str(reordered), "--dry-run").returncode == 0  # the same grid
    changed = tmp_path / "c.toml"
    changed.write_text(body.replace("steps = 1024", "steps = 2048") + 'methods = ["gail", "bc"]\n')
    assert_bad_input(in_process(store, "sweep", str(changed), "--dry-run"), "another spec")
    recorded = (store / "sweeps" / "order" / "spec.json").read_bytes()
    # nothing of it has run, so --amend may change anything; a dry run still writes nothing
    assert in_process(store, "sweep", str(changed), "--dry-run", "--amend").returncode == 0
    assert (store / "sweeps" / "order" / "spec.json").read_bytes() == recorded
    assert_bad_input(in_process(store, "report", "../pool"), "ASCII letters")  # a name, not a path


def test_a_killed_ray_sweep_leaves_no_ray_process(tmp_path):
    import subprocess
    import sys

    pytest.importorskip("ray", reason="the Ray backend's test needs Ray (pip install 'vpil[ray]')")
    psutil = pytest.importorskip("psutil")
    spec = tmp_path / "long.toml"
    spec.write_text('name = "killed-ray"\nenvs = ["InvertedPendulum-v5"]\nalphas = [0.5]\nmethods = ["bc"]\n'
                    "demonstrator_steps = 5000000\n")
    sweep = subprocess.Popen([sys.executable, "-m", "vpil_cli", "--store", str(tmp_path / "s"), "sweep", str(spec),
                              "--backend", "ray"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline, family = time.monotonic() + 120, []
    while time.monotonic() < deadline:  # until Ray's agents are up and a task runs
        family = psutil.Process(sweep.pid).children(recursive=True)
        names = " ".join(" ".join(p.cmdline()) for p in family if p.is_running())
        if "raylet" in names and "ray::" in names:  # the cluster and a worker are up
            break
        time.sleep(0.5)
    time.sleep(1.0)
    family = psutil.Process(sweep.pid).children(recursive=True)
    assert any("raylet" in " ".join(p.cmdline()) for p in family), "Ray did not start"
    sweep.kill()
    sweep.wait(timeout=30)
    alive = still_running(psutil, family)
    assert not alive, [" ".join(p.cmdline())[:80] for p in alive]


def test_the_examples_dry_run(tmp_path):
    result = in_process(tmp_path / "s", "sweep", "--example", "paper", "--dry-run")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert lines[-1] == "example-paper" and "hours" in lines[-2]
    assert sum("│ train " in line and "missing" in line for line in lines) == 4 * (5 * 5 + 4)
    assert not (tmp_path / "s").exists()  # a dry run writes nothing


def test_lookup_only_store_finds_and_never_writes(pipeline, tmp_path):
    store, trained, pool = pipeline
    looking = store.lookup_only()

    def tree():
        return sorted((str(p.relative_to(store.root)), p.stat().st_mtime_ns) for p in store.root.rglob("*"))

    before = tree()
    again = collect.run(collect.CollectConfig(trained.ref, episodes=3, seed=4, mcap=True, n_envs=3), looking).artifact
    assert again.manifest["fingerprint"] == pool.manifest["fingerprint"]
    with pytest.raises(NotInStore):
        collect.run(collect.CollectConfig(trained.ref, episodes=2, seed=99), looking)
    assert tree() == before  # no artifact, draft, lock or folder made


@pytest.mark.slow
def test_sweep_runs_shares_resumes_and_isolates_a_failure(pipeline):
    store, trained, _ = pipeline
    # the second env's demonstrators are not in the store: its tasks fail at run time (the
    # first, then every task that needs it, skipped), the other env's go on
    spec = _spec(envs=["InvertedPendulum-v5", "InvertedDoublePendulum-v5"], methods=["compiler", "bc", "gail"],
                 demonstrators={"InvertedPendulum-v5": "tiny@1", "InvertedDoublePendulum-v5": "no-such-demonstrators@1"},
                 method_options={"compiler": {"eval_episodes": 2}, "bc": {"eval_episodes": 2}, "gail": {"eval_episodes": 2}},
                 figure3={"estimators": ["bbe"]}, figure4={"alphas": [0.25], "noise": [0.1]})
    backend = CountingBackend()
    result = runner.run(spec, store, backend)
    statuses = {t.key: result.outcomes[t.key].status for t in result.tasks}
    failed = [k for k, s in statuses.items() if s == "failed"]
    assert sorted(failed) == sorted(k for k in statuses if "InvertedDoublePendulum" in k)
    assert all(s == "done" for k, s in statuses.items() if k not in failed)
    assert "no-such-demonstrators" in result.outcomes["demonstrators InvertedDoublePendulum-v5"].errors[""]
    assert all("skipped" in result.outcomes[k].errors[""] for k in failed if not k.startswith("demonstrators"))
    # the pool is made once and shared by every α; each train cell has an artifact per seed
    pool_ref = result.outcomes["pool InvertedPendulum-v5"].ref
    annotations = [result.outcomes[f"annotation InvertedPendulum-v5 α={a:g}"].ref for a in spec.alphas]
    assert len(set(annotations)) == 2
    assert {store.resolve(a, "annotation").config["pool"] for a in annotations} == {pool_ref}
    assert sum(k.startswith("pool ") for k in backend.submitted) == 1
    compiler_cell = result.outcomes["train InvertedPendulum-v5 α=0.5 compiler seeds=0,1"]
    assert sorted(compiler_cell.refs) == ["0", "1"] and compiler_cell.env_steps == 2 * spec.steps
    # the journal holds every finished task, the failures with their errors
    lines = runner.Journal(store, spec.name).entries()
    assert sorted(e["key"] for e in lines) == sorted(backend.submitted + [k for k in failed if "skipped" in
                                                                           result.outcomes[k].errors[""]])
    assert all({e["key"]: e["status"] for e in lines}[k] == "failed" for k in failed)
    # run again: only the failed task is tried again (what needs it is skipped again), nothing else runs
    backend = CountingBackend()
    again = runner.run(spec, store, backend)
    assert backend.submitted == ["demonstrators InvertedDoublePendulum-v5"]
    assert {k: again.outcomes[k].refs for k in statuses if k not in failed} == {
        k: result.outcomes[k].refs for k in statuses if k not in failed}


@pytest.mark.slow
def test_a_killed_worker_has_its_task_run_again_and_its_neighbour_goes_on(pipeline):
    store, _, _ = pipeline
    spec = _spec(name="killed", alphas=[0.5], methods=["compiler", "gail"], seeds=[3],
                 method_options={"compiler": {"eval_episodes": 2}, "gail": {"eval_episodes": 2}})

    class KillingBackend(CountingBackend):
        victim = None

        def submit(self, unit, spec, store_root, token, parents):
            future = super().submit(unit, spec, store_root, token, parents)
            if unit[0].stage == "train" and self.victim is None:  # the first training's process, 2 s in
                self.victim = unit[0].key
                pids = list(self._executors[future]._processes)  # its own process only
                threading.Timer(2.0, lambda: [os.kill(pid, signal.SIGKILL) for pid in pids]).start()
            return future

    backend = KillingBackend(workers=2)
    result = runner.run(spec, store, backend, rows=False)  # one cell per process: the other is a neighbour
    trains = [t.key for t in result.tasks if t.stage == "train"]
    neighbour = next(k for k in trains if k != backend.victim)
    assert backend.submitted.count(backend.victim) == 2  # started, its process killed, started again
    assert backend.submitted.count(neighbour) == 1  # the other training, running beside it, went on
    assert all(result.outcomes[k].status == "done" and result.outcomes[k].refs["3"] for k in trains)

def test_journal_ignores_a_torn_last_line_and_refuses_damage(tmp_path):
    from vpil_data.artifacts import Store

    journal = runner.Journal(Store(tmp_path), "j")
    journal.start(_spec(name="j"))
    journal.record(grid.Outcome("pool X", "done", {"": "p@1"}), "local")
    with open(journal.path, "ab") as handle:
        handle.write(b'{"key": "half')
    assert [e["key"] for e in journal.entries()] == ["pool X"]
    journal.record(grid.Outcome("pool Y", "done", {"": "p@2"}), "local")  # the next sweep appends after it
    assert [e["key"] for e in journal.entries()] == ["pool X", "pool Y"]
    journal.path.write_bytes(b'{"key": 3}\n' + journal.path.read_bytes())
    with pytest.raises(InputError, match="line 1 is damaged"):
        journal.entries()
    with pytest.raises(InputError, match="another spec"):
        journal.start(_spec(name="j", seeds=[5]))


REPORTED = pytest.mark.xdist_group("reported")
"""The tests of the ``reported`` sweep: on one worker, which builds it once (pytest -n 2 --dist loadgroup)."""


@pytest.fixture(scope="module")
def reported(pipeline, tmp_path_factory):
    """A finished sweep (two α, two methods, two seeds, Figure 3 and 4 cells) and its report."""
    store, _, _ = pipeline
    spec = _spec(name="reported", alphas=[0.5, 0.25], methods=["compiler", "bc"], seeds=[0, 1], episodes=5, n_trajectories=8,
                 figure3={"estimators": ["bbe", "pairs"], "seeds": 2}, figure4={"alphas": [0.25], "noise": [0.1]})
    runner.run(spec, store, InlineBackend())
    report = sweep_report.gather(store, "reported")
    return store, spec, report, sweep_report.write(report, tmp_path_factory.mktemp("report") / "report")


@pytest.mark.slow
@REPORTED
def test_report_of_a_sweep_from_the_store_alone(reported, tmp_path):
    store, spec, report, folder = reported
    assert not report.missing and not report.failures
    assert {(c.method, c.alpha) for c in report.cells} == {(m, a) for m in ("compiler", "bc") for a in (0.5, 0.25)}
    assert all(len(c.returns) == 2 for c in report.cells)
    compiler = next(c for c in report.cells if c.method == "compiler" and c.alpha == 0.5)
    expected = [store.resolve(ref, "policy").metrics["final_return_mean"]
                for ref in report.outcomes["train InvertedPendulum-v5 α=0.5 compiler seeds=0,1"].refs.values()]
    assert compiler.mean == pytest.approx(np.mean(expected))
    metrics = [store.resolve(ref, "policy").metrics
               for ref in report.outcomes["train InvertedPendulum-v5 α=0.5 compiler seeds=0,1"].refs.values()]
    # the env's cells trained as one row (compiler's, its ε cell's: 6 members): each counts its share
    assert {m["members_together"] for m in metrics} == {6}
    assert compiler.wall_time_s == pytest.approx(sum(m["wall_time_s"] / 6 for m in metrics))
    assert sorted(report.estimates["InvertedPendulum-v5"]["bbe"]) == ["over", "under"]
    assert list(report.estimates["InvertedPendulum-v5"]["pairs"]) == ["count"]  # the pair count has no direction
    under = report.estimates["InvertedPendulum-v5"]["bbe"]["under"]
    estimate = store.resolve(report.outcomes["estimate InvertedPendulum-v5 α=0.5 bbe"].ref, "alpha-estimate")
    assert estimate.config["classifier"]["hidden"] == SMALL_ESTIMATES["hidden"]  # [figure3] options reach the stage
    assert sorted(a for a, _ in under) == [0.25, 0.25, 0.5, 0.5]  # two annotations per α
    assert [e for e, _, _ in report.noise["InvertedPendulum-v5 α=0.25"]] == [0.0, 0.1]
    (_, at_0, one), (_, at_eps, fraction) = report.noise["InvertedPendulum-v5 α=0.25"]
    assert at_0 <= 0 or (one == 1.0 and fraction == pytest.approx(at_eps / at_0))
    names = {p.name for p in folder.iterdir()}
    assert {"report.md", "report.html", "table1.csv", "table2.csv", "figure3.csv", "figure4.csv", "figure4.png",
            "figure3-invertedpendulum-v5.png", "curves-invertedpendulum-v5-alpha0.5.png"} <= names
    html = (folder / "report.html").read_text()
    assert "Wall time per cell" in html and "Wall time per cell" in (folder / "report.md").read_text()
    assert html.count("data:image/png;base64,") == sum(n.endswith(".png") for n in names)
    with pytest.raises(InputError, match="already exists"):
        sweep_report.write(report, folder)
    artifact = next(iter(store.list("pool")))
    free = artifact.path.parent / str(max(int(p.name) for p in artifact.path.parent.iterdir() if p.name.isdigit()) + 1)
    with pytest.raises(InputError, match="is inside the store"):  # it would sit where an artifact version goes
        sweep_report.write(report, free)
    assert not free.exists()
    rows = list(csv.DictReader(open(folder / "table2.csv")))
    assert {r["method"] for r in rows} == {"compiler", "bc"} and all(r["seeds"] == "2" for r in rows)
    # a sweep that has run only in part (a third seed asked for, never trained): what is done, what is missing
    runner.Journal(store, "partial").start(dataclasses.replace(spec, name="partial", seeds=(0, 1, 2)))
    partial = sweep_report.gather(store, "partial")
    assert all(len(c.returns) == 2 and c.seeds_wanted == 3 for c in partial.cells)
    assert sorted(partial.missing) == sorted(t.key for t in partial.tasks if t.stage == "train")
    markdown = (sweep_report.write(partial, tmp_path / "partial") / "report.md").read_text()
    assert "(2/3 seeds)" in markdown and "## Missing" in markdown and "not run yet" in markdown


@pytest.mark.slow
@REPORTED
def test_html_report_renders_in_headless_chromium_with_every_figure(reported):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("the browser test needs Debian's chromium (scripts/setup.sh test installs it where apt can)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="the browser test needs Playwright (the test extra)")
    _, spec, report, folder = reported
    pngs = sorted(p.name for p in folder.glob("*.png"))
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        page = browser.new_page()
        errors = []
        page.on("pageerror", lambda error: errors.append(str(error)))
        page.goto((folder / "report.html").as_uri())
        images = page.eval_on_selector_all("img", "els => els.map(e => [e.alt, e.complete, e.naturalWidth])")
        captions = page.eval_on_selector_all("table caption", "els => els.map(e => e.textContent)")
        bold = page.eval_on_selector_all("table b", "els => els.length")
        browser.close()
    assert not errors
    assert len(images) == len(pngs) and all(done and width > 100 for _, done, width in images), images
    assert any(c.startswith("Table 2") for c in captions) and any("Table 1" in c for c in captions)
    assert bold == len(spec.envs) * len(spec.alphas)  # the best learner of each column

def test_a_worker_that_cannot_see_the_store_is_refused(pipeline):
    store, _, _ = pipeline
    spec = _spec(name="unseen")
    task = grid.expand(spec)[0]
    with pytest.raises(runner.StoreNotVisible, match="every node sees"):
        runner.run_task([task], spec, str(store.root), "not-the-token", [None])

    class Unseeing(CountingBackend):  # every task lands on a worker that sees another folder
        def submit(self, unit, spec, store_root, token, parents):
            return super().submit(unit, spec, store_root, "elsewhere", parents)

    with pytest.raises(InputError, match="not visible from host"):
        runner.run(spec, store, Unseeing())


def listening(process) -> list[str]:
    """The addresses every listening TCP socket of ``process`` and its descendants is bound to."""
    found = []
    for member in [process, *process.children(recursive=True)]:
        try:
            found += [c.laddr.ip for c in member.net_connections("tcp") if c.status == "LISTEN"]
        except Exception:  # a worker that ended meanwhile
            continue
    return found


LOOPBACK = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}


def test_a_local_ray_listens_on_the_loopback_interface_only(monkeypatch):
    ray = pytest.importorskip("ray", reason="the Ray backend's test needs Ray (pip install 'vpil[ray]')")
    psutil = pytest.importorskip("psutil")
    from ray._private import ray_constants

    monkeypatch.setenv(runner.RAY_SINGLE_MACHINE, os.environ.get(runner.RAY_SINGLE_MACHINE, "1"))  # undone after
    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", ray_constants.ENABLE_RAY_CLUSTER)
    import signal

    mine = lambda number, frame: None  # noqa: E731  (a caller's handler, as the CLI's)
    before = signal.signal(signal.SIGTERM, mine)
    # A cluster the environment names (or the machine's latest, another test's or user's) is not
    # joined: no --address means a Ray started here, which this process owns and which listens on
    # the loopback only. Joining this one would fail: nothing listens on port 1.
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")
    backend = runner.RayBackend(None, cpus_per_task=1)
    try:
        assert signal.getsignal(signal.SIGTERM) is mine  # Ray's own handler does not replace the caller's
        assert ray.get(ray.remote(lambda: 1).remote()) == 1  # a worker is up, listening too
        bound = listening(psutil.Process())
        assert len(bound) >= 3 and set(bound) <= LOOPBACK, bound  # GCS, raylet, workers
        assert backend.slots >= 1
    finally:
        ray.shutdown()
        signal.signal(signal.SIGTERM, before)


def test_an_unreachable_ray_address_is_one_line_within_seconds(tmp_path):
    start = time.monotonic()
    result = in_process(tmp_path / "s", "sweep", "--example", "small", "--backend", "ray", "--address", "127.0.0.1:1")
    assert_bad_input(result, "cannot reach the Ray cluster at 127.0.0.1:1")
    assert time.monotonic() - start < 20  # Ray's own retries take minutes
    assert_bad_input(in_process(tmp_path / "s", "sweep", "--example", "small", "--backend", "ray", "--address", "nowhere"),
                     "HOST:PORT")


@pytest.mark.slow
def test_ray_backend_on_a_local_multi_node_cluster_survives_a_killed_node(pipeline, monkeypatch):
    ray = pytest.importorskip("ray", reason="the Ray backend's test needs Ray (pip install 'vpil[ray]')")
    from ray._private import ray_constants
    from ray.cluster_utils import Cluster

    monkeypatch.setenv(runner.RAY_SINGLE_MACHINE, "0")  # the test's nodes listen on 127.0.0.1 only
    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", False)
    store, _, _ = pipeline
    spec = _spec(name="on-ray", alphas=[0.5], methods=["compiler", "bc"], seeds=[0, 1])
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})  # the head schedules, nodes work
    nodes = [cluster.add_node(num_cpus=2) for _ in range(2)]
    try:
        cluster.wait_for_nodes()
        backend = runner.RayBackend(cluster.address)
        assert backend.slots == 2

        killed, finished = [], threading.Event()

        def kill_a_busy_node():  # as the trainings start (both slots busy), take a node and its workers away
            while not finished.is_set():  # no deadline: on a loaded machine the upstream tasks take minutes
                if any(e["key"].startswith("annotation") for e in runner.Journal(store, spec.name).entries()):
                    time.sleep(1.0)
                    cluster.remove_node(nodes[0], allow_graceful=False)
                    killed.append(True)
                    return
                time.sleep(0.2)

        killer = threading.Thread(target=kill_a_busy_node)
        killer.start()
        try:
            result = runner.run(spec, store, backend)
        finally:
            finished.set()
            killer.join()
        assert killed  # a node went away with a training on it (Ray logs the task's retry)
        assert all(o.status == "done" for o in result.outcomes.values()), runner.Journal(store, spec.name).entries()
        train = [t for t in result.tasks if t.stage == "train"]
        assert all(sorted(result.outcomes[t.key].refs) == ["0", "1"] for t in train)
        assert {e["backend"] for e in runner.Journal(store, spec.name).entries()} == {"ray"}
    finally:
        ray.shutdown()
        cluster.shutdown()


@pytest.mark.slow
def test_two_sweeps_over_one_store_make_each_artifact_once(pipeline):
    store, _, _ = pipeline
    specs = [_spec(name=name, alphas=[0.5], methods=["compiler"], seeds=[7, 8], episodes=4, data_seed=77,
                   method_options={"compiler": {"eval_episodes": 2}}) for name in ("twin-a", "twin-b")]
    results = {}
    threads = [threading.Thread(target=lambda s=s: results.setdefault(s.name, runner.run(s, store, runner.LocalBackend(1))))
               for s in specs]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    a, b = (results[s.name] for s in specs)
    assert all(o.status == "done" for r in (a, b) for o in r.outcomes.values())
    assert {k: o.refs for k, o in a.outcomes.items()} == {k: o.refs for k, o in b.outcomes.items()}  # the same artifacts
    pool = store.resolve(a.outcomes["pool InvertedPendulum-v5"].ref, "pool")
    same_config = [v for v in store.versions("pool", pool.name)
                   if store.resolve(f"{pool.name}@{v}", "pool").manifest["fingerprint"] == pool.manifest["fingerprint"]]
    assert same_config == [pool.version]
    trained = [o for r in (a, b) for o in r.outcomes.values() if o.key.startswith("train")]
    assert sum(not o.reused for o in trained) <= 1  # one sweep trained the cell; the other found it


@pytest.mark.slow
@REPORTED
def test_a_seed_recorded_as_diverged_is_a_result_not_work_left(reported):
    store, spec, report, _ = reported
    wider = dataclasses.replace(spec, name="with-a-diverged-seed", seeds=(0, 1, 9))
    journal = runner.Journal(store, wider.name)
    journal.start(wider)
    cell = next(t for t in grid.expand(wider) if t.stage == "train" and t.method == "compiler" and not t.epsilon)
    found = runner.lookup(wider, store)[1][cell.key]
    assert found.status == "missing" and sorted(found.refs) == ["0", "1"]  # seed 9 has no artifact
    journal.record(grid.Outcome(cell.key, "done", found.refs, {"9": "seed 9 diverged: parameters not finite"}), "local")
    tasks, outcomes = runner.lookup(wider, store, journal)
    assert outcomes[cell.key].status == "done" and outcomes[cell.key].errors == {"9": "seed 9 diverged: parameters not finite"}
    others = [t.key for t in tasks if t.stage == "train" and t.key != cell.key]
    assert all(outcomes[k].status == "missing" for k in others)  # their seed 9 was never trained
    shown = next(c for c in sweep_report.gather(store, wider.name).cells
                 if c.method == cell.method and c.alpha == cell.alpha)
    assert "seed 9 diverged" in shown.text() and not shown.complete


def test_the_ordering_table_judges_only_converged_cells_with_welchs_test():
    spec = sweep_spec.SweepSpec(name="o", envs=("Hopper-v5",), alphas=(0.1, 0.3),
                                methods=("gail-expert", "bc", "gail", "compiler", "compiler-e"))

    def cell(alpha, method, returns, normalised=None, paper=None):
        return sweep_report.Cell("Hopper-v5", alpha, method, list(returns), 5, paper,
                                 normalised=list(normalised if normalised is not None else [r / 3500 for r in returns]))

    steady, low, same_as_steady = [3000, 3100, 3050, 2990, 3020], [1000, 1200, 900, 1100, 1050], [3010, 3060, 2980, 3090, 3030]
    cells = [cell(0.1, "gail-expert", [3400] * 5, [0.95] * 5), cell(0.1, "compiler", steady, paper=(2968.06, 142.26)),
             cell(0.1, "gail", low, paper=(2889.95, 108.94)), cell(0.1, "bc", same_as_steady),
             cell(0.1, "compiler-e", [10, 30, 20, 5, 15]),
             cell(0.3, "gail-expert", [1700] * 5, [0.5] * 5), cell(0.3, "compiler", steady), cell(0.3, "gail", low),
             cell(0.3, "bc", [5.0]), cell(0.3, "compiler-e", steady)]
    rows = {(r[1], r[3]): r for r in sweep_report.ordering(spec, cells).rows}
    assert rows[("0.1", "compiler > gail")][-1] == "holds"
    assert rows[("0.1", "compiler > gail")][6] == "+78.11"  # the paper's own difference beside ours
    assert rows[("0.1", "compiler > bc")][-1] == "not separated"
    assert rows[("0.1", "compiler-e > gail")][-1] == "reversed"
    assert rows[("0.3", "compiler > gail")][-1].startswith("not judged: the skyline is at 0.50")
    assert rows[("0.3", "compiler > bc")][-1] == "fewer than two seeds"
    assert float(rows[("0.1", "compiler > gail")][5]) < 0.001


def test_a_sweep_starting_beside_another_never_takes_its_new_marker_for_a_dead_runs(tmp_path, monkeypatch):
    import fcntl

    store = Store(tmp_path / "s")
    folder = tmp_path / "s" / "sweeps" / "beside"
    folder.mkdir(parents=True)
    real_flock = fcntl.flock

    def a_neighbour_starts_first(handle, operation):  # in the window between making the marker and locking it
        if operation == fcntl.LOCK_SH:
            runner.remove_stale_markers(store)
        return real_flock(handle, operation)

    monkeypatch.setattr(runner.fcntl, "flock", a_neighbour_starts_first)
    marker, holder = runner.hold_marker(folder, "t1")
    monkeypatch.setattr(runner.fcntl, "flock", real_flock)
    assert marker.exists() and runner.remove_stale_markers(store) == []  # held: a live sweep's
    holder.close()
    assert runner.remove_stale_markers(store) == [marker]  # nobody holds it now: a dead run's
    # a pending marker of a sweep that died while making it goes once it is old, not before
    young, old = folder / ".pending-young", folder / ".pending-old"
    young.touch(), old.touch()
    os.utime(old, (time.time() - 2 * runner.PENDING_MARKER_AGE_S,) * 2)
    assert runner.remove_stale_markers(store) == [old] and young.exists()


def _all_manifests(store):
    return {(a.kind, a.ref): a.manifest_sha256 for a in store.list() if not a.name.startswith("builtin-")}


@pytest.mark.slow
@REPORTED
def test_a_sweep_carried_by_a_pack_is_the_same_sweep_in_a_fresh_store(reported, tmp_path):
    """pack -> unpack: every artifact the sweep made (and its demonstrators) lands with its
    manifest, the pool collected again byte for byte; the report is the same and a rerun of the
    sweep finds everything done. A second unpack and a second pack add nothing."""
    from vpil_data.sweeps import carry

    store, spec, report, _ = reported
    folder = tmp_path / "pack"
    packed = in_process(store.root, "pack", "reported", str(folder))
    assert packed.returncode == 0, packed.stderr
    pool, = [p for p in (folder / "pool").glob("*/*")]
    assert [p.name for p in pool.iterdir()] == ["manifest.json"]  # a pool travels as its manifest alone
    fresh = Store(tmp_path / "fresh")
    unpacked = in_process(fresh.root, "unpack", str(folder))
    assert unpacked.returncode == 0, unpacked.stderr
    assert "1 pools collected again" in unpacked.stdout
    carried = _all_manifests(fresh)
    assert carried and all(store.resolve(ref, kind).manifest_sha256 == sha for (kind, ref), sha in carried.items())
    assert {kind for kind, _ in carried} >= {"demonstrators", "pool", "annotation", "alpha-estimate", "policy"}
    assert all(not fresh.verify(fresh.resolve(ref, kind)) for kind, ref in carried)
    again = sweep_report.gather(fresh, "reported")
    assert not again.missing and not again.failures
    assert [(c.method, c.alpha, c.returns) for c in again.cells] == [(c.method, c.alpha, c.returns) for c in report.cells]
    tasks, outcomes = runner.lookup(spec, fresh, runner.Journal(fresh, "reported"))
    assert all(outcomes[t.key].status == "done" for t in tasks)
    assert runner.Journal(fresh, "reported").entries() == runner.Journal(store, "reported").entries()
    second = carry.unpack(fresh, folder)
    assert not second.placed and not second.rebuilt and second.journal_lines == 0
    repacked = carry.pack(fresh, "reported", folder)
    assert not repacked.placed and repacked.journal_lines == 0 and repacked.present


@pytest.mark.slow
def test_a_skyline_trains_once_where_its_demonstrations_are_the_same_at_every_alpha(pipeline, tmp_path):
    """With an annotator whose Γ+ size does not depend on α (mode expected), GAIL_expert's cell is
    one per env, at the smallest α; trained at another α it gives the same policy, so the report
    shows that cell at every α (its wall time once). With pairwise annotation it is one per α."""
    store, _, _ = pipeline
    options = {"eval_episodes": 2}
    spec = _spec(name="skyline-once", mode="expected", methods=["gail-expert", "gail"], seeds=[0],
                 method_options={"gail-expert": options, "gail": options})
    assert [t.alpha for t in grid.expand(dataclasses.replace(spec, mode="pairwise")) if t.method == "gail-expert"] == [0.5, 0.25]
    trains = [t for t in grid.expand(spec) if t.stage == "train"]
    (skyline,) = [t for t in trains if t.method == "gail-expert"]
    assert (skyline.alpha, skyline.also_at) == (0.25, (0.5,))
    assert sorted(t.alpha for t in trains if t.method == "gail") == [0.25, 0.5]
    result = runner.run(spec, store, InlineBackend())
    assert not result.failed
    at_half = dataclasses.replace(skyline, key="the skyline at 0.5", alpha=0.5, also_at=())
    trained = grid.execute(at_half, spec, store, result.outcomes["annotation InvertedPendulum-v5 α=0.5"].refs[""])
    alone = store.resolve(trained.refs["0"], "policy").metrics["final_return_mean"]
    report = sweep_report.gather(store, "skyline-once")
    cells = {(c.alpha, c.method): c for c in report.cells}
    assert cells[(0.25, "gail-expert")].returns == cells[(0.5, "gail-expert")].returns == [alone]
    assert cells[(0.25, "gail-expert")].wall_time_s and cells[(0.5, "gail-expert")].wall_time_s is None
    assert cells[(0.25, "gail")].returns != cells[(0.5, "gail")].returns  # Γ+ does depend on α
    about = (sweep_report.write(report, tmp_path / "report") / "report.md").read_text()
    assert "gail-expert trained once per env, at α = 0.25, and stands for every α" in about


@pytest.mark.slow
@REPORTED
def test_an_amended_spec_keeps_what_it_leaves_and_runs_again_what_it_changes(reported, tmp_path):
    """--amend on a finished sweep: a spec that adds a method and an env (with its own learner
    settings) keeps every finished task done with the same artifacts; one that changes a finished
    task's settings names it, and the task is work left while its old artifacts stay in the store.
    A task whose every seed diverged stops an amendment. A pack of the old spec follows the
    amendment, and so does a store it is unpacked in."""
    from vpil_data.sweeps import carry

    store, spec, _, _ = reported
    old_pack = tmp_path / "old-pack"
    carry.pack(store, "reported", old_pack)
    copied = Store(shutil.copytree(store.root, tmp_path / "copied"))  # the fixture's store stays as it is
    journal = runner.Journal(copied, "reported")
    added = dataclasses.replace(spec, methods=("compiler", "bc", "gail"), envs=spec.envs + ("Hopper-v5",),
                                env_options=(("Hopper-v5", (("adversarial.discriminator.gradient_penalty", 10.0),)),))
    with pytest.raises(InputError, match="another spec"):
        runner.lookup(added, copied, journal)
    tasks, outcomes = runner.lookup(added, copied, journal, amend=True)  # as --dry-run --amend sees it
    assert journal.spec() == spec  # a lookup writes nothing
    _, before = runner.lookup(spec, copied, journal)
    assert all(outcomes[key].refs == o.refs for key, o in before.items() if o.status == "done")
    assert {t.key for t in tasks if outcomes[t.key].status != "done"} == {
        t.key for t in tasks if t.method == "gail" or t.env_id == "Hopper-v5"} - {"demonstrators Hopper-v5"}  # shipped
    assert journal.start(added, amend_on=copied) == []  # nothing finished changes
    assert journal.spec() == added
    amended_report = sweep_report.gather(copied, "reported")
    about = (sweep_report.write(amended_report, tmp_path / "amended-report") / "report.md").read_text()
    assert "on Hopper-v5, for every method: adversarial.discriminator.gradient_penalty = 10.0" in about

    changed = dataclasses.replace(added, method_options=tuple(sorted(  # in the order a spec reads back in
        [("compiler", (("eval_episodes", 3),))] + [(m, o) for m, o in added.method_options if m != "compiler"])))
    compiler_tasks = [t.key for t in tasks  # the finished ones, ε cells too; Hopper's have not run
                      if t.stage == "train" and t.method == "compiler" and t.env_id in spec.envs]
    assert len(compiler_tasks) == 3 and journal.start(changed, amend_on=copied) == compiler_tasks
    assert journal.spec() == changed
    _, after = runner.lookup(changed, copied, journal)
    assert all(after[key].status == "missing" for key in compiler_tasks)
    assert all(copied.resolve(ref, "policy") for key in compiler_tasks for ref in before[key].refs.values())
    # a record of the old settings (seed 1 diverged there) does not speak for the changed task, even
    # once its seed 0 has trained again under the new ones: seed 1 is work left, not a divergence
    cell = next(t for t in tasks if t.key == compiler_tasks[0])
    journal.record(runner.Outcome(cell.key, "done", {"0": before[cell.key].refs["0"]}, {"1": "diverged"}), "inline")
    assert grid.execute(dataclasses.replace(cell, seeds=(0,)), changed, copied, after[cell.depends].refs[""]).refs
    _, again = runner.lookup(changed, copied, journal)
    assert again[cell.key].status == "missing" and list(again[cell.key].refs) == ["0"]

    gail = next(t for t in tasks if t.method == "gail" and t.env_id == spec.envs[0])
    journal.record(runner.Outcome(gail.key, "done", errors={"0": "diverged", "1": "diverged"}), "inline")
    with pytest.raises(InputError, match="every seed diverged"):
        journal.start(dataclasses.replace(changed, methods=("compiler", "bc")), amend_on=copied)
    assert journal.spec() == changed

    repacked = carry.pack(copied, "reported", old_pack)
    assert repacked.amended == ["reported"] and runner.Journal(Store(old_pack), "reported").spec() == changed
    behind = Store(shutil.copytree(store.root, tmp_path / "behind"))  # still on the old spec
    assert carry.unpack(behind, old_pack).amended == ["reported"]
    assert runner.Journal(behind, "reported").spec() == changed


@pytest.mark.slow
@REPORTED
def test_a_damaged_or_foreign_pack_is_one_line_and_places_nothing(reported, tmp_path):
    from vpil_data.sweeps import carry

    store, _, _, _ = reported
    folder = tmp_path / "pack"
    carry.pack(store, "reported", folder)
    policy = next((folder / "policy").glob("*/*"))
    target = policy / "policy.pt"
    target.write_bytes(target.read_bytes()[:-1] + bytes([target.read_bytes()[-1] ^ 1]))
    fresh = tmp_path / "fresh"
    assert_bad_input(in_process(fresh, "unpack", str(folder)), "policy.pt", "has changed")
    assert not (fresh / "policy").exists() and not (fresh / "pool").exists()
    # a pool that comes out otherwise here (its packed file records edited: other physics, as far as
    # the check can tell) is refused, and nothing made from it is placed
    clean = tmp_path / "clean"
    carry.pack(store, "reported", clean)
    pool_manifest = next((clean / "pool").glob("*/*")) / "manifest.json"
    manifest = json.loads(pool_manifest.read_text())
    name = next(iter(manifest["files"]))
    manifest["files"][name]["sha256"] = "0" * 64
    pool_manifest.write_text(json.dumps(manifest))
    result = in_process(fresh, "unpack", str(clean))
    assert_bad_input(result, "collected here differs from the packed one", name)
    assert not list((fresh / "pool").glob("*/*")) and not (fresh / "annotation").exists()
    assert not list((fresh / ".tmp").iterdir())  # the scratch store is gone
    assert_bad_input(in_process(fresh, "unpack", str(tmp_path)), "is not a pack")
    inside = store.root / "sweeps" / "reported" / "pack"
    assert_bad_input(in_process(store.root, "pack", "reported", str(inside)), "inside the store")
    assert not inside.exists()


@pytest.mark.slow
@REPORTED
def test_unpacking_never_overwrites_another_artifact_at_the_same_version(reported, tmp_path):
    from vpil_data.sweeps import carry

    store, _, _, _ = reported
    folder = tmp_path / "pack"
    carry.pack(store, "reported", folder)
    demonstrators = next((folder / "demonstrators").glob("*/*"))
    fresh = Store(tmp_path / "fresh")
    # this store made its own artifact of that name first: another manifest at the packed version
    other = fresh.create("demonstrators", demonstrators.parent.name, {"other": True}, [],
                         lambda draft: (draft.path / "x.txt").write_text("x"))
    assert other.version == int(demonstrators.name)
    before = (other.path / "manifest.json").read_bytes()
    with pytest.raises(InputError, match="never overwritten"):
        carry.unpack(fresh, folder)
    assert (other.path / "manifest.json").read_bytes() == before and not (fresh.root / "pool").exists()


class RecordingBackend(InlineBackend):
    """Records each unit it is given and fails it at once (nothing trains)."""

    def __init__(self):
        self.units = []

    def submit(self, unit, spec, store_root, token, parents):
        from concurrent.futures import Future

        if unit[0].stage != "train":
            return super().submit(unit, spec, store_root, token, parents)
        self.units.append([task.key for task in unit])
        future = Future()
        future.set_result([grid.Outcome(task.key, "failed", errors={"": "recorded"}) for task in unit])
        return future


@pytest.mark.slow
def test_row_members_and_hours_bound_what_one_run_trains(pipeline):
    store, trained, _ = pipeline
    spec = _spec(name="bounded", demonstrators=trained.ref, methods=["compiler", "gail"], alphas=[0.5, 0.25],
                 method_options={"compiler": {"eval_episodes": 2}, "gail": {"eval_episodes": 2}})
    backend = RecordingBackend()
    runner.run(spec, store, backend, row_members=2)  # 2 seeds a cell: a cell a row
    assert sorted(map(len, backend.units)) == [1, 1, 1, 1]
    backend = RecordingBackend()
    runner.run(spec, store, backend)
    assert sorted(map(len, backend.units)) == [4]
    backend = RecordingBackend()
    # 4 cells x 2 seeds x 1,024 steps: 8,192 steps; an hour's limit of 1 s starts none of them
    result = runner.run(spec, store, backend, hours=1 / 3600)
    assert backend.units == [] and len(result.postponed) == 4
    assert all(result.outcomes[key].status == "missing" for key in result.postponed)
    assert all(result.outcomes[t.key].status == "done" for t in result.tasks if t.stage != "train")
    assert_bad_input(in_process(store.root, "sweep", "--hours", "0", "--example", "small"), "--hours")
