"""First contact: help comes at once (torch is not imported for it) and lists what a user needs."""

from __future__ import annotations

import subprocess
import sys

from lar_cli.methods import get_method, method_names
from tests.conftest import REPO, run_cli


def _modules_imported_by(code: str) -> set[str]:
    """The modules a fresh interpreter has loaded after running ``code``."""
    script = f"import sys\n{code}\nprint('\\n'.join(sys.modules))"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, check=True)
    return set(result.stdout.split())


def test_the_command_tree_loads_without_torch():
    """`lar --help`, and a typo's error, cost no torch import (5 s on a small machine)."""
    loaded = _modules_imported_by("from lar_cli.cli.main import cli")
    assert "lar_cli.cli.train" in loaded and "lar_cli.cli.prepare.sun360" in loaded
    assert "torch" not in loaded


def test_every_command_answers_help_and_the_everyday_ones_show_examples():
    groups = ["prepare"]
    commands = ["info", "train", "eval", "show", "reproduce", "tune", "prepare merge"]
    for name in groups + commands + ["prepare sun360", "prepare germs", "prepare synthetic"]:
        usage = run_cli(*name.split(), "--help").output.splitlines()[0]
        assert usage.startswith("Usage: ") and f" {name} [OPTIONS]" in usage, name
    for name in commands:
        assert "Example" in run_cli(*name.split(), "--help").output, name


def test_train_help_lists_every_method_with_its_table_row():
    text = run_cli("train", "--help").output
    for name in method_names():
        assert any(line.split()[:1] == [name] and get_method(name).label in line for line in text.splitlines()), name
