"""``results.json``: evaluation records and how they were made, which ``lar docs refresh`` renders
as the documents' results tables (lar_cli.app.docs).

Two commands write one, through :func:`write_results_file`: ``lar reproduce`` beside its tables
(its settings: the reproduction's options), and ``lar eval --results FILE`` (its settings,
:func:`eval_settings`: the table's steps, the seeds, the split, the moves and the command line
that wrote it), so that every number of a document can be remade by the command it names.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from lar_cli import __version__
from lar_cli.core.provenance import source_commit, utc_now, write_json_atomic


def write_results_file(path: str | os.PathLike, records: list[dict[str, Any]], settings: dict[str, Any]) -> None:
    """Write ``records`` and the ``settings`` that made them to ``path`` (atomically), with the lar
    version and commit and the time they were written."""
    write_json_atomic(path, {**made_now(), "settings": settings, "records": records})


def measures_table(measures: Sequence[dict[str, Any]], seeds: Sequence[int]) -> str:
    """The Markdown table of a measures file's figures (a script of benchmarks/ writes one, and
    prints this table): a row a measure (``{"measure": name, "values": [one a seed]}``), a column
    a seed and their mean, in per cent."""
    lines = [
        "| measure | " + " | ".join(f"seed {s}" for s in seeds) + " | mean |",
        "|---|" + "---:|" * (len(seeds) + 1),
    ]
    for measure in measures:
        values = measure["values"]
        cells = [f"{100 * v:.1f} %" for v in values] + [f"**{100 * sum(values) / len(values):.1f} %**"]
        lines.append(f"| {measure['measure']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def made_now() -> dict[str, Any]:
    """What every results file records of its making: the lar version and commit, and when."""
    return {"lar_version": __version__, "lar_commit": source_commit(), "created": utc_now()}


def eval_settings(
    records: Sequence[dict[str, Any]], steps: Sequence[int], split: str, moves: str, command: str
) -> dict[str, Any]:
    """What ``lar eval --results`` records of its table: the steps of its columns (a results
    marker's default), the number of seeds (distinct among the records), the split and moves
    scored, and ``command``, the command line as typed, which the document's line names."""
    return {
        "steps": list(steps),
        "seeds": len({record["seed"] for record in records}),
        "split": split,
        "moves": moves,
        "command": command,
    }
