"""Tests for the learning recipe, collection, the growing batch and offline training
(nfqdrive.learning)."""

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from nfqdrive.cli import app
from nfqdrive.control.drivers import RandomIntegratingController
from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.data import read_log
from nfqdrive.evaluation.evaluate import motor_bench
from nfqdrive.learning import Recipe, Streams, learn, train
from nfqdrive.learning.collection import (
    collect_episodes,
    episode_lengths,
    episode_targets,
    in_process,
    log_sink,
    open_log,
)
from nfqdrive.learning.growing_batch import learn_many
from nfqdrive.learning.offline import fit_networks, member_seeds
from nfqdrive.learning.patterns import (
    data_magnitudes,
    relabel,
    spread_equivalent_actions,
    start_network,
)
from nfqdrive.nfq import NFQConfig, Transitions
from nfqdrive.plants.dc_motor import DCMotor
from user_plants import FirstOrderMotor

TINY = Recipe(episodes=4, relabel_targets=1, nfq=NFQConfig(hidden=(6, 5), epochs=20))
AIR_REACH = motor_bench("air", n_tasks=1).reachable_speed


def test_recipe_round_trips_overrides_and_rejects_unknown_fields(tmp_path):
    recipe = Recipe()
    assert Recipe.from_dict(json.loads(json.dumps(recipe.to_dict()))) == recipe
    tuned = recipe.with_overrides({"episodes": 30, "nfq": {"epochs": 200}})
    assert tuned.episodes == 30 and tuned.nfq.epochs == 200
    assert tuned.nfq.hidden == recipe.nfq.hidden  # a partial nfq override keeps the rest
    with pytest.raises(ValueError, match="unknown recipe field"):
        recipe.with_overrides({"epsiodes": 3})
    with pytest.raises(ValueError, match="epsilon"):
        recipe.with_overrides({"epsilon": 2.0})
    path = tmp_path / "r.json"
    path.write_text('{"relabel_targets": 2}')
    assert Recipe.load(path).relabel_targets == 2
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not readable JSON"):
        Recipe.load(path)


def test_a_pooled_recipe_spreads_its_budget_over_the_loads_and_fits_final_networks():
    pooled = Recipe().pooled(3, 1.5, 2)
    assert pooled.episodes == 30 and pooled.final_networks == 2  # 60 x 1.5 / 3
    assert pooled.relabel_targets == Recipe().relabel_targets  # the rest unchanged
    assert Recipe(final_networks=4).pooled(3, 1.5, 2).final_networks == 4  # at least
    assert Recipe().pooled(200, 1.5, 0).episodes == Recipe().episodes_per_fit  # one NFQ call


def test_horizons_are_stated_in_seconds_and_follow_the_cycle_time():
    recipe = Recipe()
    assert recipe.discount(0.033) == pytest.approx(0.95, abs=1e-12)
    assert recipe.episode_cycles(0.033) == 100
    # at half the cycle time an episode has twice the cycles and the same horizon in s
    assert recipe.episode_cycles(0.0165) == 200
    assert recipe.discount(0.0165) ** 2 == pytest.approx(0.95)
    assert recipe.nfq_config(0.0165, seed=3).seed == 3
    with pytest.raises(ValueError, match="cycle time"):
        recipe.discount(math.inf)


def test_a_slow_drive_is_discounted_over_a_horizon_its_time_constant_sets():
    recipe = Recipe()
    fast = recipe.discount_horizon / recipe.discount_time_constants / 2
    # a drive faster than the paper's horizon keeps the paper's discount
    assert recipe.discount(0.033, fast) == pytest.approx(0.95, abs=1e-12)
    slow = 0.55  # s: the Tribot's wheel on the floor
    assert recipe.horizon(slow) == pytest.approx(recipe.discount_time_constants * slow)
    assert recipe.nfq_config(0.033, 0, slow).discount == pytest.approx(
        math.exp(-0.033 / (recipe.discount_time_constants * slow)))
    assert recipe.discount(0.033, slow) > 0.95
    # a slower drive's horizon stops at the cap; an explicit longer horizon still applies
    slower = 2 * recipe.discount_horizon_max / recipe.discount_time_constants
    assert recipe.horizon(slower) == pytest.approx(recipe.discount_horizon_max)
    assert Recipe(discount_horizon=2.0).horizon(slower) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="discount_time_constants"):
        Recipe(discount_time_constants=0.0)
    with pytest.raises(ValueError, match="discount_horizon_max"):
        Recipe(discount_horizon_max=-1.0)


