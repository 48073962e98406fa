"""Imports run one way (docs/architecture.md): from the CLI down to the data format and the core.

A module may import its own layer and the layers below it, never one above: so a change at the
bottom (a data format, an error) never needs code at the top. Inside a layer the rule says
nothing, so the import graph of all modules is checked for cycles too. The Python API
(``lar_cli/api.py``) composes the layers below it beside the CLI, and nothing imports it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "lar_cli"
# Top to bottom. `lar_cli` itself (the version) may be imported from anywhere. `api` may import
# `app` and below, but not `cli`; and no module imports `api` (test_nothing_imports_the_api).
LAYERS = ("cli", "api", "app", "evaluation", "methods", "training", "models", "env", "data", "core")
TOP_LEVEL_FILES = {"__init__.py", "__main__.py", "api.py"}  # the version, `python -m lar_cli`, the API


def layer_of(module: str) -> str:
    """The layer of ``lar_cli.X.…`` (``__main__`` runs the CLI; ``lar_cli.api`` is the API)."""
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
        if len(parts) > 2 or parts[1] in ("__main__", "api"):  # lar_cli/__init__.py is the version only
            out.append((".".join(parts), path))
    return out


def test_every_module_belongs_to_a_layer():
    assert {layer_of(m) for m, _ in modules()} <= set(LAYERS)
    assert [p.name for p in PACKAGE.glob("*.py")] and {p.name for p in PACKAGE.glob("*.py")} <= TOP_LEVEL_FILES
    assert "lar_cli.api" in dict(modules()) and layer_of("lar_cli.api") == "api"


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


def module_name(path: Path, package: Path = PACKAGE) -> str:
    """``lar_cli/data/features/weights.py`` -> ``lar_cli.data.features.weights``; a package's
    ``__init__.py`` is the package itself."""
    parts = path.relative_to(package.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """Each module of ``package`` -> the modules of it that it imports (function-level too).

    ``from lar_cli.pkg import sub`` where ``sub`` is a module imports ``lar_cli.pkg.sub``, not
    ``lar_cli.pkg``: a package's ``__init__`` re-exporting its submodules is no cycle. Any other
    name from ``lar_cli.pkg`` comes from its ``__init__``.
    """
    paths = {module_name(path, package): path for path in sorted(package.rglob("*.py"))}
    top = package.name
    graph = {}
    for module, path in paths.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == top:
                for alias in node.names:
                    sub = f"{node.module}.{alias.name}"
                    targets.add(sub if sub in paths else node.module)
        graph[module] = targets & paths.keys()
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import cycle as ``[a, b, ..., a]``, or [] where there is none."""
    done: set[str] = set()
    path: list[str] = []  # the modules being visited, each importing the next

    def visit(module: str) -> list[str]:
        if module in path:
            return path[path.index(module) :] + [module]
        if module in done:
            return []
        path.append(module)
        for target in sorted(graph[module]):
            if cycle := visit(target):
                return cycle
        path.pop()
        done.add(module)
        return []

    for module in sorted(graph):
        if cycle := visit(module):
            return cycle
    return []


def test_no_import_cycle():
    """No module imports itself through others, within a layer or across layers (a lazy,
    function-level import hides a cycle from Python but not from this check)."""
    graph = import_graph()
    assert "lar_cli.data.features" in graph and "lar_cli.data.features.weights" in graph["lar_cli.data.features"]
    cycle = find_cycle(graph)
    assert not cycle, "import cycle: " + " -> ".join(cycle)


def _plant(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / "lar_cli" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return root / "lar_cli"


def test_the_rule_catches_a_planted_cycle(tmp_path):
    """The check itself: a package's ``__init__`` importing its submodules is no cycle; a
    submodule importing a name from that ``__init__`` is one, and so is a lazy loop of three."""
    package = _plant(
        tmp_path,
        {
            "__init__.py": "",
            "data/__init__.py": "",
            "data/pkg/__init__.py": "from lar_cli.data.pkg import sub\nfrom lar_cli.data.pkg.sub import f\n",
            "data/pkg/sub.py": "from lar_cli.data.pkg import other\n\ndef f(): ...\n",
            "data/pkg/other.py": "import lar_cli\n",
        },
    )
    assert find_cycle(import_graph(package)) == []
    _plant(tmp_path, {"data/pkg/other.py": "from lar_cli.data.pkg import f\n"})  # f from __init__
    assert find_cycle(import_graph(package)) == [
        "lar_cli.data.pkg",
        "lar_cli.data.pkg.sub",
        "lar_cli.data.pkg.other",
        "lar_cli.data.pkg",
    ]
    _plant(
        tmp_path,
        {
            "data/pkg/other.py": "",
            "data/a.py": "from lar_cli.data.b import g\n",
            "data/b.py": "import lar_cli.data.c\n",
            "data/c.py": "def h():\n    from lar_cli.data import a\n",
        },
    )
    assert find_cycle(import_graph(package)) == ["lar_cli.data.a", "lar_cli.data.b", "lar_cli.data.c", "lar_cli.data.a"]


def api_importers(package: Path = PACKAGE) -> list[str]:
    """The modules of ``package`` that import its ``api`` module, in any form
    (``from lar_cli import api`` included, which the layer rule's scan does not see)."""
    api = f"{package.name}.api"
    return sorted(module for module, targets in import_graph(package).items() if api in targets)


def test_nothing_imports_the_api():
    """``lar_cli.api`` is a facade for scripts over every layer, beside the CLI: a module of the
    package importing it would make the layers it composes depend on it (and the CLI is not
    built on it: each command composes the library itself)."""
    assert not api_importers()


def test_the_rule_catches_an_import_of_the_api(tmp_path):
    package = _plant(
        tmp_path,
        {
            "__init__.py": "",
            "api.py": "from lar_cli.app import train\n",
            "app/__init__.py": "",
            "app/train.py": "",
            "cli/__init__.py": "",
            "cli/main.py": "def main():\n    from lar_cli import api\n",
        },
    )
    assert api_importers(package) == ["lar_cli.cli.main"]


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
