"""The README's Python API snippets run as written (with a tiny recipe and evaluation)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import nfqdrive.evaluation.evaluate as evaluate
import nfqdrive.learning as learning
from nfqdrive.nfq import NFQConfig

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)


def test_readme_has_the_api_snippets():
    blocks = python_blocks()
    assert len(blocks) >= 3
    assert any("learn(" in b and "motor_bench(" in b and "train(" in b for b in blocks)


def test_plant_snippet_defines_a_plant():
    from nfqdrive.plants import Plant

    namespace: dict = {}
    exec(python_blocks()[0], namespace)  # noqa: S102 - the README's own code
    plant = namespace["MyMotor"]()
    assert isinstance(plant, Plant)
    assert np.array_equal(plant.reset(seed=0).speed, np.zeros(1))


def test_learning_snippet_runs(monkeypatch, capsys):
    tiny = learning.Recipe(episodes=4, relabel_targets=1, nfq=NFQConfig(hidden=(6, 5), epochs=10))
    monkeypatch.setattr(learning, "Recipe", lambda: tiny)
    real_bench = evaluate.motor_bench
    monkeypatch.setattr(evaluate, "motor_bench",
                        lambda load, **kw: real_bench(load, n_tasks=2, **kw))
    block = next(b for b in python_blocks() if "learn(" in b and "train(" in b)
    namespace: dict = {}
    exec(block, namespace)  # noqa: S102 - the README's own code
    ratio, settled = capsys.readouterr().out.split()
    assert float(ratio) > 0 and 0.0 <= float(settled) <= 1.0
    assert namespace["trained"].controller.task.config.band == pytest.approx(
        namespace["ident"].band())


def test_engine_snippet_runs():
    from nfqdrive.control.drivers import RandomIntegratingController
    from nfqdrive.plants.dc_motor import DCMotor

    controller = RandomIntegratingController(rng=np.random.default_rng(0))
    block = next(b for b in python_blocks() if "episodes.run(" in b)
    namespace = {"plant": DCMotor(), "controller": controller,
                 "targets": np.full((30, 1), 40.0)}
    exec(block, namespace)  # noqa: S102 - the README's own code
    assert len(namespace["made"].transitions) == 30
