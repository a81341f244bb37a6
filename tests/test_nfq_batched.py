"""fit_many / RpropTrainer with K members: every member equals its separate fit, bit for bit.

Bitwise, not to a tolerance: no op mixes members, every per-member reduction (the chunks'
gradient sums, the error) runs one member at a time exactly as it runs alone, and the pattern
chunking depends on the pattern count only. So every member sees the same float operations
in the same order as its separate run, with any thread count.
"""

import dataclasses

import numpy as np
import pytest

from nfqdrive.nfq import NFQConfig, QFunction, RpropTrainer, Transitions, fit, fit_many
from nfqdrive.nfq.core import MEMBER_FIELDS, SHARED_FIELDS, init_layers

ACTIONS = np.array([-0.2, 0.0, 0.2])


def transitions(n, seed, terminal_share=0.05):
    """Random 2-d transitions with costs in the sigmoid's range."""
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, 2))
    return Transitions(s, rng.integers(3, size=n), rng.uniform(0, 0.05, n),
                       0.9 * s + 0.1 * rng.normal(size=(n, 2)), rng.random(n) < terminal_share)


def assert_same_q(a: QFunction, b: QFunction):
    for (wa, ba), (wb, bb) in zip(a.layers, b.layers, strict=True):
        np.testing.assert_array_equal(wa, wb)
        np.testing.assert_array_equal(ba, bb)
    np.testing.assert_array_equal(a.input_offset, b.input_offset)
    np.testing.assert_array_equal(a.input_scale, b.input_scale)
    assert a.target_scale == b.target_scale
    assert a.config == b.config
    assert a.metadata == b.metadata


def assert_members_differ(qs):
    """The members must not coincide, else equal-to-separate would prove little."""
    for i in range(len(qs)):
        for j in range(i + 1, len(qs)):
            assert not np.array_equal(qs[i].layers[0][0], qs[j].layers[0][0]), (i, j)


def test_shared_patterns_different_seeds_equal_separate_fits():
    t = transitions(200, 0)
    # (20, 5): every way of computing a weight gradient (one piece, transposed, two pieces)
    configs = [NFQConfig(hidden=(20, 5), epochs=25, seed=s) for s in (0, 1, 2)]
    errors = []
    batched = fit_many(t, ACTIONS, configs, 3, callback=lambda k, e: errors.append((k, e)))
    assert len(batched) == 3 and all(isinstance(q, QFunction) for q in batched)
    for q, cfg in zip(batched, configs, strict=True):
        assert_same_q(q, fit(t, ACTIONS, cfg, 3))
    assert_members_differ(batched)
    assert [k for k, _ in errors] == [0, 1, 2]
    assert [e[-1] for e in zip(*[e for _, e in errors], strict=True)] == [
        q.metadata["fit"]["train_errors"][-1] for q in batched]


def test_own_patterns_warm_starts_and_member_settings_equal_separate_fits():
    """Per-member pattern sets of one size, each warm-started from its own Q (one member from
    nothing), with different Rprop variants, discounts, step sizes, initial_q and advantage
    learning."""
    sets = [transitions(150, seed) for seed in (1, 2, 3, 4)]
    base = NFQConfig(hidden=(5,), epochs=20)
    starts = [fit(sets[k], ACTIONS, dataclasses.replace(base, seed=10 + k), 1) for k in range(3)]
    starts.append(None)
    configs = [
        dataclasses.replace(base, seed=0, rprop="rprop+"),
        dataclasses.replace(base, seed=1, rprop="irprop+", discount=0.9, delta0=0.2),
        dataclasses.replace(base, seed=2, rprop="rprop-", eta_plus=1.1, delta_max=5.0),
        dataclasses.replace(base, seed=3, initial_q="network", target_clip=(0.01, 0.99),
                            advantage_learning=0.5),
    ]
    batched = fit_many(sets, ACTIONS, configs, 2, q=starts)
    for k in range(4):
        alone = fit(sets[k], ACTIONS, configs[k], 2, q=starts[k])
        assert_same_q(batched[k], alone)
    assert batched[0].metadata["fit"]["iterations"] == 3  # continued the warm start's count
    assert_members_differ(batched)


