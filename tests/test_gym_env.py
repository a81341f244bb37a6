"""Tests for the Gymnasium speed-control environment."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from nfqdrive.control.gym_env import ENV_ID, SpeedControlEnv


def test_env_passes_check_env():
    check_env(SpeedControlEnv(), skip_render_check=True)


def test_registered_env_truncates_after_100_steps():
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    steps = 0
    truncated = False
    while not truncated:
        _, reward, terminated, truncated, _ = env.step(3)
        assert reward in (0.0, -0.01) and not terminated
        steps += 1
    assert steps == 100


def test_same_seed_same_trajectory():
    def run(seed):
        env = SpeedControlEnv(load="floor")
        obs, _ = env.reset(seed=seed)
        rows = [obs]
        for k in range(30):
            rows.append(env.step(k % 7)[0])
        return np.array(rows)

    assert np.array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))


def test_invalid_action_is_rejected():
    env = SpeedControlEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(7)
