"""FastStepper (vpil_data.envs.fast) against gymnasium's own step, bit for bit.

Each case makes two copies of an env, resets both with the same seeds, feeds both the same
seeded random in-bound actions, and requires identical bytes for observations and rewards,
equal flags, and identical MuJoCo state (qpos, qvel at every step; the full physics state,
qacc and the mj_rnePostConstraint outputs at every episode end).
"""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.error import ResetNeeded

from vpil_data.envs.fast import FastStepper, _control_cost, fast_stepper

warnings.filterwarnings("ignore", message=".*settotalmass.*")

_FULL_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


def _make(env_id: str, kwargs: dict) -> gym.Env:
    return gym.make(env_id, disable_env_checker=True, **kwargs)


def _same_float(a: object, b: object) -> bool:
    """Equal as float64, down to the sign of zero and NaN bits."""
    return np.float64(a).tobytes() == np.float64(b).tobytes()


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _assert_same_physics(ref: gym.Env, fast: gym.Env) -> None:
    d_ref, d_fast = ref.unwrapped.data, fast.unwrapped.data
    m_ref, m_fast = ref.unwrapped.model, fast.unwrapped.model
    size = mujoco.mj_stateSize(m_ref, _FULL_STATE)
    s_ref, s_fast = np.empty(size), np.empty(size)
    mujoco.mj_getState(m_ref, d_ref, s_ref, _FULL_STATE)
    mujoco.mj_getState(m_fast, d_fast, s_fast, _FULL_STATE)
    assert _same_array(s_ref, s_fast)
    for name in ("qacc", "qfrc_constraint", "cacc", "cfrc_int", "cfrc_ext", "xpos"):
        assert _same_array(getattr(d_ref, name), getattr(d_fast, name)), name


# (env id, gym.make kwargs, steps, action dtype, must see a termination, must see a truncation)
CASES = [
    ("Hopper-v5", {}, 500, np.float32, True, False),
    (
        "Hopper-v5",
        {
            "max_episode_steps": 50,
            "terminate_when_unhealthy": False,
            "exclude_current_positions_from_observation": False,
            "ctrl_cost_weight": np.float32(0.01),
            "healthy_reward": 2,
            "healthy_state_range": (-50, 50),
        },
        150,
        np.float64,
        False,
        True,
    ),
    ("Hopper-v5", {"max_episode_steps": 25, "healthy_angle_range": (-0.5, 0.5)}, 300, np.float32, True, True),
    ("Walker2d-v5", {}, 500, np.float32, True, False),
    (
        "Walker2d-v5",
        {"max_episode_steps": 20, "healthy_z_range": (0.5, 2.5), "forward_reward_weight": 2.0, "ctrl_cost_weight": np.float64(0.01)},
        200,
        np.float64,
        True,
        True,
    ),
    ("HalfCheetah-v5", {}, 1000, np.float32, False, True),  # one full default-length episode
    ("HalfCheetah-v5", {"max_episode_steps": 50, "exclude_current_positions_from_observation": False}, 120, np.float64, False, True),
    ("Swimmer-v5", {"max_episode_steps": 50}, 120, np.float32, False, True),
    ("Ant-v5", {}, 300, np.float32, True, False),
    (
        "Ant-v5",
        {
            "max_episode_steps": 50,
            "main_body": "torso",
            "include_cfrc_ext_in_observation": False,
            "contact_force_range": (0.0, 0.5),
            "healthy_z_range": (0.3, 1.0),
        },
        120,
        np.float64,
        False,
        True,
    ),
    ("InvertedPendulum-v5", {}, 300, np.float32, True, False),
    ("InvertedPendulum-v5", {"max_episode_steps": 3}, 30, np.float32, False, True),
    ("InvertedDoublePendulum-v5", {}, 300, np.float32, True, False),
    ("InvertedDoublePendulum-v5", {"max_episode_steps": 3, "healthy_reward": 5.0}, 30, np.float64, False, True),
]


