import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# The suite runs two workers on two cores: torch work other than the α̂ classifier's (which
# sets two threads) takes one thread, and vpil_data's OMP_WAIT_POLICY puts waiting threads to
# sleep (docs/benchmarks.md, "Threads that wait"). Both are read when torch is first imported,
# after this file; the processes the tests start inherit them.
os.environ.setdefault("OMP_NUM_THREADS", "1")
import vpil_data  # noqa: E402, F401


@pytest.fixture
def store(tmp_path):
    from vpil_data.artifacts import Store

    return Store(tmp_path / "store")


TINY_PPO = dict(n_envs=4, n_steps=128, batch_size=128, n_epochs=2)


def tiny_demonstrators_config(**overrides):
    from vpil_data.rl import ppo
    from vpil_data.stages.demonstrators import DemonstratorsConfig

    settings = dict(env_id="InvertedPendulum-v5", steps=2048, seed=1, ppo=ppo.preset("default", **TINY_PPO),
                    n_checkpoints=3, screen_episodes=2, eval_episodes=3, name="tiny")
    settings.update(overrides)
    return DemonstratorsConfig(**settings)


@pytest.fixture(scope="session")
def pipeline(tmp_path_factory):
    """A store with small real demonstrators and a pool (3 episodes per tier, with MCAP)."""
    from vpil_data.artifacts import Store
    from vpil_data.stages import collect, demonstrators

    store = Store(tmp_path_factory.mktemp("pipeline") / "store")
    trained = demonstrators.run(tiny_demonstrators_config(), store).artifact
    pool = collect.run(collect.CollectConfig(trained.ref, episodes=3, seed=4, mcap=True, n_envs=3), store).artifact
    return store, trained, pool


def discriminator_trainer(info, sources, trajectories, objective, config, total_steps, seeds):
    """An AdversarialTrainer on a GAIL-form discriminator over given (s, a) rows (the build of
    GAIL and COMPILER without an annotation: synthetic sources in tests)."""
    from vpil_data.imitation.adversarial import AdversarialTrainer
    from vpil_data.imitation.discriminator import DiscriminatorTrainer
    from vpil_data.rl.ppo import PPO

    learner = PPO(info, config.ppo, total_steps, seeds)
    discriminator = DiscriminatorTrainer(sources, trajectories, objective, config.discriminator,
                                         [seed + 1 for seed in learner.seeds])
    first = objective if hasattr(objective, "reward") else objective[0]
    return AdversarialTrainer.single(learner, discriminator, config, first.reward)
