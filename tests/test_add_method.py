"""docs/architecture.md's "Adding a method", followed to the letter with a method that has an
option: one module (its options, name, label, group, training and agent), its import, and a
docs marker; then lar train, --set, --list-options, lar eval and the docs table pick it up.

The module is written where the test can remove it again (a temporary folder, not
lar_cli/methods/), and importing it stands in for the guide's line in lar_cli/methods/__init__.py;
it registers into a copy of the registry, so no other test sees it.
"""

from __future__ import annotations

import importlib.util
import json
import sys

import numpy as np
import pytest

from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.methods import Group, config_families, registry
from lar_cli.training.configs import refresh_tables
from tests._train_data import tiny_benchmark
from tests.conftest import run_cli

# Step 1 of the guide: lar_cli/methods/my_method.py, a complete method with one option.
MY_METHOD = '''
"""One class: every episode answered with the class ``answer``, whatever it sees."""

from dataclasses import dataclass
from typing import cast

import torch

from lar_cli.core.errors import LarError
from lar_cli.core.runs import RunDir
from lar_cli.methods.base import Group, Method
from lar_cli.methods.chance import FixedBeliefAgent
from lar_cli.methods.registry import register
from lar_cli.training.configs import NON_NEGATIVE, Config, option
from lar_cli.training.context import TrainContext


@dataclass(frozen=True)
class OneClassConfig(Config):
    answer: int = option(0, "the class every episode is answered with (its index)", bound=NON_NEGATIVE)


@register
class OneClass(Method):
    name = "one-class"
    label = "One class"
    group = Group.PASSIVE
    config_class = OneClassConfig
    depends_on_T = False

    def train(self, context: TrainContext) -> None:
        answer, n_classes = cast(OneClassConfig, context.config).answer, len(context.meta.classes)
        if answer >= n_classes:
            raise LarError(f"answer={answer}: the file has {n_classes} classes")
        belief = torch.full((n_classes,), -1e9)
        belief[answer] = 0.0
        context.run.save_checkpoint("best", {"log_belief": torch.log_softmax(belief, dim=0)})

    def load_agent(self, run: RunDir, device: str = "cpu") -> FixedBeliefAgent:
        return FixedBeliefAgent(run.load_checkpoint("best")["log_belief"])
'''

# Step 3: the marker of its options table in the document that describes it.
MARKER = "<!-- options: OneClassConfig -->\n\n"


@pytest.fixture
def my_method(tmp_path, monkeypatch):
    """Steps 1 and 2: the module written, then imported (it registers itself), for one test."""
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    path = tmp_path / "my_method.py"
    path.write_text(MY_METHOD)
    spec = importlib.util.spec_from_file_location("my_method", path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "my_method", module)
    spec.loader.exec_module(module)
    return module


def test_a_method_added_as_the_guide_says_trains_evaluates_and_documents_itself(my_method, tmp_path):
    data = tiny_benchmark(tmp_path)
    listed = run_cli("train", data, "--method", "one-class", "--list-options").output
    assert "answer" in listed and "the class every episode is answered with" in listed

    run = tmp_path / "run"
    run_cli("train", data, "--method", "one-class", "--out", run, "--set", "answer=2", "--quiet")
    assert json.loads((run / "config.json").read_text())["hparams"] == {"answer": 2}
    refused = run_cli("train", data, "--method", "one-class", "--out", tmp_path / "bad", "--set", "answer=-1", expect=2)
    assert "bad option answer=-1 (must be >= 0)" in refused.output

    table = run_cli("eval", run, "--steps", "1", "--quiet").output
    share = 100 * np.mean(open_viewgrid(data).load_split("test").labs == 2)
    assert f"| {Group.PASSIVE.label} | One class (answer=2) | **{share:.2f}** |" in table  # its group, the only row

    documented = refresh_tables(MARKER, config_families())
    assert "| `answer` | int >= 0 | 0 | the class every episode is answered with (its index) |" in documented


def test_the_registry_is_the_packages_own_again():
    assert "one-class" not in registry.method_names() and "OneClassConfig" not in config_families()
