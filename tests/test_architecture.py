"""Imports run one way (docs/architecture.md): from the CLI down to the data format and the core.

A module may import its own layer and the layers below it, never one above: so a change at the
bottom (a data format, an error) never needs code at the top, and there is no import cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "lar_cli"
# Top to bottom. `lar_cli` itself (the version) may be imported from anywhere.
LAYERS = ("cli", "app", "evaluation", "methods", "training", "models", "env", "data", "core")


def layer_of(module: str) -> str:
    """The layer of ``lar_cli.X.…`` (``__main__`` runs the CLI)."""
    top = module.split(".")[1]
    return "cli" if top == "__main__" else top


def lar_imports(path: Path) -> list[str]:
    """The lar_cli modules a file imports (at any depth of the file: function-level ones too)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name.startswith("lar_cli.")]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("lar_cli."):
            found.append(node.module)
    return found


def modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if len(parts) > 2 or parts[1] == "__main__":  # files directly in lar_cli/ are the version only
            out.append((".".join(parts), path))
    return out


def test_every_module_belongs_to_a_layer():
    assert {layer_of(m) for m, _ in modules()} <= set(LAYERS)
    assert [p.name for p in PACKAGE.glob("*.py")] and {p.name for p in PACKAGE.glob("*.py")} <= {
        "__init__.py",
        "__main__.py",
    }


@pytest.mark.parametrize("module,path", modules(), ids=[m for m, _ in modules()])
def test_imports_only_its_own_layer_or_below(module, path):
    rank = LAYERS.index(layer_of(module))
    upward = [m for m in lar_imports(path) if LAYERS.index(layer_of(m)) < rank]
    assert not upward, f"{module} imports a layer above its own ({layer_of(module)}): {upward}"


def test_the_rule_catches_an_upward_import(tmp_path):
    """The check itself: a data module importing the methods is flagged."""
    bad = tmp_path / "bad.py"
    bad.write_text("from lar_cli.methods import get_method\n", encoding="utf-8")
    rank = LAYERS.index("data")
    assert [m for m in lar_imports(bad) if LAYERS.index(layer_of(m)) < rank] == ["lar_cli.methods"]


def test_only_the_cli_imports_click():
    """The library below the CLI reports through return values, errors and core.progress.note, so
    it can be used from Python, a notebook or another tool without click."""
    clicky = [m for m, path in modules() if layer_of(m) != "cli" and "click" in _top_level_packages(path)]
    assert not clicky


def _top_level_packages(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module.split(".")[0])
    return names
