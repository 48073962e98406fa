"""The scripts of benchmarks/ import against today's library (a renamed or reshaped API breaks
them at import, as the Recipe's did), and each has the entry point its docstring runs."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

SCRIPTS = sorted(
    p.stem for p in (Path(__file__).parent.parent / "benchmarks").glob("*.py") if not p.stem.startswith("_")
)


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_benchmark_script_imports_and_has_a_main(name):
    module = importlib.import_module(f"benchmarks.{name}")
    assert callable(getattr(module, "main", None)), f"benchmarks/{name}.py has no main()"
