"""A sweep row in one process: members of different methods, annotations and α in one learner,
each its solo run bit for bit."""

import dataclasses

import numpy as np
import pytest
import torch

from test_many_seeds import _artifact_contents, _same_state
from test_train import Killed, kill_at, tiny_train
from vpil_data import api
from vpil_data.errors import InputError
from vpil_data.imitation.discriminator import DiscriminatorTrainer
from vpil_data.stages import annotate, train
from vpil_data.stages.train import plan_rows, row_capacity

METHODS = ("compiler", "gail", "compiler-e", "airl", "gail-expert")


@pytest.fixture(scope="module")
def annotations(pipeline):
    store, _, pool = pipeline
    return [annotate.run(annotate.AnnotateConfig(pool.ref, alpha, 4, seed=3, name=f"row-ann-{alpha:g}"), store).artifact
            for alpha in (0.3, 0.5)]


def _row(annotations, methods=METHODS, seeds=(0, 1), name="row", **overrides):
    """Every method on every annotation at every seed: the configs of one row."""
    return [tiny_train(annotation, method, seed=seed, name=f"{name}-{method}", accept_flagged_alpha=True, **overrides)
            for annotation in annotations for method in methods for seed in seeds]


def _solo(store, config):
    """The config's solo run, made afresh beside the row's artifact."""
    config = api._with_inputs(config, store, lambda *a, **k: None)
    return train.run(config, store, force=True).artifact


def test_members_of_every_method_and_alpha_are_their_solo_runs(pipeline, annotations):
    store, _, _ = pipeline
    configs = _row(annotations)
    results = api.train_together(configs, store)
    assert not any(r.reused for r in results)
    assert {r.artifact.metrics.members_together for r in results} == {len(configs)}
    assert all(r.artifact.metrics.seeds_together is None for r in results)  # a row, not one cell's seeds
    # one member of each method, from both annotations and both seeds
    # (configs run annotation by annotation, method by method, seed by seed)
    for i in (0, 3, 4, 7, 9, 11, 14):
        solo = _solo(store, configs[i])
        assert solo.manifest["fingerprint"] == results[i].artifact.manifest["fingerprint"], configs[i].method
        assert _same_state(_artifact_contents(solo), _artifact_contents(results[i].artifact)), configs[i].method
    # a row's members are distinct runs: same seed, other method or α, other policy
    policies = [_artifact_contents(r.artifact)[0] for r in results[:4]]
    assert not _same_state(policies[0], policies[2])  # compiler and gail, seed 0
    assert not _same_state(policies[0], _artifact_contents(results[len(METHODS) * 2].artifact)[0])  # other α
    # asked again, every member is found, none retrained
    again = api.train_together(list(reversed(configs)), store)
    assert all(r.reused for r in again)
    fingerprint = lambda result: result.artifact.manifest["fingerprint"]  # noqa: E731 (the solo runs made copies)
    assert [fingerprint(r) for r in again] == [fingerprint(r) for r in reversed(results)]


def test_a_killed_row_saves_each_member_as_its_solo_run_and_resumes_member_by_member(pipeline, annotations):
    store, _, _ = pipeline
    configs = _row(annotations, ("compiler", "gail"), (4,), steps=2048, name="killed-row")
    configs = [dataclasses.replace(c, name=f"killed-row-{i}") for i, c in enumerate(configs)]
    with pytest.raises(Killed):
        api.train_together(configs, store, progress=kill_at(1536))
    runs = [train._plan(api._with_inputs(c, store, lambda *a, **k: None), store) for c in configs]
    checkpoints = [torch.load(r.checkpoint, weights_only=False) for r in runs]
    assert len({c["trainer"]["learner"]["steps"] for c in checkpoints}) == 1  # every member saved at one step
    # member 3 (gail on the α = 0.5 annotation), killed alone at the same point, saves the same state
    solo_config = dataclasses.replace(configs[3], name="killed-row-solo")
    with pytest.raises(Killed):
        train.run(solo_config, store, progress=kill_at(1536))
    alone = torch.load(train._plan(solo_config, store).checkpoint, weights_only=False)
    assert _same_state(alone["trainer"], checkpoints[3]["trainer"]) and _same_state(alone["curve"], checkpoints[3]["curve"])
    # one member is made meanwhile: the row resumes the others and does not retrain it
    finished = train.run(configs[0], store, resume=True).artifact
    resumed = api.train_together(configs, store, continue_saved=True)
    assert resumed[0].reused and resumed[0].artifact.ref == finished.ref
    assert [r.artifact.metrics.env_steps for r in resumed] == [2048] * 4
    assert resumed[1].artifact.metrics.members_together == 3  # the three left, in one row
    solo = train.run(solo_config, store, resume=True).artifact
    assert _same_state(_artifact_contents(solo)[:3], _artifact_contents(resumed[3].artifact)[:3])


