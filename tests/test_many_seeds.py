"""Many seeds in one process: each seed's learner is its own, whatever trains beside it."""

import dataclasses
import time

import numpy as np
import pytest
import torch

from conftest import discriminator_trainer
from test_cli import in_process
from test_train import Killed, kill_at, tiny_train
from vpil_data import api
from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.formats.tables import read_table, rows
from vpil_data.imitation import objectives
from vpil_data.imitation.adversarial import AdversarialConfig
from vpil_data.imitation.cail import CAILConfig
from vpil_data.imitation.discriminator import DiscriminatorConfig, DiscriminatorTrainer
from vpil_data.imitation.preferences import PreferenceConfig
from vpil_data.kinds.policy import CURVE_FILE, POLICY_FILE, TRAINING_EPISODES_FILE
from vpil_data.rl import ppo
from vpil_data.rl.vec_env import VecEnv
from vpil_data.stages import annotate, train

HOPPER = EnvSpec("Hopper-v5")
SMALL = AdversarialConfig(ppo=ppo.preset("default", n_envs=4, n_steps=64, batch_size=64, n_epochs=2),
                          discriminator=DiscriminatorConfig(gradient_penalty=1.0))


@pytest.fixture(scope="module")
def batch_annotation(pipeline):
    store, _, pool = pipeline
    return annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 4, seed=2, name="seeds-ann"), store).artifact