@pytest.mark.parametrize(
    ("env_id", "kwargs", "n_steps", "dtype", "want_terminated", "want_truncated"),
    CASES,
    ids=[f"{case[0]}-{i}" for i, case in enumerate(CASES)],
)
def test_fast_step_is_bit_identical(env_id, kwargs, n_steps, dtype, want_terminated, want_truncated):
    ref, fast_env = _make(env_id, kwargs), _make(env_id, kwargs)
    stepper = fast_stepper(fast_env)
    assert isinstance(stepper, FastStepper)
    rng = np.random.default_rng(12345)
    low, high = ref.action_space.low, ref.action_space.high
    qpos_ref, qvel_ref = ref.unwrapped.data.qpos, ref.unwrapped.data.qvel
    qpos_fast, qvel_fast = fast_env.unwrapped.data.qpos, fast_env.unwrapped.data.qvel

    # First reset seeded, later ones unseeded: both must draw the same reset noise.
    obs_ref, _ = ref.reset(seed=7)
    obs_fast = stepper.reset(seed=7)
    assert _same_array(obs_ref, obs_fast)
    n_terminated = n_truncated = 0
    for t in range(n_steps):
        action = rng.uniform(low, high).astype(dtype)
        obs_ref, rew_ref, term_ref, trunc_ref, _ = ref.step(action)
        obs_fast, rew_fast, term_fast, trunc_fast = stepper.step(action)
        assert _same_array(obs_ref, obs_fast), f"obs differ at step {t}"
        assert _same_float(rew_ref, rew_fast), f"reward differs at step {t}: {rew_ref!r} vs {rew_fast!r}"
        assert term_ref == term_fast and trunc_ref == trunc_fast, f"flags differ at step {t}"
        assert isinstance(term_fast, bool) and isinstance(trunc_fast, bool)
        assert _same_array(qpos_ref, qpos_fast) and _same_array(qvel_ref, qvel_fast)
        if term_ref or trunc_ref:
            n_terminated += term_ref
            n_truncated += trunc_ref
            _assert_same_physics(ref, fast_env)
            obs_ref, _ = ref.reset()
            assert _same_array(obs_ref, stepper.reset(seed=None))
            assert stepper.elapsed_steps == 0
    _assert_same_physics(ref, fast_env)
    assert n_terminated > 0 or not want_terminated, "case meant to exercise termination never terminated"
    assert n_truncated > 0 or not want_truncated, "case meant to exercise the time limit never truncated"
    ref.close()
    fast_env.close()


def test_truncated_is_independent_of_terminated():
    """TimeLimit sets truncated from the step count alone, even on a terminating step."""
    kwargs = {"max_episode_steps": 1}
    ref, fast_env = _make("InvertedPendulum-v5", kwargs), _make("InvertedPendulum-v5", kwargs)
    stepper = fast_stepper(fast_env)
    ref.reset(seed=0)
    stepper.reset(seed=0)
    push = np.array([3.0], dtype=np.float32)
    for _ in range(30):  # keep stepping past the limit, as gymnasium allows
        _, _, term_ref, trunc_ref, _ = ref.step(push)
        _, _, term_fast, trunc_fast = stepper.step(push)
        assert (term_ref, trunc_ref) == (term_fast, trunc_fast)
        assert trunc_fast
    assert term_fast  # the pole has fallen by now: both flags set at once


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16])
@pytest.mark.parametrize("weight", [1e-3, 0.1, np.float32(0.1), np.float64(0.3), 2, np.int64(3)])
def test_control_cost_matches_numpy(dtype, weight):
    """_control_cost == weight * np.sum(np.square(action)) for every branch of NumPy's pairwise sum."""
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 6, 7, 8, 9, 17, 64, 130, 300):
        for _ in range(20):
            action = rng.uniform(-1.0, 1.0, n).astype(dtype)
            expected = weight * np.sum(np.square(action))
            assert _same_float(expected, _control_cost(weight, float(weight), action)), (n, dtype, weight)


def test_unsupported_env_gives_none():
    assert fast_stepper(_make("Pendulum-v1", {})) is None  # classic control
    assert fast_stepper(_make("Reacher-v5", {})) is None  # MuJoCo, but not handled


def test_unhandled_configurations_give_none():
    # array-valued range: gymnasium broadcasts it, the fast path only handles scalars
    bounds = (np.full(10, -100.0), np.full(10, 100.0))
    assert fast_stepper(_make("Hopper-v5", {"healthy_state_range": bounds})) is None
    # gymnasium renders inside step in human mode
    human = _make("Hopper-v5", {"render_mode": "human"})
    assert fast_stepper(human) is None
    human.close()
    # a wrapper that changes what step sees or returns
    assert fast_stepper(gym.wrappers.ClipAction(_make("Hopper-v5", {}))) is None
    # a subclass may override step
    class MyHopper(HopperEnv):
        pass

    assert fast_stepper(gym.wrappers.TimeLimit(MyHopper(), 10)) is None
    # the env checker wrapper is harmless and accepted
    assert fast_stepper(gym.make("Hopper-v5")) is not None


def test_time_limit_and_no_time_limit():
    assert fast_stepper(_make("Hopper-v5", {"max_episode_steps": 50})).max_episode_steps == 50
    bare = HopperEnv()
    stepper = fast_stepper(bare)
    assert stepper is not None and stepper.max_episode_steps == math.inf
    stepper.reset(seed=0)
    assert stepper.step(np.zeros(3, dtype=np.float32))[3] is False


def test_step_errors():
    stepper = fast_stepper(_make("Hopper-v5", {}))
    with pytest.raises(ResetNeeded):
        stepper.step(np.zeros(3, dtype=np.float32))
    stepper.reset(seed=0)
    with pytest.raises(ValueError, match="Action dimension mismatch"):
        stepper.step(np.zeros(4, dtype=np.float32))
    obs, reward, terminated, truncated = stepper.step([0.0, 0.0, 0.0])  # a list is accepted, like gymnasium
    assert obs.shape == (11,) and isinstance(reward, float)