def test_a_diverging_member_of_a_row_stops_alone(pipeline, annotations, monkeypatch):
    store, _, _ = pipeline
    configs = _row(annotations, ("compiler", "gail"), (7,), name="diverging-row")
    poisoned = DiscriminatorTrainer.reward

    def reward(self, samples, kind):  # gail's part on the first annotation gets NaN rewards
        values = poisoned(self, samples, kind)
        plus = self.sources["gamma_plus"]
        if self.objective.name == "gail" and plus.shape == first_plus.shape and torch.equal(plus, first_plus):
            values[:] = np.nan
        return values

    first_plus, other = (torch.as_tensor(a.gamma().plus.features(), dtype=torch.float32) for a in annotations)
    assert first_plus.shape != other.shape or not torch.equal(first_plus, other)
    monkeypatch.setattr(DiscriminatorTrainer, "reward", reward)
    results = api.train_together(configs, store)
    monkeypatch.undo()
    assert isinstance(results[1], train.Diverged) and "not finite" in str(results[1])
    assert not any(isinstance(r, train.Diverged) for i, r in enumerate(results) if i != 1)
    solo = _solo(store, configs[2])
    assert _same_state(_artifact_contents(solo), _artifact_contents(results[2].artifact))


def test_rows_split_at_their_capacity_and_keep_each_member_whole(pipeline, annotations):
    store, _, _ = pipeline
    configs = _row(annotations[:1], ("compiler", "gail"), (0, 1, 2), name="split-row")
    runs = [train._plan(c, store) for c in configs]
    rows = plan_rows(runs, list(range(len(runs))), {}, max_members=4)
    assert [sum(map(len, row)) for row in rows] == [4, 2]
    assert rows[0] == [[0, 1, 2], [3]] and rows[1] == [[4, 5]]  # gail's part split across the two
    results = api.train_together(configs, store, max_members=4)
    assert [r.artifact.metrics.members_together for r in results] == [4, 4, 4, 4, 2, 2]
    solo = _solo(store, configs[4])
    assert _same_state(_artifact_contents(solo), _artifact_contents(results[4].artifact))


def test_what_cannot_share_a_learner_trains_apart(pipeline, annotations):
    store, _, _ = pipeline
    configs = (_row(annotations[:1], ("compiler", "bc"), (0, 1), name="apart")
               + [tiny_train(annotations[0], "gail", seed=0, steps=2048, name="apart-longer")])
    runs = [train._plan(api._with_inputs(c, store, lambda *a, **k: None), store) for c in configs]
    rows = plan_rows(runs, list(range(len(runs))), {}, max_members=64)
    assert sorted(rows) == sorted([[[0, 1]], [[2, 3]], [[4]]])  # compiler's seeds; bc offline; another budget
    with pytest.raises(InputError, match="asked for twice"):
        api.train_together([configs[0], configs[0]], store)


def test_row_capacity_follows_the_memory_and_the_learners_envs():
    assert row_capacity(8, available_mb=6_000) == 33  # half of 6 GB at 90 MB a member
    assert row_capacity(8, available_mb=100_000) == 128  # the cap
    assert row_capacity(64, available_mb=100_000) == 16  # 1,024 envs at most
    assert row_capacity(8, available_mb=50) == 1


def test_cli_trains_several_methods_and_annotations_as_one_row(pipeline, annotations):
    from test_cli import in_process

    store, _, _ = pipeline
    common = ["train", "--steps", "512", "--eval-every", "512", "--eval-episodes", "2", "--seeds", "0", "1",
              "--method", "compiler", "--method", "gail"]
    result = in_process(store.root, *common, "--annotation", annotations[0].ref, "--annotation", annotations[1].ref)
    assert result.returncode == 0, result.stderr
    refs = result.stdout.split()[-8:]
    policies = [store.resolve(ref, "policy") for ref in refs]
    assert {(p.config["method"], p.config["seed"]) for p in policies} == {(m, s) for m in ("compiler", "gail") for s in (0, 1)}
    assert {p.metrics["members_together"] for p in policies} == {8}
    again = in_process(store.root, *common, "--annotation", annotations[0].ref, "--annotation", annotations[1].ref)
    assert again.returncode == 0 and again.stdout.split()[-8:] == refs and "found existing" in again.stderr
    bad = in_process(store.root, *common, "--annotation", annotations[0].ref, "--resume")
    assert bad.returncode == 2 and "--resume applies to one annotation and method" in bad.stderr


def test_a_dry_run_prices_a_grid_at_the_rate_its_rows_ran(tmp_path, pipeline, annotations):
    from vpil_data.artifacts import Store
    from vpil_data.sweeps import runner

    empty = Store(tmp_path / "empty")
    assert runner.training_rate(empty, rows=True) == (runner.FALLBACK_ROW_STEPS_PER_S, "the 2-core reference machine's")
    assert runner.training_rate(empty, rows=False)[0] == runner.FALLBACK_STEPS_PER_S
    store, _, _ = pipeline
    results = api.train_together(_row(annotations, ("compiler", "gail"), (9,), name="priced"), store)
    rate, source = runner.training_rate(store, rows=True)
    assert source == "this store's trainings"
    for result in results:  # a row's rate is all its members' steps over the learner's time
        m = result.artifact.metrics
        assert runner._steps_per_s(result.artifact) == (m.env_steps * 4 / m.wall_time_s, True)
    seeds = train.run_seeds([tiny_train(annotations[0], "gail", seed=s, name="priced-seeds") for s in (5, 6)], store)
    m = seeds[0].artifact.metrics  # one cell's seeds: the rate of cells, not of rows
    assert runner._steps_per_s(seeds[0].artifact) == (m.env_steps * 2 / m.wall_time_s, False)