def test_a_lengthened_horizon_widens_the_action_gaps_by_as_much():
    recipe = Recipe()
    fast = recipe.discount_horizon / recipe.discount_time_constants / 2
    slow = 2 * recipe.discount_horizon_max / recipe.discount_time_constants
    # drives at the recipe's own horizon learn the paper's targets
    assert recipe.advantage_learning(fast) == 0.0
    assert recipe.nfq_config(0.033, 0, fast).advantage_learning == 0.0
    # a horizon k times longer gets gaps k times wider: 1 / (1 - alpha) = k
    k = recipe.horizon(slow) / recipe.discount_horizon
    alpha = recipe.advantage_learning(slow)
    assert 1.0 / (1.0 - alpha) == pytest.approx(k) and k > 2.0
    config = recipe.nfq_config(0.033, 7, slow)
    assert config.advantage_learning == pytest.approx(alpha) and config.seed == 7
    between = recipe.discount_horizon / recipe.discount_time_constants * 1.5
    assert 0.0 < recipe.advantage_learning(between) < alpha
    assert "advantage learning alpha" in recipe.describe(0.033, slow)
    assert "advantage" not in recipe.describe(0.033, fast)
    # an explicit horizon is the recipe's own: nothing to compensate
    assert Recipe(discount_horizon=2.0).advantage_learning(slow) == 0.0


def test_streams_are_independent_and_reproducible():
    a, b = Streams.from_seed(4), Streams.from_seed(4)
    assert a.plant_seed == b.plant_seed
    assert a.targets.random() == b.targets.random()
    assert a.exploration.random() != Streams.from_seed(5).exploration.random()
    with pytest.raises(ValueError, match="seed"):
        Streams.from_seed(-1)


def test_relabelling_keeps_the_dynamics_and_recomputes_error_and_cost():
    task = SpeedTask(SpeedTaskConfig(inband_cost=0.5))
    plant = DCMotor()
    ctl = RandomIntegratingController(task, rng=np.random.default_rng(0))
    _, made = collect_episodes(plant, ctl, task, np.array([[40.0], [-20.0]]), 30, seed=1)
    data = made.transitions
    more = relabel(data, task, 2, np.random.default_rng(0), near_fraction=0.5, limit=99.0)
    assert len(more) == 3 * len(data)
    np.testing.assert_array_equal(more.states[:len(data)], data.states)
    copy = slice(len(data), 2 * len(data))
    assert np.array_equal(more.states[copy][:, [0, 1, 3]], data.states[:, [0, 1, 3]])
    dU = np.asarray(task.action_values)
    inside = np.abs(data.next_states[:, 1]) < 1.0  # rows off a limit keep their action
    assert inside.sum() > 20 and (~inside).sum() >= 2
    assert np.array_equal(more.actions[copy][inside], data.actions[inside])
    reached = np.clip(more.states[:, 1] + dU[more.actions], -1.0, 1.0)
    np.testing.assert_allclose(reached, more.next_states[:, 1], atol=1e-12)
    implied = more.states[copy, 2] + more.states[copy, 3]  # one target for s and s'
    np.testing.assert_allclose(implied, more.next_states[copy, 2] + more.next_states[copy, 3])
    assert np.abs(implied).max() <= 99.0
    np.testing.assert_array_equal(more.costs, task.cost(more.next_states))