def _hopper_trainer(seeds, objective=None, rounds=3):
    info = HOPPER.describe()
    rng = np.random.default_rng(0)
    width = info.obs_dim + info.act_dim
    sources = {objectives.GAMMA_PLUS: rng.normal(size=(500, width)), objectives.GAMMA_MINUS: rng.normal(size=(400, width))}
    trajectories = {k: np.arange(len(v)) // 50 for k, v in sources.items()}
    trainer = discriminator_trainer(info, sources, trajectories, objective or objectives.compiler(0.3), SMALL, 10**6, seeds)
    with VecEnv(HOPPER, SMALL.ppo.n_envs * len(trainer.learner.seeds), 2) as envs:
        trainer.learner.start(envs)
        stats = [trainer.round(envs) for _ in range(rounds)]
    return trainer, stats


def _same_state(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same_state(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return a == b


@pytest.mark.parametrize("others", [[0, 1, 2, 3, 4], [0, 3, 5]])  # two places in memory for seed 3's slices
def test_seed_3_among_others_is_seed_3_alone_bit_for_bit(others):
    alone, alone_stats = _hopper_trainer([3])
    among, among_stats = _hopper_trainer(others)
    k = others.index(3)
    # everything a checkpoint holds: policy, optimiser moments, normalisers, random streams,
    # episodes, and the discriminator's network, moments and generator
    assert _same_state(alone.state(0), among.state(k))
    assert [s[0] for s in alone_stats] == [s[k] for s in among_stats]
    assert not _same_state(among.state(0)["learner"]["policy"], among.state(k)["learner"]["policy"])  # seeds differ


def test_members_may_differ_in_their_objectives_weights():
    """COMPILER-E seeds each have their own α̂: seed 1 with α = 0.2 among others with 0.4."""
    alone, _ = _hopper_trainer([1], objectives.compiler(0.2), rounds=2)
    among, _ = _hopper_trainer([0, 1, 2], [objectives.compiler(0.4), objectives.compiler(0.2),
                                           objectives.compiler(0.4)], rounds=2)
    assert _same_state(alone.state(0), among.state(1))
    with pytest.raises(Exception, match="same terms"):
        DiscriminatorTrainer({objectives.GAMMA_PLUS: np.zeros((4, 2)), objectives.GAMMA_MINUS: np.zeros((4, 2))},
                             {objectives.GAMMA_PLUS: np.arange(4), objectives.GAMMA_MINUS: np.arange(4)},
                             [objectives.compiler(0.3), objectives.gail()], DiscriminatorConfig(), [0, 1])


def test_a_diverging_seed_stops_alone(monkeypatch):
    alone, _ = _hopper_trainer([2])
    poisoned = DiscriminatorTrainer.reward

    def reward(self, samples, kind):  # seed 7 (member 1) gets NaN rewards: its PPO update diverges
        values = poisoned(self, samples, kind)
        if len(self.seeds) == 3:
            values[1] = np.nan
        return values

    monkeypatch.setattr(DiscriminatorTrainer, "reward", reward)
    among, _ = _hopper_trainer([0, 7, 2])
    assert list(among.learner.diverged) == [1] and "not finite" in among.learner.diverged[1]
    assert _same_state(alone.state(0), among.state(2))  # the others never saw it


def _artifact_contents(artifact):
    policy = torch.load(artifact.file(POLICY_FILE), weights_only=True)["state_dict"]
    curve = rows(read_table(artifact.file(CURVE_FILE), "learning-curve"))
    episodes = rows(read_table(artifact.file(TRAINING_EPISODES_FILE), "training-episodes"))
    metrics = {k: v for k, v in artifact.manifest["metrics"].items() if k not in ("wall_time_s", "seeds_together", "members_together")}
    return policy, curve, episodes, metrics


def test_the_stage_writes_each_seed_as_its_solo_run_would(pipeline, batch_annotation):
    store, _, _ = pipeline
    config = tiny_train(batch_annotation, "compiler", name="batched")
    results = train.run_seeds([dataclasses.replace(config, seed=s) for s in (0, 1, 2)], store)
    assert [r.artifact.config["seed"] for r in results] == [0, 1, 2] and not any(r.reused for r in results)
    assert all(r.artifact.metrics.seeds_together == [0, 1, 2] for r in results)
    solo = train.run(dataclasses.replace(config, seed=1), store, force=True).artifact
    assert solo.manifest["fingerprint"] == results[1].artifact.manifest["fingerprint"]
    assert solo.metrics.seeds_together is None
    assert _same_state(_artifact_contents(solo), _artifact_contents(results[1].artifact))
    # asked again, every seed is found, none retrained
    again = train.run_seeds([dataclasses.replace(config, seed=s) for s in (2, 0)], store)
    assert [r.reused for r in again] == [True, True]
    assert [r.artifact.ref for r in again] == [results[2].artifact.ref, results[0].artifact.ref]


@pytest.mark.parametrize("method", ["airl", "cail", "trex"])
def test_the_contenders_write_each_seed_as_its_solo_run_would(pipeline, method):
    """AIRL's log π, CAIL's confidences (its seeds label different trajectories, of different
    lengths) and T-REX's reward ensemble are stacked too: a seed among others is itself alone."""
    store, _, pool = pipeline
    annotation = annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 6, seed=5, name="contenders-ann"), store).artifact
    config = tiny_train(annotation, method, name=f"batched-{method}",
                        preference=PreferenceConfig(ensemble=2, hidden=(16,), pairs=40, iterations=20),
                        cail=CAILConfig(labelled_fraction=0.5))
    results = train.run_seeds([dataclasses.replace(config, seed=s) for s in (0, 1, 2)], store)
    solo = train.run(dataclasses.replace(config, seed=1), store, force=True).artifact
    if method == "cail":  # the seeds' labels differ, so their padding would if it followed them
        labels = [r.artifact.metrics.extra["labelled_trajectories"] for r in results]
        assert len({tuple(x) for x in labels}) > 1
    assert _same_state(_artifact_contents(solo), _artifact_contents(results[1].artifact))


def test_a_killed_batch_resumes_every_seed_as_a_killed_solo_run_resumes(pipeline, batch_annotation):
    store, _, _ = pipeline
    config = tiny_train(batch_annotation, "compiler", steps=2048, name="batch-resumed")
    configs = [dataclasses.replace(config, seed=s) for s in (5, 6)]
    with pytest.raises(Killed):
        train.run_seeds(configs, store, progress=kill_at(1536))
    assert not [a for a in store.list("policy") if a.name == "batch-resumed"]  # nothing committed
    resumed = train.run_seeds(configs, store, resume=True)
    solo_config = dataclasses.replace(config, seed=6, name="solo-resumed")
    with pytest.raises(Killed):
        train.run(solo_config, store, progress=kill_at(1536))
    solo = train.run(solo_config, store, resume=True).artifact
    assert [r.artifact.metrics.env_steps for r in resumed] == [2048, 2048]
    ours, theirs = _artifact_contents(resumed[1].artifact), _artifact_contents(solo)
    assert _same_state(ours[:3], theirs[:3])


def test_continue_saved_resumes_the_stopped_seeds_and_starts_the_new_ones(pipeline, batch_annotation):
    store, _, _ = pipeline
    config = tiny_train(batch_annotation, "compiler", steps=2048, name="continued")
    with pytest.raises(Killed):
        train.run_seeds([dataclasses.replace(config, seed=s) for s in (5, 6)], store, progress=kill_at(1536))
    seen = []
    results = train.run_seeds([dataclasses.replace(config, seed=s) for s in (5, 6, 7)], store,
                              progress=lambda task, completed, total, **_: seen.append(completed) if task == "train" else None,
                              continue_saved=True)
    assert [r.artifact.metrics.env_steps for r in results] == [2048, 2048, 2048]
    # seeds 5 and 6 went on from their checkpoint (at 1,536 steps from the start), seed 7 started at 0
    assert seen[0] >= 1536 and min(seen) <= 512
    fresh = train.run(dataclasses.replace(config, seed=7, name="continued-solo"), store).artifact
    assert _same_state(_artifact_contents(results[2].artifact)[:3], _artifact_contents(fresh)[:3])


def test_gail_expert_seeds_share_the_learner_each_with_its_own_expert_episodes(pipeline, batch_annotation):
    """GAIL_expert's data differ per seed: each seed is a part of its own in one learner."""
    store, _, _ = pipeline
    config = tiny_train(batch_annotation, "gail-expert", name="expert-seeds")
    results = train.run_seeds([dataclasses.replace(config, seed=s) for s in (0, 1)], store)
    assert [r.artifact.config["seed"] for r in results] == [0, 1]
    assert all(r.artifact.metrics.seeds_together is None and r.artifact.metrics.members_together == 2 for r in results)
    solo = train.run(dataclasses.replace(config, seed=1), store, force=True).artifact
    assert _same_state(_artifact_contents(solo), _artifact_contents(results[1].artifact))


def test_seeds_must_share_every_other_setting(pipeline, batch_annotation):
    store, _, _ = pipeline
    with pytest.raises(Exception, match="share every setting"):
        train.run_seeds([tiny_train(batch_annotation, "compiler"),
                         tiny_train(batch_annotation, "compiler", steps=2048, seed=1)], store)


def test_cli_trains_seeds_given_space_separated_or_as_a_range(pipeline, batch_annotation):
    store, _, _ = pipeline
    common = ["train", "--annotation", batch_annotation.ref, "--method", "gail", "--steps", "512",
              "--eval-every", "512", "--eval-episodes", "2", "--name", "cli-seeds"]
    result = in_process(store.root, *common, "--seeds", "3", "4")
    assert result.returncode == 0, result.stderr
    refs = result.stdout.split()[-2:]
    assert refs == ["cli-seeds@1", "cli-seeds@2"]
    assert [store.resolve(ref).config["seed"] for ref in refs] == [3, 4]
    again = in_process(store.root, *common, "--seeds", "3-4")
    assert again.returncode == 0 and again.stdout.split()[-2:] == refs and "found existing" in again.stderr
    bad = in_process(store.root, *common, "--seeds", "x")
    assert bad.returncode == 2 and "--seeds" in bad.stderr


@pytest.mark.parametrize("seeds, words", [
    ("0-99999999999", "at most 64 seeds"),  # counted, not listed: no MemoryError, no minutes of work
    ("0-3000000", "at most 64 seeds"),
    ("5-3", "empty range"),
    ("\u0663", "is not a seed"),  # an Arabic-Indic digit: int() takes it, a seed list should not
    ("1_2", "is not a seed"),
    ("0,0", "given twice"),
])
def test_seed_lists_are_bounded_and_said_plainly(seeds, words):
    from click.testing import CliRunner

    from vpil_cli import commands  # noqa: F401  (registers the commands)
    from vpil_cli.main import cli

    start = time.monotonic()
    result = CliRunner().invoke(cli, ["train", "--annotation", "a", "--method", "gail", "--seeds",
                                      seeds.encode().decode("unicode_escape")])
    assert result.exit_code == 2 and words in result.output, result.output
    assert time.monotonic() - start < 10


def test_the_library_bounds_a_batch_of_seeds_too(pipeline, batch_annotation):
    store, _, _ = pipeline
    config = train.TrainConfig(batch_annotation.ref, "gail")
    with pytest.raises(InputError, match="at most 64"):
        api.run_seeds(config, list(range(65)), store)
    with pytest.raises(InputError, match="seed 2 is given twice"):
        api.run_seeds(config, [1, 2, 2], store)


@pytest.mark.parametrize("algo", ["ppo", "ars"])
def test_demonstrators_of_several_seeds_are_their_solo_runs(store, algo):
    from conftest import tiny_demonstrators_config
    from vpil_data.stages import demonstrators

    config = tiny_demonstrators_config(algo=algo, name=f"seeds-{algo}",
                                       **({"steps": 3000} if algo == "ars" else {}))
    together = demonstrators.run_seeds([dataclasses.replace(config, seed=s) for s in (1, 2)], store)
    solo = demonstrators.run(dataclasses.replace(config, seed=2), store, force=True).artifact
    batched = together[1].artifact
    assert batched.manifest["fingerprint"] == solo.manifest["fingerprint"] and batched.metrics.seeds_together == [1, 2]
    assert _same_state(batched.tiers(), solo.tiers())
    for tier in ("expert", "non-expert-1"):
        ours = torch.load(batched.file(f"policies/{tier}.pt"), weights_only=True)
        theirs = torch.load(solo.file(f"policies/{tier}.pt"), weights_only=True)
        assert _same_state(ours, theirs)
    assert not _same_state(torch.load(together[0].artifact.file("policies/expert.pt"), weights_only=True),
                           torch.load(batched.file("policies/expert.pt"), weights_only=True))


def test_the_members_rewards_are_scaled_by_their_own_running_return_std():
    """The learner scales every member's rewards at once; each member's numbers are those of its
    own :class:`RunningMeanStd` updated step by step, as a solo learner did before rows."""
    from vpil_data.rl.policy import RunningMeanStd

    learner = ppo.PPO(HOPPER.describe(), ppo.preset("default", n_envs=4, n_steps=64, batch_size=64), 10**5, [0, 1, 2])
    rng = np.random.default_rng(0)
    for _ in range(2):  # the second rollout starts from the first's statistics and discounted returns
        rewards, dones = rng.normal(size=(64, 3, 4)) * np.array([1.0, 10.0, 0.1])[None, :, None], rng.random((64, 3, 4)) < 0.05
        expected, discounted = rewards.copy(), learner.discounted_return.copy()
        states = [RunningMeanStd(()) for _ in range(3)]
        for k, (rms, old) in enumerate(zip(states, learner.return_rms)):
            rms.mean, rms.var, rms.count = old.mean, old.var, old.count
            for t in range(64):
                discounted[k] = discounted[k] * 0.99 + rewards[t, k]
                rms.update(discounted[k])
                expected[t, k] = np.clip(rewards[t, k] / np.sqrt(rms.var + 1e-8), -10, 10)
                discounted[k][dones[t, k]] = 0.0
        learner._scale_rewards(rewards, dones.astype(float))
        assert np.array_equal(rewards, expected) and np.array_equal(learner.discounted_return, discounted)
        assert [(r.mean, r.var, r.count) for r in learner.return_rms] == [(r.mean, r.var, r.count) for r in states]
