"""Shared network blocks: private generators (no global torch seeding), layers that draw what
nn.Linear draws, the normalised-input MLP and the keep-the-best-epoch loop."""

import io
import os
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

from vpil_data import nn as vnn
from vpil_data.envs import EnvSpec
from vpil_data.imitation import objectives
from vpil_data.imitation.bc import BCConfig, train_bc
from vpil_data.imitation.discriminator import DiscriminatorConfig, DiscriminatorTrainer
from vpil_data.mpe.classifier import ClassifierConfig, train_classifier
from vpil_data.rl import ppo
from vpil_data.rl.policy import ActorCritic, PolicyConfig
from vpil_data.rl.vec_env import VecEnv

PENDULUM = EnvSpec("InvertedPendulum-v5")
TINY = replace(ppo.preset("default"), n_envs=2, n_steps=64, batch_size=64, n_epochs=2, n_workers=1)
SMALL_CLASSIFIER = ClassifierConfig(hidden=(16, 8), batch_size=32, max_epochs=4, threads=1)


def params(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert list(a) == list(b)
    for name in a:
        assert torch.equal(a[name], b[name]), name


def discriminator_data(rng, dim=4):
    data = {objectives.GAMMA_PLUS: rng.normal(size=(120, dim)), objectives.GAMMA_MINUS: rng.normal(0.5, 1, (80, dim))}
    return data, {k: np.arange(len(v)) // 10 for k, v in data.items()}


# -- the layers draw exactly what nn.Linear draws, from their own generator -------------------

@pytest.mark.parametrize("sizes", [(5, 7), (3, 64, 64), (11, 256, 256, 1)])
def test_mlp_draws_what_nn_linear_draws_from_a_seeded_global_generator(sizes):
    with torch.random.fork_rng():  # the legacy way seeds the global generator: keep it to this test
        torch.manual_seed(4)
        legacy = [nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:])]
    built = vnn.mlp(sizes, nn.Tanh, torch.Generator().manual_seed(4))
    linears = [m for m in built if isinstance(m, nn.Linear)]
    assert len(built) == 2 * len(linears)
    for old, new in zip(legacy, linears):
        assert torch.equal(old.weight, new.weight) and torch.equal(old.bias, new.bias)
    assert not isinstance(vnn.mlp(sizes, nn.ReLU, activate_last=False)[-1], nn.ReLU)


@pytest.mark.parametrize("config", [PolicyConfig(), PolicyConfig(shared_trunk=True),
                                    PolicyConfig((32, 32), (16,), "relu", False, -1.0, False)])
def test_policy_from_a_generator_matches_the_globally_seeded_one(config):
    with torch.random.fork_rng():
        torch.manual_seed(9)
        legacy = ActorCritic(5, 2, config)  # generator=None: torch's global generator
    assert_same(params(legacy), params(ActorCritic(5, 2, config, generator=torch.Generator().manual_seed(9))))


def test_discriminator_keeps_its_checkpoint_keys():
    rng = np.random.default_rng(0)
    trainer = DiscriminatorTrainer(*discriminator_data(rng), objectives.compiler(0.3),
                                   DiscriminatorConfig(hidden=(8, 6)), seeds=0)
    state = trainer.state()["network"]
    assert sorted(state) == sorted(
        ["mean", "std", "body.0.weight", "body.0.bias", "body.2.weight", "body.2.bias", "body.4.weight", "body.4.bias"])
    assert state["body.0.weight"].shape == (8, 4)  # one member's slice: the layout of a solo NormalisedMLP
    vnn.NormalisedMLP(4, (8, 6), torch.nn.Tanh, np.zeros(4), np.ones(4)).load_state_dict(state)


# -- nothing seeds or draws from torch's global generator ------------------------------------

def test_seeded_learners_leave_the_global_generator_alone():
    torch.manual_seed(12345)  # any state: the learners must neither reset nor advance it
    before = torch.get_rng_state()
    rng = np.random.default_rng(0)
    info = PENDULUM.describe()

    learner = ppo.PPO(info, TINY, 2 * 64 * 2, seeds=3)
    with VecEnv(PENDULUM, TINY.n_envs, 1) as envs:
        learner.start(envs)
        learner.learn(learner.collect(envs))
        state = learner.state()
    assert "torch_rng" not in state

    data, trajectories = discriminator_data(rng)
    trainer = DiscriminatorTrainer(data, trajectories, objectives.compiler(0.3),
                                   DiscriminatorConfig(hidden=(8,), updates=3, gradient_penalty=1.0), seeds=4)
    trainer.update(rng.normal(size=(1, 50, 4)))
    trainer.update(rng.normal(size=(1, 50, 4)), [np.ones(50)])  # weighted (multinomial) sampling too

    train_bc(info, rng.normal(size=(200, info.obs_dim)), rng.normal(size=(200, info.act_dim)),
             BCConfig(epochs=2, batch_size=32), seed=5)
    train_classifier(rng.normal(size=(100, 3)), rng.normal(1, 1, (100, 3)), SMALL_CLASSIFIER, rng)
    ActorCritic.from_checkpoint(learner.member(0).checkpoint())

    assert torch.equal(torch.get_rng_state(), before)


