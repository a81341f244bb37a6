"""Tests for the Gymnasium speed-control environment."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from nfqdrive.control.gym_env import ENV_ID, U_LATTICE_STEP, SpeedControlEnv
from nfqdrive.control.nfq_controller import NOMINAL_INPUT_SCALE
from nfqdrive.evaluation import tasks as evaluation_tasks
from nfqdrive.evaluation.tasks import SteadyStateMap
from nfqdrive.plants.dc_motor import DCMotor


@pytest.mark.parametrize("kwargs", [{}, {"observation": "nominal", "start": "continue",
                                         "inband_cost": 0.95, "load": "heavy"}])
def test_env_passes_check_env(kwargs):
    check_env(SpeedControlEnv(**kwargs), skip_render_check=True)


def test_the_load_estimate_observation_tells_the_floor_from_the_free_wheel():
    from nfqdrive.control.task import SpeedTaskConfig

    seen = {}
    for load in ("air", "floor"):
        env = SpeedControlEnv(SpeedTaskConfig(load_signal="load_estimate", load_prior=1.0),
                              load=load, start="continue")
        check_env(env, skip_render_check=True)
        obs, _ = env.reset(seed=0)
        assert obs[0] == 0.0  # the prior, less itself, before any speed change
        rows = [env.step(6 if k < 3 else int(env.np_random.integers(7)))[0][0]
                for k in range(150)]
        seen[load] = float(np.median(rows[50:]))
    # the estimate less the prior of 1: the free wheel's inertia (0.08 A per rad/s per cycle)
    # well below it, the floor's (2.1) above
    assert seen["air"] < -0.7 and seen["floor"] > 0.4, seen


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


@pytest.mark.parametrize("load", ["air", "heavy"])
def test_episodes_start_in_equilibrium_at_the_previous_target(load):
    steady = SteadyStateMap(DCMotor(load=load).drive_models()[0])
    assert U_LATTICE_STEP == evaluation_tasks.U_LATTICE_STEP
    env = SpeedControlEnv(load=load)
    assert env.reachable_speed == pytest.approx(steady.reachable_speed)
    obs, info = env.reset(seed=3)
    assert obs[1] == 0.0 and abs(obs[3]) < 1.5  # the chain starts at rest
    for _ in range(4):
        previous = info["target"]
        for _ in range(100):
            env.step(int(env.np_random.integers(7)))
        obs, info = env.reset()
        u = float(steady.input_for(np.array([previous]))[0])
        assert obs[1] == pytest.approx(u)
        assert obs[3] == pytest.approx(float(steady.speed_for(np.array([u]))[0]), abs=1.5)
        assert obs[2] == pytest.approx(info["target"] - obs[3], abs=1e-3)


def test_targets_span_the_evaluations_range_and_differ_by_two_bands():
    env = SpeedControlEnv(load="floor")
    limit = 0.9 * SteadyStateMap(DCMotor(load="floor").drive_models()[0]).reachable_speed
    env.reset(seed=1)
    targets = [env.reset()[1]["target"] for _ in range(300)]
    assert np.max(np.abs(targets)) <= limit
    assert np.max(targets) > 0.9 * limit and np.min(targets) < -0.9 * limit
    assert np.min(np.abs(np.diff(targets))) >= 2 * 5.0


def test_continue_keeps_the_motor_running_and_nominal_scales_the_observation():
    raw, scaled = SpeedControlEnv(start="continue"), SpeedControlEnv(observation="nominal")
    obs_raw, _ = raw.reset(seed=2)
    obs_scaled, _ = scaled.reset(seed=2)
    np.testing.assert_allclose(obs_scaled, obs_raw / NOMINAL_INPUT_SCALE[:4], rtol=1e-6)
    for _ in range(50):
        last, *_ = raw.step(6)
    obs, _ = raw.reset()
    assert obs[0] == last[0] and obs[1] == last[1] and obs[3] == last[3]


def test_inband_cost_shapes_the_reward_inside_the_band():
    env = SpeedControlEnv(inband_cost=0.95)
    obs, _ = env.reset(seed=0)
    values = np.asarray(env.task.action_values)
    errors, rewards = [], []
    for _ in range(100):  # a proportional choice of dU reaches the target
        obs, reward, *_ = env.step(int(np.abs(values - 0.0015 * obs[2]).argmin()))
        errors.append(obs[2])
        rewards.append(reward)
    errors, rewards = np.array(errors), np.array(rewards)
    inside = np.abs(errors) < 5.0
    assert inside.sum() > 20
    np.testing.assert_allclose(rewards[inside], -0.01 * 0.95 * (errors[inside] / 5.0) ** 2,
                               rtol=1e-4, atol=1e-9)
    assert np.all(rewards[~inside] == -0.01)


def test_same_seed_same_trajectory():
    def run(seed):
        env = SpeedControlEnv(load="floor")
        obs, _ = env.reset(seed=seed)
        rows = [obs]
        for k in range(130):
            rows.append(env.step(k % 7)[0])
            if k == 99:
                rows.append(env.reset()[0])
        return np.array(rows)

    assert np.array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))


def test_bad_arguments_are_rejected():
    env = SpeedControlEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(7)
    for kwargs, match in (({"start": "rest"}, "start"), ({"observation": "z"}, "observation"),
                          ({"target_fraction": 1.5}, "target_fraction")):
        with pytest.raises(ValueError, match=match):
            SpeedControlEnv(**kwargs)