def test_a_step_into_a_limit_of_u_is_spread_over_the_actions_that_reach_it():
    task = SpeedTask()
    dU = np.asarray(task.action_values)  # -0.3, -0.1, -0.01, 0, 0.01, 0.1, 0.3
    n = 4000
    u_previous = np.repeat([1.0, 0.95, 0.0, -1.0], n)
    recorded = np.repeat([6, 5, 3, 0], n)
    u = np.clip(u_previous + dU[recorded], -1.0, 1.0)
    states = np.column_stack([np.ones(4 * n), u_previous, np.full(4 * n, 5.0), np.zeros(4 * n)])
    next_states = np.column_stack([np.ones(4 * n), u, np.full(4 * n, 4.0), np.ones(4 * n)])
    data = Transitions(states, recorded, task.cost(next_states), next_states,
                       np.zeros(4 * n, dtype=bool))
    spread = spread_equivalent_actions(data, task, np.random.default_rng(3))
    np.testing.assert_array_equal(spread.states, data.states)
    np.testing.assert_array_equal(spread.next_states, data.next_states)
    np.testing.assert_array_equal(spread.costs, data.costs)
    np.testing.assert_allclose(np.clip(u_previous + dU[spread.actions], -1, 1), u, atol=1e-12)
    equivalents = {0: [3, 4, 5, 6], 1: [5, 6], 2: [3], 3: [0, 1, 2, 3]}
    for group, allowed in equivalents.items():
        drawn = np.bincount(spread.actions[group * n:(group + 1) * n], minlength=7) / n
        np.testing.assert_allclose(drawn[allowed], 1 / len(allowed), atol=0.04)
        assert np.isclose(drawn[allowed].sum(), 1.0)
    again = spread_equivalent_actions(data, task, np.random.default_rng(3))
    np.testing.assert_array_equal(again.actions, spread.actions)
    inside = slice(2 * n, 3 * n)
    unsaturated = Transitions(states[inside], recorded[inside], data.costs[inside],
                              next_states[inside], data.terminal[inside])
    assert spread_equivalent_actions(unsaturated, task, np.random.default_rng(3)) is unsaturated