def test_ppo_loads_a_state_saved_with_the_global_generator():
    info = PENDULUM.describe()
    a = ppo.PPO(info, TINY, 2 * 64 * 3, seeds=3)
    with VecEnv(PENDULUM, TINY.n_envs, 1) as envs:
        a.start(envs)
        a.learn(a.collect(envs))
    # as a checkpoint of the old format travels: with the global generator's state, through a file
    buffer = io.BytesIO()
    torch.save({**a.state(), "torch_rng": torch.Generator().manual_seed(77).get_state()}, buffer)
    buffer.seek(0)
    b = ppo.PPO(info, TINY, 2 * 64 * 3, seeds=99)
    before = torch.get_rng_state()
    b.load_state(torch.load(buffer, weights_only=False))
    assert torch.equal(torch.get_rng_state(), before)  # the old key is ignored, not restored
    # the learners' own generators were restored: resumed, both continue alike
    rollouts, stats = [], []
    for learner in (a, b):
        with VecEnv(PENDULUM, TINY.n_envs, 1) as envs:
            learner.start(envs)
            rollouts.append(learner.collect(envs))
            stats.append(learner.learn(rollouts[-1]))
    assert np.array_equal(rollouts[0].actions, rollouts[1].actions)
    assert np.array_equal(rollouts[0].raw_obs, rollouts[1].raw_obs)
    assert stats[0] == stats[1]
    assert_same(params(a.policy), params(b.policy))


def test_construction_order_does_not_matter():
    info = PENDULUM.describe()
    data, trajectories = discriminator_data(np.random.default_rng(0))
    config = DiscriminatorConfig(hidden=(8,))
    make_ppo = lambda: params(ppo.PPO(info, TINY, 1000, seeds=0).policy)  # noqa: E731
    make_discriminator = lambda: params(  # noqa: E731
        DiscriminatorTrainer(data, trajectories, objectives.compiler(0.3), config, seeds=1).network)
    make_bc = lambda: params(train_bc(info, np.ones((20, info.obs_dim)), np.zeros((20, info.act_dim)),  # noqa: E731
                                      BCConfig(epochs=1), seed=2)[0])
    x = np.random.default_rng(1).normal(size=(60, 3))
    make_classifier = lambda: params(  # noqa: E731
        train_classifier(x, x + 1, SMALL_CLASSIFIER, np.random.default_rng(3))[0])

    forward = [make_ppo(), make_discriminator(), make_bc(), make_classifier()]
    torch.randn(100)  # a caller's own draw in between changes nothing either
    backward = [make_classifier(), make_bc(), make_discriminator(), make_ppo()][::-1]
    for a, b in zip(forward, backward):
        assert_same(a, b)


# -- the keep-the-best-epoch loop ---------------------------------------------------------------

def run_fit(held_out: list[float], **options) -> tuple[vnn.Fit, float, list[float]]:
    """A one-parameter model whose value counts the steps taken; held-out losses scripted."""
    model = nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        model.weight.zero_()
    optimiser = torch.optim.SGD(model.parameters(), lr=1.0)
    values, losses = [], iter(held_out)

    def batch_loss(batch: np.ndarray) -> torch.Tensor:
        return -model.weight.sum() * 1.0  # each step adds 1 to the weight

    def held_out_loss() -> torch.Tensor:
        values.append(float(model.weight.detach()))
        return torch.tensor(next(losses))

    fit = vnn.fit_keeping_best(model, optimiser, batch_loss, held_out_loss, n_train=4, batch_size=2,
                               max_epochs=len(held_out), rng=np.random.default_rng(0), **options)
    return fit, float(model.weight.detach()), values


def test_fit_without_patience_keeps_the_best_of_all_epochs():
    fit, kept, values = run_fit([3.0, 2.0, 2.5, 2.6, 1.0, 1.5])
    assert (fit.epochs, fit.best_epoch, fit.best_loss) == (6, 5, 1.0)
    assert kept == values[4] == 10.0  # two steps per epoch


def test_fit_with_patience_stops_and_needs_the_margin():
    # 2.99995 is better than 3.0 but not by the 1e-4 margin: it counts as a miss
    fit, kept, _ = run_fit([3.0, 2.99995, 2.5, 2.6, 2.7, 0.1], patience=2, min_improvement=1e-4)
    assert (fit.epochs, fit.best_epoch, fit.best_loss) == (5, 3, 2.5)
    assert kept == 6.0
    fit, _, _ = run_fit([3.0, 2.99995, 2.9], patience=1, min_improvement=1e-4)
    assert (fit.epochs, fit.best_epoch) == (2, 1)


def test_fit_never_counts_a_nan_loss_and_bc_reports_divergence():
    fit, _, _ = run_fit([float("nan")] * 3)
    assert (fit.best_epoch, fit.best_loss) == (0, float("inf"))
    info = PENDULUM.describe()
    with pytest.raises(ValueError, match="diverged"):
        train_bc(info, np.full((20, info.obs_dim), np.nan), np.zeros((20, info.act_dim)), BCConfig(epochs=1), seed=0)


def test_importing_vpil_puts_waiting_openmp_threads_to_sleep_unless_the_user_chose():
    import subprocess
    import sys

    probe = "import os, vpil_data; print(os.environ['OMP_WAIT_POLICY'])"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    chosen = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert chosen.stdout.strip() == "PASSIVE"
    kept = subprocess.run([sys.executable, "-c", probe], env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
                          capture_output=True, text=True, check=True)
    assert kept.stdout.strip() == "ACTIVE"


def test_use_threads_sets_torch_threads():
    before = torch.get_num_threads()
    try:
        vnn.use_threads(1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_threads_sets_the_count_for_the_block_and_restores_it():
    import torch

    from vpil_data.nn import threads, use_threads

    use_threads(2)
    with threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    with pytest.raises(RuntimeError), threads(1):
        raise RuntimeError("restored even so")
    assert torch.get_num_threads() == 2
