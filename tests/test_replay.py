"""Replay: a recorded episode's states put back into MuJoCo, checked against the live run."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from vpil_data.envs.replay import Replay
from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.formats.episode import Episode


def live_episode(env_id: str, seed: int, steps: int, **kwargs):
    """An episode stepped in gymnasium, with the body poses MuJoCo had at every step."""
    env = gym.make(env_id, disable_env_checker=True, **kwargs)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    model, data = env.unwrapped.model, env.unwrapped.data
    mujoco.mj_kinematics(model, data)
    observations, actions, rewards, xpos, xquat, root = [obs], [], [], [data.xpos.copy()], [data.xquat.copy()], [data.qpos[0]]
    for _ in range(steps):
        action = rng.uniform(-0.4, 0.4, env.action_space.shape).astype(np.float32)  # float32 as a pool keeps it
        obs, reward, terminated, truncated, _ = env.step(action.astype(np.float64))
        # after mj_step, xpos/xquat are those of the last substep's start; the poses of the state
        # the observation shows are its kinematics (the next mj_step recomputes them anyway)
        mujoco.mj_kinematics(model, data)
        observations.append(obs), actions.append(action), rewards.append(reward)
        xpos.append(data.xpos.copy()), xquat.append(data.xquat.copy()), root.append(data.qpos[0])
        if terminated or truncated:
            break
    env.close()
    n = len(actions)
    episode = Episode(episode_id=7, seed=seed, tier="t", demonstrator="d",
                      observations=np.asarray(observations), actions=np.asarray(actions),
                      rewards=np.asarray(rewards), terminations=np.zeros(n, bool), truncations=np.zeros(n, bool))
    return episode, np.asarray(xpos), np.asarray(xquat), np.asarray(root)


@pytest.mark.parametrize("env_id", ["Hopper-v5", "HalfCheetah-v5", "InvertedPendulum-v5"])
def test_replayed_body_poses_are_the_live_ones_root_included(env_id):
    episode, xpos, xquat, root = live_episode(env_id, seed=3, steps=60)
    with Replay(EnvSpec(env_id)) as replay:
        seen = [(t, replay.data.xpos.copy(), replay.data.xquat.copy(), replay.data.qpos[0]) for t in replay.play(episode)]
    assert [t for t, *_ in seen] == list(range(episode.length + 1))
    np.testing.assert_allclose(np.asarray([s[1] for s in seen]), xpos, atol=1e-6)
    np.testing.assert_allclose(np.asarray([s[2] for s in seen]), xquat, atol=1e-6)
    # the root's x is not in the observation: it must come from the replay's own steps
    np.testing.assert_allclose(np.asarray([s[3] for s in seen]), root, atol=1e-6)
    if env_id != "InvertedPendulum-v5":
        assert abs(root[-1] - root[0]) > 1e-3, "the test episode should move the root"


def test_frames_follow_the_robot(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    episode, *_ = live_episode("HalfCheetah-v5", seed=1, steps=30)
    with Replay(EnvSpec("HalfCheetah-v5"), width=64, height=48) as replay:
        frames = [replay.frame() for _ in replay.play(episode)]
    assert len(frames) == episode.length + 1 and frames[0].shape == (48, 64, 3) and frames[0].dtype == np.uint8
    assert not np.array_equal(frames[0], frames[-1])


def test_an_episode_from_another_env_or_seed_is_refused():
    episode, *_ = live_episode("Hopper-v5", seed=3, steps=5)
    with Replay(EnvSpec("Hopper-v5")) as replay:
        with pytest.raises(InputError, match="does not start where Hopper-v5 resets with its seed 4"):
            list(replay.play(Episode(**{**episode.__dict__, "seed": 4})))
    with Replay(EnvSpec("Hopper-v5", (("reset_noise_scale", 0.1),))) as replay:
        with pytest.raises(InputError, match="recorded in another env or damaged"):
            list(replay.play(episode))


def test_an_env_whose_observation_is_not_its_state_is_refused():
    with pytest.raises(InputError, match="cannot replay InvertedDoublePendulum-v5 episodes: its observation does not hold its state"):
        Replay(EnvSpec("InvertedDoublePendulum-v5"))


def test_frames_larger_than_the_models_offscreen_buffer(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    episode, *_ = live_episode("InvertedPendulum-v5", seed=1, steps=1)
    with Replay(EnvSpec("InvertedPendulum-v5"), width=800, height=520) as replay:  # gymnasium's XMLs: 640x480
        shapes = [replay.frame().shape for _ in replay.play(episode)]
    assert shapes == [(520, 800, 3)] * 2
