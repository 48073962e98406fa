"""``lar docs refresh``: every generated table of the documentation, written from its source.

Two kinds of table are generated, so that no number or default in README.md and docs/ is pasted
by hand:

- **Options tables** follow ``<!-- options: FamilyName -->`` and are written from the config
  dataclasses the registered methods' options are made of (:func:`lar_cli.methods.config_families`,
  :func:`lar_cli.training.configs.refresh_tables`).
- **Results tables** sit between ``<!-- results: PATH [task=T] [steps=1,2,3] [methods=a,b] -->``
  and ``<!-- /results -->``, and are written from the records of the ``results.json`` at PATH
  (relative to the repository), which ``lar reproduce`` or ``lar eval --results`` wrote
  (lar_cli.evaluation.results): the same tables it printed, restricted to one task or some
  methods where the marker says so, with a line under them naming the file and the command that
  made it.
- **Measures tables** sit between ``<!-- measures: PATH -->`` and ``<!-- /measures -->``, and are
  written from a JSON file of named figures over seeds (``measures``: a name and one value a seed each)
  that a script of benchmarks/ wrote with its command line in its settings
  (``benchmarks/design_check.py``: the built-in benchmark's design check).

A test refreshes every document in memory and fails when one differs from what is committed.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from lar_cli.core.errors import LarError, file_error
from lar_cli.core.provenance import write_text_atomic
from lar_cli.evaluation.results import measures_table
from lar_cli.evaluation.tables import render_tables
from lar_cli.methods import config_families
from lar_cli.training.configs import refresh_tables

DOCUMENTS = ("README.md", "docs/*.md")  # the files whose marked tables are generated
RESULTS = re.compile(
    r"^<!-- results: (?P<path>\S+)(?P<options>[^>]*?) -->\n(?P<body>.*?)^<!-- /results -->$", re.M | re.S
)
OPTIONS = ("task", "steps", "methods")
MEASURES = re.compile(r"^<!-- measures: (?P<path>\S+) -->\n(?P<body>.*?)^<!-- /measures -->$", re.M | re.S)


def documents(root: str | Path = ".") -> list[Path]:
    """The documents under the repository ``root`` whose tables are generated."""
    return sorted(path for pattern in DOCUMENTS for path in Path(root).glob(pattern))


def refresh_text(markdown: str, root: str | Path, where: str | Path = "document") -> str:
    """``markdown`` with its options tables and results tables regenerated."""
    markdown = RESULTS.sub(lambda m: _results_block(m, Path(root), where), refresh_tables(markdown, config_families()))
    return MEASURES.sub(lambda m: _measures_block(m, Path(root)), markdown)


def refresh_documents(root: str | Path = ".", check: bool = False) -> list[Path]:
    """Regenerate every document's tables under ``root``; the documents that changed (with
    ``check``, that would change: nothing is written)."""
    changed = []
    for path in documents(root):
        text = path.read_text(encoding="utf-8")
        fresh = refresh_text(text, root, path)
        if fresh != text:
            changed.append(path)
            if not check:
                write_text_atomic(path, fresh)
    return changed


def _results_block(match: re.Match[str], root: Path, where: str | Path) -> str:
    options = _marker_options(match["options"], where)
    source = root / match["path"]
    results = _read_results(source)
    records = results["records"]
    if "task" in options:
        records = [r for r in records if r.get("task", "recognition") == options["task"]]
    if "methods" in options:
        wanted = options["methods"].split(",")
        records = [r for r in records if r["method"] in wanted]
    if not records:
        raise file_error(source, f"has no records for the table that {where} asks for ({match['options'].strip()})")
    steps = [int(s) for s in options.get("steps", ",".join(map(str, results["settings"]["steps"]))).split(",")]
    table = render_tables(records, steps, "md", provenance=False)  # the line under it names the source
    made_by = _made_by(match["path"], results, _trained_commits(records))
    return f"<!-- results: {match['path']}{match['options']} -->\n{table}\n{made_by}\n<!-- /results -->"


def _measures_block(match: re.Match[str], root: Path) -> str:
    """A measures table: a row a figure, a column a seed and their mean, in per cent."""
    source = root / match["path"]
    results = _read_json(source)
    if not isinstance(results, dict) or not isinstance(results.get("measures"), list) or "settings" not in results:
        raise file_error(source, "not a measures file of a benchmarks/ script (no measures and settings)")
    table = measures_table(results["measures"], results["settings"]["seeds"])
    return f"<!-- measures: {match['path']} -->\n{table}\n\n{_made_by(match['path'], results)}\n<!-- /measures -->"


def _trained_at(trained: list[str], evaluated: str | None) -> str:
    if not trained or trained == [evaluated]:
        return ""
    return f"; runs trained at {', '.join(trained)}"


def _marker_options(text: str, where: str | Path) -> dict[str, str]:
    options = dict(part.split("=", 1) for part in text.split() if "=" in part)
    unknown = sorted(set(options) - set(OPTIONS)) + [p for p in text.split() if "=" not in p]
    if unknown:
        raise LarError(f"{where}: a results marker has {', '.join(unknown)}; it takes {', '.join(OPTIONS)}")
    return options


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise file_error(path, "not found (a marker names it)") from None
    except json.JSONDecodeError as exc:
        raise file_error(path, f"not JSON ({exc.msg}, line {exc.lineno})") from None


def _read_results(path: Path) -> dict[str, Any]:
    results = _read_json(path)
    if not isinstance(results, dict) or not {"records", "settings"} <= set(results):
        raise file_error(path, "not a results.json of lar reproduce or lar eval --results (no records and settings)")
    return results


def _trained_commits(records: list[dict[str, Any]]) -> list[str]:
    """The commits the records' runs were trained at, where their runs recorded one."""
    return sorted({str(r["trained_commit"]) for r in records if r.get("trained_commit")})


def _made_by(path: str, results: dict[str, Any], trained: list[str] | None = None) -> str:
    """The line under a results table: its file, the command that wrote it (``lar reproduce``, or
    the ``lar eval --results`` command line its settings record), the lar version, commit and day,
    the seeds, and the commits its runs were ``trained`` at when that is not the commit that
    evaluated them (a study's runs are trained first and evaluated later)."""
    settings = results["settings"]
    command, seeds = settings.get("command", "lar reproduce"), settings.get("seeds", "?")
    seeds = len(seeds) if isinstance(seeds, list) else seeds  # a measures file lists its seeds
    commit = f" at commit {results['lar_commit']}" if results.get("lar_commit") else ""
    return (
        f"*Written by `lar docs refresh` from `{path}`: `{command}` (lar {results.get('lar_version', '?')}{commit},"
        f" {str(results.get('created', '?'))[:10]}), {seeds} seed{'' if seeds == 1 else 's'}"
        f"{_trained_at(trained or [], results.get('lar_commit'))}.*\n"
    )