def test_motors_under_different_loads_train_within_their_own_reach(tmp_path):
    from nfqdrive.evaluation.tasks import SteadyStateMap
    from nfqdrive.learning.growing_batch import GrowingBatch

    plant = DCMotor(n_motors=2, load=["air", "heavy"])
    recipe = Recipe(episodes=40, relabel_targets=2, nfq=NFQConfig(hidden=(6, 5), epochs=5))
    run = GrowingBatch(plant, None, recipe, seed=1, log_path=tmp_path / "log.parquet")
    run.close()
    reach = [SteadyStateMap(m).reachable_speed for m in plant.drive_models()]
    np.testing.assert_allclose(run.identification.reachable_speeds, reach, rtol=0.02)
    np.testing.assert_allclose(run.limits, 0.82 * np.array(run.identification.reachable_speeds))
    assert reach[0] > 1.15 * reach[1]  # the free wheel runs faster than the heavy one
    assert (np.abs(run.targets) <= run.limits).all()
    assert np.abs(run.targets[:, 0]).max() > run.limits[1]  # beyond the heavy wheel's range
    patterns = run.patterns[0]  # the identification's rows and their relabelled copies
    targets = patterns.states[:, 2] + patterns.states[:, 3]
    motor = np.tile([0, 1], len(patterns) // 2)  # rows go motor by motor
    copies = slice(len(patterns) // 3, None)  # the relabelled rows
    assert (np.abs(targets[copies]) <= run.limits[motor[copies]] + 1e-9).all()
    assert np.abs(targets[copies][motor[copies] == 0]).max() > run.limits[1]
    header = read_log(tmp_path / "log.parquet").metadata
    assert header["target_limits_rad_s"] == run.limits.tolist()
    assert header["target_limit_rad_s"] == run.limits.min()


def test_offline_training_relabels_each_motor_within_its_own_range():
    from nfqdrive.learning import log_task

    rows = Transitions(np.ones((3, 4)), [0, 1, 2], np.zeros(3), np.ones((3, 4)), np.zeros(3))
    header = {"target_limit_rad_s": 80.0, "target_limits_rad_s": [99.0, 80.0]}
    read = log_task(header, rows)
    assert read.row_limits(np.array([0, 1, 0])).tolist() == [99.0, 80.0, 99.0]
    with pytest.raises(ValueError, match="target ranges for 2 motors"):
        read.row_limits(np.array([0, 2]))
    assert log_task({"target_limit_rad_s": 80.0}, rows).row_limits(np.array([0, 5])) == 80.0


def test_low_targets_lie_within_a_fifth_of_the_range():
    targets = episode_targets(np.random.default_rng(0), 400, 2, 100.0, low_share=1.0)
    assert np.abs(targets).max() <= 20.0
    wide = episode_targets(np.random.default_rng(0), 400, 2, 100.0, low_share=0.0)
    assert np.abs(wide).max() > 90.0
    with pytest.raises(ValueError, match="target range"):
        episode_targets(np.random.default_rng(0), 1, 1, math.nan)
    each = episode_targets(np.random.default_rng(0), 400, 2, np.array([100.0, 10.0]))
    assert np.abs(each[:, 0]).max() > 90.0 and np.abs(each[:, 1]).max() <= 10.0
    with pytest.raises(ValueError, match="one per motor"):
        episode_targets(np.random.default_rng(0), 1, 3, np.array([100.0, 10.0]))


def test_a_short_growing_batch_beats_the_untrained_network(tmp_path):
    recipe = Recipe(episodes=8, relabel_targets=4, nfq=NFQConfig(hidden=(10, 10), epochs=300),
                    average_last=1)
    task = SpeedTaskConfig()
    result = learn(DCMotor(), task, recipe, seed=2, log_path=tmp_path / "log.parquet",
                   log_metadata={"plant": {"class": "DCMotor"}})
    bench = motor_bench("air", n_tasks=10, seed=7)
    untrained = NFQController(start_network(result.controller.task, recipe, 2),
                              result.controller.task)
    assert bench.score(result.controller)[0]["optimality_ratio"] < \
        0.5 * bench.score(untrained)[0]["optimality_ratio"]
    # The log holds every recorded transition (not the relabelled copies), the identification
    # experiment's first, and its costs are the task's cost of s'.
    loaded = read_log(tmp_path / "log.parquet")
    t = loaded.to_transitions()
    first = result.identification.trajectory.decisions
    assert 0 < first < 100  # the identification opens the budget, a short episode completes it
    assert len(t) == len(result.transitions) == 100 * 8
    assert loaded.metadata["identification_cycles"] == first
    assert loaded.metadata["cost"].startswith("task.cost(next state)")
    header_task = SpeedTask(SpeedTaskConfig.from_dict(loaded.metadata["task"]))
    np.testing.assert_allclose(t.costs, header_task.cost(t.next_states))
    assert loaded.metadata["target_limit_rad_s"] == pytest.approx(
        recipe.target_fraction * result.identification.reachable_speed)
    assert result.interaction_seconds == pytest.approx(len(t) * 0.033)
    assert len(result.snapshots) == 4


def test_average_last_averages_the_newest_q_functions_and_leaves_collection_alone():
    plain = learn(DCMotor(), SpeedTaskConfig(), TINY.with_overrides({"average_last": 1}), seed=2)
    averaged = learn(DCMotor(), SpeedTaskConfig(), TINY.with_overrides({"average_last": 2}), seed=2)
    np.testing.assert_array_equal(averaged.transitions.states, plain.transitions.states)
    states = plain.transitions.states[:200]
    qs = [q for _, q in plain.snapshots]
    np.testing.assert_allclose(averaged.controller.q(states),
                               (qs[-1](states) + qs[-2](states)) / 2, rtol=1e-10, atol=1e-12)


def test_final_networks_join_the_controller_without_changing_the_data():
    """The networks trained after the last episode leave collection as it was; the
    controller is the mean of the growing batch's last calls and theirs, each fitted by
    offline training's own code (fit_networks) from seeds spawned from the run's."""
    recipe = TINY.with_overrides({"average_last": 2, "offline_iterations": 4})
    plain = learn(DCMotor(), SpeedTaskConfig(), recipe, seed=2)
    joined = learn(DCMotor(), SpeedTaskConfig(), recipe.with_overrides({"final_networks": 2}),
                   seed=2)
    np.testing.assert_array_equal(joined.transitions.states, plain.transitions.states)
    assert len(joined.snapshots) == len(plain.snapshots)
    states = plain.transitions.states[:200]
    np.testing.assert_allclose(joined.snapshots[-1][1](states), joined.controller.q(states))
    seeds = member_seeds(2, 3)
    assert seeds[0] == 2 and len(set(seeds)) == 3 and seeds == member_seeds(2, 3)
    ident = plain.identification
    fitted = fit_networks(plain.transitions, plain.controller.task, recipe, seeds[1:],
                          cycle_time=0.033,
                          target_limit=recipe.target_fraction * ident.reachable_speed,
                          input_magnitudes=ident.input_magnitudes(plain.controller.task),
                          time_constant=ident.time_constant, iterations=4)
    assert len(fitted.newest) == 4  # two networks, each its last two calls
    # six Q-functions in one mean: the growing batch's last two calls and the four
    expected = (2 * plain.controller.q(states) + sum(q(states) for q in fitted.newest)) / 6
    np.testing.assert_allclose(joined.controller.q(states), expected, rtol=1e-6, atol=1e-9)
    assert not np.allclose(joined.controller.q(states), plain.controller.q(states))
    with pytest.raises(ValueError, match="final_networks"):
        Recipe(final_networks=-1)


def test_offline_training_averages_its_final_networks():
    """``train`` with final_networks k averages k + 1 networks, the first the one it trains
    alone (the run's seed)."""
    transitions = learn(DCMotor(), SpeedTaskConfig(), TINY, seed=4).transitions
    recipe = TINY.with_overrides({"offline_iterations": 4, "average_last": 1})
    kwargs = {"cycle_time": 0.033, "target_limit": 90.0, "seed": 4}
    alone = train(transitions, SpeedTaskConfig(), recipe, **kwargs)
    three = train(transitions, SpeedTaskConfig(), recipe.with_overrides({"final_networks": 2}),
                  **kwargs)
    states = transitions.states[:100]
    task = SpeedTask(recipe.learning_task(SpeedTaskConfig()))
    others = fit_networks(transitions, task, recipe, member_seeds(4, 3)[1:], cycle_time=0.033,
                          target_limit=90.0, input_magnitudes=data_magnitudes(transitions),
                          time_constant=0.0, iterations=4)
    expected = (alone.controller.q(states) + sum(q(states) for q in others.newest)) / 3
    np.testing.assert_allclose(three.controller.q(states), expected, rtol=1e-6, atol=1e-9)
    assert three.patterns == alone.patterns


def test_the_growing_batch_learns_on_a_plant_that_is_not_a_dc_motor():
    plant = FirstOrderMotor(n_motors=2)
    result = learn(plant, None, TINY, seed=0)
    ident = result.identification
    assert ident.reachable_speed == pytest.approx(100.0, rel=0.01)  # speed = 100 u at rest
    assert result.controller.task.config.band == pytest.approx(100.0 / 24, abs=0.05)
    assert len(result.transitions) == 2 * 100 * 4  # two motors, the budget's 4 episodes
    assert result.trajectory.n_motors == 2


def test_the_first_collection_round_is_what_collect_gives_for_the_same_controller(tmp_path):
    """Growing batch and `collect` (in-process) identify the drive, draw targets and explore
    alike: with the untrained network as the policy, the first round's transitions (the
    identification and the two episodes completing the first two of the budget) are
    identical."""
    recipe = Recipe(episodes=3, episodes_per_fit=2, relabel_targets=0,
                    nfq=NFQConfig(hidden=(6, 5), epochs=2))
    result = learn(DCMotor(), SpeedTaskConfig(), recipe, seed=3)
    start = NFQController(start_network(result.controller.task, recipe, 3,
                                        result.identification.input_magnitudes(
                                            result.controller.task)),
                          result.controller.task)
    path = tmp_path / "start.npz"
    start.save(path)
    config = tmp_path / "recipe.json"
    recipe.save(config)
    out = tmp_path / "log.parquet"
    run = CliRunner().invoke(app, ["collect", "--plant", "sim", "--fast", "--policy", str(path),
                                   "--episodes", "2", "--cycles", "100", "--seed", "3",
                                   "--out", str(out), "--config", str(config), "--quiet"])
    assert run.exit_code == 0, run.output
    logged = read_log(out).to_transitions()
    assert len(logged) == 200  # the budget of 2 episodes, the identification included
    first_round = result.transitions.states[:200]  # the identification, then two episodes
    np.testing.assert_array_equal(logged.states, first_round)
    np.testing.assert_array_equal(logged.actions, result.transitions.actions[:200])
    np.testing.assert_array_equal(logged.next_states, result.transitions.next_states[:200])


def test_offline_training_runs_the_recipe_and_is_reproducible(tmp_path):
    task = SpeedTask()
    plant = DCMotor(n_motors=3)
    driver = RandomIntegratingController(task, rng=np.random.default_rng(1))
    targets = episode_targets(np.random.default_rng(2), 6, 3, 99.0)
    with open_log(tmp_path / "r.parquet", task.config, cycle_time=0.033, target_limit=99.0,
                  episode_cycles=50, plant={"class": "DCMotor"}) as log:
        _, made = collect_episodes(plant, driver, task, targets, 50, seed=0,
                                   collector=in_process, sink_for=lambda first: log_sink(
                                       log, first_cycle=first, episode_cycles=50))
    assert len(read_log(tmp_path / "r.parquet")) == len(made) == 900
    recipe = TINY.with_overrides({"offline_iterations": 4, "average_last": 2})
    a = train(made.transitions, task.config, recipe, cycle_time=0.033, target_limit=99.0, seed=5)
    b = train(made.transitions, task.config, recipe, cycle_time=0.033, target_limit=99.0, seed=5)
    assert a.patterns == 2 * 900 and [n for n, _ in a.snapshots] == [2, 4]
    states = made.transitions.states[:50]
    np.testing.assert_array_equal(a.controller.q(states), b.controller.q(states))
    with pytest.raises(ValueError, match="iterations"):
        train(made.transitions, task.config, recipe, cycle_time=0.033, target_limit=99.0,
              iterations=0)


def test_episode_lengths_fill_the_budget_after_the_identification():
    assert episode_lengths(6000, 100, 40) == [60] + [100] * 59  # 6 000 cycles in all
    assert episode_lengths(6000, 100, 200) == [100] * 58  # whole episodes of identification
    assert episode_lengths(60, 20, 220) == [20]  # an identification over budget: one more
    assert episode_lengths(20, 10, 0) == [10, 10]
    # a slow drive's longer episodes: fewer, and a shorter last one keeps the budget
    assert episode_lengths(6000, 110, 45) == [65] + [110] * 53 + [60]
    assert 45 + sum(episode_lengths(6000, 110, 45)) == 6000
    with pytest.raises(ValueError, match="budget"):
        episode_lengths(0, 100, 40)


def test_learn_many_equals_separate_runs():
    """Lockstep runs with batched NFQ calls give each seed's own learn(): the same data, the
    same Q-functions (seeds 0 and 3 identify in different numbers of cycles, yet their budgets
    hold the same number of transitions, so they share the batched passes)."""
    recipe = TINY.with_overrides({"average_last": 2})
    together = learn_many([DCMotor(), DCMotor()], SpeedTaskConfig(), recipe, [0, 3])
    assert (together[0].identification.trajectory.decisions
            != together[1].identification.trajectory.decisions)
    for seed, result in zip((0, 3), together, strict=True):
        alone = learn(DCMotor(), SpeedTaskConfig(), recipe, seed=seed)
        np.testing.assert_array_equal(result.transitions.states, alone.transitions.states)
        assert len(result.snapshots) == len(alone.snapshots)
        for (n, q), (n_alone, q_alone) in zip(result.snapshots, alone.snapshots, strict=True):
            assert n == n_alone
            for (w, b), (w_alone, b_alone) in zip(q.layers, q_alone.layers, strict=True):
                np.testing.assert_allclose(w, w_alone, rtol=0, atol=1e-12)
                np.testing.assert_allclose(b, b_alone, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="one plant per seed"):
        learn_many([DCMotor()], SpeedTaskConfig(), recipe, [0, 1])


def test_collect_then_train_matches_the_growing_batch_on_the_same_budget(tmp_path):
    """The user's offline path (collect with the default steering policy, then train, both on
    the command line) against learn() with the same recipe, budget and seed, on one bench."""
    recipe = Recipe(episodes=12, relabel_targets=4, average_last=2,
                    nfq=NFQConfig(hidden=(10, 10), epochs=150))
    config = tmp_path / "recipe.json"
    recipe.save(config)
    runner = CliRunner()
    log, controller = tmp_path / "log.parquet", tmp_path / "trained.npz"
    done = runner.invoke(app, ["collect", "--plant", "sim", "--fast", "--episodes", "12",
                               "--cycles", "100", "--seed", "4", "--out", str(log),
                               "--config", str(config), "--quiet"])
    assert done.exit_code == 0, done.output
    assert read_log(log).metadata["policy"] == "steer" and len(read_log(log)) == 1200
    done = runner.invoke(app, ["train", str(log), "--out", str(controller), "--iterations",
                               "12", "--config", str(config), "--quiet"])
    assert done.exit_code == 0, done.output
    grown = learn(DCMotor(), None, recipe, seed=4)
    bench = motor_bench("air", n_tasks=10, seed=7)
    offline = bench.score(NFQController.load(controller))[0]["optimality_ratio"]
    online = bench.score(grown.controller)[0]["optimality_ratio"]
    untrained = bench.score(NFQController(start_network(grown.controller.task, recipe, 4),
                                          grown.controller.task))[0]["optimality_ratio"]
    assert offline < 0.5 * untrained
    assert offline <= 1.1 * online, (offline, online)  # at this budget: 1.6 against 9.6


def test_a_logs_header_gives_train_the_band_the_run_controlled_to():
    from nfqdrive.learning import log_task

    rows = Transitions([[0.1, 0.0, 1.0, 1.0], [0.0, 0.2, -0.5, 0.0]], [0, 1], [0.0, 0.01],
                       np.ones((2, 4)), [False, False])
    header = {"task": SpeedTaskConfig(band=5.0).to_dict(), "cycle_time_s": 0.02,
              "target_limit_rad_s": 80.0,
              "identification": {"band_rad_s": 3.3, "reachable_speed_rad_s": 96.0,
                                 "current_range_a": 4.0, "time_constant_s": 0.5}}
    assert log_task(header, rows).task.band == 3.3  # the identification's suggestion
    assert log_task({**header, "band_rad_s": 4.0}, rows).task.band == 4.0  # what it ran with
    assert log_task({**header, "band_rad_s": 4.0}, rows, band=2.0).task.band == 2.0
    read = log_task(header, rows)
    assert (read.cycle_time, read.target_limit, read.time_constant) == (0.02, 80.0, 0.5)
    np.testing.assert_allclose(read.input_magnitudes[[0, 2]], [2.0, 40.0])
    changes = {**header, "task": SpeedTaskConfig(load_signal="speed_change").to_dict()}
    changes["identification"] = {**header["identification"], "speed_change_range_rad_s": 12.0}
    # half the change's range compressed by the band it runs with (3.3 rad/s)
    assert log_task(changes, rows).input_magnitudes[0] == pytest.approx(
        0.5 * 3.3 * np.arcsinh(12.0 / 3.3))
    bare = log_task({}, rows)  # a log from elsewhere: the paper's task, the data's span
    assert bare.task.band == 5.0 and bare.input_magnitudes is None and bare.target_limit == 2.0
    assert bare.time_constant == 0.0


def test_offline_training_starts_silent_as_the_growing_batch_does():
    # bootstrapping from the random network's outputs (~0.5) would put every first target
    # near 0.95 * 0.5, while eq. (2) costs at most 0.01 per cycle
    plant = DCMotor()
    task = SpeedTask()
    driver = RandomIntegratingController(task, rng=np.random.default_rng(3))
    _, made = collect_episodes(plant, driver, task, episode_targets(
        np.random.default_rng(4), 3, 1, 99.0), 50, seed=0)
    recipe = TINY.with_overrides({"average_last": 1, "inband_cost": 0.0})
    first = train(made.transitions, task.config, recipe, cycle_time=0.033, target_limit=99.0,
                  seed=2, iterations=1)
    q = first.controller.q(made.transitions.states)
    assert np.abs(q).max() < 0.1, np.abs(q).max()