def test_reinit_and_hint_to_goal_members_equal_separate_fits():
    """Re-initialising members refit their scaling; hint patterns drawn per member's seed from
    its own goal states; one shared start network."""
    sets = [transitions(120, seed) for seed in (5, 6)]
    goals = [np.zeros((1, 2)), np.full((3, 2), 0.1)]
    cfgs = [NFQConfig(hidden=(4, 4), epochs=15, hint_to_goal=0.1, reinit_each_iteration=r,
                      seed=s, input_scaling=scaling, advantage_learning=alpha)
            for r, s, scaling, alpha in ((True, 3, "standard", 0.3), (False, 4, "none", 0.0))]
    start = fit(sets[0], ACTIONS, NFQConfig(hidden=(4, 4), epochs=5), 1)
    batched = fit_many(sets, ACTIONS, cfgs, 2, q=start, goal_states=goals)
    for k in range(2):
        assert_same_q(batched[k], fit(sets[k], ACTIONS, cfgs[k], 2, q=start,
                                      goal_states=goals[k]))
    assert batched[0].metadata["fit"]["n_hint_patterns"] == 12


@pytest.mark.parametrize("threads", [1, 2])
def test_chunked_pattern_sets_equal_separate_fits_with_any_thread_count(threads):
    """>= 16 x 512 patterns: chunked gradients, split between threads; a few epochs only."""
    sets = [transitions(8300, seed) for seed in (7, 8)]
    configs = [NFQConfig(hidden=(6, 6), epochs=4, seed=s) for s in (0, 1)]
    batched = fit_many(sets, ACTIONS, configs, 2, threads=threads)
    for k in range(2):
        assert_same_q(batched[k], fit(sets[k], ACTIONS, configs[k], 2))


def test_trainer_members_equal_single_member_trainers_for_every_rprop_variant():
    """The trainer itself, float64 and float32: four variants side by side in one batch."""
    sizes = [3, 4, 1]
    rng = np.random.default_rng(9)
    x = rng.normal(size=(4, 40, 3))
    t = rng.uniform(0.05, 0.95, size=(4, 40))
    nets = [init_layers(sizes, 0.5, rng) for _ in range(4)]
    acts = ["sigmoid", "sigmoid"]
    for dtype in ("float32", "float64"):
        cfgs = [NFQConfig(hidden=(4,), rprop=v, delta0=0.4, dtype=dtype)
                for v in ("rprop+", "rprop-", "irprop+", "irprop-")]
        batched = RpropTrainer(x, sizes, acts, cfgs).train_many(nets, t, 12)
        for k in range(4):
            layers, error = RpropTrainer(x[k], sizes, acts, cfgs[k]).train(nets[k], t[k], 12)
            assert batched[k][1] == error
            for (wa, ba), (wb, bb) in zip(batched[k][0], layers, strict=True):
                np.testing.assert_array_equal(wa, wb)
                np.testing.assert_array_equal(ba, bb)
        outputs = RpropTrainer(x, sizes, acts, cfgs, train=False).outputs_many(nets)
        for k in range(4):
            single = RpropTrainer(x[k], sizes, acts, cfgs[k], train=False).outputs(nets[k])
            np.testing.assert_array_equal(outputs[k], single)


def test_members_average_like_separate_fits():
    t = transitions(100, 10)
    configs = [NFQConfig(hidden=(5,), epochs=10, seed=s) for s in range(3)]
    averaged = QFunction.average(fit_many(t, ACTIONS, configs, 2))
    separate = QFunction.average([fit(t, ACTIONS, c, 2) for c in configs])
    states = np.random.default_rng(0).normal(size=(20, 2))
    np.testing.assert_array_equal(averaged(states), separate(states))


def test_every_config_field_is_either_shared_or_per_member():
    names = {f.name for f in dataclasses.fields(NFQConfig)}
    assert set(SHARED_FIELDS) | set(MEMBER_FIELDS) == names
    assert not set(SHARED_FIELDS) & set(MEMBER_FIELDS)


