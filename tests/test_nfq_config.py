"""NFQConfig: paper defaults, JSON round trip, and validation messages."""

import dataclasses
import json

import pytest

from nfqdrive.nfq import NFQConfig


def test_defaults_are_the_papers_network_and_rprop():
    c = NFQConfig()
    assert c.hidden == (10, 10) and c.activation == "sigmoid" == c.output_activation
    assert c.epochs == 300 and c.rprop == "irprop-"
    assert (c.delta0, c.eta_plus, c.eta_minus, c.delta_min, c.delta_max) == (
        0.1, 1.2, 0.5, 1e-6, 50.0)
    assert c.init_range == 0.5 and 0 < c.discount < 1


def test_every_field_has_a_docstring_in_the_source():
    import inspect

    src = inspect.getsource(NFQConfig)
    for f in dataclasses.fields(NFQConfig):
        after = src.split(f"\n    {f.name}:", 1)[1].split("\n", 2)[1]
        assert after.strip().startswith('"""'), f.name


def test_json_round_trip_and_frozen():
    c = NFQConfig(hidden=(7, 3), target_clip=None, rprop="rprop+", seed=5, discount=1)
    d = c.to_dict()
    assert NFQConfig.from_dict(json.loads(json.dumps(d))) == c
    assert NFQConfig.from_dict({"epochs": 10}).epochs == 10
    assert isinstance(c.discount, float)
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.epochs = 3
    with pytest.raises(ValueError, match=r"unknown NFQConfig field\(s\): \['epoch'\]"):
        NFQConfig.from_dict({"epoch": 10})


def test_removed_weight_decay_reads_only_at_its_neutral_value():
    """Files saved before weight_decay was removed carry weight_decay = 0.0: they still load;
    a file that trained with a decay asks for an option that no longer exists."""
    saved = {**NFQConfig(epochs=7).to_dict(), "weight_decay": 0.0}
    assert NFQConfig.from_dict(saved) == NFQConfig(epochs=7)
    assert "weight_decay" not in NFQConfig().to_dict()
    with pytest.raises(ValueError, match=r"weight_decay=1e-05 asks for an option that was removed"):
        NFQConfig.from_dict({**saved, "weight_decay": 1e-5})


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(epochs=0), "epochs must be an int >= 1"),
        (dict(epochs=2.5), "epochs must be an int"),
        (dict(discount=1.5), r"discount must lie in \[0, 1\]"),
        (dict(discount=-0.1), r"discount must lie in \[0, 1\]"),
        (dict(eta_minus=1.0), "0 < eta_minus < 1 < eta_plus"),
        (dict(eta_plus=0.9), "0 < eta_minus < 1 < eta_plus"),
        (dict(delta0=100.0), "delta_min <= delta0 <= delta_max"),
        (dict(delta_min=0.0), "0 < delta_min"),
        (dict(hidden=(10, 0)), "widths must be >= 1"),
        (dict(hidden=10), "tuple of layer widths"),
        (dict(activation="relu"), r"activation must be one of \['sigmoid', 'tanh'\]"),
        (dict(output_activation="tanh"), "output_activation must be one of"),
        (dict(rprop="adam"), "rprop must be one of"),
        (dict(input_scaling="minmax"), "input_scaling must be one of"),
        (dict(target_scale=0.0), "target_scale must be > 0"),
        (dict(target_clip=(0.9, 0.1)), "low < high"),
        (dict(hint_to_goal=-1.0), "hint_to_goal must be >= 0"),
        (dict(init_range=float("nan")), "init_range must be a finite number"),
        (dict(dtype="float16"), "dtype must be one of"),
        (dict(initial_q="random"), "initial_q must be one of"),
        (dict(seed=1.5), "seed must be an int"),
        (dict(advantage_learning=1.0), r"advantage_learning must be a number in \[0, 1\)"),
        (dict(advantage_learning=-0.1), "advantage_learning must be"),
        (dict(advantage_learning=True), "advantage_learning must be"),
    ],
)
def test_invalid_fields_raise_naming_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NFQConfig(**kwargs)