# --- errors ----------------------------------------------------------------------------------
@pytest.mark.parametrize("field", SHARED_FIELDS)
def test_a_member_differing_in_a_shared_field_is_rejected(field):
    other = {"hidden": (3,), "activation": "tanh", "output_activation": "linear", "epochs": 7,
             "hint_to_goal": 0.1, "dtype": "float64"}[field]
    configs = [NFQConfig(epochs=5), dataclasses.replace(NFQConfig(epochs=5), **{field: other})]
    goals = np.zeros((1, 2)) if field == "hint_to_goal" else None
    with pytest.raises(ValueError,
                       match=rf"member 1's config differs from member 0's in {field} "):
        fit_many(transitions(50, 0), ACTIONS, configs, 1,
                 goal_states=None if goals is None else [None, goals])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(transitions=[transitions(50, 0), transitions(51, 1)]),
         r"member 1 has 51 transitions, member 0 has 50; .* same size"),
        (dict(configs=[NFQConfig(epochs=2)] * 3, q=[None, None]),
         r"per-member sequences differ in length \(configs: 3, q: 2\)"),
        (dict(configs=NFQConfig(epochs=2)), r"fit_many needs to know K"),
        (dict(configs=[]), r"at least one member"),
        (dict(configs="irprop-"), r"configs must be one value for every member or a sequence"),
        (dict(configs=[NFQConfig(epochs=2), "x"]),
         r"fit_many member 1: config must be an NFQConfig, got str"),
        (dict(transitions=[transitions(50, 0), transitions(50, 1).states]),
         r"fit_many member 1: transitions must be a Transitions"),
        (dict(iterations=0), r"iterations must be an int >= 1"),
        (dict(goal_states=[None, np.zeros((1, 2))]),
         r"fit_many member 1: goal_states given but config.hint_to_goal is 0"),
    ],
)
def test_bad_batches_raise_clear_errors(kwargs, match):
    args = dict(transitions=transitions(50, 0), action_values=ACTIONS,
                configs=[NFQConfig(epochs=2, seed=s) for s in (0, 1)], iterations=1)
    args.update(kwargs)
    with pytest.raises((ValueError, TypeError), match=match):
        fit_many(**args)


def test_a_member_of_other_state_dim_is_rejected():
    wide = Transitions(np.zeros((50, 3)), np.zeros(50, int), np.zeros(50), np.zeros((50, 3)),
                       np.zeros(50, bool))
    with pytest.raises(ValueError, match=r"member 1's states have dim 3, member 0's 2"):
        fit_many([transitions(50, 0), wide], ACTIONS, NFQConfig(epochs=2), 1)


def test_trainer_rejects_mismatched_members():
    sizes = [3, 4, 1]
    x = np.zeros((2, 10, 3))
    cfg = NFQConfig(hidden=(4,))
    with pytest.raises(ValueError, match=r"2 input matrices do not fit 3 configs"):
        RpropTrainer(x, sizes, ["sigmoid"] * 2, [cfg] * 3)
    with pytest.raises(ValueError, match=r"one dtype"):
        RpropTrainer(x, sizes, ["sigmoid"] * 2, [cfg, dataclasses.replace(cfg, dtype="float64")])
    trainer = RpropTrainer(x, sizes, ["sigmoid"] * 2, cfg)
    with pytest.raises(ValueError, match=r"train is for one member, this trainer has 2"):
        trainer.train(init_layers(sizes, 0.5, np.random.default_rng(0)), np.zeros(10), 1)
    with pytest.raises(ValueError, match=r"targets must have shape \(2, 10\)"):
        trainer.train_many([init_layers(sizes, 0.5, np.random.default_rng(0))] * 2,
                           np.zeros(10), 1)
    with pytest.raises(ValueError, match=r"member must be in 0..1, got 2"):
        trainer.load_inputs(np.zeros((10, 3)), member=2)
    with pytest.raises(ValueError, match=r"inputs must have shape \(10, 3\), got \(2, 10, 3\)"):
        trainer.load_inputs(x, member=0)
